//! The experts a student is distilled from, and which of them teaches which clip.
//!
//! One expert teaches everything it was trained on. Several tracking experts (`pretrain
//! expert --task track`, say one on all clips and specialists on the kick, the punch and the
//! jump) teach together: the student's environments play every clip of any of them, and each
//! clip is taught by the expert trained on the fewest clips that include it (the specialist),
//! the first given where two tie. The routing follows the clip an environment's reference
//! plays now, so a clip switch hands the environment to the next clip's teacher mid-episode.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use candle_core::{Device, Tensor};

use crate::checkpoint::{self, CheckpointMeta};
use crate::cli::args::CharacterArgs;
use crate::ppo::policy::MlpPolicy;
use crate::ppo::{ObsSpec, Policy};
use crate::run_record::{Method, RunRecord};
use crate::sim::tasks::{TaskKind, TrackConfig};
use crate::train::load_mlp_actor;

/// One expert's checkpoint, read but not yet loaded into a policy.
pub struct ExpertFile {
    /// The checkpoint.
    pub path: PathBuf,
    /// Its metadata.
    pub meta: CheckpointMeta,
    /// Its run record.
    pub record: RunRecord,
    /// Its task (Goals, Goals with the gait, or Track).
    pub task: TaskKind,
    /// The clips it tracks (Track), with their settings as it was trained on them.
    pub track: Option<TrackConfig>,
}

impl ExpertFile {
    /// Reads `path`, which must be a `pretrain expert` checkpoint.
    pub fn read(path: &std::path::Path) -> Result<Self> {
        let context = || format!("--expert {}", path.display());
        let meta = checkpoint::read_meta(path).with_context(context)?;
        let record = RunRecord::of_checkpoint(&meta).with_context(context)?;
        let task = TaskKind::parse(&record.task)
            .filter(|t| matches!(t, TaskKind::Goals | TaskKind::GoalsGait | TaskKind::Track));
        let Some(task) = task.filter(|_| record.method == Method::FromScratch) else {
            bail!(
                "--expert {} is not a `pretrain expert` checkpoint (it records {})",
                path.display(),
                meta.extra
            );
        };
        let track = match crate::train::recorded_motions(&record).with_context(context)? {
            Some(t) => Some(t),
            None if task == TaskKind::Track => Some(TrackConfig::default()),
            None => None,
        };
        Ok(ExpertFile {
            path: path.to_path_buf(),
            meta,
            record,
            task,
            track,
        })
    }
}

/// Reads the experts `paths` and checks that they can teach one student: one task, and, where
/// there are several, all Track experts on one character, start pose and reference lead.
pub fn read_experts(paths: &[PathBuf]) -> Result<Vec<ExpertFile>> {
    if paths.is_empty() {
        bail!("--expert: give at least one expert checkpoint");
    }
    let experts = paths
        .iter()
        .map(|p| ExpertFile::read(p))
        .collect::<Result<Vec<_>>>()?;
    let first = &experts[0];
    for other in &experts[1..] {
        let clash = |what: &str, a: String, b: String| {
            anyhow::anyhow!(
                "--expert {} and {} cannot teach one student: {what} {a} against {b}",
                first.path.display(),
                other.path.display()
            )
        };
        if first.task != TaskKind::Track || other.task != TaskKind::Track {
            return Err(clash(
                "several experts must all be tracking experts; their tasks are",
                first.record.task.clone(),
                other.record.task.clone(),
            ));
        }
        let (a, b) = (
            CharacterArgs::recorded(&first.record),
            CharacterArgs::recorded(&other.record),
        );
        if a.mjcf != b.mjcf || a.body_roles != b.body_roles {
            return Err(clash(
                "they were trained on other characters:",
                format!("{:?} {:?}", a.mjcf, a.body_roles),
                format!("{:?} {:?}", b.mjcf, b.body_roles),
            ));
        }
        if first.record.start_pose != other.record.start_pose {
            return Err(clash(
                "start poses",
                format!("{:?}", first.record.start_pose),
                format!("{:?}", other.record.start_pose),
            ));
        }
        let lead = |e: &ExpertFile| e.track.as_ref().map(|t| t.reference_lead);
        if lead(first) != lead(other) {
            // The reference action is the base of each expert's residual: one environment
            // cannot give two experts different bases.
            return Err(clash(
                "reference leads (the base of their residuals)",
                format!("{:?}", lead(first)),
                format!("{:?}", lead(other)),
            ));
        }
    }
    Ok(experts)
}

