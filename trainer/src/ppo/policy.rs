//! Policies PPO can train: Task Tokens (frozen BFM + trainable encoder), fine-tuning (the whole
//! BFM trainable) and an MLP from scratch. Each maps observation fields to action means; the
//! action distribution is a fixed-sigma Gaussian around them.

use anyhow::{bail, Context, Result};
use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Tensor, Var};
use tasktokens_model::{Bfm, BfmInputs, TaskEncoder};
use tasktokens_runtime::config::{BfmConfig, TokenKind};
use tasktokens_runtime::format::schema::Module;
use tasktokens_runtime::format::{Weight, Weights};
use tasktokens_runtime::{BfmFile, TaskEncoderFile};

use super::dense::{grad_store, insert_grads, DenseMlp};
use super::env::ObsSpec;
use super::normalizer::RunningMeanStd;
use super::token_grad::{self, Prepared, TokenGradModel};
use super::weight_grad::{self, WeightGradModel};

/// A differentiable policy.
pub trait Policy {
    /// Action means `[rows, action_size]` for observation fields laid out as the env's [`ObsSpec`].
    fn mean(&self, fields: &[Tensor]) -> Result<Tensor>;
    /// Log standard deviation of every action dimension.
    fn log_sigma(&self) -> f32;
    /// The variables PPO updates.
    fn trainable(&self) -> Vec<Var>;

    /// Per trainable variable ([`Self::trainable`], same order), its factor on the actor's
    /// learning rate: `bfm_scale` for a fine-tuned BFM's weights, 1 for everything else.
    fn lr_scales(&self, bfm_scale: f32) -> Vec<f32> {
        let _ = bfm_scale;
        vec![1.0; self.trainable().len()]
    }

    /// Whether PPO runs the policy's hand-written path ([`Policy::detached_mean`] and
    /// [`Policy::detached_gradients`]); otherwise it differentiates [`Policy::mean`] with
    /// candle's autograd.
    fn hand_written(&self) -> bool {
        false
    }

    /// The part of a batch (`fields` of every row) that stays constant while PPO learns from it,
    /// for [`Policy::detached_mean`], where the hand-written path has one.
    fn prepare(&self, _fields: &[Tensor]) -> Result<Option<Prepared>> {
        Ok(None)
    }

    /// Action means of the samples `rows` of a batch (`fields` holds every sample of it, in its
    /// order; `prepared` its [`Policy::prepare`]), computed outside candle's graph, and what
    /// [`Policy::detached_gradients`] needs.
    fn detached_mean(
        &self,
        _prepared: Option<&Prepared>,
        _rows: &[u32],
        _fields: &[Tensor],
    ) -> Result<(Vec<f32>, DetachedTape)> {
        bail!("this policy has no hand-written backward pass")
    }

    /// Gradients of the trainable variables from a loss's gradient `grad_mu` with respect to
    /// the means of [`Policy::detached_mean`].
    fn detached_gradients(&self, _tape: DetachedTape, _grad_mu: &[f32]) -> Result<GradStore> {
        bail!("this policy has no hand-written backward pass")
    }

    /// After an update: merges the rollout's observation `fields` into the running input
    /// statistics the policy normalises with, where it keeps some (the task encoder's).
    fn update_input_stats(&mut self, _fields: &[Tensor]) -> Result<()> {
        Ok(())
    }

    /// The running input statistics, where the policy keeps some (for the checkpoint).
    fn input_stats(&self) -> Option<&RunningMeanStd> {
        None
    }

    /// Restores the running input statistics (from a checkpoint).
    fn set_input_stats(&mut self, _stats: RunningMeanStd) -> Result<()> {
        bail!("this policy keeps no running input statistics")
    }
}

/// The forward state of a minibatch under [`Policy::detached_mean`]: the trainable MLP's
/// weights, input and layer outputs, and the frozen model's tape where the MLP feeds one.
pub struct DetachedTape {
    frozen: Option<token_grad::Tape>,
    /// The fine-tuned model's pass and its tape.
    tuned: Option<(WeightGradModel, weight_grad::Tape)>,
    mlp: DenseMlp,
    rows: usize,
    input: Vec<f32>,
    outs: Vec<Vec<f32>>,
}

