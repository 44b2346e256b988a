//! Criterion benchmark of one distillation minibatch (issue 17): the mean squared error of 512
//! samples' action means against labels and its gradient with respect to every BFM weight,
//! with the hand-written pass (`ppo::weight_grad`, `pretrain distill`'s default) and with
//! candle's autograd (`pretrain distill --autograd`, the reference) on the same model and
//! samples.
//!
//! The model is the motion student `trainer/assets/students/track_student2.safetensors`; each
//! sample has the sequence distillation gives it: the state, 15 history tokens, 11 prompt
//! tokens of which about half are masked, and the terrain token (28 rows).
//! `cargo bench -p tasktokens-trainer --bench weight_grad`.

use std::time::Duration;

use candle_core::{Device, Tensor};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tasktokens_model::Bfm;
use tasktokens_runtime::config::TokenKind;
use tasktokens_runtime::BfmFile;
use tasktokens_trainer::ppo::policy::BfmFields;
use tasktokens_trainer::ppo::weight_grad::WeightGradModel;
use tasktokens_trainer::ppo::ObsSpec;

const ROWS: usize = 512;

fn minibatch(c: &mut Criterion) {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/assets/students/track_student2.safetensors"
    );
    let file = BfmFile::load(path).expect("the motion student");
    let config = &file.config;
    let size = |k: TokenKind| config.token(k).map(|t| t.count * t.input_size).unwrap();
    let count = |k: TokenKind| config.token(k).map(|t| t.count).unwrap();
    let spec = ObsSpec {
        fields: vec![
            ("self_obs".into(), config.self_obs_size()),
            ("history".into(), size(TokenKind::History)),
            ("target_pose".into(), size(TokenKind::TargetPose)),
            ("target_pose_visible".into(), count(TokenKind::TargetPose)),
            ("terrain".into(), size(TokenKind::Terrain)),
            ("task_input".into(), 3),
        ],
        critic: vec![],
    };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let obs: Vec<Vec<f32>> = spec
        .fields
        .iter()
        .map(|(name, n)| {
            (0..ROWS * n)
                .map(|_| match name.ends_with("_visible") {
                    true => rng.random_bool(0.5) as u8 as f32,
                    false => rng.random_range(-1.7f32..1.7),
                })
                .collect()
        })
        .collect();
    let a = config.action_size;
    let labels: Vec<f32> = (0..ROWS * a)
        .map(|_| rng.random_range(-0.5f32..0.5))
        .collect();
    let fields = BfmFields::new(&spec, &file).unwrap();
    let student = Bfm::new(&file, &Device::Cpu, true).unwrap();
    let tensors = spec.tensors(&obs).unwrap();
    let label_tensor = Tensor::from_vec(labels.clone(), (ROWS, a), &Device::Cpu).unwrap();

    let mut group = c.benchmark_group("weight_grad");
    group.throughput(Throughput::Elements(ROWS as u64));
    group.sample_size(10);
    group.warm_up_time(Duration::from_secs(1));
    group.measurement_time(Duration::from_secs(5));
    group.bench_function(BenchmarkId::new("hand", ROWS), |b| {
        b.iter(|| {
            // As `pretrain distill` does per minibatch: the model from the current variables.
            let model = WeightGradModel::new(&file, student.vars(), &fields).unwrap();
            let (loss, grads) = model.mse_gradients(&obs, &labels).unwrap();
            (loss, model.grad_store(grads).unwrap())
        })
    });
    group.bench_function(BenchmarkId::new("autograd", ROWS), |b| {
        b.iter(|| {
            let inputs = fields.inputs(config, &tensors, None).unwrap();
            let mu = student.forward(&inputs).unwrap().mu;
            let loss = (mu - &label_tensor)
                .unwrap()
                .sqr()
                .unwrap()
                .mean_all()
                .unwrap();
            loss.backward().unwrap()
        })
    });
    group.finish();
}

criterion_group!(benches, minibatch);
criterion_main!(benches);
