//! The history buffer of past poses and the history tokens built from it (docs/FORMAT.md).

use glam::Quat;

use crate::config::BfmConfig;
use crate::error::{Error, Result};

use super::math::{
    body_rotation, check_bodies, check_len, inverse_heading_quat, try_normalize_xyzw, vec3,
    write_tan_norm, write_vec3,
};
use super::BodyState;

/// Values stored per body per frame: world position xyz, then the rotation x, y, z, w as given.
pub const HISTORY_VALUES_PER_BODY: usize = 7;

/// Which history tokens a character shows the model.
///
/// A reset fills the whole buffer with the reset pose, so right after it the "past" frames are
/// copies, not poses the character had. MaskedMimic hides them: its environments keep a validity
/// flag per stored frame (`valid_hist_buf`), cleared at a reset except for the current frame and
/// set for each new frame, and hide history token `i` while the frame it is read at (`1 +
/// stride * i` steps ago) is not valid. Task Tokens' environments show every history token
/// always. With the v1 layout quirk (see [`History::write_tokens`]) a token mixes several frames;
/// the rule looks at the frame its time offset names, as MaskedMimic does.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash)]
pub enum HistoryMasking {
    /// Every history token is visible (Task Tokens' environments; the default).
    #[default]
    ShowAll,
    /// A history token is hidden until the frame it is read at was pushed after the last reset
    /// (MaskedMimic).
    MaskInvalid,
}

/// A ring buffer of one character's past poses (one frame per control step), and the writer of
/// its history tokens.
///
/// Per control step `t` the caller first builds the observation of step `t`, including
/// [`History::write_tokens`] with the current pose, and only **then** pushes step `t`'s pose with
/// [`History::push`]; so the most recently pushed frame is "1 step ago" when tokens are written.
/// At an episode start, [`History::reset`] fills every frame with the initial pose.
///
/// All storage is allocated by the constructor; no call allocates afterwards.
#[derive(Clone, Debug, PartialEq)]
pub struct History {
    num_bodies: usize,
    frames: usize,
    stride: usize,
    tokens: usize,
    control_dt: f32,
    /// `frames x num_bodies x 7` values, frame slots in ring order.
    data: Vec<f32>,
    /// The slot the next [`History::push`] writes (the oldest frame).
    cursor: usize,
    /// Frames pushed since the last reset, at most `frames`: the frames up to this many steps
    /// ago are poses the character had.
    valid: usize,
}

impl History {
    /// A history for the model described by `config`: `config.history_frames` frames, tokens every
    /// `config.history_stride` frames, as many tokens as the `history` token group has (or
    /// `history_frames / history_stride` when the model has no history token).
    pub fn from_config(config: &BfmConfig) -> Result<Self> {
        let stride = config.history_stride;
        let tokens = match config.history_tokens() {
            0 if stride > 0 => config.history_frames / stride,
            t => t,
        };
        Self::new(
            config.skeleton.num_bodies(),
            config.history_frames,
            stride,
            tokens,
            config.control_dt,
        )
    }

    /// A history with explicit sizes: `frames` stored poses of `num_bodies` bodies, `tokens` tokens
    /// taking the frames `1 + stride * i` steps ago, time offsets in multiples of `control_dt`.
    ///
    /// Errors when a size is 0, when the oldest used frame (`1 + stride * (tokens - 1)` ago) is not
    /// stored, or when `control_dt` is not finite and positive. Frames start as the identity pose
    /// at the origin; call [`History::reset`] before use.
    pub fn new(
        num_bodies: usize,
        frames: usize,
        stride: usize,
        tokens: usize,
        control_dt: f32,
    ) -> Result<Self> {
        for (name, v) in [
            ("num_bodies", num_bodies),
            ("frames", frames),
            ("stride", stride),
            ("tokens", tokens),
        ] {
            if v == 0 {
                return Err(Error::argument(name, "must be at least 1, found 0"));
            }
        }
        let oldest = 1 + stride * (tokens - 1);
        if oldest > frames {
            return Err(Error::argument(
                "frames",
                format!(
                    "{tokens} tokens at stride {stride} need the frame {oldest} steps ago, \
                     but only {frames} frames are stored"
                ),
            ));
        }
        if !(control_dt.is_finite() && control_dt > 0.0) {
            return Err(Error::argument(
                "control_dt",
                format!("must be finite and positive, found {control_dt}"),
            ));
        }
        let len = frames
            .checked_mul(num_bodies)
            .and_then(|n| n.checked_mul(HISTORY_VALUES_PER_BODY))
            .unwrap_or(usize::MAX);
        let mut data = crate::memory::filled(len, 0.0, "history buffer")?;
        for body in data.chunks_exact_mut(HISTORY_VALUES_PER_BODY) {
            body[6] = 1.0;
        }
        Ok(History {
            num_bodies,
            frames,
            stride,
            tokens,
            control_dt,
            data,
            cursor: 0,
            valid: frames,
        })
    }

