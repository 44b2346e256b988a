//! [`Recording`]: a rollout of one character at the control rate, saved as a self-describing
//! safetensors file.
//!
//! File layout (`format = "tasktokens-recording"`, `version = "1"` in the metadata):
//!
//! | tensor | dtype | shape | meaning |
//! |---|---|---|---|
//! | `position` | F32 | `[F, B, 3]` | world position of each body (m, z up) |
//! | `rotation` | F32 | `[F, B, 4]` | world rotation, quaternion x, y, z, w |
//! | `linear_velocity` | F32 | `[F, B, 3]` | world linear velocity (m/s) |
//! | `angular_velocity` | F32 | `[F, B, 3]` | world angular velocity (rad/s) |
//! | `parent` | I32 | `[B]` | parent body index, -1 for the root (parents come first) |
//! | `rest_offset` | F32 | `[B, 3]` | body origin in its parent's frame (m) |
//! | `end_site` | F32 | `[B, 3]` | end point of a leaf body in its own frame (m; zeros elsewhere) |
//! | `label` | I32 | `[F]` | index into the metadata's `labels`, -1 for no label |
//! | `marker` | F32 | `[M, 3]` | marker points (m, world frame) |
//! | `marker_frame` | I32 | `[M]` | frame of each marker point |
//!
//! Metadata: `body_names` and `labels` (JSON lists of strings) and `frame_time` (seconds).

use std::collections::HashMap;
use std::path::Path;

use anyhow::{anyhow, bail, Context, Result};
use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use tasktokens_runtime::format::write_atomically;
use tasktokens_runtime::observation::BodyState;

use crate::sim::{CharacterModel, World};

/// The `format` metadata value of a recording file.
pub const RECORDING_FORMAT: &str = "tasktokens-recording";
/// The `version` metadata value written by this code.
pub const RECORDING_VERSION: &str = "1";

/// The kinematic tree of a recorded character: what a BVH hierarchy needs.
#[derive(Clone, Debug, PartialEq)]
pub struct Skeleton {
    /// Body names, parents before children.
    pub names: Vec<String>,
    /// Parent index of each body (`None` for the root, body 0).
    pub parents: Vec<Option<usize>>,
    /// Each body's origin in its parent's frame (m; the root's file position for the root).
    pub rest_offsets: Vec<[f32; 3]>,
    /// End point of each leaf body in its own frame (m); `None` for bodies with children.
    pub end_sites: Vec<Option<[f32; 3]>>,
}

impl Skeleton {
    /// The skeleton of a character model: MJCF body names, parents and `pos` offsets. A leaf's
    /// end site is twice the centre of its first geom (the far side of the hand, head or toe),
    /// or 5 cm along its incoming offset when it has no off-centre geom.
    pub fn from_model(model: &CharacterModel) -> Self {
        let bodies = &model.mjcf.bodies;
        let has_child: Vec<bool> = (0..bodies.len())
            .map(|i| bodies.iter().any(|b| b.parent == Some(i)))
            .collect();
        let end_sites = bodies
            .iter()
            .enumerate()
            .map(|(i, b)| {
                if has_child[i] {
                    return None;
                }
                let centre = b.geoms.first().map(|g| g.pos).unwrap_or_default();
                let tip = if centre.length() > 0.01 {
                    centre * 2.0
                } else if b.pos.length() > 1e-6 {
                    b.pos.normalize() * 0.05
                } else {
                    rapier3d::glamx::Vec3::new(0.0, 0.0, 0.05)
                };
                Some([tip.x, tip.y, tip.z])
            })
            .collect();
        Skeleton {
            names: bodies.iter().map(|b| b.name.clone()).collect(),
            parents: bodies.iter().map(|b| b.parent).collect(),
            rest_offsets: bodies.iter().map(|b| [b.pos.x, b.pos.y, b.pos.z]).collect(),
            end_sites,
        }
    }

    /// Number of bodies.
    pub fn num_bodies(&self) -> usize {
        self.names.len()
    }

