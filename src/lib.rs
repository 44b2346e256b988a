//! tasktokens: run a frozen behavior foundation model plus learned task encoders as a character
//! controller, and train new task encoders. This facade re-exports the runtime crate.
pub use tasktokens_runtime::*;