    /// Number of bodies per frame.
    pub fn num_bodies(&self) -> usize {
        self.num_bodies
    }

    /// Number of stored frames (v1: 120).
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Frames between consecutive tokens (v1: 8).
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// Number of history tokens (v1: 15).
    pub fn token_count(&self) -> usize {
        self.tokens
    }

    /// Values per token: `9 n + 1` (217 for 24 bodies).
    pub fn token_size(&self) -> usize {
        9 * self.num_bodies + 1
    }

    /// Values written by [`History::write_tokens`]: `token_count() * token_size()`.
    pub fn output_size(&self) -> usize {
        self.tokens * self.token_size()
    }

    /// Steps ago of the frame that token `i` uses: `1 + stride * i`.
    pub fn frame_age(&self, token: usize) -> usize {
        1 + self.stride * token
    }

    /// Values of one stored frame: `num_bodies * 7`.
    pub fn frame_size(&self) -> usize {
        self.num_bodies * HISTORY_VALUES_PER_BODY
    }

    /// Fills every frame with the pose `bodies` (positions and rotations; velocities are unused).
    /// Errors on a wrong body count or non-finite/unnormalisable values, leaving the buffer as it was.
    pub fn reset(&mut self, bodies: &[BodyState]) -> Result<()> {
        check_bodies("bodies", bodies, self.num_bodies, false)?;
        let fs = self.frame_size();
        Self::store(bodies, &mut self.data[..fs]);
        let (first, rest) = self.data.split_at_mut(fs);
        for frame in rest.chunks_exact_mut(fs) {
            frame.copy_from_slice(first);
        }
        self.cursor = 0;
        self.valid = 0;
        Ok(())
    }

    /// Adds `bodies` as the newest frame, overwriting the oldest. Errors as [`History::reset`].
    pub fn push(&mut self, bodies: &[BodyState]) -> Result<()> {
        check_bodies("bodies", bodies, self.num_bodies, false)?;
        let fs = self.frame_size();
        let start = self.cursor * fs;
        Self::store(bodies, &mut self.data[start..start + fs]);
        self.cursor = (self.cursor + 1) % self.frames;
        self.valid = (self.valid + 1).min(self.frames);
        Ok(())
    }

    /// Frames pushed since the last [`History::reset`], at most [`History::frames`] (a history
    /// that was never reset counts as full).
    pub fn valid_frames(&self) -> usize {
        self.valid
    }

    /// Writes one visibility flag per history token (1 visible, 0 hidden) under `masking`.
    pub fn write_visibility(&self, masking: HistoryMasking, out: &mut [u8]) -> Result<()> {
        check_len("out", out.len(), self.tokens)?;
        for (i, v) in out.iter_mut().enumerate() {
            *v = match masking {
                HistoryMasking::ShowAll => 1,
                HistoryMasking::MaskInvalid => (self.frame_age(i) <= self.valid) as u8,
            };
        }
        Ok(())
    }

    fn store(bodies: &[BodyState], frame: &mut [f32]) {
        for (b, slot) in bodies
            .iter()
            .zip(frame.chunks_exact_mut(HISTORY_VALUES_PER_BODY))
        {
            slot[..3].copy_from_slice(&b.position);
            slot[3..].copy_from_slice(&b.rotation);
        }
    }

    /// The stored frame `age` steps ago (1 = the most recently pushed), `num_bodies * 7` values.
    /// `age` must be in `1..=frames()`.
    pub fn frame(&self, age: usize) -> Result<&[f32]> {
        if age == 0 || age > self.frames {
            return Err(Error::argument(
                "age",
                format!("must be in 1..={}, found {age}", self.frames),
            ));
        }
        let slot = (self.cursor + self.frames - age) % self.frames;
        let fs = self.frame_size();
        Ok(&self.data[slot * fs..(slot + 1) * fs])
    }

