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
    /// The model produced a NaN or an infinity (its inputs or a restored state drive it out of
    /// range); nothing was written.
    #[error("the model produced a non-finite {what}")]
    NonFiniteOutput {
        /// Which output, e.g. `action (degree of freedom 3)`.
        what: String,
    },
    /// Memory for a buffer could not be reserved (sizes come from the model file and the
    /// caller's character count).
    #[error("out of memory: {what} needs {bytes} bytes")]
    OutOfMemory {
        /// The buffer.
        what: String,
        /// Its size (`usize::MAX` when the size itself overflows).
        bytes: usize,
    },
    /// A character had no input for a [`crate::controller::Controller::step_fed`].
    #[error("no input was given for this step (set_input)")]
    MissingInput,
    /// A step failed because of one character's input or state.
    #[error("character {character}: {source}")]
    Character {
        /// The character's id.
        character: usize,
        /// What was wrong.
        #[source]
        source: Box<Error>,
    },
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
    /// This error, attributed to the character `character` (an error that already names a
    /// character keeps it).
    pub fn in_character(self, character: usize) -> Self {
        match self {
            e @ Error::Character { .. } => e,
            e => Error::Character {
                character,
                source: Box::new(e),
            },
        }
    }
    /// The character a step error is attributed to, if any.
    pub fn character(&self) -> Option<usize> {
        match self {
            Error::Character { character, .. } => Some(*character),
            _ => None,
        }
    }
    /// The error without its character attribution.
    pub fn cause(&self) -> &Error {
        match self {
            Error::Character { source, .. } => source.cause(),
            e => e,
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