    /// Checks that the lists agree in length, body 0 is the only root and parents come first.
    pub fn validate(&self) -> Result<()> {
        let n = self.names.len();
        if n == 0 {
            bail!("skeleton: no bodies");
        }
        for (what, len) in [
            ("parents", self.parents.len()),
            ("rest offsets", self.rest_offsets.len()),
            ("end sites", self.end_sites.len()),
        ] {
            if len != n {
                bail!("skeleton: {n} body names but {len} {what}");
            }
        }
        for (i, p) in self.parents.iter().enumerate() {
            match (i, p) {
                (0, None) => {}
                (0, Some(_)) => bail!("skeleton: body 0 `{}` must be the root", self.names[0]),
                (_, None) => bail!("skeleton: body {i} `{}` has no parent", self.names[i]),
                (_, Some(p)) if *p >= i => bail!(
                    "skeleton: body {i} `{}` has parent {p}; parents must come first",
                    self.names[i]
                ),
                _ => {}
            }
        }
        for (i, name) in self.names.iter().enumerate() {
            if name.is_empty() || name.chars().any(char::is_whitespace) {
                bail!("skeleton: body {i} name {name:?} is empty or contains white space");
            }
        }
        Ok(())
    }
}

/// A rollout of one character at the control rate: per frame every body's world state, an
/// optional label (e.g. the active task) and any marker points (e.g. the task's target).
#[derive(Clone, Debug, PartialEq)]
pub struct Recording {
    /// The recorded character's kinematic tree.
    pub skeleton: Skeleton,
    /// Seconds between frames (1/30 at the 30 Hz control rate).
    pub frame_time: f64,
    /// Body states per frame, `frames[f][b]` (world frame, z up, metres).
    pub frames: Vec<Vec<BodyState>>,
    /// Label of each frame, if any.
    pub labels: Vec<Option<String>>,
    /// Marker points as `(frame, world xyz in m)`, in frame order.
    pub markers: Vec<(usize, [f32; 3])>,
}

impl Recording {
    /// An empty recording of `model`'s skeleton with this frame time (s).
    pub fn new(model: &CharacterModel, frame_time: f64) -> Self {
        Recording {
            skeleton: Skeleton::from_model(model),
            frame_time,
            frames: Vec::new(),
            labels: Vec::new(),
            markers: Vec::new(),
        }
    }

    /// An empty recording of a world's character at its control rate
    /// (`dt * steps_per_control`, snapped to `1 / n` s when within 1e-4 of a whole rate `n`
    /// so that f32 rounding of `dt` does not show up as 0.0333333338 s).
    pub fn for_world(world: &World) -> Self {
        let t = world.cfg.dt as f64 * world.cfg.steps_per_control as f64;
        let rate = (1.0 / t).round();
        let frame_time = if rate >= 1.0 && (1.0 / t - rate).abs() < 1e-4 {
            1.0 / rate
        } else {
            t
        };
        Self::new(&world.model, frame_time)
    }

    /// Appends the world's current body states as a frame with an optional label and marker
    /// points; returns the frame's index.
    ///
    /// # Panics
    /// When the world's character has another number of bodies than the recording.
    pub fn push(&mut self, world: &World, label: Option<&str>, markers: &[[f32; 3]]) -> usize {
        self.push_states(world.body_states(), label, markers)
            .expect("the world's character matches the recording's skeleton")
    }

    /// Appends a frame from body states (one per skeleton body); see [`Self::push`].
    pub fn push_states(
        &mut self,
        states: &[BodyState],
        label: Option<&str>,
        markers: &[[f32; 3]],
    ) -> Result<usize> {
        if states.len() != self.skeleton.num_bodies() {
            bail!(
                "a frame of {} body states for a skeleton of {} bodies",
                states.len(),
                self.skeleton.num_bodies()
            );
        }
        let f = self.frames.len();
        self.frames.push(states.to_vec());
        self.labels.push(label.map(str::to_string));
        self.markers.extend(markers.iter().map(|m| (f, *m)));
        Ok(f)
    }

    /// Number of frames.
    pub fn num_frames(&self) -> usize {
        self.frames.len()
    }

    /// Whether no frame was recorded.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// The distinct labels in order of first appearance.
    pub fn distinct_labels(&self) -> Vec<String> {
        let mut out: Vec<String> = Vec::new();
        for l in self.labels.iter().flatten() {
            if !out.contains(l) {
                out.push(l.clone());
            }
        }
        out
    }

