//! covla's network transport: the federation service and the policy-serving service, over
//! gRPC (tonic + prost) with TLS by rustls.
//!
//! # Services
//!
//! **`covla.federation.v1.Federation`** (`proto/federation.proto`) carries a federated run.
//! Sites sit behind firewalls, so every call is made by the client; the server never dials out.
//! Payloads are opaque bytes (safetensors written by other crates): this crate moves, limits
//! and checks them but never parses them.
//!
//! | call | what |
//! |---|---|
//! | `Join(JoinRequest)` → `JoinReply` | registers the caller; `protocol_version` must equal [`PROTOCOL_VERSION`], `layout_digest` must equal the run's when the hub has one; at most [`HubConfig::max_joins_per_minute`] per client (RESOURCE_EXHAUSTED past it) |
//! | `Heartbeat` → `HeartbeatReply{server_round}` | keeps the client *connected*; sent every `heartbeat_interval_ms` by a background task |
//! | `NextTask(TaskRequest{after_round})` → `stream TaskChunk` | long poll for a task of a later round (or STOP) |
//! | `Upload(stream UploadChunk)` → `UploadReply{accepted, reason}` | the answer to a task |
//!
//! The client's identity is always the one its **credential** maps to, never a field of a
//! request.
//!
//! ## A round
//!
//! 1. The coordinator waits for clients ([`Hub::wait_for_clients`]), then
//!    [`Hub::dispatch`]es round `r`: one [`Task`] (kind, steps, deadline, payload, the
//!    client's slot, and `base_round`: the round whose state the server holds from that
//!    client) per chosen client. Rounds strictly increase. Tasks whose payloads are one
//!    buffer (the same broadcast for everyone) are compressed and held once
//!    ([`Hub::held_task_bytes`]), and only the clients given a task are woken.
//! 2. Each client's pending `NextTask(after_round = r - 1)` returns: a `TaskHeader` chunk
//!    (`round, steps, deadline_unix_ms, payload_bytes, compression, kind, slot, base_round,
//!    secagg`), then the payload in
//!    chunks of [`HubConfig::chunk_bytes`] (1 MiB by default, [`MAX_CHUNK_BYTES`] at most). A
//!    long poll that finds nothing within [`HubConfig::long_poll`] ends with an empty stream
//!    and the client asks again, so idle middleboxes never see a call open for long.
//! 3. The client trains and `Upload`s: an `UploadHeader` chunk (`round, payload_bytes,
//!    compression, metrics`), then data chunks.
//! 4. [`Hub::collect`] returns as soon as every dispatched client has uploaded, or at the
//!    deadline with what arrived (an error below `min_uploads`); the round is then closed.
//! 5. [`Hub::stop`] ends the run: every client's `NextTask` returns STOP.
//!
//! Secure aggregation adds three task kinds (`SECAGG_KEYS`, `SECAGG_SHARES`,
//! `SECAGG_UNMASK`), each a hub round of its own, and `TaskHeader.secagg`: the client's own
//! message of the phase (at most [`MAX_SECAGG_BYTES`]), also on the TRAIN task between them,
//! whose upload is then the masked input. This crate moves those bytes like the payload and
//! never reads them (covla-secagg does).
//!
//! ## Limits the server enforces on an upload
//!
//! Checked on the header, before any payload is read: the declared size is at most
//! [`HubConfig::max_payload_bytes`]; the round is the one this client was given; the client
//! has not uploaded (or started uploading) for it; the deadline has not passed; metrics are
//! finite. While reading: more bytes than declared ends the upload at once (nothing past the
//! declared size is buffered); fewer is refused at the end. zstd payloads are decoded with a
//! cap of `max_payload_bytes` on the output (a decompression bomb stops at the cap + 1 byte);
//! undecodable ones are refused. Refusals are logged (`tracing`, with client id and reason)
//! and returned as `UploadReply{accepted: false, reason}`; they never touch other state. The
//! client checks the same sizes on tasks against [`ClientOptions::max_payload_bytes`].
//!
//! A client not heard from (any call) within [`HubConfig::heartbeat_timeout`] is reported
//! `connected: false` by [`Hub::clients`] and does not count for `wait_for_clients`; `collect`
//! never waits for anyone past its deadline.
//!
//! **`covla.policy.v1.Policy`** (`proto/policy.proto`) serves a policy to a simulator (LIBERO
//! in Python) or a robot loop: `GetInfo` (image keys with HWC shapes, state and action sizes,
//! chunk size, actions to execute), `Reset{session, seed}`, `Infer{session, images (u8 HWC),
//! state, instruction}` → `ActionChunk{actions (row-major), steps, action_dim, latency_ms}`.
//! The server validates every request against the description (each expected image exactly
//! once, with its shape, and `h*w*c` bytes; `state_dim` finite values) and answers
//! `InvalidArgument` with what is wrong; the transport refuses messages over the configured
//! size. The model sits behind [`ActionProvider`], which does its own normalisation.
//!
//! ### Why not LeRobot's async-inference protocol
//!
//! LeRobot's `PolicyServer` (`lerobot/async_inference/policy_server.py`, service
//! `AsyncInference` in `lerobot/transport/services.proto`) carries observations and actions
//! as `bytes` that are Python pickles: `SendObservations` calls `pickle.loads` on what the
//! robot sent and `GetActions` returns `pickle.dumps` of the action chunk, on an insecure
//! port. Unpickling runs arbitrary code chosen by the sender, and a pickle of torch tensors
//! cannot be parsed safely (or at all, without a Python interpreter) from Rust. covla's
//! protocol uses plain typed messages instead; a Python caller needs only the generated
//! `policy_pb2` stubs.
//!
//! # Security
//!
//! Both servers use TLS (rustls, ring) unless [`ServerSecurity::PlaintextLoopbackOnly`] is
//! asked for, which is refused unless the bind address is loopback; clients likewise accept
//! `http://` URLs for loopback hosts only. Every call carries `authorization: Bearer <token>`;
//! the [`auth::AuthLayer`] maps it to a client id through a [`TokenRegistry`] that holds only
//! SHA-256 hashes of tokens, compared in constant time over all entries. A missing or unknown
//! token is `Unauthenticated` and logged.
//!
//! ## Credential files (TOML)
//!
//! A client's file (secret: it holds the token):
//!
//! ```toml
//! client_id = "site-a"
//! token = "9f2c…"                      # 64 hex digits: 32 random bytes
//! server_url = "https://fed.example.org:7443"
//! ca_cert = "ca.pem"                   # PEM of the CA that signed the server certificate
//! ```
//!
//! The server's registry (no secrets; `token_sha256` is the hex SHA-256 of the token string):
//!
//! ```toml
//! [[clients]]
//! id = "site-a"
//! token_sha256 = "5e88…"
//! ```
//!
//! [`issue_credential`] makes both halves from the OS CSPRNG. System trust roots are not used:
//! a federation runs its own CA, so `https://` needs `ca_cert`.
//!
//! # Code generation
//!
//! The Rust for the protos is committed in `src/gen/` (with `PROTO_SHA256`, the digest of the
//! protos it came from), so builds need neither `protoc` nor a build script. After editing a
//! proto: `cargo run -p covla-net --example codegen --features codegen` (protox, a pure-Rust
//! protobuf compiler, plus tonic-prost-build). `cargo test -p covla-net` fails when the protos
//! no longer match `PROTO_SHA256`; `cargo test -p covla-net --features codegen` also
//! regenerates into a temporary directory and compares the code byte for byte. The full check
//! sits behind the feature because protox and prost-build add a heavy build to every test run.
//!
//! # Sync and async
//!
//! The servers and [`Hub`] are async (tokio). The training code is synchronous, so
//! [`BlockingFedClient`] and [`BlockingFederationServer`] own a small tokio runtime and
//! expose blocking methods; the runtime's worker keeps heartbeats and the server going while
//! the caller's thread computes.

