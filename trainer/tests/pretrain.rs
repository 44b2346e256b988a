//! The pretraining pipeline end to end at toy size: an expert checkpoint from `pretrain expert`'s
//! PPO, then `pretrain distill` into a BFM file the runtime loads, killed and resumed; and the
//! motion-capture path from a DeepMimic file through `motion import` to a tracking expert and
//! its distilled student.

use std::path::Path;

use clap::Parser;
use tasktokens_runtime::controller::Controller;
use tasktokens_runtime::BfmFile;
use tasktokens_trainer::pretrain::{distill, DistillArgs, DistillStats};
use tasktokens_trainer::train::{self, TrainArgs};

#[derive(Parser)]
struct TrainCli {
    #[command(flatten)]
    args: TrainArgs,
}

#[derive(Parser)]
struct MotionCli {
    #[command(subcommand)]
    cmd: tasktokens_trainer::motion::command::MotionCommand,
}

#[derive(Parser)]
struct PretrainCli {
    #[command(subcommand)]
    cmd: tasktokens_trainer::pretrain::PretrainCommand,
}

#[derive(Parser)]
struct DistillCli {
    #[command(flatten)]
    args: DistillArgs,
}

#[derive(Parser)]
struct EvalCli {
    #[command(flatten)]
    args: tasktokens_trainer::eval::EvalArgs,
}

