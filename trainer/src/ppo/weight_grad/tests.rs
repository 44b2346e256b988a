//! The hand-written pass against candle's autograd on the same model and samples.

use candle_core::Device;
use tasktokens_model::Bfm;
use tasktokens_runtime::BfmFile;

use super::WeightGradModel;
use crate::ppo::policy::BfmFields;
use crate::ppo::rng::SplitMix;
use crate::ppo::token_grad::tests::model;
use crate::ppo::ObsSpec;

/// The fields of a distillation batch: self observation, history and prompt with their
/// visibility, terrain and an (unread) task input.
fn spec(file: &BfmFile) -> ObsSpec {
    use tasktokens_runtime::config::TokenKind;
    let c = &file.config;
    let size = |k: TokenKind| c.token(k).map(|t| t.count * t.input_size).unwrap();
    let count = |k: TokenKind| c.token(k).map(|t| t.count).unwrap();
    ObsSpec {
        fields: vec![
            ("self_obs".into(), c.self_obs_size()),
            ("history".into(), size(TokenKind::History)),
            ("history_visible".into(), count(TokenKind::History)),
            ("target_pose".into(), size(TokenKind::TargetPose)),
            ("target_pose_visible".into(), count(TokenKind::TargetPose)),
            ("terrain".into(), size(TokenKind::Terrain)),
            ("task_input".into(), 3),
        ],
        critic: vec![],
    }
}

fn samples(spec: &ObsSpec, b: usize, rng: &mut SplitMix) -> Vec<Vec<f32>> {
    spec.fields
        .iter()
        .map(|(name, size)| {
            (0..b * size)
                .map(|_| match name.ends_with("_visible") {
                    true => (rng.uniform(0.0, 1.0) < 0.6) as u8 as f32,
                    false => rng.normal(),
                })
                .collect()
        })
        .collect()
}

/// Loss, action means and every weight's gradient agree with candle's autograd, for a batch
/// that is not a whole number of chunks, masked tokens included.
fn agrees_with_autograd(layers: usize, tanh: bool, clamp: Option<f32>) {
    let mut file = model(layers, tanh, 11 + layers as u64);
    file.config.obs_clamp = clamp;
    let file = BfmFile::new(file.config.clone(), file.weights.clone()).unwrap();
    let spec = spec(&file);
    let fields = BfmFields::new(&spec, &file).unwrap();
    let mut rng = SplitMix::new(5);
    let b = 45;
    let obs = samples(&spec, b, &mut rng);
    let a = file.config.action_size;
    let labels: Vec<f32> = (0..b * a).map(|_| rng.normal() * 0.5).collect();

    let candle = Bfm::new(&file, &Device::Cpu, true).unwrap();
    let inputs = fields
        .inputs(&file.config, &spec.tensors(&obs).unwrap(), None)
        .unwrap();
    let mu = candle.forward(&inputs).unwrap().mu;
    let want_mu: Vec<f32> = mu.flatten_all().unwrap().to_vec1().unwrap();
    let label_t = candle_core::Tensor::from_vec(labels.clone(), (b, a), &Device::Cpu).unwrap();
    let loss = (mu - label_t).unwrap().sqr().unwrap().mean_all().unwrap();
    let want_loss = loss.to_scalar::<f32>().unwrap() as f64;
    let grads = loss.backward().unwrap();

    let model = WeightGradModel::new(&file, candle.vars(), &fields).unwrap();
    let got_mu = model.forward(&obs).unwrap();
    let worst = got_mu
        .iter()
        .zip(&want_mu)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max);
    assert!(worst < 1e-4, "action means differ by {worst}");
    let (got_loss, got) = model.mse_gradients(&obs, &labels).unwrap();
    assert!(
        (got_loss - want_loss).abs() < 1e-5 * want_loss.max(1.0),
        "loss {got_loss} against {want_loss}"
    );
    let store = model.grad_store(got).unwrap();
    let mut compared = 0;
    for (name, var) in candle.vars() {
        let Some(want) = grads.get(var.as_tensor()) else {
            // A group the fields do not feed (text, object): no gradient either way.
            assert!(store.get(var.as_tensor()).is_none(), "{name}");
            continue;
        };
        compared += 1;
        let want: Vec<f32> = want.flatten_all().unwrap().to_vec1().unwrap();
        let got: Vec<f32> = store
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("no hand-written gradient for {name}"))
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let worst = got
            .iter()
            .zip(&want)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
        assert!(
            worst <= 1e-3 * scale + 1e-7,
            "{name}: largest difference {worst} at gradient scale {scale}"
        );
    }
    assert_eq!(compared, model.vars.len());
}

#[test]
fn weight_gradients_agree_with_autograd_through_two_layers() {
    agrees_with_autograd(2, false, None);
}

#[test]
fn weight_gradients_agree_with_autograd_through_one_layer_with_tanh_and_a_clamp() {
    agrees_with_autograd(1, true, Some(1.5));
}

#[test]
fn a_variable_outside_the_model_is_refused_by_name() {
    let file = model(1, false, 3);
    let spec = spec(&file);
    let fields = BfmFields::new(&spec, &file).unwrap();
    let candle = Bfm::new(&file, &Device::Cpu, true).unwrap();
    let mut vars = candle.vars().to_vec();
    vars.push((
        "stray.weight".into(),
        candle_core::Var::zeros(3, candle_core::DType::F32, &Device::Cpu).unwrap(),
    ));
    let err = WeightGradModel::new(&file, &vars, &fields)
        .err()
        .expect("refused")
        .to_string();
    assert!(err.contains("stray.weight"), "{err}");
    let missing = &candle.vars()[1..];
    let err = WeightGradModel::new(&file, missing, &fields)
        .err()
        .expect("refused")
        .to_string();
    assert!(err.contains(&candle.vars()[0].0), "{err}");
}