impl DetachedTape {
    /// The gradients of the MLP's `layers` from the gradient `g` at its output.
    fn mlp_gradients(self, layers: &[(Var, Var)], g: Vec<f32>) -> Result<GradStore> {
        let grads = self.mlp.backward(&self.input, &self.outs, g, self.rows);
        Ok(grad_store(layers, grads)?)
    }
}

/// The paper's method: a frozen BFM and a trainable task encoder.
pub struct TaskTokensPolicy {
    bfm: Bfm,
    encoder: TaskEncoder,
    /// The encoder input's running statistics, when they are kept ([`Self::with_running_norm`]).
    input_stats: Option<RunningMeanStd>,
    fields: BfmFields,
    /// The hand-written pass over the frozen model (`None` when fine-tuning).
    frozen: Option<TokenGradModel>,
    /// When fine-tuning by hand ([`WeightGradModel`]): the BFM file, for its configuration and
    /// normalisation statistics (the weights are the candle model's variables).
    tuned: Option<BfmFile>,
    /// The encoder MLP's `(weight, bias)` variables per layer.
    encoder_layers: Vec<(Var, Var)>,
}

/// Which observation field feeds which model input: per token group its values field and, where
/// the environment provides a `{group}_visible` field (`count` values per row, 1 visible / 0
/// masked), its visibility mask.
#[derive(Clone, Debug)]
pub struct BfmFields {
    self_obs: usize,
    task_input: usize,
    groups: Vec<(TokenKind, usize, Option<usize>)>,
}

impl BfmFields {
    /// The fields of `spec` that feed `bfm`; fails where a field's size does not fit the BFM or
    /// a group it always needs is missing.
    pub fn new(spec: &ObsSpec, bfm: &BfmFile) -> Result<Self> {
        let mut groups = Vec::new();
        for t in &bfm.config.tokens {
            let name = match t.kind {
                TokenKind::State | TokenKind::Task => continue,
                k => k.as_str(),
            };
            let visible = format!("{name}_visible");
            match spec.index(name) {
                Some(i) => {
                    let v = spec.index(&visible);
                    if let Some(v) = v {
                        if spec.fields[v].1 != t.count {
                            bail!(
                                "the environment's `{visible}` field has {} values but the BFM has {} `{name}` tokens",
                                spec.fields[v].1,
                                t.count
                            );
                        }
                    }
                    groups.push((t.kind, i, v))
                }
                None if spec.index(&visible).is_some() => {
                    bail!("the environment provides `{visible}` but no `{name}` field")
                }
                None if t.maskable => {}
                None => {
                    bail!("the environment provides no `{name}` field, which this BFM always needs")
                }
            }
        }
        let need = |n: &str| {
            spec.index(n)
                .ok_or_else(|| anyhow::anyhow!("the environment provides no `{n}` field"))
        };
        let self_obs = need("self_obs")?;
        if spec.fields[self_obs].1 != bfm.config.self_obs_size() {
            bail!(
                "the environment's self observation has {} values but the BFM expects {} (different skeleton?)",
                spec.fields[self_obs].1,
                bfm.config.self_obs_size()
            );
        }
        Ok(BfmFields {
            self_obs,
            task_input: need("task_input")?,
            groups,
        })
    }

    /// The observation field of the self observation.
    pub(crate) fn self_obs(&self) -> usize {
        self.self_obs
    }

    /// Per token group fed: its kind, its values field and its visibility field.
    pub(crate) fn groups(&self) -> &[(TokenKind, usize, Option<usize>)] {
        &self.groups
    }

    /// The token groups these fields feed, in the model's order, with the first row of each in
    /// the token sequence they make (with the task token's slot when `with_task`) and its count.
    fn layout(&self, config: &BfmConfig, with_task: bool) -> Vec<(TokenKind, usize, usize)> {
        let mut rows = 0;
        let mut out = Vec::new();
        for t in &config.tokens {
            let given = match t.kind {
                TokenKind::State => true,
                TokenKind::Task => with_task,
                k => self.groups.iter().any(|(g, _, _)| *g == k),
            };
            if given {
                out.push((t.kind, rows, t.count));
                rows += t.count;
            }
        }
        out
    }

    /// Length of the token sequence these fields make with a task token, and the task row.
    pub(crate) fn sequence(&self, config: &BfmConfig) -> (usize, usize) {
        let layout = self.layout(config, true);
        let task = layout.iter().find(|(k, _, _)| *k == TokenKind::Task);
        let rows = layout.last().map_or(0, |(_, r, c)| r + c);
        (rows, task.map_or(0, |(_, r, _)| *r))
    }