/// The clips of all experts (their Track settings `tracks`, `None` for other tasks) in one
/// Track configuration: the settings of the expert with the most clips (the first given where
/// two tie), and every clip another has that it lacks, appended with that expert's weight for
/// it. Each clip is its teacher's own copy ([`route_clips`]): the one its residual was trained
/// on, targets and path included, where two experts' files of one name differ. `None` where
/// no expert tracks clips.
pub fn merged_track(tracks: &[Option<&TrackConfig>]) -> Result<Option<TrackConfig>> {
    let Some((_, base)) = base_expert(tracks) else {
        return Ok(None);
    };
    let mut track = base.clone();
    if tracks.len() == 1 {
        return Ok(Some(track));
    }
    if track.clip_weights.is_empty() {
        track.clip_weights = vec![1.0; track.clips.len()];
    }
    for e in tracks.iter().flatten() {
        for (c, clip) in e.clips.iter().enumerate() {
            if track.clips.iter().any(|k| k.name == clip.name) {
                continue;
            }
            track.clips.push(clip.clone());
            track
                .clip_weights
                .push(e.clip_weights.get(c).copied().unwrap_or(1.0));
        }
    }
    let route = route_clips(tracks, &track)?;
    for clip in &mut track.clips {
        let teacher = tracks[route[&clip.name]].expect("routed to a tracking expert");
        *clip = (teacher.clips.iter())
            .find(|c| c.name == clip.name)
            .expect("routed to an expert with the clip")
            .clone();
    }
    Ok(Some(track))
}

/// The expert whose Track settings the student's environments follow: the one with the most
/// clips, the first given where two tie; `None` where no expert tracks clips.
fn base_expert<'a>(tracks: &[Option<&'a TrackConfig>]) -> Option<(usize, &'a TrackConfig)> {
    (tracks.iter().enumerate())
        .filter_map(|(e, t)| t.map(|t| (e, t)))
        .min_by_key(|(_, t)| std::cmp::Reverse(t.clips.len()))
}

/// The Track settings where the experts (`tracks`) differ from the one whose settings
/// [`merged_track`] keeps, one line each: the student's environments follow that one's.
pub fn setting_differences(tracks: &[Option<&TrackConfig>]) -> Vec<String> {
    let Some((base, b)) = base_expert(tracks) else {
        return Vec::new();
    };
    let mut out = Vec::new();
    for (e, t) in tracks.iter().enumerate() {
        let Some(t) = t.filter(|_| e != base) else {
            continue;
        };
        let mut differ = Vec::new();
        if t.max_drift != b.max_drift {
            differ.push(format!("max drift {} m", t.max_drift));
        }
        if t.time_warp != b.time_warp {
            differ.push(format!("time warp {:?}", t.time_warp));
        }
        if t.switch_rate != b.switch_rate {
            differ.push(format!("clip switches {}/s", t.switch_rate));
        }
        if t.path_starts != b.path_starts {
            differ.push(format!("path starts {}", t.path_starts));
        }
        if !differ.is_empty() {
            out.push(format!(
                "expert {} was trained with {}; the student's environments use expert {}'s ({} m, {:?}, {}/s, path starts {})",
                e + 1,
                differ.join(", "),
                base + 1,
                b.max_drift,
                b.time_warp,
                b.switch_rate,
                b.path_starts
            ));
        }
    }
    out
}

/// The teacher of every clip of `merged`: of the experts (`tracks`, as [`merged_track`]'s)
/// that track a clip of its name, the one with the fewest clips, the first given where two
/// tie.
pub fn route_clips(
    tracks: &[Option<&TrackConfig>],
    merged: &TrackConfig,
) -> Result<BTreeMap<String, usize>> {
    let mut route = BTreeMap::new();
    for clip in &merged.clips {
        let teacher = (0..tracks.len())
            .filter_map(|e| tracks[e].map(|t| (e, t)))
            .filter(|(_, t)| t.clips.iter().any(|c| c.name == clip.name))
            .min_by_key(|(_, t)| t.clips.len())
            .map(|(e, _)| e)
            .with_context(|| format!("no expert tracks the clip `{}`", clip.name))?;
        route.insert(clip.name.clone(), teacher);
    }
    Ok(route)
}

