//! The runtime's error type.

use std::path::Path;

/// What can go wrong while running an experiment.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// A configuration value is missing, out of range or inconsistent.
    #[error("config: {0}")]
    Config(String),
    /// A file or folder could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// A checkpoint is missing, corrupt or belongs to another run.
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    /// From the strategies.
    #[error(transparent)]
    Fed(#[from] covla_fed::FedError),
    /// From parameter sets.
    #[error(transparent)]
    Params(#[from] covla_params::ParamError),
    /// From the policy.
    #[error(transparent)]
    Policy(#[from] covla_policies::PolicyError),
    /// From the tensor engine.
    #[error("engine: {0}")]
    Engine(#[from] tch::TchError),
    /// From the dataset layer.
    #[error(transparent)]
    Data(#[from] covla_data::DataError),
    /// From the benchmark.
    #[error(transparent)]
    Tabletop(#[from] covla_tabletop::TabletopError),
    /// A message broke the protocol (bad bytes, wrong round, unknown client).
    #[error("protocol: {0}")]
    Protocol(String),
    /// Local training failed.
    #[error("training: {0}")]
    Train(String),
    /// From reports and plots.
    #[error("report: {0}")]
    Report(String),
}

impl RuntimeError {
    /// An I/O error at `path`.
    pub fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io { path: path.display().to_string(), source }
    }
}

/// Result with [`RuntimeError`].
pub type Result<T, E = RuntimeError> = std::result::Result<T, E>;
