//! The lean inference path for the 30 Hz hot loop.
//!
//! An [`Engine`] holds a frozen BFM and any number of task encoders with their weights packed
//! for the kernel; it is immutable, `Send + Sync`, and shared by reference or `Arc` across
//! threads (cloning it is cheap: the BFM part is reference-counted). A [`Workspace`] (one per
//! thread) owns every scratch buffer, sized at creation for a maximum number of characters, so
//! [`Workspace::step`] performs no heap allocation.
//!
//! A step takes a batch of already-built token inputs ([`StepInput`]: flat row-major slices, as
//! the controller builds them) and writes the action means. It computes the same function as the
//! candle model (`tasktokens_model::Bfm`) with these savings, all exact:
//!
//! - masked tokens are dropped (each character's sequence holds only its visible tokens, packed
//!   one character after the other: no padding), and a token group with no visible token in the
//!   batch is not encoded at all;
//! - in the last transformer layer only the state token's row is computed (keys and values still
//!   come from every visible token);
//! - every layer of every character of the frame runs as one matrix product per weight matrix;
//!   bias and ReLU are fused into the product, residual and LayerNorm into one row pass.
//!
//! **Determinism.** Every output element of every matrix product is one fused multiply-add chain
//! from the bias over the inputs in order, and every other reduction has a fixed order over the
//! character's own data. A character's actions are therefore bitwise identical whatever the batch
//! size, the other characters in the batch and its position in it (tested), on every matrix
//! kernel ([`Kernel`]: AVX-512, AVX2 + FMA, NEON, portable).
//!
//! Single-threaded: the caller's job system owns parallelism (one [`Workspace`] per worker, each
//! stepping its own characters).

mod kernel;
mod ops;
pub mod random;

pub use kernel::{Kernel, WeightStorage};

use std::sync::Arc;

use crate::config::{BfmConfig, OutputActivation, TokenKind};
use crate::error::{Error, Result};
use crate::format::schema::{self, Module};
use crate::format::{BfmFile, TaskEncoderFile, Weights};
use kernel::{matmul, AlignedVec, PackedLinear};
use ops::{add_layer_norm, attend_head, AttendScratch, Norm, Rows};

/// How an [`Engine`] stores its weights and which kernel it runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EngineOptions {
    /// Storage of the packed matrix weights (biases, LayerNorm and statistics stay f32).
    pub storage: WeightStorage,
    /// The matrix kernel to run; `None` (the default) picks the fastest this CPU supports
    /// ([`Kernel::detect`]). Every kernel gives the same bits; forcing one is for tests and
    /// benchmarks, and a kernel the CPU lacks is refused.
    pub kernel: Option<Kernel>,
}

/// The input of one token group for a batch of `B` characters.
#[derive(Clone, Copy, Debug)]
pub struct GroupInput<'a> {
    /// Which group of the model's configuration (not `state` or `task`).
    pub kind: TokenKind,
    /// `[B, count, input_size]` row-major.
    pub values: &'a [f32],
    /// `[B, count]`, non-zero = visible; `None` = all visible. Only maskable groups may have it.
    pub visible: Option<&'a [u8]>,
}

/// A batch of already-built token inputs for one step.
///
/// A maskable group that is not listed is entirely masked (as in the candle model); a group that
/// can never be masked (e.g. `terrain`) must be listed.
#[derive(Clone, Copy, Debug)]
pub struct StepInput<'a> {
    /// Number of characters `B`.
    pub batch: usize,
    /// `[B, self_obs_size]`.
    pub self_obs: &'a [f32],
    /// The groups present, in any order, each at most once.
    pub groups: &'a [GroupInput<'a>],
    /// Per character, the index of its task encoder in the engine, or `None` (no task token).
    /// May be empty: no character has a task.
    pub tasks: &'a [Option<usize>],
    /// Task-encoder inputs, one row of `task_input_stride` values per character; row `r` holds
    /// the `input_size` of its task's encoder at its start (ignored for rows without a task).
    pub task_inputs: &'a [f32],
    /// Distance between task-input rows (at least the largest input size in use).
    pub task_input_stride: usize,
}

struct Mlp {
    layers: Vec<PackedLinear>,
}

impl Mlp {
    fn load(
        w: &Weights,
        module: Module,
        input: usize,
        widths: &[usize],
        storage: WeightStorage,
        kernel: Kernel,
    ) -> Result<Self> {
        let mut fan_in = input;
        let mut layers = Vec::with_capacity(widths.len());
        for (i, &n) in widths.iter().enumerate() {
            let names = module.mlp_layer(i);
            let weight = w.values(&names.weight())?;
            let bias = w.values(&names.bias())?;
            layers.push(PackedLinear::pack(weight, bias, n, fan_in, storage, kernel));
            fan_in = n;
        }
        Ok(Mlp { layers })
    }

    fn out(&self) -> usize {
        self.layers.last().map_or(0, |l| l.n)
    }

    /// Widest hidden (non-final) layer.
    fn hidden(&self) -> usize {
        self.layers
            .iter()
            .rev()
            .skip(1)
            .map(|l| l.n)
            .max()
            .unwrap_or(0)
    }

    fn bytes(&self) -> usize {
        self.layers.iter().map(PackedLinear::weight_bytes).sum()
    }