pub mod auth;
pub mod bench;
mod blocking;
pub mod buffer;
#[cfg(feature = "codegen")]
pub mod codegen;
mod compress;
mod error;
pub mod fdlimit;
mod fed_client;
mod fed_server;
mod hub;
mod policy;
mod transport;

/// Generated protobuf messages and tonic clients and servers.
pub mod proto {
    /// `covla.federation.v1`.
    #[allow(missing_docs, clippy::all, clippy::pedantic, rust_2018_idioms)]
    pub mod federation {
        include!("gen/covla.federation.v1.rs");
    }
    /// `covla.policy.v1`.
    #[allow(missing_docs, clippy::all, clippy::pedantic, rust_2018_idioms)]
    pub mod policy {
        include!("gen/covla.policy.v1.rs");
    }
}

pub use auth::{ClientCredential, RegistryEntry, RegistryFile, TokenRegistry, issue_credential};
pub use blocking::BlockingFederationServer;
pub use compress::{Compression, compress, decompress};
pub use error::NetError;
pub use fed_client::{
    Assignment, BlockingFedClient, ClientOptions, FedClient, JoinInfo, upload_chunks,
};
pub use fed_server::serve_federation;
pub use hub::{ClientStatus, Hub, HubConfig, MAX_SECAGG_BYTES, Received, Task, TaskKind};
pub use policy::{
    ActionProvider, Actions, CameraImage, DEFAULT_POLICY_MESSAGE_BYTES, ImageSpec,
    MAX_INSTRUCTION_BYTES, MAX_QUEUED_INFERS, Observation, PolicyClient, PolicyDescription,
    ProviderError, serve_policy, session_owner, validate,
};
pub use transport::{
    ConnectionGate, ConnectionLimits, RunningServer, ServerOptions, ServerSecurity,
    is_loopback_host,
};

/// Version of the federation protocol; Join refuses clients speaking another.
pub const PROTOCOL_VERSION: u32 = 3;

/// Default payload chunk size on both streams.
pub const DEFAULT_CHUNK_BYTES: usize = 1 << 20;

/// Largest payload chunk either side sends.
pub const MAX_CHUNK_BYTES: usize = 4 << 20;

/// Message size limit of the federation service: a chunk plus room for a header's metrics.
pub(crate) const MESSAGE_LIMIT: usize = MAX_CHUNK_BYTES + (1 << 20);

#[cfg(test)]
mod tests {
    #[test]
    fn committed_code_matches_the_protos() {
        // Editing a proto without regenerating src/gen/ fails here (see the crate docs).
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let names = ["federation.proto", "policy.proto"];
        let mut hasher = <sha2::Sha256 as sha2::Digest>::new();
        for name in names {
            let text = std::fs::read(dir.join("proto").join(name)).unwrap();
            sha2::Digest::update(&mut hasher, name.as_bytes());
            sha2::Digest::update(&mut hasher, (text.len() as u64).to_le_bytes());
            sha2::Digest::update(&mut hasher, &text);
        }
        let digest = crate::auth::hex_encode(&sha2::Digest::finalize(hasher));
        let committed = std::fs::read_to_string(dir.join("src/gen/PROTO_SHA256")).unwrap();
        assert_eq!(
            committed.trim(),
            digest,
            "proto/ changed: run `cargo run -p covla-net --example codegen --features codegen`"
        );
    }
}