fn log_lines(dir: &Path) -> Vec<DistillStats> {
    std::fs::read_to_string(dir.join("log.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// `train --method from-scratch` of a toy MLP on `task` into `out` for one update (unless `extra`, more
/// flags, gives `--updates`).
fn toy_expert(task: &str, out: &Path, extra: &[&str]) -> anyhow::Result<()> {
    let o = out.to_string_lossy().to_string();
    let mut v = vec![
        "t",
        "--method",
        "from-scratch",
        "--task",
        task,
        "--mlp-widths",
        "32",
        "--critic-widths",
        "32",
        "--num-envs",
        "4",
        "--horizon",
        "8",
        "--minibatch",
        "16",
        "--epochs",
        "1",
        "--out",
        &o,
    ];
    if !extra.contains(&"--updates") {
        v.extend(["--updates", "1"]);
    }
    v.extend_from_slice(extra);
    train::run(TrainCli::parse_from(v).args)
}

/// `pretrain distill` arguments of a toy run of `expert` into `out`.
fn toy_distill(expert: &Path, out: &Path, iterations: &str, resume: bool) -> DistillArgs {
    toy_distill_of(&[expert], out, iterations, resume)
}

/// `pretrain distill` arguments of a toy run of the `experts` together into `out`.
fn toy_distill_of(experts: &[&Path], out: &Path, iterations: &str, resume: bool) -> DistillArgs {
    let c: Vec<String> = experts
        .iter()
        .map(|e| e.to_string_lossy().to_string())
        .collect();
    let o = out.to_string_lossy().to_string();
    let mut v = vec!["d", "--expert"];
    v.extend(c.iter().map(String::as_str));
    v.extend([
        "--out",
        &o,
        "--iterations",
        iterations,
        "--num-envs",
        "4",
        "--horizon",
        "4",
        "--minibatch",
        "8",
        "--buffer",
        "64",
        "--stats-steps",
        "4",
        "--expert-iterations",
        "1",
    ]);
    if resume {
        v.push("--resume");
    }
    DistillCli::parse_from(v).args
}

#[test]
fn distill_writes_a_loadable_bfm_and_resumes() {
    let root = std::env::temp_dir().join(format!("tasktokens-pretrain-{}", std::process::id()));
    let expert = root.join("expert");
    let out = root.join("bfm");
    toy_expert("goals", &expert, &[]).unwrap();
    let ckpt = expert.join("checkpoint.safetensors");
    let args = |iterations: &str, resume: bool| toy_distill(&ckpt, &out, iterations, resume);
    distill(args("2", false)).unwrap();
    assert_eq!(log_lines(&out).len(), 2);
    let first = BfmFile::load(out.join("bfm.safetensors")).unwrap();
    distill(args("3", true)).unwrap();
    let log = log_lines(&out);
    assert_eq!(
        log.iter().map(|s| s.iteration).collect::<Vec<_>>(),
        vec![1, 2, 3]
    );
    assert_eq!(log[2].env_steps, 3 * 4 * 4);
    assert_eq!(log[0].beta, 1.0);
    assert_eq!(log[2].beta, 0.0);
    let bfm = BfmFile::load(out.join("bfm.safetensors")).unwrap();
    assert_ne!(
        bfm.content_hash(),
        first.content_hash(),
        "the resumed iteration trained"
    );
    assert_eq!(
        bfm.extra_metadata
            .get("tasktokens.provenance.iterations")
            .map(String::as_str),
        Some("3")
    );
    // The student's statistics came from data, not the identity initialisation.
    let var = bfm.weights.values("tokens.state.norm.var").unwrap();
    assert!(var.iter().any(|v| (v - 1.0).abs() > 1e-3));
    // The runtime (and so the C ABI) runs it.
    Controller::new(bfm).unwrap();

    // A run that is already complete does nothing; a non-expert checkpoint is refused.
    distill(args("3", true)).unwrap();
    assert_eq!(log_lines(&out).len(), 3);
    let mut bad = args("1", false);
    bad.expert = vec![out.join("distill_state.safetensors")];
    let err = format!("{:#}", distill(bad).unwrap_err());
    assert!(err.contains("--expert"), "{err}");
    // Several experts must all track clips.
    let err = format!(
        "{:#}",
        distill(toy_distill_of(
            &[&ckpt, &ckpt],
            &root.join("two"),
            "1",
            false
        ))
        .unwrap_err()
    );
    assert!(err.contains("tracking experts"), "{err}");
    // A resume that asks for another simulator randomisation than the run's is refused.
    let mut other = args("4", true);
    other.env.randomize.randomize_gains = vec![0.5, 1.5];
    let err = format!("{:#}", distill(other).unwrap_err());
    assert!(err.contains("randomisation"), "{err}");
    // A floor keeps the expert driving a share of the environments.
    let mut floor = args("4", true);
    floor.expert_floor = 0.5;
    distill(floor).unwrap();
    assert_eq!(log_lines(&out)[3].beta, 0.5);
    std::fs::remove_dir_all(root).ok();
}

/// The walking-expert path at toy size: a plain Goals expert, a `goals_gait` expert grown from it
/// (`--init-actor`: two more inputs) and trained with the virtual assistant, then distilled.
#[test]
fn a_gait_expert_grows_from_a_plain_one_trains_assisted_and_distils() {
    let root = std::env::temp_dir().join(format!("tasktokens-gait-{}", std::process::id()));
    let (plain, gait, out) = (root.join("plain"), root.join("gait"), root.join("bfm"));
    let run = toy_expert;
    run("goals", &plain, &[]).unwrap();
    let init = plain
        .join("checkpoint.safetensors")
        .to_string_lossy()
        .to_string();
    run(
        "goals_gait",
        &gait,
        &["--init-actor", &init, "--assist", "0.5"],
    )
    .unwrap();
    // The assistant exists only on the pretraining tasks, and only in [0, 1].
    let e = format!(
        "{:#}",
        run("direction", &root.join("x"), &["--assist", "0.5"]).unwrap_err()
    );
    assert!(e.contains("--assist"), "{e}");
    let e = format!(
        "{:#}",
        run("goals", &root.join("x"), &["--assist", "2"]).unwrap_err()
    );
    assert!(e.contains("[0, 1]"), "{e}");
    // Widths that do not match are refused, naming the file and what differs.
    let e = format!(
        "{:#}",
        run(
            "goals_gait",
            &root.join("y"),
            &["--init-actor", &init, "--mlp-widths", "16"]
        )
        .unwrap_err()
    );
    assert!(
        e.contains("--init-actor") && e.contains(&init) && e.contains("actor tensors"),
        "{e}"
    );

    let args = toy_distill(&gait.join("checkpoint.safetensors"), &out, "1", false);
    distill(args).unwrap();
    Controller::new(BfmFile::load(out.join("bfm.safetensors")).unwrap()).unwrap();
    std::fs::remove_dir_all(root).ok();
}

/// A DeepMimic humanoid3d clip (JSON, y up): `frames` frames of a standing pose whose root
/// glides forward at 0.6 m/s and sways its chest.
fn deepmimic_json(frames: usize) -> String {
    let identity = [1.0, 0.0, 0.0, 0.0];
    let rows: Vec<String> = (0..frames)
        .map(|f| {
            let t = f as f64 / 30.0;
            let sway = 0.1 * (t * 6.0).sin();
            let mut v = vec![1.0 / 30.0, 0.6 * t, 0.85, 0.0];
            v.extend(identity);
            v.extend([(sway / 2.0).cos(), 0.0, 0.0, (sway / 2.0).sin()]); // chest
            v.extend(identity); // neck
            for _side in 0..2 {
                v.extend(identity); // hip
                v.push(0.0); // knee
                v.extend(identity); // ankle
                v.extend(identity); // shoulder
                v.push(0.0); // elbow
            }
            assert_eq!(v.len(), 44);
            format!(
                "[{}]",
                v.iter().map(f64::to_string).collect::<Vec<_>>().join(",")
            )
        })
        .collect();
    format!("{{\"Loop\": \"wrap\", \"Frames\": [{}]}}", rows.join(","))
}

/// The motion path at toy size: a DeepMimic file imported by `motion import`, a tracking expert
/// trained on that file alone (`--motions`, recorded in its checkpoint and resumed from it),
/// then distilled, killed and resumed, into a BFM the runtime loads.
#[test]
fn an_imported_clip_trains_a_tracking_expert_that_distils_and_resumes() {
    let root = std::env::temp_dir().join(format!("tasktokens-track-e2e-{}", std::process::id()));
    std::fs::create_dir_all(&root).unwrap();
    let source = root.join("humanoid3d_glide.txt");
    std::fs::write(&source, deepmimic_json(40)).unwrap();
    let clips = root.join("clips");
    let (s, c) = (
        source.to_string_lossy().to_string(),
        clips.to_string_lossy().to_string(),
    );
    tasktokens_trainer::motion::command::run(
        MotionCli::parse_from(["m", "import", "--out", &c, &s]).cmd,
    )
    .unwrap();
    let clip = clips.join("glide.motion.safetensors");
    assert!(
        clip.exists(),
        "motion import writes NAME.motion.safetensors"
    );
    let clip_arg = clip.to_string_lossy().to_string();

    let expert = root.join("expert");
    let flags = ["--motions", clip_arg.as_str()];
    let keep = ["--keep-best", "1", "--keep-best-episodes", "2"];
    toy_expert("track", &expert, &[&flags[..], &keep[..]].concat()).unwrap();
    // `--keep-best`: the first score is the best so far, a checkpoint of that update.
    let best: tasktokens_trainer::track_score::BestScore =
        serde_json::from_slice(&std::fs::read(expert.join("best.json")).unwrap()).unwrap();
    assert_eq!((best.update, best.episodes), (1, 2));
    assert_eq!(best.clips.len(), 1, "the clip, not its mirror: {best:?}");
    assert_eq!(best.clips[0].0, "glide");
    let kept = tasktokens_trainer::checkpoint::read_meta(&expert.join("best.safetensors")).unwrap();
    assert_eq!(kept.updates, 1);
    let ckpt = expert.join("checkpoint.safetensors");
    let meta = tasktokens_trainer::checkpoint::read_meta(&ckpt).unwrap();
    let record = tasktokens_trainer::run_record::RunRecord::of_checkpoint(&meta).unwrap();
    assert_eq!(
        record.motions,
        Some(vec![std::path::PathBuf::from(&clip_arg)])
    );
    assert_eq!(meta.extra["motions"], serde_json::json!([clip_arg]));
    // Resuming without the motions is another run's settings, and is refused.
    let mut resume = vec!["--resume", "--updates", "2"];
    let err = format!("{:#}", toy_expert("track", &expert, &resume).unwrap_err());
    assert!(err.contains("motions"), "{err}");
    resume.extend(flags);
    toy_expert("track", &expert, &resume).unwrap();
    assert_eq!(
        tasktokens_trainer::checkpoint::read_meta(&ckpt)
            .unwrap()
            .updates,
        2
    );

    let out = root.join("bfm");
    let keeping = |iterations, resume| {
        let mut a = toy_distill(&ckpt, &out, iterations, resume);
        (a.keep.keep_best, a.keep.keep_best_episodes) = (1, 2);
        a.ema = Some(0.5);
        a
    };
    distill(keeping("1", false)).unwrap();
    let ema1 = BfmFile::load(out.join("bfm_ema.safetensors")).unwrap();
    let bfm1 = BfmFile::load(out.join("bfm.safetensors")).unwrap();
    // A trainable tensor: the average (half the start, half iteration 1) is not the student.
    let (name, _) = (ema1.weights.iter())
        .find(|(n, w)| w.values() != bfm1.weights.get(n).and_then(|b| b.values()))
        .expect("the average differs from the student in a trainable tensor");
    let name = name.to_string();
    distill(keeping("2", true)).unwrap();
    let log = log_lines(&out);
    assert_eq!(
        log.iter().map(|s| s.iteration).collect::<Vec<_>>(),
        vec![1, 2]
    );
    let bfm = BfmFile::load(out.join("bfm.safetensors")).unwrap();
    // `--ema`: the weight average is a BFM of its own, between the iterations' weights.
    let ema = BfmFile::load(out.join("bfm_ema.safetensors")).unwrap();
    assert_ne!(ema.content_hash(), bfm.content_hash());
    let key = tasktokens_trainer::pretrain::EMA_KEY;
    assert_eq!(ema.extra_metadata.get(key).map(String::as_str), Some("0.5"));
    // The resume continued the average: half of iteration 1's average, half iteration 2.
    let values = |f: &BfmFile| f.weights.values(&name).unwrap().to_vec();
    let (a1, a2, b2) = (values(&ema1), values(&ema), values(&bfm));
    for ((a1, a2), b2) in a1.iter().zip(&a2).zip(&b2) {
        assert!(
            (a2 - (0.5 * a1 + 0.5 * b2)).abs() < 1e-6,
            "{name}: {a2} vs {a1}, {b2}"
        );
    }
    Controller::new(ema).unwrap();
    Controller::new(bfm).unwrap();
    // `--keep-best`: the student is scored on the clip, and the best iteration is a BFM file
    // (the resume read the first best back: a later one is kept only where it beats it).
    let best: tasktokens_trainer::track_score::BestScore =
        serde_json::from_slice(&std::fs::read(out.join("best.json")).unwrap()).unwrap();
    assert!([1, 2].contains(&best.update), "{best:?}");
    assert_eq!((best.episodes, best.clips.len()), (2, 1));
    assert_eq!(best.weights.as_deref(), Some("weight average"));
    assert_eq!(best.clips[0].0, "glide");
    let kept = BfmFile::load(out.join("best.safetensors")).unwrap();
    assert_eq!(
        kept.extra_metadata
            .get("tasktokens.provenance.iterations")
            .map(String::as_str),
        Some(best.update.to_string().as_str())
    );

    // A second expert on another clip: the two teach one student, which plays both clips.
    let hop_source = root.join("humanoid3d_hop.txt");
    std::fs::write(&hop_source, deepmimic_json(36)).unwrap();
    let h = hop_source.to_string_lossy().to_string();
    tasktokens_trainer::motion::command::run(
        MotionCli::parse_from(["m", "import", "--out", &c, &h]).cmd,
    )
    .unwrap();
    let hop = clips
        .join("hop.motion.safetensors")
        .to_string_lossy()
        .to_string();
    let hop_expert = root.join("hop_expert");
    toy_expert("track", &hop_expert, &["--motions", &hop]).unwrap();
    let hop_ckpt = hop_expert.join("checkpoint.safetensors");
    let both = root.join("bfm_both");
    distill(toy_distill_of(&[&ckpt, &hop_ckpt], &both, "1", false)).unwrap();
    let bfm = BfmFile::load(both.join("bfm.safetensors")).unwrap();
    let prov =
        tasktokens_trainer::run_record::DistillProvenance::from_metadata(&bfm.extra_metadata)
            .unwrap();
    assert_eq!(prov.experts, vec![ckpt.clone(), hop_ckpt.clone()]);
    assert!(prov.recipe.contains("2 Track experts"), "{}", prov.recipe);
    // The student gets the standing pose it learnt to start from, in place; its hash (and so
    // its encoders) and its provenance stay.
    let student = both.join("bfm.safetensors");
    tasktokens_trainer::pretrain::run(
        PretrainCli::parse_from(["p", "standing-pose", student.to_str().unwrap()]).cmd,
    )
    .unwrap();
    let posed = BfmFile::load(&student).unwrap();
    let want = tasktokens_trainer::motion::standing::standing_pose(
        &tasktokens_trainer::sim::CharacterModel::default_humanoid(),
    )
    .unwrap();
    assert_eq!(posed.standing_pose(), Some(&want));
    assert_eq!(posed.content_hash(), bfm.content_hash());
    assert_eq!(posed.extra_metadata, bfm.extra_metadata);
    // Clip weights name the merged clips; an unknown one is named with the clips there are.
    let mut args = toy_distill_of(&[&ckpt, &hop_ckpt], &root.join("bfm3"), "1", false);
    args.clip_weights = vec![("skip".into(), 2.0)];
    let err = format!("{:#}", distill(args).unwrap_err());
    assert!(err.contains("glide") && err.contains("hop"), "{err}");
    // Shares outside [0, 1] are refused as the command line is read, naming the flag.
    for flag in ["--path-starts", "--expert-floor", "--visible-probability"] {
        for value in ["1.5", "-0.1", "NaN"] {
            let given = format!("{flag}={value}");
            let argv = ["d", "--expert", "x.safetensors", &given];
            let err = DistillCli::try_parse_from(argv).err().unwrap().to_string();
            assert!(err.contains(flag) && err.contains("from 0 to 1"), "{err}");
        }
    }

    // The clip re-imported with another frame: resuming or distilling the expert on it is
    // refused, naming the clip (the record keeps each clip's content hash).
    std::fs::write(&source, deepmimic_json(41)).unwrap();
    tasktokens_trainer::motion::command::run(
        MotionCli::parse_from(["m", "import", "--out", &c, &s]).cmd,
    )
    .unwrap();
    let mut resume = vec!["--resume", "--updates", "3"];
    resume.extend(flags);
    let err = format!("{:#}", toy_expert("track", &expert, &resume).unwrap_err());
    assert!(err.contains("`glide` differs"), "{err}");
    let err = format!(
        "{:#}",
        distill(toy_distill(&ckpt, &root.join("bfm4"), "1", false)).unwrap_err()
    );
    assert!(err.contains("`glide` differs"), "{err}");

    // The recorded clip is needed to distil: a missing file is named.
    std::fs::remove_file(&clip).unwrap();
    let err = format!(
        "{:#}",
        distill(toy_distill(&ckpt, &root.join("bfm2"), "1", false)).unwrap_err()
    );
    assert!(err.contains("glide.motion.safetensors"), "{err}");
    std::fs::remove_dir_all(root).ok();
}

/// `--mjcf` through the whole pipeline: an expert on a user's file (the shipped humanoid with
/// its root inside the ground, where ProtoMotions' `smpl_humanoid.xml` puts it), its student
/// distilled on the same file without naming it again (the expert's checkpoint records it),
/// Task Tokens trained and evaluated on it. Naming another file where the expert recorded one,
/// or resuming without the file, is refused.
#[test]
fn a_users_mjcf_goes_through_pretrain_train_and_eval() {
    use tasktokens_trainer::sim::character::DEFAULT_HUMANOID_MJCF;
    let root = std::env::temp_dir().join(format!("tasktokens-mjcf-e2e-{}", std::process::id()));
    std::fs::create_dir_all(&root).unwrap();
    let mjcf = root.join("user_humanoid.xml");
    std::fs::write(
        &mjcf,
        DEFAULT_HUMANOID_MJCF.replace(
            r#"<body name="Pelvis" pos="0 0 0.89">"#,
            r#"<body name="Pelvis" pos="0 0 0.028">"#,
        ),
    )
    .unwrap();
    let m = mjcf.to_string_lossy().to_string();
    let expert = root.join("expert");
    toy_expert("goals", &expert, &["--mjcf", &m]).unwrap();
    let e = format!(
        "{:#}",
        toy_expert("goals", &expert, &["--resume", "--updates", "2"]).unwrap_err()
    );
    assert!(e.contains("mjcf"), "resumed without the file: {e}");

    let ckpt = expert.join("checkpoint.safetensors");
    let student = root.join("bfm");
    distill(toy_distill(&ckpt, &student, "1", false)).unwrap();
    let mut other = toy_distill(&ckpt, &root.join("bfm2"), "1", false);
    other.env.character.mjcf = Some(root.join("another.xml"));
    let e = format!("{:#}", distill(other).unwrap_err());
    assert!(
        e.contains("the expert was trained on") && e.contains(&m),
        "{e}"
    );

    tokens_train_and_eval(&root, &student.join("bfm.safetensors"), &["--mjcf", &m]).unwrap();
    std::fs::remove_dir_all(root).ok();
}

/// Task Tokens on Direction at toy size: trains an encoder on `bfm` into `root/tokens` and
/// evaluates it, both with the `character` options.
fn tokens_train_and_eval(root: &Path, bfm: &Path, character: &[&str]) -> anyhow::Result<()> {
    let bfm = bfm.to_string_lossy().to_string();
    let run = root.join("tokens");
    let r = run.to_string_lossy().to_string();
    let mut v = vec![
        "t",
        "--task",
        "direction",
        "--bfm",
        &bfm,
        "--num-envs",
        "2",
        "--horizon",
        "4",
        "--minibatch",
        "8",
        "--updates",
        "1",
        "--out",
        &r,
    ];
    v.extend_from_slice(character);
    train::run(TrainCli::parse_from(v).args)?;
    let encoder = run
        .join("encoder.safetensors")
        .to_string_lossy()
        .to_string();
    let mut v = vec![
        "e",
        "--task",
        "direction",
        "--bfm",
        &bfm,
        "--encoder",
        &encoder,
        "--num-envs",
        "2",
        "--games",
        "1",
        "--episode-steps",
        "8",
    ];
    v.extend_from_slice(character);
    tasktokens_trainer::eval::run(EvalCli::parse_from(v).args)
}

/// A character that is not SMPL's through the whole pipeline: the AMP-style humanoid of
/// `tests/data` (15 bodies, one-hinge knees and elbows, welded hands: 28 action values), with
/// one role named on the command line. The expert is pretrained on the goals task, its student
/// distilled (the expert's checkpoint records the file and the roles), and the student is a
/// BFM of that skeleton that the runtime loads; Task Tokens trains and evaluates on it. A run
/// without the roles the BFM was made with is refused, and so are the SMPL-only tasks.
#[test]
fn a_non_smpl_humanoid_goes_through_pretrain_train_and_eval() {
    let root = std::env::temp_dir().join(format!("tasktokens-amp-e2e-{}", std::process::id()));
    std::fs::create_dir_all(&root).unwrap();
    let m = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/amp_style_humanoid.xml"
    );
    let roles = "right_hand=right_lower_arm";
    let character = ["--mjcf", m, "--body-roles", roles];
    let e = format!(
        "{:#}",
        toy_expert("track", &root.join("track"), &character).unwrap_err()
    );
    assert!(e.contains("SMPL") && e.contains("goals"), "{e}");

    let expert = root.join("expert");
    toy_expert("goals", &expert, &character).unwrap();
    let student = root.join("bfm");
    distill(toy_distill(
        &expert.join("checkpoint.safetensors"),
        &student,
        "1",
        false,
    ))
    .unwrap();
    let bfm_path = student.join("bfm.safetensors");
    let bfm = BfmFile::load(&bfm_path).unwrap();
    assert_eq!(bfm.config.action_size, 28);
    assert_eq!(bfm.config.skeleton.num_bodies(), 15);
    assert_eq!(
        bfm.config.skeleton.conditioning_bodies,
        [
            "left_foot",
            "right_foot",
            "pelvis",
            "head",
            "left_hand",
            "right_lower_arm"
        ]
    );
    Controller::new(bfm).unwrap();

    let e = format!(
        "{:#}",
        tokens_train_and_eval(&root, &bfm_path, &["--mjcf", m]).unwrap_err()
    );
    assert!(
        e.contains("conditioning bodies") && e.contains("--body-roles"),
        "{e}"
    );
    tokens_train_and_eval(&root, &bfm_path, &character).unwrap();
    std::fs::remove_dir_all(root).ok();
}