    /// Runs `m` rows of `x` (`ldx` apart) through all layers into `out` (`ldo` apart), with the
    /// hidden activations alternating between `a` and `b`.
    #[allow(clippy::too_many_arguments)]
    fn run(
        &self,
        x: &[f32],
        ldx: usize,
        m: usize,
        a: &mut [f32],
        b: &mut [f32],
        out: &mut [f32],
        ldo: usize,
    ) {
        let nl = self.layers.len();
        let l = &self.layers;
        if nl == 1 {
            matmul(x, ldx, m, &l[0], false, out, ldo);
            return;
        }
        matmul(x, ldx, m, &l[0], true, a, l[0].n);
        for i in 1..nl - 1 {
            if !i.is_multiple_of(2) {
                matmul(a, l[i - 1].n, m, &l[i], true, b, l[i].n);
            } else {
                matmul(b, l[i - 1].n, m, &l[i], true, a, l[i].n);
            }
        }
        let src: &[f32] = if nl.is_multiple_of(2) { a } else { b };
        matmul(src, l[nl - 2].n, m, &l[nl - 1], false, out, ldo);
    }
}

struct Group {
    kind: TokenKind,
    count: usize,
    input: usize,
    maskable: bool,
    norm: Option<Norm>,
    mlp: Mlp,
}

struct Layer {
    /// Packed q/k/v (`d -> 3d`), for every layer but the last.
    qkv: Option<PackedLinear>,
    /// Query only (`d -> d`) and keys + values (`d -> 2d`), for the last layer.
    q: Option<PackedLinear>,
    kv: Option<PackedLinear>,
    out: PackedLinear,
    ff0: PackedLinear,
    ff1: PackedLinear,
    ln1: (Vec<f32>, Vec<f32>),
    ln2: (Vec<f32>, Vec<f32>),
}

/// The packed BFM (shared by every clone of an engine).
struct Core {
    config: BfmConfig,
    /// Per entry of `config.tokens`: the group encoder, `None` for `state` (in `state`) and `task`.
    groups: Vec<Option<Group>>,
    state: Group,
    /// Index of the terrain group in `config.tokens` when the decoder reads it.
    decoder_terrain: Option<usize>,
    layers: Vec<Layer>,
    prior: Mlp,
    latent_embed: Mlp,
    decoder_norm: Norm,
    decoder: Mlp,
    d: usize,
    heads: usize,
    ff: usize,
    eps: f32,
    max_tokens: usize,
}

struct Task {
    name: String,
    input: usize,
    norm: Norm,
    mlp: Mlp,
}

/// An immutable, shareable inference engine: one frozen BFM and its task encoders.
#[derive(Clone)]
pub struct Engine {
    core: Arc<Core>,
    tasks: Vec<Arc<Task>>,
    options: EngineOptions,
    kernel: Kernel,
}

impl std::fmt::Debug for Engine {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Engine")
            .field(
                "tasks",
                &self
                    .tasks
                    .iter()
                    .map(|t| t.name.as_str())
                    .collect::<Vec<_>>(),
            )
            .field("options", &self.options)
            .field("kernel", &self.kernel)
            .finish()
    }
}

impl Engine {
    /// Packs a BFM and task encoders (each checked against the BFM) with f32 weights.
    pub fn new(bfm: &BfmFile, tasks: &[&TaskEncoderFile]) -> Result<Self> {
        Self::with_options(bfm, tasks, EngineOptions::default())
    }

