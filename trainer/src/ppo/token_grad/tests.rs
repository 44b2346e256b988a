use candle_core::{Device, Tensor, Var};
use tasktokens_model::{Bfm, BfmInputs};
use tasktokens_runtime::config::{BfmConfig, OutputActivation, TokenKind};
use tasktokens_runtime::format::Weight;
use tasktokens_runtime::BfmFile;

use super::TokenGradModel;
use crate::ppo::rng::SplitMix;

fn normal(rng: &mut SplitMix, n: usize, scale: f32) -> Vec<f32> {
    (0..n).map(|_| rng.normal() * scale).collect()
}

/// A random model whose layer norms and normalisers are not the identity.
pub(crate) fn model(layers: usize, tanh: bool, seed: u64) -> BfmFile {
    let mut c = BfmConfig::compact_smpl();
    c.transformer.layers = layers;
    if tanh {
        c.output_activation = OutputActivation::Tanh;
    }
    let mut f = BfmFile::random(c.clone(), seed).unwrap();
    let mut rng = SplitMix::new(seed + 1);
    let names: Vec<(String, Vec<usize>)> = f
        .weights
        .iter()
        .filter(|(n, w)| n.contains("norm") && w.values().is_some())
        .map(|(n, w)| (n.to_string(), w.shape.clone()))
        .collect();
    for (name, shape) in names {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n)
            .map(|_| match () {
                _ if name.ends_with("var") || name.ends_with("weight") => rng.uniform(0.5, 1.5),
                _ => rng.uniform(-0.3, 0.3),
            })
            .collect();
        f.weights.insert(name, Weight::f32(shape, v));
    }
    BfmFile::new(c, f.weights).unwrap()
}

