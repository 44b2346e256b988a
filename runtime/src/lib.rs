//! The tasktokens runtime: load a frozen MaskedMimic-family behavior foundation model (BFM) and
//! Task Tokens encoders from self-describing safetensors files, build observations and tokens from
//! body states, and produce actions for many characters.
//!
//! - [`config`]: the model's self-description (skeleton, token kinds, sizes).
//! - [`observation`]: self observation, history, target-pose and task-encoder inputs, shared by
//!   the trainer and the C ABI.
#![warn(missing_docs)]

pub mod config;
pub mod controller;
pub mod engine;
pub mod error;
pub mod format;
mod memory;
pub mod observation;

pub use config::{BfmConfig, Skeleton, TaskEncoderConfig, TokenKind, TokenSpec};
pub use error::{Error, Result};
pub use format::{BfmFile, TaskEncoderFile};