    /// Packs a BFM and task encoders with the given options.
    pub fn with_options(
        bfm: &BfmFile,
        tasks: &[&TaskEncoderFile],
        options: EngineOptions,
    ) -> Result<Self> {
        let c = &bfm.config;
        let w = &bfm.weights;
        let st = options.storage;
        let kernel = match options.kernel {
            None => Kernel::detect(),
            Some(k) if k.supported() => k,
            Some(k) => {
                return Err(Error::argument(
                    "kernel",
                    format!("this CPU cannot run the {k} kernel"),
                ))
            }
        };
        let tr = &c.transformer;
        let d = tr.d_model;
        let load_group = |spec: &crate::config::TokenSpec| -> Result<Group> {
            let module = Module::Token(spec.kind);
            let norm = if spec.normalized {
                let stats = module.stats();
                Some(Norm::new(
                    w.values(&stats.mean)?,
                    w.values(&stats.var)?,
                    c.norm_eps,
                    c.obs_clamp,
                ))
            } else {
                None
            };
            Ok(Group {
                kind: spec.kind,
                count: spec.count,
                input: spec.input_size,
                maskable: spec.maskable,
                norm,
                mlp: Mlp::load(w, module, spec.input_size, &spec.widths, st, kernel)?,
            })
        };
        let state = load_group(&c.tokens[0])?;
        let mut groups = Vec::with_capacity(c.tokens.len());
        for spec in &c.tokens {
            groups.push(match spec.kind {
                TokenKind::State | TokenKind::Task => None,
                _ => Some(load_group(spec)?),
            });
        }
        let mut layers = Vec::with_capacity(tr.layers);
        for l in 0..tr.layers {
            let names = schema::trunk_layer(l);
            let lin = |names: &schema::WeightBias,
                       rows: std::ops::Range<usize>,
                       k: usize|
             -> Result<PackedLinear> {
                let wt = w.values(&names.weight())?;
                let b = w.values(&names.bias())?;
                let n = rows.len();
                Ok(PackedLinear::pack(
                    &wt[rows.start * k..rows.end * k],
                    &b[rows],
                    n,
                    k,
                    st,
                    kernel,
                ))
            };
            let last = l + 1 == tr.layers;
            let affine = |names: &schema::WeightBias| -> Result<(Vec<f32>, Vec<f32>)> {
                Ok((
                    w.values(&names.weight())?.to_vec(),
                    w.values(&names.bias())?.to_vec(),
                ))
            };
            layers.push(Layer {
                qkv: (!last)
                    .then(|| lin(&names.in_proj, 0..3 * d, d))
                    .transpose()?,
                q: last.then(|| lin(&names.in_proj, 0..d, d)).transpose()?,
                kv: last.then(|| lin(&names.in_proj, d..3 * d, d)).transpose()?,
                out: lin(&names.out_proj, 0..d, d)?,
                ff0: lin(&names.ff0, 0..tr.feed_forward, d)?,
                ff1: lin(&names.ff1, 0..d, tr.feed_forward)?,
                ln1: affine(&names.norm1)?,
                ln2: affine(&names.norm2)?,
            });
        }
        let mut dec_widths = c.decoder_widths.clone();
        dec_widths.push(c.action_size);
        let decoder_terrain = if c.decoder_uses_terrain {
            c.tokens.iter().position(|t| t.kind == TokenKind::Terrain)
        } else {
            None
        };
        let core = Core {
            state,
            groups,
            decoder_terrain,
            layers,
            prior: Mlp::load(w, Module::Prior, d, &c.prior_widths, st, kernel)?,
            latent_embed: Mlp::load(
                w,
                Module::LatentEmbed,
                c.latent_size(),
                &c.latent_embed_widths,
                st,
                kernel,
            )?,
            decoder_norm: Norm::new(
                w.values(&Module::Decoder.stats().mean)?,
                w.values(&Module::Decoder.stats().var)?,
                c.norm_eps,
                c.obs_clamp,
            ),
            decoder: Mlp::load(
                w,
                Module::Decoder,
                c.decoder_input_size(),
                &dec_widths,
                st,
                kernel,
            )?,
            d,
            heads: tr.heads,
            ff: tr.feed_forward,
            eps: tr.layer_norm_eps as f32,
            max_tokens: c.tokens.iter().map(|t| t.count).sum(),
            config: c.clone(),
        };
        let mut engine = Engine {
            core: Arc::new(core),
            tasks: Vec::new(),
            options,
            kernel,
        };
        for t in tasks {
            engine.add_task(bfm, t)?;
        }
        Ok(engine)
    }

    /// Removes the task added last (undoes an [`Engine::add_task`] whose caller failed after
    /// it).
    pub(crate) fn pop_task(&mut self) {
        self.tasks.pop();
    }

    /// Packs one more task encoder (checked against `bfm`, which must be the file this engine was
    /// built from) and returns its index. Only the encoder is packed; clones made before keep
    /// their own task list.
    pub fn add_task(&mut self, bfm: &BfmFile, file: &TaskEncoderFile) -> Result<usize> {
        file.check_compatible(bfm)?;
        if bfm.config != self.core.config {
            return Err(Error::argument(
                "bfm",
                "not the BFM this engine was built from",
            ));
        }
        let c = &file.config;
        let w = &file.weights;
        self.tasks.push(Arc::new(Task {
            name: c.task.clone(),
            input: c.input_size,
            norm: Norm::new(
                w.values(&Module::TaskEncoder.stats().mean)?,
                w.values(&Module::TaskEncoder.stats().var)?,
                c.norm_eps,
                c.obs_clamp,
            ),
            mlp: Mlp::load(
                w,
                Module::TaskEncoder,
                c.input_size,
                &c.widths,
                self.options.storage,
                self.kernel,
            )?,
        }));
        Ok(self.tasks.len() - 1)
    }

    /// The BFM's configuration.
    pub fn config(&self) -> &BfmConfig {
        &self.core.config
    }

    /// The options the engine was built with.
    pub fn options(&self) -> EngineOptions {
        self.options
    }

    /// The matrix kernel this engine runs (chosen from the CPU's features when it was built).
    pub fn kernel(&self) -> Kernel {
        self.kernel
    }

    /// Number of action values per character.
    pub fn action_size(&self) -> usize {
        self.core.config.action_size
    }

    /// Number of loaded task encoders.
    pub fn num_tasks(&self) -> usize {
        self.tasks.len()
    }

    /// Index of the task encoder named `name`.
    pub fn task_by_name(&self, name: &str) -> Option<usize> {
        self.tasks.iter().position(|t| t.name == name)
    }

    /// Input size of task encoder `task`.
    pub fn task_input_size(&self, task: usize) -> Option<usize> {
        self.tasks.get(task).map(|t| t.input)
    }

    /// Normalises a raw input of task encoder `task` into `out` as a step does (running
    /// statistics, then the clamp).
    pub fn normalize_task_input(&self, task: usize, input: &[f32], out: &mut [f32]) -> Result<()> {
        let Some(t) = self.tasks.get(task) else {
            return Err(Error::argument(
                "task",
                format!(
                    "no task encoder {task} (the engine has {})",
                    self.tasks.len()
                ),
            ));
        };
        for (name, len) in [("input", input.len()), ("out", out.len())] {
            if len != t.input {
                return Err(Error::argument(
                    name,
                    format!("task `{}` takes {} values, found {len}", t.name, t.input),
                ));
            }
        }
        t.norm.apply(input, out);
        Ok(())
    }

