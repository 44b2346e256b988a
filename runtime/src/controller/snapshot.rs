//! Saving and restoring one character's state (task, prompt, history, random stream) into a
//! caller's byte buffer, e.g. for rollback netcode or save games.
//!
//! Layout (little-endian), version 3: `b"TTCS"`, version `u32` (3), the BFM's content hash (64
//! hex characters), the task: name (`u8` length, bytes; 0 = no task) and, after a name, the
//! encoder's content hash (64 hex characters), then the 32-byte RNG seed, the RNG word position
//! (`u128`), the history cursor (`u32`) and frames (`f32` each), the history's valid frames
//! (`u32`) and masking (`u8`: 0 show all, 1 mask invalid), then the prompt: target count
//! (`u8`), per target `time_offset`, optional root heading, optional root velocity, body count
//! (`u8`), per body its index (`u16`) and optional position and rotation (each optional is a
//! `u8` flag then its `f32`s); finally an optional text embedding.
//!
//! Version 2 (still read) had no valid-frame count or masking: its history restores as full and
//! shown. Version 1 (still read) also had only the first 16 hex characters of the BFM hash and no
//! encoder hash: its task is found by name, and only when exactly one loaded task has that name.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{CharacterId, Controller, HistoryMasking, Prompt, PromptTarget, TaskId};
use crate::config::TokenKind;
use crate::error::{Error, Result};
use crate::observation::{History, JointTarget};

const MAGIC: &[u8; 4] = b"TTCS";
const VERSION: u32 = 3;
/// Hex characters of a content hash (SHA-256).
const HASH_LEN: usize = 64;
/// Hex characters of the BFM hash in a version-1 state.
const V1_HASH_PREFIX: usize = 16;
const MAX_TASK_NAME: usize = 255;

struct Writer<'a> {
    out: &'a mut [u8],
    pos: usize,
}

impl Writer<'_> {
    fn put(&mut self, bytes: &[u8]) -> Result<()> {
        let end = self.pos + bytes.len();
        if end > self.out.len() {
            return Err(Error::argument(
                "buffer",
                format!(
                    "too small for the character state ({} bytes needed so far, {} given)",
                    end,
                    self.out.len()
                ),
            ));
        }
        self.out[self.pos..end].copy_from_slice(bytes);
        self.pos = end;
        Ok(())
    }
    fn f32s(&mut self, v: &[f32]) -> Result<()> {
        v.iter().try_for_each(|x| self.put(&x.to_le_bytes()))
    }
    fn opt(&mut self, v: Option<&[f32]>) -> Result<()> {
        match v {
            Some(v) => {
                self.put(&[1])?;
                self.f32s(v)
            }
            None => self.put(&[0]),
        }
    }
}

struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8]> {
        let end = self.pos + n;
        if end > self.data.len() {
            return Err(Error::argument(
                "buffer",
                "the character state is truncated",
            ));
        }
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn f32(&mut self) -> Result<f32> {
        Ok(f32::from_le_bytes(
            self.take(4)?.try_into().expect("4 bytes"),
        ))
    }
    fn f32s<const N: usize>(&mut self) -> Result<[f32; N]> {
        let mut a = [0.0; N];
        for v in a.iter_mut() {
            *v = self.f32()?;
        }
        Ok(a)
    }
    fn opt<const N: usize>(&mut self) -> Result<Option<[f32; N]>> {
        match self.u8()? {
            0 => Ok(None),
            1 => Ok(Some(self.f32s::<N>()?)),
            f => Err(Error::argument(
                "buffer",
                format!("corrupt character state (flag {f})"),
            )),
        }
    }
}

impl Controller {
    /// The task of a version-1 state, which names it only: the one loaded task of that name.
    fn saved_task_by_name(&self, name: &str) -> Result<TaskId> {
        let mut found = self
            .tasks
            .iter()
            .enumerate()
            .filter(|(_, t)| t.task() == name);
        match (found.next(), found.next()) {
            (Some((i, _)), None) => Ok(TaskId(i)),
            (None, _) => Err(Error::argument(
                "buffer",
                format!("the saved task `{name}` is not loaded in this controller"),
            )),
            (Some(_), Some(_)) => Err(Error::argument(
                "buffer",
                format!(
                    "the saved task `{name}` is ambiguous: several loaded tasks have that name, \
                     and a version-1 state names its task only by name (save it again to get a \
                     version-2 state, which names the encoder)"
                ),
            )),
        }
    }