    /// Checks the recording's internal consistency (skeleton, frame sizes, labels, markers,
    /// finite values).
    pub fn validate(&self) -> Result<()> {
        self.skeleton.validate()?;
        if !(self.frame_time.is_finite() && self.frame_time > 0.0) {
            bail!("frame time {} is not a positive number", self.frame_time);
        }
        if self.labels.len() != self.frames.len() {
            bail!(
                "{} frames but {} labels",
                self.frames.len(),
                self.labels.len()
            );
        }
        let nb = self.skeleton.num_bodies();
        for (f, frame) in self.frames.iter().enumerate() {
            if frame.len() != nb {
                bail!("frame {f} has {} bodies, expected {nb}", frame.len());
            }
            for (b, s) in frame.iter().enumerate() {
                let all = s
                    .position
                    .iter()
                    .chain(&s.rotation)
                    .chain(&s.linear_velocity)
                    .chain(&s.angular_velocity);
                if all.clone().any(|v| !v.is_finite()) {
                    bail!(
                        "frame {f} body {b} `{}` holds a non-finite value",
                        self.skeleton.names[b]
                    );
                }
                let norm: f32 = s.rotation.iter().map(|v| v * v).sum::<f32>().sqrt();
                if (norm - 1.0).abs() > 1e-3 {
                    bail!(
                        "frame {f} body {b} `{}`: rotation quaternion has norm {norm}, not 1",
                        self.skeleton.names[b]
                    );
                }
            }
        }
        for (k, (f, p)) in self.markers.iter().enumerate() {
            if *f >= self.frames.len() {
                bail!(
                    "marker {k} is on frame {f} of a {}-frame recording",
                    self.frames.len()
                );
            }
            if p.iter().any(|v| !v.is_finite()) {
                bail!("marker {k} holds a non-finite value");
            }
        }
        Ok(())
    }