    /// Bytes of packed matrix weights (BFM and task encoders).
    pub fn weight_bytes(&self) -> usize {
        let c = &self.core;
        let layers: usize = c
            .layers
            .iter()
            .map(|l| {
                [&l.qkv, &l.q, &l.kv]
                    .iter()
                    .filter_map(|x| x.as_ref())
                    .map(|x| x.weight_bytes())
                    .sum::<usize>()
                    + l.out.weight_bytes()
                    + l.ff0.weight_bytes()
                    + l.ff1.weight_bytes()
            })
            .sum();
        let groups: usize = c.groups.iter().flatten().map(|g| g.mlp.bytes()).sum();
        layers
            + groups
            + c.state.mlp.bytes()
            + c.prior.bytes()
            + c.latent_embed.bytes()
            + c.decoder.bytes()
            + self.tasks.iter().map(|t| t.mlp.bytes()).sum::<usize>()
    }
}

/// Per-group gather lists of a step.
struct GroupScratch {
    /// Flat token index `row * count + t` of each visible token.
    src: Vec<u32>,
    /// Its row in the packed sequence.
    dst: Vec<u32>,
}

/// Scratch memory for stepping up to `max_characters` characters of one engine (one per thread).
pub struct Workspace {
    core: Arc<Core>,
    max_characters: usize,
    max_task_input: usize,
    max_task_width: usize,
    groups: Vec<GroupScratch>,
    row_offset: Vec<u32>,
    row_cursor: Vec<u32>,
    task_dst: Vec<u32>,
    task_rows: Vec<u32>,
    x_in: AlignedVec<f32>,
    mlp_a: AlignedVec<f32>,
    mlp_b: AlignedVec<f32>,
    tok: AlignedVec<f32>,
    h: AlignedVec<f32>,
    qkv: AlignedVec<f32>,
    attn: AlignedVec<f32>,
    tmp: AlignedVec<f32>,
    ff: AlignedVec<f32>,
    h0: AlignedVec<f32>,
    q0: AlignedVec<f32>,
    z: AlignedVec<f32>,
    e: AlignedVec<f32>,
    dec_in: AlignedVec<f32>,
    attend: AttendScratch,
    last_batch: usize,
}

impl std::fmt::Debug for Workspace {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Workspace")
            .field("max_characters", &self.max_characters)
            .finish()
    }
}

impl Workspace {
    /// Allocates every buffer a step of up to `max_characters` characters of `engine` needs
    /// (for the task encoders it holds now; a larger one added later needs a new workspace).
    /// Panics when the memory cannot be had; [`Workspace::try_new`] returns an error instead.
    pub fn new(engine: &Engine, max_characters: usize) -> Self {
        Self::try_new(engine, max_characters).unwrap_or_else(|e| panic!("{e}"))
    }

    /// [`Workspace::new`], with an [`Error::OutOfMemory`](crate::Error::OutOfMemory) naming the
    /// buffer when its memory cannot be had (sizes come from the model file and
    /// `max_characters`).
    pub fn try_new(engine: &Engine, max_characters: usize) -> Result<Self> {
        let core = &engine.core;
        let c = &core.config;
        let cmax = max_characters.max(1);
        let d = core.d;
        let n_tok = cmax * core.max_tokens;
        let max_task_input = engine
            .tasks
            .iter()
            .map(|t| t.input)
            .max()
            .unwrap_or(0)
            .max(16);
        let max_task_width = engine
            .tasks
            .iter()
            .map(|t| t.mlp.hidden())
            .max()
            .unwrap_or(0)
            .max(d);
        // Hidden activations of every MLP: rows x widest hidden layer.
        let mut mlp = cmax * max_task_width;
        let mut x_in = cmax * max_task_input;
        let mut tok = cmax * d;
        for g in core
            .groups
            .iter()
            .flatten()
            .chain(std::iter::once(&core.state))
        {
            mlp = mlp.max(cmax * g.count * g.mlp.hidden());
            x_in = x_in.max(cmax * g.count * g.input);
            tok = tok.max(cmax * g.count * d);
        }
        for m in [&core.prior, &core.latent_embed, &core.decoder] {
            mlp = mlp.max(cmax * m.hidden());
        }
        let groups = c
            .tokens
            .iter()
            .map(|t| {
                Ok(GroupScratch {
                    src: crate::memory::with_capacity(cmax * t.count, "engine token rows")?,
                    dst: crate::memory::with_capacity(cmax * t.count, "engine token rows")?,
                })
            })
            .collect::<Result<_>>()?;
        Ok(Workspace {
            core: core.clone(),
            max_characters: cmax,
            max_task_input,
            max_task_width,
            groups,
            row_offset: vec![0; cmax + 1],
            row_cursor: vec![0; cmax],
            task_dst: vec![0; cmax],
            task_rows: Vec::with_capacity(cmax),
            x_in: AlignedVec::try_zeroed(x_in, "engine scratch `x_in`")?,
            mlp_a: AlignedVec::try_zeroed(mlp, "engine scratch `mlp_a`")?,
            mlp_b: AlignedVec::try_zeroed(mlp, "engine scratch `mlp_b`")?,
            tok: AlignedVec::try_zeroed(tok, "engine scratch `tok`")?,
            h: AlignedVec::try_zeroed(n_tok * d, "engine scratch `h`")?,
            qkv: AlignedVec::try_zeroed(n_tok * 3 * d, "engine scratch `qkv`")?,
            attn: AlignedVec::try_zeroed(n_tok * d, "engine scratch `attn`")?,
            tmp: AlignedVec::try_zeroed(n_tok * d, "engine scratch `tmp`")?,
            ff: AlignedVec::try_zeroed(n_tok * core.ff, "engine scratch `ff`")?,
            h0: AlignedVec::try_zeroed(cmax * d, "engine scratch `h0`")?,
            q0: AlignedVec::try_zeroed(cmax * d, "engine scratch `q0`")?,
            z: AlignedVec::try_zeroed(cmax * c.latent_size(), "engine scratch `z`")?,
            e: AlignedVec::try_zeroed(cmax * core.latent_embed.out(), "engine scratch `e`")?,
            dec_in: AlignedVec::try_zeroed(
                cmax * c.decoder_input_size(),
                "engine scratch `dec_in`",
            )?,
            attend: AttendScratch::new(core.max_tokens, d / core.heads),
            last_batch: 0,
        })
    }

