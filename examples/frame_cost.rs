//! What a game frame costs: the bundled BFM and Direction encoder driving N characters through
//! the Rust controller (observations, history, tokens, the engine), split over T worker threads
//! the way an engine's job system would do it: one [`Controller`] per worker over one shared
//! [`LoadedBfm`], each stepping its own disjoint range of characters, all in the same frame.
//!
//! ```text
//! cargo run --release --example frame_cost -- [--characters 1,4,16,64] [--threads 1,2]
//!     [--frames 300] [--bfm models/bfm.safetensors] [--encoder models/direction.safetensors]
//!     [--json]
//! ```
//!
//! Prints, per (characters, threads): the median and p99 frame time (wall time from the start of
//! the frame until the last worker finished it), the median cost per character, and the scaling
//! of the frame time over one thread. The kernel the engine chose is printed first. Characters
//! have a synthetic standing pose moved forward kinematically; the numbers do not depend on it.

use std::sync::{Arc, Barrier};
use std::time::Instant;

use tasktokens::config::SMPL_BODY_NAMES;
use tasktokens::controller::{CharacterId, CharacterInput, Controller, LoadedBfm};
use tasktokens::observation::BodyState;
use tasktokens::{BfmFile, TaskEncoderFile};

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

fn list(args: &[String], name: &str, default: &str) -> Vec<usize> {
    arg(args, name)
        .unwrap_or_else(|| default.into())
        .split(',')
        .map(|s| s.parse().expect("a list of integers"))
        .collect()
}

fn standing_pose(x: f32, yaw: f32) -> Vec<BodyState> {
    let q = [0.0, 0.0, (yaw / 2.0).sin(), (yaw / 2.0).cos()];
    (0..SMPL_BODY_NAMES.len())
        .map(|i| BodyState {
            position: [
                x + 0.01 * i as f32,
                0.02 * (i % 5) as f32 - 0.04,
                0.9 + 0.03 * (i as f32 - 8.0),
            ],
            rotation: q,
            linear_velocity: [1.0, 0.0, 0.0],
            angular_velocity: [0.0; 3],
        })
        .collect()
}

/// One worker: a controller over the shared BFM with its own characters.
struct Worker {
    ctl: Controller,
    ids: Vec<CharacterId>,
    poses: Vec<Vec<BodyState>>,
    means: Vec<f32>,
}

impl Worker {
    fn new(bfm: &Arc<LoadedBfm>, encoder: &TaskEncoderFile, first: usize, count: usize) -> Self {
        let mut ctl = Controller::with_shared(bfm.clone(), count.max(1));
        let task = ctl.add_task(encoder).expect("encoder fits the BFM");
        let poses: Vec<_> = (0..count)
            .map(|c| standing_pose(0.0, 0.1 * (first + c) as f32))
            .collect();
        let ids = poses
            .iter()
            .enumerate()
            .map(|(c, p)| {
                let id = ctl.add_character(p, (first + c) as u64).unwrap();
                ctl.set_task(id, Some(task)).unwrap();
                id
            })
            .collect();
        let a = bfm.file().config.action_size;
        Worker {
            ctl,
            ids,
            poses,
            means: vec![0.0; count * a],
        }
    }

    fn frame(&mut self, task_obs: &[f32]) {
        let inputs: Vec<CharacterInput> = self
            .ids
            .iter()
            .zip(&self.poses)
            .map(|(&id, p)| CharacterInput {
                id,
                bodies: p,
                ground_height: 0.0,
                task_obs,
            })
            .collect();
        self.ctl.step(&inputs, &mut self.means, None).unwrap();
        for p in self.poses.iter_mut() {
            for b in p.iter_mut() {
                b.position[0] += 1.0 / 30.0;
            }
        }
    }
}

/// Frame times (ms) of `frames` frames of `characters` characters split over `threads` workers.
fn measure(
    bfm: &Arc<LoadedBfm>,
    encoder: &TaskEncoderFile,
    characters: usize,
    threads: usize,
    frames: usize,
) -> Vec<f64> {
    let threads = threads.clamp(1, characters.max(1));
    let mut workers: Vec<Worker> = (0..threads)
        .map(|t| {
            let first = characters * t / threads;
            let last = characters * (t + 1) / threads;
            Worker::new(bfm, encoder, first, last - first)
        })
        .collect();
    let obs_size = encoder.config.input_size - 6;
    let task_obs: Vec<f32> = (0..obs_size).map(|i| [1.0, 0.0, 1.5][i % 3]).collect();
    let warmup = 10;
    let total = warmup + frames;
    // Worker 0 runs on this thread and times the frame; the others wait at a barrier, which is
    // what a job system's "run these jobs, wait for all" costs.
    let start = Barrier::new(threads);
    let end = Barrier::new(threads);
    let mut times = Vec::with_capacity(total);
    std::thread::scope(|s| {
        let (first, rest) = workers.split_first_mut().expect("one worker");
        for w in rest {
            let (start, end, obs) = (&start, &end, &task_obs);
            s.spawn(move || {
                for _ in 0..total {
                    start.wait();
                    w.frame(obs);
                    end.wait();
                }
            });
        }
        for _ in 0..total {
            start.wait();
            let t0 = Instant::now();
            first.frame(&task_obs);
            end.wait();
            times.push(t0.elapsed().as_secs_f64() * 1e3);
        }
    });
    times.split_off(warmup)
}

fn percentile(sorted: &[f64], q: f64) -> f64 {
    let i = ((sorted.len() as f64 - 1.0) * q).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let characters = list(&args, "--characters", "1,4,16,64");
    let threads = list(&args, "--threads", "1,2");
    let frames: usize = arg(&args, "--frames").map_or(Ok(300), |s| s.parse())?;
    let json = args.iter().any(|a| a == "--json");
    let bfm_path = arg(&args, "--bfm").unwrap_or_else(|| "models/bfm.safetensors".into());
    let enc_path = arg(&args, "--encoder").unwrap_or_else(|| "models/direction.safetensors".into());
    let bfm = LoadedBfm::new(BfmFile::load(&bfm_path)?)?;
    let encoder = TaskEncoderFile::load(&enc_path)?;
    let kernel = bfm.kernel();
    if !json {
        println!("{bfm_path} + {enc_path}, kernel {kernel}, {frames} frames per row");
        println!("| characters | threads | frame median ms | frame p99 ms | per character ms | scaling over 1 thread |");
        println!("|---|---|---|---|---|---|");
    }
    let mut rows = Vec::new();
    for &n in &characters {
        let mut one = None;
        for &t in &threads {
            let mut times = measure(&bfm, &encoder, n, t, frames);
            times.sort_by(|a, b| a.partial_cmp(b).unwrap());
            let (med, p99) = (percentile(&times, 0.5), percentile(&times, 0.99));
            let base = *one.get_or_insert(med);
            if json {
                rows.push(format!(
                    "{{\"characters\":{n},\"threads\":{t},\"median_ms\":{med:.4},\"p99_ms\":{p99:.4},\"per_character_ms\":{:.4},\"scaling\":{:.3}}}",
                    med / n as f64,
                    base / med
                ));
            } else {
                println!(
                    "| {n} | {t} | {med:.3} | {p99:.3} | {:.4} | {:.2}x |",
                    med / n as f64,
                    base / med
                );
            }
        }
    }
    if json {
        println!("{{\"kernel\":\"{kernel}\",\"rows\":[{}]}}", rows.join(","));
    }
    Ok(())
}
