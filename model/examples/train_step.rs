//! Times one training step of the candle model at distillation size: forward and backward of a
//! mean-squared error over a batch, for the compact configuration (`pretrain distill`'s
//! student) with its state, history, target-pose (half visible) and terrain inputs. Prints the
//! median of `--reps` steps, so that changes to the differentiable layers can be compared in one
//! run on one machine.
//!
//! ```sh
//! cargo run --release -p tasktokens-model --example train_step -- 512 10
//! ```

use std::time::Instant;

use candle_core::{Device, Tensor};
use tasktokens_model::{Bfm, BfmInputs};
use tasktokens_runtime::config::{BfmConfig, TokenKind};
use tasktokens_runtime::BfmFile;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let batch: usize = args.next().map_or(Ok(512), |a| a.parse())?;
    let reps: usize = args.next().map_or(Ok(10), |a| a.parse())?;
    let config = BfmConfig::compact_smpl();
    let file = BfmFile::random(config.clone(), 1)?;
    let dev = Device::Cpu;
    let bfm = Bfm::new(&file, &dev, true)?;
    let values = |shape: &[usize], seed: usize| -> candle_core::Result<Tensor> {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|i| ((i * 7919 + seed * 104_729) % 1000) as f32 / 500.0 - 1.0)
            .collect();
        Tensor::from_vec(v, shape, &dev)
    };
    let mut inputs = BfmInputs::new(values(&[batch, config.self_obs_size()], 1)?);
    for (k, spec) in config.tokens.iter().enumerate() {
        let visible = match spec.kind {
            TokenKind::History | TokenKind::Terrain => None,
            TokenKind::TargetPose => {
                let v: Vec<f32> = (0..batch * spec.count)
                    .map(|i| ((i % 2 == 0) || i % spec.count == 0) as u8 as f32)
                    .collect();
                Some(Tensor::from_vec(v, (batch, spec.count), &dev)?)
            }
            _ => continue,
        };
        let x = values(&[batch, spec.count, spec.input_size], k + 2)?;
        inputs = inputs.with(spec.kind, x, visible);
    }
    let target = values(&[batch, config.action_size], 99)?;
    let mut times = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        let mu = bfm.forward(&inputs)?.mu;
        let loss = (mu - &target)?.sqr()?.mean_all()?;
        let grads = loss.backward()?;
        std::hint::black_box(&grads);
        times.push(t.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    println!(
        "batch {batch}: median {:.3} s per forward + backward over {reps} steps (min {:.3}, max {:.3})",
        times[reps / 2],
        times[0],
        times[reps - 1]
    );
    Ok(())
}
