//! Whole-clip tracking scores: how `examples/track_eval`, `pretrain expert --keep-best` and
//! `pretrain distill --keep-best` judge a tracker.
//!
//! Each clip is played from its beginning at a random heading, as recorded or at one time
//! warp, without mirror images or clip switches, under deterministic actions; an episode ends
//! when a body drifts more than the drift bar from its reference, when a clip that does not
//! loop ends, or after `max(clip length, loop seconds)` of a looping one. Episodes run in
//! batches of at most 64 environments, one episode per environment (environments whose
//! episodes fail early would otherwise contribute more), the batches seeded 11, 12, ...: the
//! same command scores the same episodes.

use std::collections::BTreeMap;
use std::sync::Arc;

use anyhow::Result;
use tasktokens_runtime::config::BfmConfig;
use tasktokens_runtime::BfmFile;

use crate::motion::MotionClip;
use crate::ppo::{EnginePolicy, Policy, VecEnv as _};
use crate::sim::tasks::{DriftRule, TaskKind, Track, TrackConfig, CONTROL_DT, DEFAULT_MAX_DRIFT};
use crate::sim::vec_env::{EpisodeEnd, VecEnvConfig};
use crate::sim::CharacterModel;
use crate::sim_env::SimTaskEnv;

/// Environments per batch of episodes.
pub const BATCH: usize = 64;

/// The seed of the first batch's environments.
pub const FIRST_SEED: u64 = 11;

/// How one clip's episodes are played.
#[derive(Clone, Debug)]
pub struct WholeClip {
    /// The Track settings of the episodes (the one clip, from its start).
    pub track: TrackConfig,
    /// The episode's length (s) and its control steps.
    pub seconds: f32,
    /// See `seconds`.
    pub steps: usize,
}

impl WholeClip {
    /// `clip` from its start, played `warp` times as fast as recorded, a looping clip for at
    /// least `loop_seconds`; the reference action `reference_lead` steps ahead (as the expert
    /// was trained), the prompt showing the bodies of `prompt_set`
    /// ([`crate::sim::tasks::PROMPT_BODY_SETS`]), episodes lost by `drift_rule`.
    pub fn new(
        clip: Arc<MotionClip>,
        warp: f32,
        loop_seconds: f32,
        reference_lead: usize,
        prompt_set: usize,
        drift_rule: DriftRule,
    ) -> Self {
        let seconds = if clip.looping {
            clip.duration().max(loop_seconds)
        } else {
            clip.duration() / warp
        };
        WholeClip {
            steps: (seconds / CONTROL_DT).ceil() as usize,
            seconds,
            track: TrackConfig {
                clips: vec![clip],
                clip_weights: Vec::new(),
                random_start: false,
                time_warp: [warp, warp],
                switch_rate: 0.0,
                prompt_set: Some(prompt_set),
                reference_lead,
                drift_rule,
                ..TrackConfig::default()
            },
        }
    }

    /// The clip.
    pub fn clip(&self) -> &MotionClip {
        &self.track.clips[0]
    }

    /// The environments of batch `batch` (from 0): `n` of them on `character`, observing the
    /// prompt where `prompt` is set.
    pub fn batch_env(
        &self,
        batch: u64,
        n: usize,
        character: &Arc<CharacterModel>,
        config: &BfmConfig,
        prompt: bool,
    ) -> Result<SimTaskEnv> {
        let cfg = VecEnvConfig {
            num_envs: n,
            task: TaskKind::Track,
            seed: FIRST_SEED + batch,
            max_episode_steps: self.steps,
            early_termination: true,
            character: character.clone(),
            ..VecEnvConfig::default()
        };
        let track = self.track.clone();
        SimTaskEnv::with_tasks(cfg, config, &|_| Box::new(Track::new(track.clone())))?
            .with_prompt(prompt)
    }
}