    /// The largest number of bytes [`Controller::save_character`] can write for this model.
    pub fn character_state_size(&self) -> usize {
        let c = &self.bfm.file.config;
        let frames = c.history_frames
            * c.skeleton.num_bodies()
            * crate::observation::history::HISTORY_VALUES_PER_BODY;
        let targets = c.token(TokenKind::TargetPose).map_or(0, |t| t.count);
        let bodies = c.skeleton.conditioning_bodies.len();
        let per_target = 4 + 5 + 9 + 1 + bodies * (2 + 13 + 17);
        let text = c.token(TokenKind::Text).map_or(0, |t| t.input_size);
        4 + 4
            + HASH_LEN
            + 1
            + MAX_TASK_NAME
            + HASH_LEN
            + 32
            + 16
            + 4
            + 4 * frames
            + 4
            + 1
            + 1
            + targets * per_target
            + 1
            + 4 * text
    }

    /// Writes the character's state into `buffer` and returns the number of bytes written.
    pub fn save_character(&self, id: CharacterId, buffer: &mut [u8]) -> Result<usize> {
        let ch = self.character(id)?;
        let mut w = Writer {
            out: buffer,
            pos: 0,
        };
        w.put(MAGIC)?;
        w.put(&VERSION.to_le_bytes())?;
        w.put(self.bfm.file.content_hash().as_bytes())?;
        match ch.task {
            Some(t) => {
                let task = &self.tasks[t.0];
                let name = task.task().as_bytes();
                // A name is at least one byte long (its length 0 means "no task"); names longer
                // than 255 bytes are cut, which the encoder hash makes harmless.
                let name = if name.is_empty() {
                    b"?"
                } else {
                    &name[..name.len().min(MAX_TASK_NAME)]
                };
                w.put(&[name.len() as u8])?;
                w.put(name)?;
                w.put(task.content_hash().as_bytes())?;
            }
            None => w.put(&[0])?,
        }
        w.put(&ch.rng.get_seed())?;
        w.put(&ch.rng.get_word_pos().to_le_bytes())?;
        w.put(&(ch.history.cursor() as u32).to_le_bytes())?;
        w.f32s(ch.history.raw_frames())?;
        w.put(&(ch.history.valid_frames() as u32).to_le_bytes())?;
        w.put(&[match ch.history_masking {
            HistoryMasking::ShowAll => 0,
            HistoryMasking::MaskInvalid => 1,
        }])?;
        w.put(&[ch.prompt.targets.len() as u8])?;
        for t in &ch.prompt.targets {
            w.f32s(&[t.time_offset])?;
            w.opt(t.root_heading.as_ref().map(std::slice::from_ref))?;
            w.opt(t.root_velocity.as_ref().map(|v| &v[..]))?;
            w.put(&[t.bodies.len() as u8])?;
            for b in &t.bodies {
                w.put(&(b.body as u16).to_le_bytes())?;
                w.opt(b.position.as_ref().map(|v| &v[..]))?;
                w.opt(b.rotation.as_ref().map(|v| &v[..]))?;
            }
        }
        w.opt(ch.prompt.text.as_deref())?;
        Ok(w.pos)
    }