    /// The most characters one step may hold.
    pub fn max_characters(&self) -> usize {
        self.max_characters
    }

    /// The prior-mean latents `[B, latent]` of the last step.
    pub fn latents(&self) -> &[f32] {
        &self.z.as_slice()[..self.last_batch * self.core.config.latent_size()]
    }

    /// Checks the input against the model; returns a bit set of the config positions given.
    fn validate(&self, engine: &Engine, input: &StepInput<'_>, actions: &[f32]) -> Result<u64> {
        let core = &self.core;
        let c = &core.config;
        let b = input.batch;
        if !Arc::ptr_eq(&engine.core, &self.core) {
            return Err(Error::argument(
                "engine",
                "this workspace was created for another engine",
            ));
        }
        if b > self.max_characters {
            return Err(Error::argument(
                "batch",
                format!(
                    "{b} characters, the workspace holds at most {}",
                    self.max_characters
                ),
            ));
        }
        if input.self_obs.len() != b * c.self_obs_size() {
            return Err(Error::argument(
                "self_obs",
                format!(
                    "expected {b} x {} values, found {}",
                    c.self_obs_size(),
                    input.self_obs.len()
                ),
            ));
        }
        if actions.len() != b * c.action_size {
            return Err(Error::argument(
                "actions",
                format!(
                    "expected {b} x {} values, found {}",
                    c.action_size,
                    actions.len()
                ),
            ));
        }
        let mut given = 0u64;
        for g in input.groups {
            let name = g.kind.as_str();
            let pos = c
                .tokens
                .iter()
                .position(|t| t.kind == g.kind)
                .filter(|_| !matches!(g.kind, TokenKind::State | TokenKind::Task))
                .ok_or_else(|| {
                    Error::argument(
                        name,
                        "this model has no such token group (or it is given elsewhere)",
                    )
                })?;
            if given & (1 << pos) != 0 {
                return Err(Error::argument(name, "given twice"));
            }
            given |= 1 << pos;
            let grp = core.groups[pos].as_ref().expect("non-task group");
            if g.values.len() != b * grp.count * grp.input {
                return Err(Error::argument(
                    name,
                    format!(
                        "expected {b} x {} x {} values, found {}",
                        grp.count,
                        grp.input,
                        g.values.len()
                    ),
                ));
            }
            if let Some(v) = g.visible {
                if !grp.maskable {
                    return Err(Error::argument(
                        format!("{name}.visible"),
                        "this token can never be masked",
                    ));
                }
                if v.len() != b * grp.count {
                    return Err(Error::argument(
                        format!("{name}.visible"),
                        format!("expected {b} x {} values, found {}", grp.count, v.len()),
                    ));
                }
            }
        }
        for (pos, grp) in core.groups.iter().enumerate() {
            if let Some(grp) = grp {
                if !grp.maskable && given & (1 << pos) == 0 {
                    return Err(Error::argument(
                        grp.kind.as_str(),
                        "this token group is never masked and must be given",
                    ));
                }
            }
        }
        if !input.tasks.is_empty() {
            if input.tasks.len() != b {
                return Err(Error::argument(
                    "tasks",
                    format!(
                        "expected {b} entries (or none), found {}",
                        input.tasks.len()
                    ),
                ));
            }
            let has_slot = c.token(TokenKind::Task).is_some();
            for (r, t) in input.tasks.iter().enumerate() {
                let Some(t) = *t else { continue };
                if !has_slot {
                    return Err(Error::argument("tasks", "the model has no task-token slot"));
                }
                let task = engine.tasks.get(t).ok_or_else(|| {
                    Error::argument(
                        "tasks",
                        format!("row {r}: no task {t} (loaded: {})", engine.tasks.len()),
                    )
                })?;
                if task.input > input.task_input_stride
                    || input.task_inputs.len() < r * input.task_input_stride + task.input
                {
                    return Err(Error::argument(
                        "task_inputs",
                        format!(
                            "row {r}: task `{}` takes {} values; stride {}, {} values given",
                            task.name,
                            task.input,
                            input.task_input_stride,
                            input.task_inputs.len()
                        ),
                    ));
                }
                if task.input > self.max_task_input || task.mlp.hidden() > self.max_task_width {
                    return Err(Error::argument("tasks", format!("task `{}` was added after this workspace was created and needs more scratch: create a new workspace", task.name)));
                }
            }
        }
        Ok(given)
    }