/// Totals over one clip's episodes.
#[derive(Clone, Debug, Default)]
pub struct Tally {
    /// Episodes done.
    pub done: usize,
    /// Episodes tracked to the end.
    pub tracked: usize,
    /// Tracked episodes in which no body ever drifted more than the 0.5 m (differs
    /// from `tracked` under [`DriftRule::MeanOfBodies`]).
    pub tracked_strictly: usize,
    /// Control steps in all.
    pub steps: usize,
    /// Sums over episodes of the mean body position error, the largest drift and the largest
    /// mean drift (m).
    pub error: f64,
    /// See `error`.
    pub drift: f64,
    /// See `error`.
    pub mean_drift: f64,
    /// Per body, the lost episodes in which it was the furthest from its reference, and the
    /// sum of their times lost (s).
    pub lost_by: BTreeMap<usize, (usize, f64)>,
    /// 1-s speed windows completed, and those within 20% of the reference's speed.
    pub windows: f64,
    /// See `windows`.
    pub matched: f64,
    /// 140-step blocks completed ([`crate::sim::tasks::speed_blocks`]), those that passed
    /// Direction's per-step speed rule at the reference's speed, and at the character's own.
    pub blocks: [f64; 3],
}

impl Tally {
    /// Adds an episode.
    pub fn add(&mut self, end: &EpisodeEnd) {
        let metric = |k: &str| {
            end.metrics
                .iter()
                .find(|(m, _)| *m == k)
                .map_or(0.0, |(_, v)| *v as f64)
        };
        self.done += 1;
        self.tracked += end.success as usize;
        self.tracked_strictly +=
            (end.success && metric("max_drift_m") <= DEFAULT_MAX_DRIFT as f64) as usize;
        self.steps += end.length;
        self.error += metric("mean_body_error_m");
        self.drift += metric("max_drift_m");
        self.mean_drift += metric("max_mean_drift_m");
        if metric("lost_body") >= 0.0 {
            let e = self
                .lost_by
                .entry(metric("lost_body") as usize)
                .or_default();
            *e = (e.0 + 1, e.1 + metric("lost_at_s"));
        }
        self.windows += metric("speed_windows");
        self.matched += metric("speed_windows_matched");
        for (k, name) in [
            "speed_blocks",
            "speed_blocks_passed",
            "speed_blocks_passed_own",
        ]
        .into_iter()
        .enumerate()
        {
            self.blocks[k] += metric(name);
        }
    }

    /// The share of episodes tracked to the end.
    pub fn tracked_share(&self) -> f64 {
        self.tracked as f64 / self.done.max(1) as f64
    }

    /// The mean over episodes of their mean body position error (m).
    pub fn mean_error(&self) -> f64 {
        self.error / self.done.max(1) as f64
    }

    /// The mean time tracked (s).
    pub fn mean_seconds(&self) -> f64 {
        self.steps as f64 * CONTROL_DT as f64 / self.done.max(1) as f64
    }
}

/// Plays `episodes` episodes in batches (see the module docs) of the environments
/// `make_env(batch, n)` builds ([`WholeClip::batch_env`]), each batch acting with the actor
/// `actor(env)` makes for it (observation fields to action means), and calling
/// `after_step(batch, env, ended)` after every step (`ended`: the environments whose episode
/// ended before this step). Returns the tally.
pub fn play<A>(
    episodes: usize,
    mut make_env: impl FnMut(u64, usize) -> Result<SimTaskEnv>,
    mut actor: impl FnMut(&SimTaskEnv) -> Result<A>,
    mut after_step: impl FnMut(u64, &mut SimTaskEnv, &[bool]),
) -> Result<Tally>
where
    A: FnMut(&[Vec<f32>]) -> Result<Vec<f32>>,
{
    let mut tally = Tally::default();
    let mut batch = 0;
    while tally.done < episodes {
        let n = (episodes - tally.done).min(BATCH);
        let mut env = make_env(batch, n)?;
        let mut act = actor(&env)?;
        let mut ended = vec![false; n];
        while ended.iter().any(|e| !e) {
            let obs = env.observe()?;
            let mu = act(&obs)?;
            env.step(&mu)?;
            after_step(batch, &mut env, &ended);
            for (i, end) in env.sim().episode_ends().iter().enumerate() {
                let Some(end) = end.as_ref().filter(|_| !ended[i]) else {
                    continue;
                };
                ended[i] = true;
                tally.add(end);
            }
        }
        batch += 1;
    }
    Ok(tally)
}

/// Scores a tracking expert's actor (`policy`, an MLP on the environment's fields) on `clip`
/// over `episodes` episodes.
pub fn score_expert(
    policy: &impl Policy,
    clip: &WholeClip,
    episodes: usize,
    character: &Arc<CharacterModel>,
    config: &BfmConfig,
) -> Result<Tally> {
    play(
        episodes,
        |b, n| clip.batch_env(b, n, character, config, false),
        |env| {
            let spec = env.obs_spec();
            Ok(move |obs: &[Vec<f32>]| -> Result<Vec<f32>> {
                Ok(policy.mean(&spec.tensors(obs)?)?.flatten_all()?.to_vec1()?)
            })
        },
        |_, _, _| {},
    )
}