/// Random inputs for `b` rows with a prompt partly masked, the task token given separately.
fn inputs(c: &BfmConfig, b: usize, rng: &mut SplitMix) -> (BfmInputs, Vec<f32>) {
    let dev = Device::Cpu;
    let t = |v: Vec<f32>, shape: &[usize]| Tensor::from_vec(v, shape, &dev).unwrap();
    let mut inputs = BfmInputs::new(t(
        normal(rng, b * c.self_obs_size(), 1.0),
        &[b, c.self_obs_size()],
    ));
    for kind in [
        TokenKind::History,
        TokenKind::TargetPose,
        TokenKind::Terrain,
    ] {
        let s = c.token(kind).unwrap();
        let values = t(
            normal(rng, b * s.count * s.input_size, 1.0),
            &[b, s.count, s.input_size],
        );
        let visible = s.maskable.then(|| {
            let v: Vec<f32> = (0..b * s.count)
                .map(|_| (rng.uniform(0.0, 1.0) < 0.6) as u8 as f32)
                .collect();
            t(v, &[b, s.count])
        });
        inputs = inputs.with(kind, values, visible);
    }
    let token = normal(rng, b * c.transformer.d_model, 1.0);
    (inputs, token)
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// Means and task-token gradients of `loss = sum(mu * weights)` agree with candle's autograd
/// for a random subset of the rows in a shuffled order.
fn agrees_with_autograd(layers: usize, tanh: bool) {
    let file = model(layers, tanh, 7 + layers as u64);
    let c = &file.config;
    let d = c.transformer.d_model;
    let bfm = Bfm::new(&file, &Device::Cpu, false).unwrap();
    let mut rng = SplitMix::new(3);
    let b = 45;
    let (inputs, token) = inputs(c, b, &mut rng);
    let var = Var::from_vec(token.clone(), (b, 1, d), &Device::Cpu).unwrap();
    let full = inputs
        .clone()
        .with(TokenKind::Task, var.as_tensor().clone(), None);
    let mu = bfm.forward(&full).unwrap().mu;
    let a = c.action_size;
    let weights = normal(&mut rng, b * a, 1.0);
    let w = Tensor::from_vec(weights.clone(), (b, a), &Device::Cpu).unwrap();
    let grads = (&mu * &w).unwrap().sum_all().unwrap().backward().unwrap();
    let want_grad: Vec<f32> = grads
        .get(&var)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let want_mu: Vec<f32> = mu.flatten_all().unwrap().to_vec1().unwrap();

    let placeholder = Tensor::zeros((b, 1, d), candle_core::DType::F32, &Device::Cpu).unwrap();
    let ctx = bfm
        .context(&inputs.with(TokenKind::Task, placeholder, None))
        .unwrap();
    let (_, t, _) = ctx.tokens.dims3().unwrap();
    let m = TokenGradModel::new(&file, t, ctx.task_row.unwrap()).unwrap();
    let prepared = m.prepare(&ctx).unwrap();
    let rows: Vec<u32> = (0..40u32).map(|i| (i * 17 + 5) % b as u32).collect();
    let pick = |v: &[f32], n: usize| -> Vec<f32> {
        rows.iter()
            .flat_map(|r| v[*r as usize * n..][..n].to_vec())
            .collect()
    };
    let (got_mu, tape) = m.forward(&prepared, &rows, &pick(&token, d)).unwrap();
    let got_grad = m.backward(&tape, &pick(&weights, a)).unwrap();
    let dm = max_diff(&got_mu, &pick(&want_mu, a));
    let want_g = pick(&want_grad, d);
    let scale = want_g.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let dg = max_diff(&got_grad, &want_g);
    assert!(dm < 1e-4, "{layers} layers: action means differ by {dm}");
    eprintln!("{layers} layers: mean diff {dm:.2e}, gradient diff {dg:.2e} of max {scale:.2e}");
    assert!(scale > 1e-5, "gradient vanishes ({scale})");
    assert!(
        dg < 1e-3 * scale,
        "{layers} layers: token gradients differ by {dg} (max {scale})"
    );
}

#[test]
fn hand_written_pass_agrees_with_autograd_two_layers() {
    agrees_with_autograd(2, false);
}

#[test]
fn hand_written_pass_agrees_with_autograd_one_layer_tanh() {
    agrees_with_autograd(1, true);
}

#[test]
fn hand_written_pass_agrees_with_autograd_three_layers() {
    agrees_with_autograd(3, false);
}

/// Batches prepared apart and put together give the means and gradients of one batch.
#[test]
fn concatenated_batches_act_as_one() {
    let file = model(2, false, 5);
    let c = &file.config;
    let d = c.transformer.d_model;
    let bfm = Bfm::new(&file, &Device::Cpu, false).unwrap();
    let mut rng = SplitMix::new(11);
    let b = 30;
    let (inputs, token) = inputs(c, b, &mut rng);
    let placeholder = Tensor::zeros((b, 1, d), candle_core::DType::F32, &Device::Cpu).unwrap();
    let ctx = bfm
        .context(&inputs.with(TokenKind::Task, placeholder, None))
        .unwrap();
    let (_, t, _) = ctx.tokens.dims3().unwrap();
    let m = TokenGradModel::new(&file, t, ctx.task_row.unwrap()).unwrap();
    let part = |start: usize, len: usize| {
        let narrow = |x: &Tensor| x.narrow(0, start, len).unwrap();
        let sub = tasktokens_model::BfmContext {
            tokens: narrow(&ctx.tokens),
            bias: ctx.bias.as_ref().map(narrow),
            decoder_input: narrow(&ctx.decoder_input),
            task_row: ctx.task_row,
        };
        m.prepare(&sub).unwrap()
    };
    let whole = m.prepare(&ctx).unwrap();
    let joined = super::Prepared::concat(vec![part(0, 7), part(7, 0), part(7, 23)]).unwrap();
    assert_eq!(joined.rows(), b);
    let rows: Vec<u32> = (0..b as u32).rev().collect();
    let tok: Vec<f32> = rows
        .iter()
        .flat_map(|r| token[*r as usize * d..][..d].to_vec())
        .collect();
    let (mu_a, tape_a) = m.forward(&whole, &rows, &tok).unwrap();
    let (mu_b, tape_b) = m.forward(&joined, &rows, &tok).unwrap();
    assert_eq!(mu_a, mu_b);
    let g = normal(&mut rng, mu_a.len(), 1.0);
    assert_eq!(
        m.backward(&tape_a, &g).unwrap(),
        m.backward(&tape_b, &g).unwrap()
    );
    let err = m
        .forward(&joined, &[30], &tok[..d])
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("row 30 of a prepared batch of 30"), "{err}");
}

#[test]
fn mismatched_context_is_refused_with_the_shapes() {
    let file = model(2, false, 1);
    let err = TokenGradModel::new(&file, 18, 0).err().unwrap().to_string();
    assert!(
        err.contains("task token must follow the state token"),
        "{err}"
    );
}