    /// The same fields without the token group `kind` (e.g. the prompt's `TargetPose`): the
    /// model then sees that group as absent, which a maskable group may be (building inputs
    /// for a group the BFM always needs fails).
    pub fn without(&self, kind: TokenKind) -> BfmFields {
        BfmFields {
            groups: self
                .groups
                .iter()
                .filter(|(g, _, _)| *g != kind)
                .copied()
                .collect(),
            ..*self
        }
    }

    /// The model's inputs from observation `fields` (one `[rows, size]` tensor per field of
    /// the layout), plus a task token `[rows, 1, d_model]` where given.
    pub fn inputs(
        &self,
        config: &BfmConfig,
        fields: &[Tensor],
        task: Option<Tensor>,
    ) -> Result<BfmInputs> {
        let rows = fields[self.self_obs].dim(0)?;
        let mut inputs = BfmInputs::new(fields[self.self_obs].clone());
        for (kind, i, v) in &self.groups {
            let spec = config.token(*kind).expect("group from config");
            let x = fields[*i].reshape((rows, spec.count, spec.input_size))?;
            let visible = match v {
                Some(v) => Some(fields[*v].reshape((rows, spec.count))?),
                None => None,
            };
            inputs = inputs.with(*kind, x, visible);
        }
        if let Some(t) = task {
            inputs = inputs.with(TokenKind::Task, t, None);
        }
        Ok(inputs)
    }
}

/// The mean of the BFM's embedded joint-conditioning prompt tokens (the target-pose group) that
/// are visible in `obs` (observation fields laid out as `spec`, which must hold the prompt):
/// a point of the token space the frozen model reads; `None` when no prompt token is visible
/// (Long Jump's prompt is empty). A Task Tokens encoder whose output starts there moves the
/// model's actions as much as a prompt does; one that starts at a freshly initialised MLP's
/// output is nearly ignored (`examples/token_response.rs` measures both).
pub fn mean_prompt_token(
    bfm_file: &BfmFile,
    spec: &ObsSpec,
    obs: &[Vec<f32>],
) -> Result<Option<Vec<f32>>> {
    let config = &bfm_file.config;
    let Some(pose) = config.token(TokenKind::TargetPose) else {
        bail!("the BFM has no target-pose (joint-conditioning) token group");
    };
    let Some(vis) = spec.index(&format!("{}_visible", TokenKind::TargetPose.as_str())) else {
        bail!("the environment provides no joint-conditioning prompt (`target_pose_visible`)");
    };
    let fields = BfmFields::new(spec, bfm_file)?;
    let row = fields
        .layout(config, false)
        .iter()
        .find(|(k, _, _)| *k == TokenKind::TargetPose)
        .map(|(_, r, _)| *r)
        .context("the environment provides no joint-conditioning prompt (`target_pose`)")?;
    let bfm = Bfm::new(bfm_file, &Device::Cpu, false)?;
    let ctx = bfm.context(&fields.inputs(config, &spec.tensors(obs)?, None)?)?;
    let (n, rows, d) = ctx.tokens.dims3()?;
    let embedded: Vec<f32> = ctx.tokens.flatten_all()?.to_vec1()?;
    let mut mean = vec![0f64; d];
    let mut count = 0usize;
    for i in 0..n {
        for k in 0..pose.count {
            if obs[vis][i * pose.count + k] > 0.5 {
                let r = (i * rows + row + k) * d;
                for (m, x) in mean.iter_mut().zip(&embedded[r..r + d]) {
                    *m += *x as f64;
                }
                count += 1;
            }
        }
    }
    Ok((count > 0).then(|| mean.iter().map(|m| (m / count as f64) as f32).collect()))
}

