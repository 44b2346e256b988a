//! The model crate's error: the runtime's (files, configurations, arguments) or candle's.

/// Result alias of the model crate.
pub type Result<T> = std::result::Result<T, Error>;

/// What can go wrong building or running the candle model, or converting a checkpoint.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file, configuration, tensor or argument error, as the runtime reports it.
    #[error(transparent)]
    Runtime(#[from] tasktokens_runtime::Error),
    /// An error inside candle.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
}

impl Error {
    /// An error about the argument `name`.
    pub fn argument(name: impl Into<String>, problem: impl Into<String>) -> Self {
        tasktokens_runtime::Error::argument(name, problem).into()
    }
    /// An error about the tensor `name`.
    pub fn tensor(name: impl Into<String>, problem: impl Into<String>) -> Self {
        tasktokens_runtime::Error::tensor(name, problem).into()
    }
    /// A metadata error.
    pub fn metadata(msg: impl Into<String>) -> Self {
        tasktokens_runtime::Error::metadata(msg).into()
    }
    /// A configuration error.
    pub fn config(msg: impl Into<String>) -> Self {
        tasktokens_runtime::Error::config(msg).into()
    }
}