    /// The recording as safetensors bytes (layout in the module documentation).
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        self.validate()?;
        let nf = self.frames.len();
        let nb = self.skeleton.num_bodies();
        let per_frame = |get: &dyn Fn(&BodyState) -> &[f32]| -> Vec<u8> {
            f32_bytes(
                self.frames
                    .iter()
                    .flatten()
                    .flat_map(|s| get(s).iter().copied()),
            )
        };
        let labels = self.distinct_labels();
        let label_index = self.labels.iter().map(|l| match l {
            Some(l) => labels.iter().position(|x| x == l).expect("distinct label") as i32,
            None => -1,
        });
        let parent = self
            .skeleton
            .parents
            .iter()
            .map(|p| p.map_or(-1, |p| p as i32));
        let tensors: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = vec![
            (
                "position",
                Dtype::F32,
                vec![nf, nb, 3],
                per_frame(&|s| &s.position),
            ),
            (
                "rotation",
                Dtype::F32,
                vec![nf, nb, 4],
                per_frame(&|s| &s.rotation),
            ),
            (
                "linear_velocity",
                Dtype::F32,
                vec![nf, nb, 3],
                per_frame(&|s| &s.linear_velocity),
            ),
            (
                "angular_velocity",
                Dtype::F32,
                vec![nf, nb, 3],
                per_frame(&|s| &s.angular_velocity),
            ),
            ("parent", Dtype::I32, vec![nb], i32_bytes(parent)),
            (
                "rest_offset",
                Dtype::F32,
                vec![nb, 3],
                f32_bytes(self.skeleton.rest_offsets.iter().flatten().copied()),
            ),
            (
                "end_site",
                Dtype::F32,
                vec![nb, 3],
                f32_bytes(
                    self.skeleton
                        .end_sites
                        .iter()
                        .flat_map(|e| e.unwrap_or([0.0; 3])),
                ),
            ),
            ("label", Dtype::I32, vec![nf], i32_bytes(label_index)),
            (
                "marker",
                Dtype::F32,
                vec![self.markers.len(), 3],
                f32_bytes(self.markers.iter().flat_map(|(_, p)| *p)),
            ),
            (
                "marker_frame",
                Dtype::I32,
                vec![self.markers.len()],
                i32_bytes(self.markers.iter().map(|(f, _)| *f as i32)),
            ),
        ];
        let views = tensors
            .iter()
            .map(|(name, dtype, shape, data)| {
                Ok((*name, TensorView::new(*dtype, shape.clone(), data)?))
            })
            .collect::<Result<Vec<_>, safetensors::SafeTensorError>>()?;
        let mut meta = HashMap::new();
        meta.insert("format".to_string(), RECORDING_FORMAT.to_string());
        meta.insert("version".to_string(), RECORDING_VERSION.to_string());
        meta.insert(
            "body_names".to_string(),
            serde_json::to_string(&self.skeleton.names)?,
        );
        meta.insert("labels".to_string(), serde_json::to_string(&labels)?);
        meta.insert("frame_time".to_string(), format!("{:?}", self.frame_time));
        Ok(safetensors::serialize(views, Some(meta))?)
    }

    /// Writes the recording to `path` (through a temporary file and a rename).
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let bytes = self
            .to_bytes()
            .with_context(|| format!("recording {}", path.display()))?;
        write_atomically(path, &bytes)?;
        Ok(())
    }

    /// Reads a recording file; errors name the file and the tensor or key at fault.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes =
            std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
        Self::from_bytes(&bytes).with_context(|| format!("recording {}", path.display()))
    }

    /// Parses and validates recording bytes.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| anyhow!("not a valid safetensors file: {e}"))?;
        let meta = header.metadata().clone().unwrap_or_default();
        let key = |k: &str| {
            meta.get(k)
                .ok_or_else(|| anyhow!("metadata: no `{k}` (not a recording file?)"))
        };
        let format = key("format")?;
        if format != RECORDING_FORMAT {
            bail!("metadata: format is {format:?}, expected {RECORDING_FORMAT:?}");
        }
        let version = key("version")?;
        if version != RECORDING_VERSION {
            bail!("metadata: version {version:?} is not supported (this code reads {RECORDING_VERSION:?})");
        }
        let names: Vec<String> = serde_json::from_str(key("body_names")?)
            .map_err(|e| anyhow!("metadata `body_names`: not a JSON list of strings: {e}"))?;
        let labels: Vec<String> = serde_json::from_str(key("labels")?)
            .map_err(|e| anyhow!("metadata `labels`: not a JSON list of strings: {e}"))?;
        let frame_time: f64 = key("frame_time")?
            .parse()
            .map_err(|e| anyhow!("metadata `frame_time`: not a number: {e}"))?;
        let st = SafeTensors::deserialize(bytes)
            .map_err(|e| anyhow!("not a valid safetensors file: {e}"))?;
        let nb = names.len();
        let tensor = |name: &str, dtype: Dtype| -> Result<(Vec<usize>, &[u8])> {
            let view = st
                .tensor(name)
                .map_err(|_| anyhow!("tensor `{name}`: missing"))?;
            if view.dtype() != dtype {
                bail!(
                    "tensor `{name}`: dtype {:?}, expected {dtype:?}",
                    view.dtype()
                );
            }
            Ok((view.shape().to_vec(), view.data()))
        };
        let expect_shape = |name: &str, shape: &[usize], want: &[usize], pattern: &str| {
            if shape != want {
                bail!("tensor `{name}`: shape {shape:?}, expected {pattern} = {want:?}");
            }
            Ok(())
        };
        let (pshape, pdata) = tensor("position", Dtype::F32)?;
        if pshape.len() != 3 || pshape[1] != nb || pshape[2] != 3 {
            bail!("tensor `position`: shape {pshape:?}, expected [frames, {nb} bodies, 3]");
        }
        let nf = pshape[0];
        let float = |name: &str, inner: usize| -> Result<Vec<f32>> {
            let (shape, data) = tensor(name, Dtype::F32)?;
            expect_shape(
                name,
                &shape,
                &[nf, nb, inner],
                &format!("[frames, bodies, {inner}]"),
            )?;
            Ok(read_f32(data))
        };
        let position = read_f32(pdata);
        let rotation = float("rotation", 4)?;
        let linvel = float("linear_velocity", 3)?;
        let angvel = float("angular_velocity", 3)?;
        let (shape, data) = tensor("parent", Dtype::I32)?;
        expect_shape("parent", &shape, &[nb], "[bodies]")?;
        let parents_raw = read_i32(data);
        let mut parents = Vec::with_capacity(nb);
        for (i, &p) in parents_raw.iter().enumerate() {
            parents.push(match p {
                -1 => None,
                p if p >= 0 && (p as usize) < nb => Some(p as usize),
                p => bail!("tensor `parent`: body {i} has parent {p}, not -1 or a body index"),
            });
        }
        let (shape, data) = tensor("rest_offset", Dtype::F32)?;
        expect_shape("rest_offset", &shape, &[nb, 3], "[bodies, 3]")?;
        let rest_offsets: Vec<[f32; 3]> = read_f32(data)
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        let (shape, data) = tensor("end_site", Dtype::F32)?;
        expect_shape("end_site", &shape, &[nb, 3], "[bodies, 3]")?;
        let end_raw = read_f32(data);
        let end_sites = (0..nb)
            .map(|i| {
                let leaf = !parents.contains(&Some(i));
                leaf.then(|| [end_raw[3 * i], end_raw[3 * i + 1], end_raw[3 * i + 2]])
            })
            .collect();
        let (shape, data) = tensor("label", Dtype::I32)?;
        expect_shape("label", &shape, &[nf], "[frames]")?;
        let mut frame_labels = Vec::with_capacity(nf);
        for (f, &l) in read_i32(data).iter().enumerate() {
            frame_labels.push(match l {
                -1 => None,
                l if l >= 0 && (l as usize) < labels.len() => Some(labels[l as usize].clone()),
                l => bail!(
                    "tensor `label`: frame {f} has label {l}, but metadata `labels` has {}",
                    labels.len()
                ),
            });
        }
        let (mshape, mdata) = tensor("marker", Dtype::F32)?;
        if mshape.len() != 2 || mshape[1] != 3 {
            bail!("tensor `marker`: shape {mshape:?}, expected [markers, 3]");
        }
        let nm = mshape[0];
        let (shape, data) = tensor("marker_frame", Dtype::I32)?;
        expect_shape("marker_frame", &shape, &[nm], "[markers]")?;
        let mpos = read_f32(mdata);
        let mut markers = Vec::with_capacity(nm);
        for (k, &f) in read_i32(data).iter().enumerate() {
            if f < 0 || f as usize >= nf {
                bail!(
                    "tensor `marker_frame`: marker {k} is on frame {f} of a {nf}-frame recording"
                );
            }
            markers.push((f as usize, [mpos[3 * k], mpos[3 * k + 1], mpos[3 * k + 2]]));
        }
        let frames = (0..nf)
            .map(|f| {
                (0..nb)
                    .map(|b| {
                        let i = f * nb + b;
                        BodyState {
                            position: [position[3 * i], position[3 * i + 1], position[3 * i + 2]],
                            rotation: [
                                rotation[4 * i],
                                rotation[4 * i + 1],
                                rotation[4 * i + 2],
                                rotation[4 * i + 3],
                            ],
                            linear_velocity: [linvel[3 * i], linvel[3 * i + 1], linvel[3 * i + 2]],
                            angular_velocity: [angvel[3 * i], angvel[3 * i + 1], angvel[3 * i + 2]],
                        }
                    })
                    .collect()
            })
            .collect();
        let rec = Recording {
            skeleton: Skeleton {
                names,
                parents,
                rest_offsets,
                end_sites,
            },
            frame_time,
            frames,
            labels: frame_labels,
            markers,
        };
        rec.validate()?;
        Ok(rec)
    }
}

fn f32_bytes(values: impl Iterator<Item = f32>) -> Vec<u8> {
    values.flat_map(f32::to_le_bytes).collect()
}

fn i32_bytes(values: impl Iterator<Item = i32>) -> Vec<u8> {
    values.flat_map(i32::to_le_bytes).collect()
}

fn read_f32(data: &[u8]) -> Vec<f32> {
    data.chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

fn read_i32(data: &[u8]) -> Vec<i32> {
    data.chunks_exact(4)
        .map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}
