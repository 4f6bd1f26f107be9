//! The crate's error type.

use std::path::PathBuf;

/// Everything that can go wrong in covla-net.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file concerned.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A TOML file did not parse or serialise.
    #[error("{path}: {message}")]
    Toml {
        /// The file concerned.
        path: PathBuf,
        /// The parser's message.
        message: String,
    },
    /// A registry entry is invalid.
    #[error("registry entry for client {client:?}: {reason}")]
    Registry {
        /// The entry's client id.
        client: String,
        /// What is wrong.
        reason: String,
    },
    /// A credential is unusable.
    #[error("credential: {0}")]
    Credential(String),
    /// Plain text was asked for on an address other than loopback.
    #[error("refusing plain text on {addr}: unencrypted transport is allowed on loopback only")]
    PlaintextNotLoopback {
        /// The address (bind address or URL host).
        addr: String,
    },
    /// A server URL is malformed or has an unsupported scheme.
    #[error("server url {url:?}: {reason}")]
    BadUrl {
        /// The URL.
        url: String,
        /// What is wrong.
        reason: String,
    },
    /// Binding, TLS setup or connecting failed.
    #[error("transport ({context}): {source}")]
    Transport {
        /// What was being done.
        context: String,
        /// The underlying error.
        source: tonic::transport::Error,
    },
    /// Binding the listening socket failed.
    #[error("binding {addr}: {source}")]
    Bind {
        /// The address.
        addr: std::net::SocketAddr,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A call failed with a gRPC status.
    #[error("{call}: {status}")]
    Rpc {
        /// The RPC that failed.
        call: &'static str,
        /// The status (boxed: tonic's status is large).
        status: Box<tonic::Status>,
    },
    /// The server refused an upload; the reason is the server's.
    #[error("upload for round {round} refused: {reason}")]
    Rejected {
        /// The round of the upload.
        round: u64,
        /// The server's reason.
        reason: String,
    },
    /// The peer broke the protocol (bad chunk order, sizes, headers).
    #[error("protocol violation: {0}")]
    Protocol(String),
    /// A payload exceeds a size limit.
    #[error("payload of {bytes} bytes exceeds the limit of {limit} bytes")]
    TooLarge {
        /// The size seen or declared.
        bytes: u64,
        /// The limit.
        limit: u64,
    },
    /// A compressed payload did not decode.
    #[error("payload does not decompress: {0}")]
    Decompress(String),
    /// The coordinator asked for something inconsistent (unknown client, stale round, ...).
    #[error("{0}")]
    Coordinator(String),
    /// Too few clients joined before the timeout.
    #[error("only {have} of {need} clients connected within the timeout")]
    NotEnoughClients {
        /// Connected clients.
        have: usize,
        /// Clients wanted.
        need: usize,
    },
    /// Too few uploads arrived before the deadline.
    #[error("round {round}: {got} uploads arrived before the deadline, {need} needed")]
    TooFewUploads {
        /// The round.
        round: u64,
        /// Uploads received.
        got: usize,
        /// Uploads required.
        need: usize,
    },
    /// The client was not joined when it needed to be.
    #[error("client has not joined")]
    NotJoined,
    /// A tokio runtime for the blocking wrappers could not start.
    #[error("starting the tokio runtime: {0}")]
    Runtime(std::io::Error),
}

impl NetError {
    pub(crate) fn rpc(call: &'static str, status: tonic::Status) -> Self {
        Self::Rpc { call, status: Box::new(status) }
    }

    /// The gRPC status code, when the error is a failed call.
    pub fn code(&self) -> Option<tonic::Code> {
        match self {
            Self::Rpc { status, .. } => Some(status.code()),
            _ => None,
        }
    }
}