    /// Runs one step: writes `[B, action_size]` action means into `actions`. Performs no heap
    /// allocation. Nothing is written when an error is returned.
    pub fn step(
        &mut self,
        engine: &Engine,
        input: &StepInput<'_>,
        actions: &mut [f32],
    ) -> Result<()> {
        let given = self.validate(engine, input, actions)?;
        let b = input.batch;
        self.last_batch = b;
        if b == 0 {
            return Ok(());
        }
        let core = Arc::clone(&self.core);
        let n = self.lay_out_sequence(&core, input, given);
        self.embed_tokens(&core, engine, input, given);
        let last = core.layers.len() - 1;
        for (li, layer) in core.layers.iter().enumerate() {
            if li < last {
                self.full_layer(&core, layer, b, n);
            } else {
                self.last_layer(&core, layer, b);
            }
        }
        self.decode(&core, input, actions);
        Ok(())
    }

    /// Phase 1, the sequence layout: each character's visible tokens in sequence order, packed
    /// (`row_offset`, the gather lists of every group, `task_dst`). Returns the token count.
    fn lay_out_sequence(&mut self, core: &Core, input: &StepInput<'_>, given: u64) -> usize {
        let c = &core.config;
        let b = input.batch;
        let task_of = |r: usize| input.tasks.get(r).copied().flatten();
        let mut total = 0u32;
        for r in 0..b {
            self.row_offset[r] = total;
            self.row_cursor[r] = total;
            let mut t = 0u32;
            for (pos, spec) in c.tokens.iter().enumerate() {
                t += match spec.kind {
                    TokenKind::State => 1,
                    TokenKind::Task => task_of(r).is_some() as u32,
                    _ if given & (1 << pos) == 0 => 0,
                    _ => match input
                        .groups
                        .iter()
                        .find(|g| g.kind == spec.kind)
                        .and_then(|g| g.visible)
                    {
                        None => spec.count as u32,
                        Some(v) => v[r * spec.count..(r + 1) * spec.count]
                            .iter()
                            .filter(|x| **x != 0)
                            .count() as u32,
                    },
                };
            }
            total += t;
        }
        self.row_offset[b] = total;
        let n = total as usize;
        for (pos, spec) in c.tokens.iter().enumerate() {
            let gs = &mut self.groups[pos];
            gs.src.clear();
            gs.dst.clear();
            match spec.kind {
                TokenKind::State => {
                    for r in 0..b {
                        gs.src.push(r as u32);
                        gs.dst.push(self.row_cursor[r]);
                        self.row_cursor[r] += 1;
                    }
                }
                TokenKind::Task => {
                    for r in 0..b {
                        if task_of(r).is_some() {
                            self.task_dst[r] = self.row_cursor[r];
                            self.row_cursor[r] += 1;
                        }
                    }
                }
                _ if given & (1 << pos) == 0 => {}
                _ => {
                    let vis = input
                        .groups
                        .iter()
                        .find(|g| g.kind == spec.kind)
                        .and_then(|g| g.visible);
                    for r in 0..b {
                        for t in 0..spec.count {
                            let i = r * spec.count + t;
                            if vis.is_none_or(|v| v[i] != 0) {
                                gs.src.push(i as u32);
                                gs.dst.push(self.row_cursor[r]);
                                self.row_cursor[r] += 1;
                            }
                        }
                    }
                }
            }
        }
        n
    }

    /// Phase 2, the token encoders: gather and normalise the visible rows of each group, one
    /// MLP pass per group and per task, scattered into the packed sequence `h`.
    fn embed_tokens(&mut self, core: &Core, engine: &Engine, input: &StepInput<'_>, given: u64) {
        let c = &core.config;
        let d = core.d;
        let b = input.batch;
        let task_of = |r: usize| input.tasks.get(r).copied().flatten();
        let h = self.h.as_mut_slice();
        for (pos, spec) in c.tokens.iter().enumerate() {
            let (grp, values): (&Group, &[f32]) = match spec.kind {
                TokenKind::State => (&core.state, input.self_obs),
                TokenKind::Task => continue,
                _ => {
                    if given & (1 << pos) == 0 {
                        continue;
                    }
                    let g = input
                        .groups
                        .iter()
                        .find(|g| g.kind == spec.kind)
                        .expect("given");
                    (core.groups[pos].as_ref().expect("group"), g.values)
                }
            };
            let gs = &self.groups[pos];
            let m = gs.src.len();
            if m == 0 {
                continue;
            }
            let k = grp.input;
            let x = self.x_in.as_mut_slice();
            for (i, &s) in gs.src.iter().enumerate() {
                let src = &values[s as usize * k..(s as usize + 1) * k];
                let dst = &mut x[i * k..(i + 1) * k];
                match &grp.norm {
                    Some(nm) => nm.apply(src, dst),
                    None => dst.copy_from_slice(src),
                }
            }
            let tok = self.tok.as_mut_slice();
            grp.mlp.run(
                x,
                k,
                m,
                self.mlp_a.as_mut_slice(),
                self.mlp_b.as_mut_slice(),
                tok,
                d,
            );
            for (i, &t) in gs.dst.iter().enumerate() {
                h[t as usize * d..(t as usize + 1) * d].copy_from_slice(&tok[i * d..(i + 1) * d]);
            }
        }
        for (ti, task) in engine.tasks.iter().enumerate() {
            self.task_rows.clear();
            for r in 0..b {
                if task_of(r) == Some(ti) {
                    self.task_rows.push(r as u32);
                }
            }
            let m = self.task_rows.len();
            if m == 0 {
                continue;
            }
            let k = task.input;
            let x = self.x_in.as_mut_slice();
            for (i, &r) in self.task_rows.iter().enumerate() {
                let s = r as usize * input.task_input_stride;
                task.norm
                    .apply(&input.task_inputs[s..s + k], &mut x[i * k..(i + 1) * k]);
            }
            let tok = self.tok.as_mut_slice();
            task.mlp.run(
                x,
                k,
                m,
                self.mlp_a.as_mut_slice(),
                self.mlp_b.as_mut_slice(),
                tok,
                d,
            );
            for (i, &r) in self.task_rows.iter().enumerate() {
                let t = self.task_dst[r as usize] as usize;
                h[t * d..(t + 1) * d].copy_from_slice(&tok[i * d..(i + 1) * d]);
            }
        }
    }