    /// Restores a state written by [`Controller::save_character`] (of this BFM; its task's
    /// encoder, matched by content hash, must be loaded in this controller) into character
    /// `id`. The state is validated as the setters validate their arguments; nothing changes on
    /// error.
    pub fn restore_character(&mut self, id: CharacterId, state: &[u8]) -> Result<()> {
        self.character(id)?;
        let mut r = Reader {
            data: state,
            pos: 0,
        };
        if r.take(4)? != MAGIC {
            return Err(Error::argument("buffer", "not a saved character state"));
        }
        let version = u32::from_le_bytes(r.take(4)?.try_into().expect("4 bytes"));
        let hash_len = match version {
            1 => V1_HASH_PREFIX,
            2 | VERSION => HASH_LEN,
            v => {
                return Err(Error::argument(
                    "buffer",
                    format!("character state version {v} is not supported (1 to {VERSION} are)"),
                ))
            }
        };
        if r.take(hash_len)? != &self.bfm.file.content_hash().as_bytes()[..hash_len] {
            return Err(Error::argument(
                "buffer",
                "the character state was saved with another BFM",
            ));
        }
        let name_len = r.u8()? as usize;
        let task = if name_len == 0 {
            None
        } else {
            let name = String::from_utf8_lossy(r.take(name_len)?).into_owned();
            Some(if version == 1 {
                self.saved_task_by_name(&name)?
            } else {
                let hash = r.take(HASH_LEN)?;
                self.tasks
                    .iter()
                    .position(|t| t.content_hash().as_bytes() == hash)
                    .map(TaskId)
                    .ok_or_else(|| {
                        Error::argument(
                            "buffer",
                            format!(
                                "the saved task `{name}` (encoder {}) is not loaded in this \
                                 controller",
                                String::from_utf8_lossy(&hash[..V1_HASH_PREFIX])
                            ),
                        )
                    })?
            })
        };
        let seed: [u8; 32] = r.take(32)?.try_into().expect("32 bytes");
        let word_pos = u128::from_le_bytes(r.take(16)?.try_into().expect("16 bytes"));
        let cursor = u32::from_le_bytes(r.take(4)?.try_into().expect("4 bytes")) as usize;
        let mut history = History::from_config(&self.bfm.file.config)?;
        let frames: Vec<f32> = (0..history.raw_frames().len())
            .map(|_| r.f32())
            .collect::<Result<_>>()?;
        let (valid, masking) = if version >= 3 {
            let valid = u32::from_le_bytes(r.take(4)?.try_into().expect("4 bytes")) as usize;
            let masking = match r.u8()? {
                0 => HistoryMasking::ShowAll,
                1 => HistoryMasking::MaskInvalid,
                m => {
                    return Err(Error::argument(
                        "buffer",
                        format!("corrupt character state (history masking {m})"),
                    ))
                }
            };
            (valid, masking)
        } else {
            (history.frames(), HistoryMasking::ShowAll)
        };
        history.load(&frames, cursor, valid)?;
        let mut prompt = Prompt::default();
        for _ in 0..r.u8()? {
            let time_offset = r.f32()?;
            let root_heading = r.opt::<1>()?.map(|v| v[0]);
            let root_velocity = r.opt::<2>()?;
            let mut bodies = Vec::new();
            for _ in 0..r.u8()? {
                let body = u16::from_le_bytes(r.take(2)?.try_into().expect("2 bytes")) as usize;
                bodies.push(JointTarget {
                    body,
                    position: r.opt::<3>()?,
                    rotation: r.opt::<4>()?,
                });
            }
            prompt.targets.push(PromptTarget {
                time_offset,
                bodies,
                root_heading,
                root_velocity,
            });
        }
        prompt.text = match r.u8()? {
            0 => None,
            1 => {
                let n = self
                    .bfm
                    .file
                    .config
                    .token(TokenKind::Text)
                    .map_or(0, |t| t.input_size);
                Some((0..n).map(|_| r.f32()).collect::<Result<_>>()?)
            }
            f => {
                return Err(Error::argument(
                    "buffer",
                    format!("corrupt character state (flag {f})"),
                ))
            }
        };
        if r.pos != state.len() {
            return Err(Error::argument(
                "buffer",
                format!(
                    "{} bytes follow the end of the character state",
                    state.len() - r.pos
                ),
            ));
        }
        let mut rng = ChaCha8Rng::from_seed(seed);
        rng.set_word_pos(word_pos);
        // Validate the prompt as `set_prompt` would, then commit everything at once.
        self.set_prompt(id, prompt)?;
        let ch = self.character_mut(id)?;
        ch.task = task;
        ch.history = history;
        ch.history_masking = masking;
        ch.rng = rng;
        Ok(())
    }
}
