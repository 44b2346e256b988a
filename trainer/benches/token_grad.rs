//! Criterion benchmark of one PPO minibatch through the frozen BFM (issue 6): the action means of
//! 1024 samples and the gradient of a loss at those means back to their task tokens, with the
//! hand-written pass (`ppo::token_grad`, the training default) and with candle's autograd (`train
//! --autograd`, the reference) on the same model, inputs and loss.
//!
//! The model is the bundled `models/bfm.safetensors`; each sample has the sequence Task Tokens
//! training gives it without a prompt: the state, 15 history tokens, the terrain token and the
//! task token (18 rows). `cargo bench -p tasktokens-trainer --bench token_grad`.

use std::time::Duration;

use candle_core::{DType, Device, Tensor, Var};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tasktokens_model::{Bfm, BfmInputs};
use tasktokens_runtime::config::TokenKind;
use tasktokens_runtime::BfmFile;
use tasktokens_trainer::ppo::token_grad::TokenGradModel;

const ROWS: usize = 1024;

fn normal(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.7f32..1.7)).collect()
}

fn minibatch(c: &mut Criterion) {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../models/bfm.safetensors");
    let file = BfmFile::load(path).expect("the bundled BFM");
    let config = file.config.clone();
    let dev = Device::Cpu;
    let bfm = Bfm::new(&file, &dev, false).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let obs = config.self_obs_size();
    let tensor = |v: Vec<f32>, shape: &[usize]| Tensor::from_vec(v, shape, &dev).unwrap();
    let mut inputs = BfmInputs::new(tensor(normal(&mut rng, ROWS * obs), &[ROWS, obs]));
    for kind in [TokenKind::History, TokenKind::Terrain] {
        let s = config.token(kind).unwrap();
        let n = s.count * s.input_size;
        let values = tensor(normal(&mut rng, ROWS * n), &[ROWS, s.count, s.input_size]);
        inputs = inputs.with(kind, values, None);
    }
    let d = config.transformer.d_model;
    let a = config.action_size;
    let token = normal(&mut rng, ROWS * d);
    let weights = normal(&mut rng, ROWS * a);
    let w = tensor(weights.clone(), &[ROWS, a]);

    let placeholder = Tensor::zeros((ROWS, 1, d), DType::F32, &dev).unwrap();
    let context = bfm
        .context(&inputs.clone().with(TokenKind::Task, placeholder, None))
        .unwrap();
    let (_, t, _) = context.tokens.dims3().unwrap();
    let model = TokenGradModel::new(&file, t, context.task_row.unwrap()).unwrap();
    let prepared = model.prepare(&context).unwrap();
    let mut rows: Vec<u32> = (0..ROWS as u32).collect();
    for i in (1..ROWS).rev() {
        rows.swap(i, rng.random_range(0..=i));
    }

    let mut group = c.benchmark_group("token_grad");
    group.throughput(Throughput::Elements(ROWS as u64));
    group.sample_size(10);
    group.warm_up_time(Duration::from_secs(1));
    group.measurement_time(Duration::from_secs(5));
    group.bench_function(BenchmarkId::new("hand", ROWS), |b| {
        b.iter(|| {
            let (mu, tape) = model.forward(&prepared, &rows, &token).unwrap();
            let g = model.backward(&tape, &weights).unwrap();
            (mu, g)
        })
    });
    group.bench_function(BenchmarkId::new("autograd", ROWS), |b| {
        b.iter(|| {
            let var = Var::from_vec(token.clone(), (ROWS, 1, d), &dev).unwrap();
            let full = inputs
                .clone()
                .with(TokenKind::Task, var.as_tensor().clone(), None);
            let mu = bfm.forward(&full).unwrap().mu;
            let grads = (&mu * &w).unwrap().sum_all().unwrap().backward().unwrap();
            grads.get(&var).unwrap().flatten_all().unwrap()
        })
    });
    group.finish();
}

criterion_group!(benches, minibatch);
criterion_main!(benches);