impl TaskTokensPolicy {
    /// The frozen `bfm` with `encoder` trainable (`finetune` also makes every BFM weight
    /// trainable: the paper's fine-tuning baseline).
    pub fn new(
        bfm_file: &BfmFile,
        encoder: &TaskEncoderFile,
        spec: &ObsSpec,
        finetune: bool,
    ) -> Result<Self> {
        encoder.check_compatible(bfm_file)?;
        let fields = BfmFields::new(spec, bfm_file)?;
        if spec.fields[fields.task_input].1 != encoder.config.input_size {
            bail!(
                "the task provides {} encoder inputs but the encoder takes {}",
                spec.fields[fields.task_input].1,
                encoder.config.input_size
            );
        }
        let (frozen, tuned) = if finetune {
            (None, Some(bfm_file.clone()))
        } else {
            let (tokens, task_row) = fields.sequence(&bfm_file.config);
            (Some(TokenGradModel::new(bfm_file, tokens, task_row)?), None)
        };
        let encoder = TaskEncoder::new(encoder, &Device::Cpu, true)?;
        let var = |name: String| {
            encoder
                .vars()
                .iter()
                .find(|(n, _)| *n == name)
                .map(|(_, v)| v.clone())
        };
        let encoder_layers = (0..)
            .map_while(|i| {
                let names = Module::TaskEncoder.mlp_layer(i);
                Some((var(names.weight())?, var(names.bias())?))
            })
            .collect::<Vec<_>>();
        if encoder_layers.len() != encoder.config().widths.len() {
            bail!(
                "the encoder has {} layers named mlp.N.weight/bias, its configuration {}",
                encoder_layers.len(),
                encoder.config().widths.len()
            );
        }
        Ok(TaskTokensPolicy {
            bfm: Bfm::new(bfm_file, &Device::Cpu, finetune)?,
            encoder,
            input_stats: None,
            fields,
            frozen,
            tuned,
            encoder_layers,
        })
    }

    /// The same policy differentiated by candle's autograd through the frozen model instead of
    /// the hand-written pass (the reference; slower).
    pub fn with_autograd(mut self) -> Self {
        self.frozen = None;
        self.tuned = None;
        self
    }

    /// The encoder's current MLP, its normalised input for the samples `index` of the
    /// task-input field `task_input`, and its layers' outputs (the task tokens last).
    fn encode(
        &self,
        task_input: &Tensor,
        index: &Tensor,
    ) -> Result<(DenseMlp, Vec<f32>, Vec<Vec<f32>>)> {
        let encoder = DenseMlp::from_vars(&self.encoder_layers, true)?;
        let input: Vec<f32> = self
            .encoder
            .normalize(&task_input.index_select(index, 0)?)?
            .flatten_all()?
            .to_vec1()?;
        let outs = encoder.forward(&input, index.elem_count());
        Ok((encoder, input, outs))
    }

    /// [`Policy::detached_mean`] of the fine-tune baseline: the encoder and every BFM weight
    /// differentiated by hand ([`WeightGradModel`]) at the variables' current values.
    fn tuned_mean(
        &self,
        file: &BfmFile,
        rows: &[u32],
        fields: &[Tensor],
    ) -> Result<(Vec<f32>, DetachedTape)> {
        let index = Tensor::from_slice(rows, rows.len(), &Device::Cpu)?;
        let values: Vec<Vec<f32>> = fields
            .iter()
            .map(|f| f.index_select(&index, 0)?.flatten_all()?.to_vec1())
            .collect::<candle_core::Result<_>>()?;
        let (encoder, input, outs) = self.encode(&fields[self.fields.task_input], &index)?;
        let token = outs.last().expect("the encoder has layers");
        let model = WeightGradModel::with_task_token(file, self.bfm.vars(), &self.fields)?;
        let (mu, bfm_tape) = model.forward_with_tape(&values, Some(token))?;
        let tape = DetachedTape {
            frozen: None,
            tuned: Some((model, bfm_tape)),
            mlp: encoder,
            rows: rows.len(),
            input,
            outs,
        };
        Ok((mu, tape))
    }

    /// The BFM inside (for tests).
    pub fn bfm(&self) -> &Bfm {
        &self.bfm
    }

    /// The normalised encoder inputs `[rows, input_size]` the encoder reads for these
    /// observation fields, with the statistics it holds now.
    pub fn normalized_task_input(&self, fields: &[Tensor]) -> Result<Vec<f32>> {
        Ok(self
            .encoder
            .normalize(&fields[self.fields.task_input])?
            .flatten_all()?
            .to_vec1()?)
    }