/// The loaded experts and the clip each teaches.
pub struct Teachers {
    policies: Vec<MlpPolicy>,
    paths: Vec<PathBuf>,
    /// Clip name to the index of its teacher.
    route: BTreeMap<String, usize>,
}

impl Teachers {
    /// Loads `experts`' actors on the environments of `spec` and routes every clip of `track`
    /// to its teacher (see the module docs).
    pub fn load(
        experts: &[ExpertFile],
        track: Option<&TrackConfig>,
        spec: &ObsSpec,
        action: usize,
        log_sigma: f32,
    ) -> Result<Self> {
        let mut policies = Vec::new();
        for e in experts {
            let p = load_mlp_actor(spec, &e.meta, &e.path, action, log_sigma)
                .with_context(|| format!("--expert {}", e.path.display()))?;
            policies.push(p);
        }
        let tracks: Vec<Option<&TrackConfig>> = experts.iter().map(|e| e.track.as_ref()).collect();
        let route = match track {
            Some(t) => route_clips(&tracks, t)?,
            None => BTreeMap::new(),
        };
        Ok(Teachers {
            policies,
            paths: experts.iter().map(|e| e.path.clone()).collect(),
            route,
        })
    }

    /// The number of experts.
    pub fn len(&self) -> usize {
        self.policies.len()
    }

    /// Whether there are none (never, once loaded).
    pub fn is_empty(&self) -> bool {
        self.policies.is_empty()
    }

    /// The teacher of an environment whose reference plays `clip`: the first expert where
    /// there is one, or where there is no clip (not a Track task); fails for a clip no expert
    /// was routed for.
    pub fn teacher_of(&self, clip: Option<&str>) -> Result<usize> {
        match clip {
            _ if self.policies.len() == 1 => Ok(0),
            None => Ok(0),
            Some(c) => self.route.get(c).copied().with_context(|| {
                format!("the environment plays the clip `{c}`, which no expert teaches")
            }),
        }
    }

    /// Each clip with the checkpoint that teaches it, for the log.
    pub fn routing(&self) -> Vec<(&str, &std::path::Path)> {
        self.route
            .iter()
            .map(|(c, &t)| (c.as_str(), self.paths[t].as_path()))
            .collect()
    }

