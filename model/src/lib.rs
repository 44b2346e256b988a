//! The differentiable model of the tasktokens workspace (candle): what the trainer
//! backpropagates through and the reference the runtime's lean engine is tested against, and
//! the converter of ProtoMotions MaskedMimic v1 checkpoints into the runtime's files.
//!
//! The runtime (`tasktokens-runtime`, and the C library over it) does not depend on this crate:
//! a game never compiles candle.
#![warn(missing_docs)]

pub mod bfm;
pub mod convert;
pub mod error;
pub mod layers;
pub mod transformer;

pub use bfm::{gaussian_log_prob, Bfm, BfmContext, BfmInputs, BfmOutput, GroupInput, TaskEncoder};
pub use error::{Error, Result};