    /// Keeps running statistics of the encoder's input, as the authors' `MLP_WithNorm` does:
    /// they start at one pseudo-sample of mean 0 and variance 1 (identity normalisation),
    /// every rollout's inputs are merged after its update ([`Policy::update_input_stats`]),
    /// and the encoder normalises with them from the next rollout on.
    pub fn with_running_norm(mut self) -> Result<Self> {
        let mut stats = RunningMeanStd::new(self.encoder.config().input_size);
        stats.count = 1.0;
        self.set_input_stats(stats)?;
        Ok(self)
    }

    /// The encoder's current weights, and its running statistics where it keeps them, as a
    /// task-encoder file (the template's normalisation otherwise).
    pub fn encoder_file(&self, template: &TaskEncoderFile) -> Result<TaskEncoderFile> {
        let mut w = template.weights.clone();
        overwrite(&mut w, self.encoder.vars())?;
        if let Some(s) = &self.input_stats {
            let (mean, var) = stats_f32(s);
            let n = mean.len();
            let names = Module::TaskEncoder.stats();
            w.insert(names.mean, Weight::f32(vec![n], mean));
            w.insert(names.var, Weight::f32(vec![n], var));
            w.insert(names.count, Weight::count(s.count.round() as i64));
        }
        Ok(TaskEncoderFile::new(template.config.clone(), w)?)
    }
}

/// Replaces the named tensors of `w` with the current values of `vars`.
pub fn overwrite(w: &mut Weights, vars: &[(String, Var)]) -> Result<()> {
    for (name, var) in vars {
        let t = var.as_tensor();
        w.insert(
            name.clone(),
            Weight::f32(t.dims().to_vec(), t.flatten_all()?.to_vec1()?),
        );
    }
    Ok(())
}

/// The statistics as the encoder file stores them (f32).
fn stats_f32(s: &RunningMeanStd) -> (Vec<f32>, Vec<f32>) {
    (
        s.mean.iter().map(|&m| m as f32).collect(),
        s.var.iter().map(|&v| v as f32).collect(),
    )
}

impl Policy for TaskTokensPolicy {
    fn update_input_stats(&mut self, fields: &[Tensor]) -> Result<()> {
        let Some(stats) = &mut self.input_stats else {
            return Ok(());
        };
        stats.update(
            &fields[self.fields.task_input]
                .flatten_all()?
                .to_vec1::<f32>()?,
        );
        let (mean, var) = stats_f32(stats);
        self.encoder.set_normalizer(&mean, &var)?;
        Ok(())
    }

    fn input_stats(&self) -> Option<&RunningMeanStd> {
        self.input_stats.as_ref()
    }

    fn set_input_stats(&mut self, stats: RunningMeanStd) -> Result<()> {
        if stats.size() != self.encoder.config().input_size {
            bail!(
                "input statistics of {} values for an encoder of {} inputs",
                stats.size(),
                self.encoder.config().input_size
            );
        }
        let (mean, var) = stats_f32(&stats);
        self.encoder.set_normalizer(&mean, &var)?;
        self.input_stats = Some(stats);
        Ok(())
    }

    fn mean(&self, fields: &[Tensor]) -> Result<Tensor> {
        let token = self.encoder.forward(&fields[self.fields.task_input])?;
        let inputs = self.fields.inputs(self.bfm.config(), fields, Some(token))?;
        Ok(self.bfm.forward(&inputs)?.mu)
    }

    fn log_sigma(&self) -> f32 {
        self.bfm.config().action_log_sigma
    }

    fn trainable(&self) -> Vec<Var> {
        self.encoder
            .vars()
            .iter()
            .chain(self.bfm.vars())
            .map(|(_, v)| v.clone())
            .collect()
    }

    fn lr_scales(&self, bfm_scale: f32) -> Vec<f32> {
        let encoder = self.encoder.vars().len();
        let bfm = self.bfm.vars().len();
        std::iter::repeat_n(1.0, encoder)
            .chain(std::iter::repeat_n(bfm_scale, bfm))
            .collect()
    }

    fn prepare(&self, fields: &[Tensor]) -> Result<Option<Prepared>> {
        let Some(frozen) = &self.frozen else {
            return Ok(None);
        };
        let rows = fields[self.fields.self_obs].dim(0)?;
        let placeholder = Tensor::zeros((rows, 1, frozen.token_size()), DType::F32, &Device::Cpu)?;
        let inputs = self
            .fields
            .inputs(self.bfm.config(), fields, Some(placeholder))?;
        Ok(Some(frozen.prepare(&self.bfm.context(&inputs)?)?))
    }