/// Scores a BFM (a student of `pretrain distill`) on `clip` over `episodes` episodes, acting
/// through the lean engine on the prompt `clip` shows.
pub fn score_bfm(
    file: &BfmFile,
    clip: &WholeClip,
    episodes: usize,
    character: &Arc<CharacterModel>,
) -> Result<Tally> {
    play(
        episodes,
        |b, n| clip.batch_env(b, n, character, &file.config, true),
        |env| {
            let mut policy = EnginePolicy::new(file, &env.obs_spec(), env.num_envs())?;
            Ok(move |obs: &[Vec<f32>]| policy.mean(obs))
        },
        |_, _, _| {},
    )
}

/// `train` / `pretrain expert --keep-best` and `pretrain distill --keep-best`: every few
/// updates (a student's iterations), scores the tracker on whole clips
/// at one or more time warps and keeps the best checkpoint so far as `best.safetensors` beside
/// the run's own, with its scores in `best.json` (read back on `--resume`). Better is a larger
/// sum over the entries (a clip at a warp) of the share of episodes tracked to the end, then a
/// lower mean body error. A tracking expert's neighbouring checkpoints, and a student's
/// neighbouring iterations, can differ between none and every episode tracked, so the last is
/// seldom the best.
pub struct KeepBest {
    every: u64,
    episodes: usize,
    /// The scored entries: a label and how the clip is played.
    clips: Vec<(String, WholeClip)>,
    dir: std::path::PathBuf,
    best: Option<BestScore>,
    weights: Option<String>,
}

/// What `best.json` holds: the kept checkpoint's update and its score per clip.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BestScore {
    /// The update of `best.safetensors` (a student's iteration).
    pub update: u64,
    /// Episodes per clip.
    pub episodes: usize,
    /// Per entry (a clip at one warp: `CLIP`, or `CLIP@WARP` at a warp other than 1): its
    /// label, the share tracked to the end and the mean body error (m).
    pub clips: Vec<(String, f64, f64)>,
    /// What was scored where it was not the run's own weights: `weight average` for
    /// `pretrain distill --ema` (absent in records from before the field).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weights: Option<String>,
}

impl BestScore {
    /// The sum over entries of the share tracked, and the mean of the entries' errors (m).
    fn key(&self) -> (f64, f64) {
        let n = self.clips.len().max(1) as f64;
        (
            self.clips.iter().map(|c| c.1).sum(),
            self.clips.iter().map(|c| c.2).sum::<f64>() / n,
        )
    }

    /// Whether this score beats `other` (more tracked, then less error).
    pub fn beats(&self, other: &BestScore) -> bool {
        let ((a, ea), (b, eb)) = (self.key(), other.key());
        a > b + 1e-9 || ((a - b).abs() <= 1e-9 && ea < eb)
    }

    /// One line: the update and each entry's share tracked and error.
    pub fn summary(&self) -> String {
        format!("update {}: {}", self.update, self.entries())
    }

    /// Each entry's share tracked and error, comma-separated.
    pub fn entries(&self) -> String {
        let parts: Vec<String> = (self.clips.iter())
            .map(|(c, t, e)| format!("{c} {:.0}% {:.2} cm", 100.0 * t, 100.0 * e))
            .collect();
        parts.join(", ")
    }
}

