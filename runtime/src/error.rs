//! The runtime's error type: every failure names what was wrong.

/// Result alias of the runtime.
pub type Result<T> = std::result::Result<T, Error>;

/// Everything that can go wrong when loading or running a model.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The underlying error.
        source: std::io::Error,
    },
    /// The bytes are not a valid safetensors file (truncated, corrupt header).
    #[error("not a valid safetensors file: {0}")]
    Safetensors(String),
    /// The file's metadata is missing, of another format or version, or not parseable.
    #[error("metadata: {0}")]
    Metadata(String),
    /// A configuration is internally inconsistent.
    #[error("configuration: {0}")]
    Config(String),
    /// A tensor is missing, has the wrong dtype or shape, or holds NaN/Inf.
    #[error("tensor `{name}`: {problem}")]
    Tensor {
        /// The tensor's name in the file.
        name: String,
        /// What is wrong with it.
        problem: String,
    },
    /// A task encoder does not fit the BFM it is used with.
    #[error("task encoder `{task}`: {problem}")]
    Incompatible {
        /// The encoder's task name.
        task: String,
        /// What does not fit.
        problem: String,
    },
    /// An argument of a runtime call is invalid (wrong length, unknown id, non-finite value).
    #[error("invalid argument `{name}`: {problem}")]
    Argument {
        /// The argument.
        name: String,
        /// What is wrong with it.
        problem: String,
    },
    /// An error inside candle.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
}

impl Error {
    /// A configuration error.
    pub fn config(msg: impl Into<String>) -> Self {
        Error::Config(msg.into())
    }
    /// A metadata error.
    pub fn metadata(msg: impl Into<String>) -> Self {
        Error::Metadata(msg.into())
    }
    /// An error about the tensor `name`.
    pub fn tensor(name: impl Into<String>, problem: impl Into<String>) -> Self {
        Error::Tensor {
            name: name.into(),
            problem: problem.into(),
        }
    }
    /// An error about the argument `name`.
    pub fn argument(name: impl Into<String>, problem: impl Into<String>) -> Self {
        Error::Argument {
            name: name.into(),
            problem: problem.into(),
        }
    }
}
