use covla_params::ParamError;

/// Error raised by a local trainer (a policy, a convex objective); boxed so that any engine fits.
pub type TrainError = Box<dyn std::error::Error + Send + Sync>;

/// Everything a strategy can refuse or fail at.
#[derive(Debug, thiserror::Error)]
pub enum FedError {
    /// A parameter-set operation failed.
    #[error(transparent)]
    Params(#[from] ParamError),
    /// An upload was rejected; the server state is unchanged.
    #[error("upload from client {client} rejected: {reason}")]
    Rejected {
        /// Client index.
        client: usize,
        /// Why.
        reason: String,
    },
    /// The configuration cannot work.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// A message does not fit the strategy's state.
    #[error("protocol error: {0}")]
    Protocol(String),
    /// Local training failed.
    #[error("local training failed: {0}")]
    Train(#[source] TrainError),
    /// Something failed on one client (added by whoever runs the clients).
    #[error("client {client}: {source}")]
    AtClient {
        /// Client index.
        client: usize,
        /// What failed.
        #[source]
        source: Box<FedError>,
    },
    /// A linear-algebra routine failed (e.g. an SVD did not converge).
    #[error("linear algebra: {0}")]
    Linalg(String),
}