impl KeepBest {
    /// Scores every `every` updates on `episodes` episodes of each of `track`'s clips but
    /// their mirror images at each time warp of `warps` (played as [`WholeClip::new`] with
    /// `reference_lead`; a score's entry is named `CLIP`, or `CLIP@WARP` at a warp other than
    /// 1; a BFM sees the full-body prompt), keeping the best in `dir`. With `resume`, the best
    /// so far is read from `dir/best.json` where there is one; it must have been scored on the
    /// same entries.
    pub fn new(
        every: u64,
        episodes: usize,
        warps: &[f32],
        track: &TrackConfig,
        dir: &std::path::Path,
        resume: bool,
    ) -> Result<Self> {
        anyhow::ensure!(
            every > 0 && episodes > 0,
            "--keep-best needs updates and episodes above 0"
        );
        if let Some(w) = warps.iter().find(|w| !(**w > 0.0 && w.is_finite())) {
            anyhow::bail!("--keep-best-warps {w}: a warp must be a finite number above 0");
        }
        anyhow::ensure!(!warps.is_empty(), "--keep-best-warps: at least one warp");
        // In increasing order, each once: the same warps score the same entries.
        let mut warps = warps.to_vec();
        warps.sort_by(f32::total_cmp);
        warps.dedup();
        let mut clips = Vec::new();
        for c in track
            .clips
            .iter()
            .filter(|c| !c.name.ends_with("_mirrored"))
        {
            for &warp in &warps {
                let label = if warp == 1.0 {
                    c.name.clone()
                } else {
                    format!("{}@{warp}", c.name)
                };
                let whole = WholeClip::new(
                    c.clone(),
                    warp,
                    5.0,
                    track.reference_lead,
                    0,
                    DriftRule::AnyBody,
                );
                clips.push((label, whole));
            }
        }
        let json = dir.join("best.json");
        // `best.json` is written after `best.safetensors`: without the checkpoint (a crash
        // between the two writes of the first best) it is not a best.
        let best: Option<BestScore> =
            if resume && json.exists() && dir.join("best.safetensors").exists() {
                let text = std::fs::read_to_string(&json)?;
                Some(serde_json::from_str(&text).map_err(|e| {
                    anyhow::anyhow!("{}: not a best-checkpoint record ({e})", json.display())
                })?)
            } else {
                None
            };
        if let Some(b) = &best {
            let was: Vec<&str> = b.clips.iter().map(|c| c.0.as_str()).collect();
            let now: Vec<&str> = clips.iter().map(|c| c.0.as_str()).collect();
            anyhow::ensure!(
                was == now,
                "{}: the best so far was scored on {was:?}, this run scores {now:?} (give the run's --keep-best-warps, or move best.json and best.safetensors aside)",
                json.display()
            );
        }
        Ok(KeepBest {
            every,
            episodes,
            clips,
            dir: dir.to_path_buf(),
            best,
            weights: None,
        })
    }

    /// Scores `weights` (see [`BestScore::weights`]; `None`: the run's own) from now on; a
    /// best so far that scored other weights is refused, as a best on other entries is.
    pub fn scoring(mut self, weights: Option<&str>) -> Result<Self> {
        let weights = weights.map(str::to_string);
        if let Some(b) = self.best.as_ref().filter(|b| b.weights != weights) {
            let name =
                |w: &Option<String>| w.clone().unwrap_or_else(|| "the run's own weights".into());
            anyhow::bail!(
                "{}: the best so far scored {}, this run scores {} (move best.json and best.safetensors aside)",
                self.dir.join("best.json").display(),
                name(&b.weights),
                name(&weights)
            );
        }
        self.weights = weights;
        Ok(self)
    }

    /// The best kept so far.
    pub fn best(&self) -> Option<&BestScore> {
        self.best.as_ref()
    }

    /// After update `update`: where the update is due, scores the tracker with
    /// `score_clip(clip, episodes)` ([`score_expert`], [`score_bfm`]) and, where it beats the best so far,
    /// writes `best.safetensors` with `save` (which writes the run's checkpoint to the path it
    /// is given) and `best.json`. Returns the score where it scored.
    pub fn after_update(
        &mut self,
        update: u64,
        mut score_clip: impl FnMut(&WholeClip, usize) -> Result<Tally>,
        save: impl FnOnce(&std::path::Path) -> Result<()>,
    ) -> Result<Option<BestScore>> {
        if !update.is_multiple_of(self.every) {
            return Ok(None);
        }
        let mut score = BestScore {
            update,
            episodes: self.episodes,
            clips: Vec::new(),
            weights: self.weights.clone(),
        };
        for (label, clip) in &self.clips {
            let t = score_clip(clip, self.episodes)?;
            score
                .clips
                .push((label.clone(), t.tracked_share(), t.mean_error()));
        }
        self.consider(&score, save)?;
        Ok(Some(score))
    }

