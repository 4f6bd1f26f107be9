//! Errors of the tabletop environment, its suites and the evaluator.

use std::path::PathBuf;

use crate::policy::PolicyError;

/// Everything that can go wrong in `covla-tabletop`.
#[derive(Debug, thiserror::Error)]
pub enum TabletopError {
    /// Camera resolution outside the supported range.
    #[error("resolution {got} is outside the supported range {min}..={max}")]
    Resolution {
        /// Requested side length in pixels.
        got: usize,
        /// Smallest supported side length.
        min: usize,
        /// Largest supported side length.
        max: usize,
    },
    /// An embodiment setting out of range.
    #[error("invalid embodiment: {0}")]
    Embodiment(String),
    /// Wrist camera field of view is not a positive finite number.
    #[error("wrist camera half-extent {0} must be finite and in (0, 1]")]
    WristExtent(f32),
    /// An action contained NaN or infinity.
    #[error("action {0:?} contains a non-finite value")]
    NonFiniteAction([f32; crate::ACTION_DIM]),
    /// An action slice had the wrong length.
    #[error("action has {got} values, expected {expected}")]
    ActionDim {
        /// Length received.
        got: usize,
        /// Length expected ([`crate::ACTION_DIM`]).
        expected: usize,
    },
    /// `step` was called after the episode ended; call `reset` first.
    #[error("episode is over (success or step limit reached); call reset")]
    EpisodeOver,
    /// Suite name not recognised.
    #[error("unknown suite {0:?}; expected one of spatial, object, goal, long")]
    UnknownSuite(String),
    /// Task index outside the suite.
    #[error("suite {suite} has no task {index} (it has {len})")]
    UnknownTask {
        /// Suite name.
        suite: String,
        /// Requested index.
        index: usize,
        /// Number of tasks in the suite.
        len: usize,
    },
    /// No built-in policy has this name.
    #[error("unknown built-in policy {0:?}; expected expert or random")]
    UnknownPolicy(String),
    /// An evaluation setting is invalid.
    #[error("invalid evaluation config: {0}")]
    EvalConfig(String),
    /// The policy returned an empty action chunk.
    #[error("policy {policy} returned an empty action chunk")]
    EmptyChunk {
        /// Policy name.
        policy: String,
    },
    /// The policy returned a batch of the wrong size.
    #[error("policy {policy} returned {got} chunks for a batch of {expected}")]
    BatchSize {
        /// Policy name.
        policy: String,
        /// Chunks received.
        got: usize,
        /// Batch size sent.
        expected: usize,
    },
    /// The policy itself failed.
    #[error("policy failed: {0}")]
    Policy(#[from] PolicyError),
    /// Image encoding parameters are invalid (empty frame list, size mismatch, too large).
    #[error("cannot encode image: {0}")]
    Encode(String),
    /// Reading or writing a LeRobot dataset failed.
    #[error("dataset: {0}")]
    Dataset(#[from] covla_data::DataError),
    /// The expert kept failing a task while recording demonstrations.
    #[error(
        "the expert failed task {task_id} too often: {kept} successful episodes after {attempts} attempts"
    )]
    ExpertFailed {
        /// Task id.
        task_id: String,
        /// Successful episodes so far.
        kept: usize,
        /// Episodes tried.
        attempts: usize,
    },
    /// Writing a file failed.
    #[error("cannot write {path}: {source}")]
    Io {
        /// File being written.
        path: PathBuf,
        /// Underlying error.
        source: std::io::Error,
    },
}