    fn hand_written(&self) -> bool {
        self.frozen.is_some() || self.tuned.is_some()
    }

    fn detached_mean(
        &self,
        prepared: Option<&Prepared>,
        rows: &[u32],
        fields: &[Tensor],
    ) -> Result<(Vec<f32>, DetachedTape)> {
        if let Some(file) = &self.tuned {
            return self.tuned_mean(file, rows, fields);
        }
        let (Some(frozen), Some(prepared)) = (&self.frozen, prepared) else {
            bail!("the hand-written pass needs the frozen model and the prepared batch");
        };
        let index = Tensor::from_slice(rows, rows.len(), &Device::Cpu)?;
        let (encoder, input, outs) = self.encode(&fields[self.fields.task_input], &index)?;
        let token = outs.last().expect("the encoder has layers");
        let (mu, tape) = frozen.forward(prepared, rows, token)?;
        let tape = DetachedTape {
            frozen: Some(tape),
            tuned: None,
            mlp: encoder,
            rows: rows.len(),
            input,
            outs,
        };
        Ok((mu, tape))
    }

    fn detached_gradients(&self, mut tape: DetachedTape, grad_mu: &[f32]) -> Result<GradStore> {
        if let Some((model, bfm_tape)) = tape.tuned.take() {
            let grads = model.backward(&bfm_tape, grad_mu)?;
            let mut store = model.grad_store(grads.weights)?;
            let g_task =
                (grads.task).context("the fine-tuned model returns its task tokens' gradient")?;
            let encoder = tape
                .mlp
                .backward(&tape.input, &tape.outs, g_task, tape.rows);
            insert_grads(&mut store, &self.encoder_layers, encoder)?;
            return Ok(store);
        }
        let (Some(frozen), Some(frozen_tape)) = (&self.frozen, &tape.frozen) else {
            bail!("the hand-written pass needs the frozen model and its tape");
        };
        let g = frozen.backward(frozen_tape, grad_mu)?;
        tape.mlp_gradients(&self.encoder_layers, g)
    }
}

/// The "J.C. only" baseline and the frozen model without a task token: no trainable weights.
pub struct FrozenBfmPolicy {
    bfm: Bfm,
    fields: BfmFields,
}

impl FrozenBfmPolicy {
    /// The frozen `bfm` on the environment's fields (any prompt fields it provides).
    pub fn new(bfm_file: &BfmFile, spec: &ObsSpec) -> Result<Self> {
        Ok(FrozenBfmPolicy {
            bfm: Bfm::new(bfm_file, &Device::Cpu, false)?,
            fields: BfmFields::new(spec, bfm_file)?,
        })
    }
}

impl Policy for FrozenBfmPolicy {
    fn mean(&self, fields: &[Tensor]) -> Result<Tensor> {
        Ok(self
            .bfm
            .forward(&self.fields.inputs(self.bfm.config(), fields, None)?)?
            .mu)
    }
    fn log_sigma(&self) -> f32 {
        self.bfm.config().action_log_sigma
    }
    fn trainable(&self) -> Vec<Var> {
        Vec::new()
    }
}

/// A plain MLP policy (the "PPO from scratch" baseline): ReLU hidden layers on the concatenation
/// of chosen fields, optionally plus a field added to its output (a task's reference action:
/// the MLP then learns a residual on it).
pub struct MlpPolicy {
    inputs: Vec<usize>,
    offset: Option<usize>,
    layers: Vec<(Var, Var)>,
    log_sigma: f32,
    /// Whether PPO runs the hand-written path (`ppo::dense`) rather than autograd.
    hand: bool,
}

