//! The differentiable model definition (candle): what the trainer backpropagates through and the
//! reference that the lean inference path is tested against.

pub mod bfm;
pub mod layers;
pub mod transformer;

pub use bfm::{gaussian_log_prob, Bfm, BfmContext, BfmInputs, BfmOutput, GroupInput, TaskEncoder};