    /// Writes the history tokens, `token_count()` rows of `token_size()` values, relative to the
    /// `current` pose (call before pushing the current pose, see [`History`]).
    ///
    /// For token `i`, the frame `1 + stride * i` steps ago gives the `n` body positions minus the
    /// current root position, rotated by the current inverse heading `H^-1` (3 n), and the `n`
    /// rotations `H^-1 * q` as tangent-normal 6-D (6 n).
    ///
    /// **MaskedMimic v1 layout quirk** (reproduced exactly for weight compatibility): all
    /// `count x 3n` positions (frame-major) are concatenated, then all `count x 6n` rotations, and
    /// those `count * 9n` values are reshaped into `count` rows of `9n`, so a row does not hold
    /// one time step. Row `i` is then followed by the time offset `(1 + stride * i) * control_dt`.
    pub fn write_tokens(&self, current: &[BodyState], out: &mut [f32]) -> Result<()> {
        check_bodies("current", current, self.num_bodies, false)?;
        check_len("out", out.len(), self.output_size())?;
        let n = self.num_bodies;
        let row = 9 * n;
        let row_out = row + 1;
        let root = &current[0];
        let root_pos = vec3(root.position);
        let h_inv: Quat = inverse_heading_quat(body_rotation(root));

        // The concatenated [positions; rotations] block is written in its own order (positions
        // frame by frame and body by body, likewise rotations), so two cursors walk it.
        let mut pos = BlockCursor::at(0, row, row_out);
        let mut rot = BlockCursor::at(self.tokens * 3 * n, row, row_out);
        // The frames a step reads lie apart in the ring (and the rings of many characters do not
        // stay in cache between steps): ask for all of them first so that the misses overlap.
        #[cfg(target_arch = "x86_64")]
        for i in 0..self.tokens {
            let slot = (self.cursor + self.frames - self.frame_age(i)) % self.frames;
            let frame = &self.data[slot * self.frame_size()..(slot + 1) * self.frame_size()];
            for line in frame.chunks(16) {
                // SAFETY: a prefetch of a valid address; it reads nothing and never faults.
                unsafe {
                    std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(
                        line.as_ptr().cast(),
                    )
                };
            }
        }
        let mut buf = [0.0f32; 6];
        for i in 0..self.tokens {
            let slot = (self.cursor + self.frames - self.frame_age(i)) % self.frames;
            let frame = &self.data[slot * self.frame_size()..(slot + 1) * self.frame_size()];
            for v in frame.chunks_exact(HISTORY_VALUES_PER_BODY) {
                let p = h_inv.mul_vec3(vec3([v[0], v[1], v[2]]) - root_pos);
                write_vec3(p, &mut buf);
                for value in &buf[..3] {
                    out[pos.next()] = *value;
                }
                let q = try_normalize_xyzw([v[3], v[4], v[5], v[6]]).unwrap_or(Quat::IDENTITY);
                write_tan_norm(h_inv * q, &mut buf);
                for value in &buf {
                    out[rot.next()] = *value;
                }
            }
            out[i * row_out + row] = self.frame_age(i) as f32 * self.control_dt;
        }
        Ok(())
    }

    /// The raw stored frames for saving a character: `frames() * num_bodies() * 7` values, frame
    /// slots in ring order (slot `cursor()` is the oldest frame), per body position xyz then
    /// rotation xyzw as pushed (normalised when tokens are written).
    pub fn raw_frames(&self) -> &[f32] {
        &self.data
    }

    /// The ring slot that the next [`History::push`] overwrites (the oldest frame).
    pub fn cursor(&self) -> usize {
        self.cursor
    }

    /// Restores a state saved from [`History::raw_frames`], [`History::cursor`] and
    /// [`History::valid_frames`] of a history with the same sizes, bit for bit. Checks the
    /// length, the cursor and valid-frame ranges, finiteness and normalisable rotations; on error
    /// the history is unchanged.
    pub fn load(&mut self, frames: &[f32], cursor: usize, valid: usize) -> Result<()> {
        check_len("frames", frames.len(), self.data.len())?;
        if valid > self.frames {
            return Err(Error::argument(
                "valid",
                format!(
                    "valid frames must be at most the frame count {}, found {valid}",
                    self.frames
                ),
            ));
        }
        if cursor >= self.frames {
            return Err(Error::argument(
                "cursor",
                format!(
                    "must be below the frame count {}, found {cursor}",
                    self.frames
                ),
            ));
        }
        for (i, v) in frames.chunks_exact(HISTORY_VALUES_PER_BODY).enumerate() {
            let (frame, body) = (i / self.num_bodies, i % self.num_bodies);
            if !v[..3].iter().all(|x| x.is_finite()) {
                return Err(Error::argument(
                    "frames",
                    format!("frame slot {frame}, body {body}: position is not finite"),
                ));
            }
            if try_normalize_xyzw([v[3], v[4], v[5], v[6]]).is_none() {
                return Err(Error::argument(
                    "frames",
                    format!(
                        "frame slot {frame}, body {body}: rotation is not a finite, \
                         normalisable quaternion"
                    ),
                ));
            }
        }
        self.data.copy_from_slice(frames);
        self.cursor = cursor;
        self.valid = valid;
        Ok(())
    }
}

/// Walks a flat block of `row` values per row, in order, through an output whose rows are
/// `row_out` apart: the place in the output of each next value.
struct BlockCursor {
    row: usize,
    col: usize,
    row_len: usize,
    row_out: usize,
}

impl BlockCursor {
    /// A cursor at flat index `f`.
    fn at(f: usize, row_len: usize, row_out: usize) -> Self {
        BlockCursor {
            row: f / row_len,
            col: f % row_len,
            row_len,
            row_out,
        }
    }

    /// The place of the current value; moves to the next.
    #[inline]
    fn next(&mut self) -> usize {
        let place = self.row * self.row_out + self.col;
        self.col += 1;
        if self.col == self.row_len {
            self.col = 0;
            self.row += 1;
        }
        place
    }
}