    /// Phase 3, a transformer layer before the last: each character's attention over its own
    /// tokens among the batch's `n` packed ones, then the feed-forward block, in place in `h`.
    fn full_layer(&mut self, core: &Core, layer: &Layer, b: usize, n: usize) {
        let (d, heads, eps, ffw) = (core.d, core.heads, core.eps, core.ff);
        let hd = d / heads;
        let scale = 1.0 / (hd as f32).sqrt();
        let offsets = &self.row_offset[..=b];
        let h = self.h.as_mut_slice();
        let qkv = self.qkv.as_mut_slice();
        let attn = self.attn.as_mut_slice();
        let scratch = &mut self.attend;
        let wqkv = layer.qkv.as_ref().expect("qkv");
        project_in_chunks(h, d, offsets, wqkv, qkv, |r, rows| {
            let (o, t) = (offsets[r] as usize, (offsets[r + 1] - offsets[r]) as usize);
            let at = |off| Rows {
                data: rows,
                ld: 3 * d,
                off,
            };
            for hh in 0..heads {
                attend_head(
                    at(hh * hd),
                    t,
                    at(d + hh * hd),
                    at(2 * d + hh * hd),
                    t,
                    hd,
                    scale,
                    scratch,
                    &mut attn[o * d..(o + t) * d],
                    d,
                    hh * hd,
                );
            }
        });
        let tmp = self.tmp.as_mut_slice();
        matmul(attn, d, n, &layer.out, false, tmp, d);
        for i in 0..n {
            add_layer_norm(
                &mut h[i * d..(i + 1) * d],
                &tmp[i * d..(i + 1) * d],
                &layer.ln1.0,
                &layer.ln1.1,
                eps,
            );
        }
        let ff = self.ff.as_mut_slice();
        matmul(h, d, n, &layer.ff0, true, ff, ffw);
        matmul(ff, ffw, n, &layer.ff1, false, tmp, d);
        for i in 0..n {
            add_layer_norm(
                &mut h[i * d..(i + 1) * d],
                &tmp[i * d..(i + 1) * d],
                &layer.ln2.0,
                &layer.ln2.1,
                eps,
            );
        }
    }

    /// Phase 3, the last transformer layer: keys and values of every token, everything else
    /// at the state token only (`h0`, one row per character).
    fn last_layer(&mut self, core: &Core, layer: &Layer, b: usize) {
        let (d, heads, eps, ffw) = (core.d, core.heads, core.eps, core.ff);
        let hd = d / heads;
        let scale = 1.0 / (hd as f32).sqrt();
        let offsets = &self.row_offset[..=b];
        let h = self.h.as_slice();
        let kvb = self.qkv.as_mut_slice();
        let h0 = self.h0.as_mut_slice();
        for r in 0..b {
            let o = offsets[r] as usize;
            h0[r * d..(r + 1) * d].copy_from_slice(&h[o * d..(o + 1) * d]);
        }
        let q0 = self.q0.as_mut_slice();
        matmul(h0, d, b, layer.q.as_ref().expect("q"), false, q0, d);
        let attn = self.attn.as_mut_slice();
        let scratch = &mut self.attend;
        let wkv = layer.kv.as_ref().expect("kv");
        let q0: &[f32] = q0;
        project_in_chunks(h, d, offsets, wkv, kvb, |r, kv| {
            let t = (offsets[r + 1] - offsets[r]) as usize;
            let at = |off| Rows {
                data: kv,
                ld: 2 * d,
                off,
            };
            for hh in 0..heads {
                let q = Rows {
                    data: &q0[r * d..(r + 1) * d],
                    ld: d,
                    off: hh * hd,
                };
                attend_head(
                    q,
                    1,
                    at(hh * hd),
                    at(d + hh * hd),
                    t,
                    hd,
                    scale,
                    scratch,
                    &mut attn[r * d..(r + 1) * d],
                    d,
                    hh * hd,
                );
            }
        });
        let tmp = self.tmp.as_mut_slice();
        matmul(attn, d, b, &layer.out, false, tmp, d);
        for r in 0..b {
            add_layer_norm(
                &mut h0[r * d..(r + 1) * d],
                &tmp[r * d..(r + 1) * d],
                &layer.ln1.0,
                &layer.ln1.1,
                eps,
            );
        }
        let ff = self.ff.as_mut_slice();
        matmul(h0, d, b, &layer.ff0, true, ff, ffw);
        matmul(ff, ffw, b, &layer.ff1, false, tmp, d);
        for r in 0..b {
            add_layer_norm(
                &mut h0[r * d..(r + 1) * d],
                &tmp[r * d..(r + 1) * d],
                &layer.ln2.0,
                &layer.ln2.1,
                eps,
            );
        }
    }