    /// The action means of every row by its teacher, `teacher_of_row[r]` (`fields`: one
    /// tensor per observation field, a row per environment), `rows x action` row-major.
    pub fn means(&self, fields: &[Tensor], teacher_of_row: &[usize]) -> Result<Vec<f32>> {
        if self.policies.len() == 1 {
            return Ok(self.policies[0].mean(fields)?.flatten_all()?.to_vec1()?);
        }
        debug_assert!(teacher_of_row.iter().all(|&t| t < self.policies.len()));
        let mut out: Vec<f32> = Vec::new();
        for (t, policy) in self.policies.iter().enumerate() {
            let rows: Vec<u32> = (0..teacher_of_row.len() as u32)
                .filter(|&r| teacher_of_row[r as usize] == t)
                .collect();
            if rows.is_empty() {
                continue;
            }
            let ids = Tensor::from_vec(rows.clone(), rows.len(), &Device::Cpu)?;
            let picked = fields
                .iter()
                .map(|f| f.index_select(&ids, 0))
                .collect::<candle_core::Result<Vec<_>>>()?;
            let mu: Vec<Vec<f32>> = policy.mean(&picked)?.to_vec2()?;
            let action = mu[0].len();
            if out.is_empty() {
                out = vec![0.0; teacher_of_row.len() * action];
            }
            for (r, m) in rows.iter().zip(mu) {
                let r = *r as usize;
                out[r * action..(r + 1) * action].copy_from_slice(&m);
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::motion::MotionClip;
    use std::sync::Arc;

    fn names(t: &TrackConfig) -> Vec<&str> {
        t.clips.iter().map(|c| c.name.as_str()).collect()
    }

    #[test]
    fn specialists_teach_their_clips_and_the_broadest_expert_the_rest() {
        let all = TrackConfig::with_weighted_clips(&[("walk", 1.0), ("kick", 2.0)])
            .and_then(TrackConfig::with_mirrors)
            .unwrap();
        let kick = TrackConfig::with_clips(&["kick"])
            .and_then(TrackConfig::with_mirrors)
            .unwrap();
        let jump = TrackConfig::with_weighted_clips(&[("jump", 3.0)])
            .and_then(TrackConfig::with_mirrors)
            .unwrap();
        // The specialist given first: the broad expert's settings still lead.
        let tracks = [Some(&kick), Some(&all), None, Some(&jump)];
        let merged = merged_track(&tracks).unwrap().unwrap();
        assert_eq!(
            names(&merged),
            [
                "walk",
                "kick",
                "walk_mirrored",
                "kick_mirrored",
                "jump",
                "jump_mirrored"
            ]
        );
        assert_eq!(merged.clip_weights, [1.0, 2.0, 1.0, 2.0, 3.0, 3.0]);
        let route = route_clips(&tracks, &merged).unwrap();
        let teacher = |c: &str| route[c];
        assert_eq!(
            [teacher("walk"), teacher("walk_mirrored")],
            [1, 1],
            "{route:?}"
        );
        assert_eq!([teacher("kick"), teacher("kick_mirrored")], [0, 0]);
        assert_eq!([teacher("jump"), teacher("jump_mirrored")], [3, 3]);
        // Two experts on the same clips: the first given teaches.
        let route = route_clips(&[Some(&kick), Some(&kick)], &kick).unwrap();
        assert!(route.values().all(|&t| t == 0), "{route:?}");
        // One expert keeps its settings untouched (uniform weights stay empty).
        let one = merged_track(&[Some(&kick)]).unwrap().unwrap();
        assert!(one.clip_weights.is_empty());
        assert!(merged_track(&[None]).unwrap().is_none());
        // Each clip is its teacher's copy: a specialist's own kick replaces the broad one's.
        let mut own = kick.clone();
        own.clips[0] = Arc::new(MotionClip {
            frame_time: 0.5 * kick.clips[0].frame_time,
            ..(*kick.clips[0]).clone()
        });
        let merged = merged_track(&[Some(&all), Some(&own)]).unwrap().unwrap();
        assert!(Arc::ptr_eq(&merged.clips[1], &own.clips[0]));
        assert!(Arc::ptr_eq(&merged.clips[0], &all.clips[0]));
        assert!(setting_differences(&[Some(&all), Some(&own)]).is_empty());
        own.max_drift = 0.25;
        let notes = setting_differences(&[Some(&all), Some(&own)]);
        assert!(
            notes.len() == 1 && notes[0].contains("max drift 0.25"),
            "{notes:?}"
        );
        // A clip nobody tracks is named.
        let err = route_clips(&[Some(&kick)], &all).unwrap_err().to_string();
        assert!(err.contains("`walk`"), "{err}");
    }

    #[test]
    fn each_row_gets_its_own_teachers_action() {
        let spec = ObsSpec {
            fields: vec![("self_obs".into(), 3), ("task_obs".into(), 2)],
            critic: Vec::new(),
        };
        let policy = |seed| MlpPolicy::new(&spec, &["self_obs", "task_obs"], &[8], 4, -1.0, seed);
        let teachers = Teachers {
            policies: vec![policy(1).unwrap(), policy(2).unwrap()],
            paths: vec!["a".into(), "b".into()],
            route: BTreeMap::new(),
        };
        let obs = vec![
            (0..9).map(|x| x as f32 / 9.0).collect::<Vec<f32>>(),
            vec![0.5, -0.5, 1.0, 0.0, -1.0, 0.25],
        ];
        let fields = spec.tensors(&obs).unwrap();
        let own = |t: usize| -> Vec<f32> {
            let mu = teachers.policies[t].mean(&fields).unwrap();
            mu.flatten_all().unwrap().to_vec1().unwrap()
        };
        let got = teachers.means(&fields, &[1, 0, 1]).unwrap();
        let (a, b) = (own(0), own(1));
        assert_ne!(a, b);
        let want: Vec<f32> = [&b[0..4], &a[4..8], &b[8..12]].concat();
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-6, "{got:?} against {want:?}");
        }
        assert_eq!(got.len(), 12);
        let err = teachers
            .teacher_of(Some("unrouted"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("`unrouted`"), "{err}");
        assert_eq!(teachers.teacher_of(None).unwrap(), 0);
    }
}