impl MlpPolicy {
    /// An MLP on the fields named `inputs`, hidden `widths`, `action_size` outputs, initialised as
    /// PyTorch does (uniform in ±1/sqrt(fan_in)), last layer scaled by 0.01.
    pub fn new(
        spec: &ObsSpec,
        inputs: &[&str],
        widths: &[usize],
        action_size: usize,
        log_sigma: f32,
        seed: u64,
    ) -> Result<Self> {
        let idx: Vec<usize> = inputs
            .iter()
            .map(|n| {
                spec.index(n)
                    .ok_or_else(|| anyhow::anyhow!("the environment provides no `{n}` field"))
            })
            .collect::<Result<_>>()?;
        let fan_in: usize = idx.iter().map(|i| spec.fields[*i].1).sum();
        let mut rng = super::rng::SplitMix::new(seed);
        let sizes: Vec<usize> = widths.iter().copied().chain([action_size]).collect();
        let layers = super::dense::init_layers(&mut rng, fan_in, &sizes, 0.01)?;
        Ok(MlpPolicy {
            inputs: idx,
            offset: None,
            layers,
            log_sigma,
            hand: true,
        })
    }

    /// The same policy differentiated by candle's autograd (the reference; slower).
    pub fn with_autograd(mut self) -> Self {
        self.hand = false;
        self
    }

    /// Adds the field `name` (of the action's size) to the MLP's output: `mean = MLP(x) + field`.
    pub fn with_offset(mut self, spec: &ObsSpec, name: &str) -> Result<Self> {
        let i = spec
            .index(name)
            .ok_or_else(|| anyhow::anyhow!("the environment provides no `{name}` field"))?;
        let out = self.layers.last().map_or(0, |(_, b)| b.elem_count());
        if spec.fields[i].1 != out {
            anyhow::bail!(
                "field `{name}` has {} values per row; the MLP outputs {out}",
                spec.fields[i].1
            );
        }
        self.offset = Some(i);
        Ok(self)
    }

    /// Whether the MLP's output has a field added to it ([`Self::with_offset`]).
    pub fn has_offset(&self) -> bool {
        self.offset.is_some()
    }
}

/// `relu(x W1 + b1) ... W_last + b_last` over `[rows, in]` with weights stored `[in, out]`.
pub fn mlp_forward(layers: &[(Var, Var)], x: &Tensor) -> Result<Tensor> {
    let mut h = x.clone();
    for (k, (w, b)) in layers.iter().enumerate() {
        h = h.matmul(w.as_tensor())?.broadcast_add(b.as_tensor())?;
        if k + 1 < layers.len() {
            h = h.relu()?;
        }
    }
    Ok(h)
}

impl Policy for MlpPolicy {
    fn mean(&self, fields: &[Tensor]) -> Result<Tensor> {
        let parts: Vec<Tensor> = self.inputs.iter().map(|i| fields[*i].clone()).collect();
        let mean = mlp_forward(&self.layers, &Tensor::cat(&parts, 1)?)?;
        Ok(match self.offset {
            Some(i) => (mean + &fields[i])?,
            None => mean,
        })
    }
    fn log_sigma(&self) -> f32 {
        self.log_sigma
    }
    fn trainable(&self) -> Vec<Var> {
        self.layers
            .iter()
            .flat_map(|(w, b)| [w.clone(), b.clone()])
            .collect()
    }

    fn hand_written(&self) -> bool {
        self.hand
    }

    fn detached_mean(
        &self,
        _prepared: Option<&Prepared>,
        rows: &[u32],
        fields: &[Tensor],
    ) -> Result<(Vec<f32>, DetachedTape)> {
        let index = Tensor::from_slice(rows, rows.len(), &Device::Cpu)?;
        let parts: Vec<Tensor> = self
            .inputs
            .iter()
            .map(|i| fields[*i].index_select(&index, 0))
            .collect::<candle_core::Result<_>>()?;
        let input: Vec<f32> = Tensor::cat(&parts, 1)?.flatten_all()?.to_vec1()?;
        let mlp = DenseMlp::from_vars(&self.layers, false)?;
        let outs = mlp.forward(&input, rows.len());
        let mut mu = outs.last().cloned().unwrap_or_default();
        if let Some(i) = self.offset {
            let offset: Vec<f32> = fields[i]
                .index_select(&index, 0)?
                .flatten_all()?
                .to_vec1()?;
            mu.iter_mut().zip(&offset).for_each(|(m, o)| *m += o);
        }
        let tape = DetachedTape {
            frozen: None,
            tuned: None,
            mlp,
            rows: rows.len(),
            input,
            outs,
        };
        Ok((mu, tape))
    }

    fn detached_gradients(&self, tape: DetachedTape, grad_mu: &[f32]) -> Result<GradStore> {
        tape.mlp_gradients(&self.layers, grad_mu.to_vec())
    }
}
