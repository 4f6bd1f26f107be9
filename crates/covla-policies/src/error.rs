//! The error type of this crate.

/// Everything a policy can fail at.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// libtorch refused an operation (shape mismatch inside a kernel, out of memory, ...).
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// What failed.
        #[source]
        source: std::io::Error,
    },
    /// A JSON file does not parse or lacks fields.
    #[error("{path}: {message}")]
    Json {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// A parameter-set operation failed.
    #[error(transparent)]
    Params(#[from] covla_params::ParamError),
    /// A checkpoint does not fit the model; every problem is listed.
    #[error("checkpoint {source_name} does not fit the model:\n  {}", problems.join("\n  "))]
    Checkpoint {
        /// The file or folder.
        source_name: String,
        /// Unknown keys, missing keys and wrong shapes, one per line.
        problems: Vec<String>,
    },
    /// The configuration cannot work.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A tokenizer file does not load or a text does not encode.
    #[error("tokenizer {origin}: {message}")]
    Tokenizer {
        /// The file, or `in-memory`.
        origin: String,
        /// What failed.
        message: String,
    },
    /// A hub id cannot be resolved to files on disk.
    #[error("hub id `{repo_id}`: {message}")]
    Hub {
        /// The id, e.g. `lerobot/smolvla_base`.
        repo_id: String,
        /// What is missing and where it was looked for.
        message: String,
    },
    /// An input batch is missing a tensor or has a wrong shape.
    #[error("bad input: {0}")]
    Input(String),
}

impl PolicyError {
    pub(crate) fn io(path: &std::path::Path, source: std::io::Error) -> Self {
        Self::Io { path: path.display().to_string(), source }
    }
}

/// Shorthand for results of this crate.
pub type Result<T, E = PolicyError> = std::result::Result<T, E>;