    /// Keeps `score`'s checkpoint (written by `save`) where it beats the best so far; returns
    /// whether it did.
    fn consider(
        &mut self,
        score: &BestScore,
        save: impl FnOnce(&std::path::Path) -> Result<()>,
    ) -> Result<bool> {
        if self.best.as_ref().is_some_and(|b| !score.beats(b)) {
            return Ok(false);
        }
        save(&self.dir.join("best.safetensors"))?;
        let json = serde_json::to_vec_pretty(score)?;
        tasktokens_runtime::format::write_atomically(&self.dir.join("best.json"), &json)?;
        self.best = Some(score.clone());
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn score(update: u64, clips: &[(f64, f64)]) -> BestScore {
        named(update, "c", clips)
    }

    fn named(update: u64, name: &str, clips: &[(f64, f64)]) -> BestScore {
        BestScore {
            update,
            episodes: 32,
            clips: (clips.iter())
                .map(|&(t, e)| (name.to_string(), t, e))
                .collect(),
            weights: None,
        }
    }

    #[test]
    fn more_tracked_wins_then_less_error() {
        let a = score(1, &[(1.0, 0.12), (0.5, 0.10)]);
        let b = score(2, &[(0.75, 0.05), (0.75, 0.05)]);
        assert!(
            b.beats(&a) && !a.beats(&b),
            "a tie on tracked: b has less error"
        );
        let b = score(2, &[(0.75, 0.05), (0.5, 0.05)]);
        assert!(a.beats(&b) && !b.beats(&a));
        let c = score(3, &[(1.0, 0.10), (0.5, 0.10)]);
        assert!(c.beats(&a) && !a.beats(&c));
        assert!(!a.beats(&a));
        assert_eq!(a.summary(), "update 1: c 100% 12.00 cm, c 50% 10.00 cm");
    }

    #[test]
    fn only_a_better_score_is_kept_and_a_resume_reads_it_back() {
        let dir = std::env::temp_dir().join(format!("tasktokens-keep-best-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let track = TrackConfig::with_clips(&["kick"]).unwrap();
        let with = |warps: &[f32], resume| KeepBest::new(5, 2, warps, &track, &dir, resume);
        let make = |resume| with(&[1.0], resume);
        let mut keep = make(false).unwrap();
        let saved = std::cell::Cell::new(0);
        let save = |p: &std::path::Path| {
            saved.set(saved.get() + 1);
            std::fs::write(p, b"checkpoint").map_err(Into::into)
        };
        assert!(keep
            .consider(&named(5, "kick", &[(0.5, 0.1)]), save)
            .unwrap());
        assert!(!keep
            .consider(&named(10, "kick", &[(0.25, 0.05)]), save)
            .unwrap());
        assert!(keep
            .consider(&named(15, "kick", &[(0.5, 0.09)]), save)
            .unwrap());
        assert_eq!(saved.get(), 2);
        assert_eq!(keep.best().unwrap().update, 15);
        // Not on the update's multiple: nothing is scored.
        let never = |_: &WholeClip, _: usize| -> Result<Tally> { panic!("not due") };
        assert!(keep.after_update(7, never, save).unwrap().is_none());
        // A resume reads the best back; a fresh run does not.
        assert_eq!(make(true).unwrap().best().unwrap().update, 15);
        assert!(make(false).unwrap().best().is_none());
        // A resume that scores other warps is refused, naming both sets of entries; a warp
        // that is no speed-up is refused.
        let err = format!("{:#}", with(&[0.8, 1.0], true).err().unwrap());
        assert!(
            err.contains("kick@0.8") && err.contains("--keep-best-warps"),
            "{err}"
        );
        assert!(with(&[0.0], false).is_err() && with(&[], false).is_err());
        // The same warps in another order, or repeated, are the same entries.
        let labels = |k: KeepBest| k.clips.into_iter().map(|c| c.0).collect::<Vec<_>>();
        let a = labels(with(&[1.15, 0.9, 1.0], false).unwrap());
        assert_eq!(a, labels(with(&[0.9, 1.0, 1.15, 1.0], false).unwrap()));
        assert_eq!(a, ["kick@0.9", "kick", "kick@1.15"]);
        // A best of the run's own weights is not one of a weight average's.
        let err = format!(
            "{:#}",
            make(true)
                .unwrap()
                .scoring(Some("weight average"))
                .err()
                .unwrap()
        );
        assert!(
            err.contains("weight average") && err.contains("aside"),
            "{err}"
        );
        assert_eq!(
            make(true)
                .unwrap()
                .scoring(None)
                .unwrap()
                .best()
                .unwrap()
                .update,
            15
        );
        // Without the checkpoint, best.json is no best.
        std::fs::remove_file(dir.join("best.safetensors")).unwrap();
        assert!(make(true).unwrap().best().is_none());
        std::fs::remove_dir_all(&dir).ok();
    }
}