    /// Phase 4, the heads: prior mean, latent embedding and decoder, into `actions`.
    fn decode(&mut self, core: &Core, input: &StepInput<'_>, actions: &mut [f32]) {
        let c = &core.config;
        let (d, b) = (core.d, input.batch);
        let (a, bb) = (self.mlp_a.as_mut_slice(), self.mlp_b.as_mut_slice());
        let lat = c.latent_size();
        let z = self.z.as_mut_slice();
        core.prior.run(self.h0.as_slice(), d, b, a, bb, z, lat);
        let le = core.latent_embed.out();
        let e = self.e.as_mut_slice();
        core.latent_embed.run(z, lat, b, a, bb, e, le);
        let s = c.self_obs_size();
        let din = c.decoder_input_size();
        let dec_in = self.dec_in.as_mut_slice();
        let terrain = core.decoder_terrain.map(|pos| {
            let g = input
                .groups
                .iter()
                .find(|g| Some(g.kind) == c.tokens.get(pos).map(|t| t.kind))
                .expect("terrain is never masked");
            (g.values, core.groups[pos].as_ref().expect("group").input)
        });
        for r in 0..b {
            let row = &mut dec_in[r * din..(r + 1) * din];
            core.decoder_norm
                .apply(&input.self_obs[r * s..(r + 1) * s], &mut row[..s]);
            let mut at = s;
            if let Some((vals, ts)) = terrain {
                row[at..at + ts].copy_from_slice(&vals[r * ts..(r + 1) * ts]);
                at += ts;
            }
            row[at..at + le].copy_from_slice(&e[r * le..(r + 1) * le]);
        }
        let act = c.action_size;
        core.decoder.run(dec_in, din, b, a, bb, actions, act);
        if c.output_activation == OutputActivation::Tanh {
            for v in actions.iter_mut() {
                *v = v.tanh();
            }
        }
    }
}

/// Bytes of projected keys and values (and queries) per chunk of characters: what stays in a
/// core's L2 cache between the projection that writes them and the attention that reads them.
/// (Measured on the bundled BFM at 64 characters: 512 KiB chunks 5-9% faster than none; no
/// change at v1 size.)
const ATTENTION_CHUNK_BYTES: usize = 512 << 10;

/// Projects the visible tokens `h` (`d` wide) through `w` into `proj` (`w.n` wide), a chunk of
/// characters at a time (at most [`ATTENTION_CHUNK_BYTES`] of projections, one character at least),
/// and right after each chunk calls `attend(r, rows)` for each of its characters `r` with its
/// projected rows, which are then still in cache.
fn project_in_chunks(
    h: &[f32],
    d: usize,
    offsets: &[u32],
    w: &PackedLinear,
    proj: &mut [f32],
    mut attend: impl FnMut(usize, &[f32]),
) {
    let width = w.n;
    let rows = (ATTENTION_CHUNK_BYTES / (4 * width)).max(6);
    for (r0, r1) in CharacterChunks::new(offsets, rows) {
        let (o0, o1) = (offsets[r0] as usize, offsets[r1] as usize);
        matmul(
            &h[o0 * d..o1 * d],
            d,
            o1 - o0,
            w,
            false,
            &mut proj[o0 * width..o1 * width],
            width,
        );
        for r in r0..r1 {
            let (o, e) = (offsets[r] as usize, offsets[r + 1] as usize);
            attend(r, &proj[o * width..e * width]);
        }
    }
}

/// Consecutive characters `(first, end)` whose visible tokens add up to at most `rows`, one
/// character at least per chunk (`offsets[r]` is character `r`'s first row, `offsets[b]` the
/// total).
struct CharacterChunks<'a> {
    offsets: &'a [u32],
    rows: usize,
    next: usize,
}

impl<'a> CharacterChunks<'a> {
    fn new(offsets: &'a [u32], rows: usize) -> Self {
        CharacterChunks {
            offsets,
            rows,
            next: 0,
        }
    }
}

impl Iterator for CharacterChunks<'_> {
    type Item = (usize, usize);

    fn next(&mut self) -> Option<(usize, usize)> {
        let b = self.offsets.len() - 1;
        let r0 = self.next;
        if r0 >= b {
            return None;
        }
        let mut r1 = r0 + 1;
        while r1 < b && (self.offsets[r1 + 1] - self.offsets[r0]) as usize <= self.rows {
            r1 += 1;
        }
        self.next = r1;
        Some((r0, r1))
    }
}

/// The engine's matrix-multiply kernel on its own, for benchmarks against other libraries.
#[doc(hidden)]
pub mod kernel_bench {
    use super::kernel::{matmul, PackedLinear};
    use super::{Kernel, WeightStorage};

    /// One packed Linear layer.
    pub struct Linear {
        inner: PackedLinear,
    }

    impl Linear {
        /// Packs `weight` `[n, k]` and `bias` `[n]`.
        pub fn new(
            weight: &[f32],
            bias: &[f32],
            n: usize,
            k: usize,
            storage: WeightStorage,
        ) -> Self {
            Linear {
                inner: PackedLinear::pack(weight, bias, n, k, storage, Kernel::detect()),
            }
        }

        /// `out[m, n] = x[m, k] W^T + b`, optionally followed by ReLU.
        pub fn forward(&self, x: &[f32], m: usize, relu: bool, out: &mut [f32]) {
            matmul(x, self.inner.k, m, &self.inner, relu, out, self.inner.n);
        }
    }
}
