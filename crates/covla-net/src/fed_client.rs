//! The client side of the federation service: async [`FedClient`] and sync [`BlockingFedClient`].

use std::collections::BTreeMap;
use std::time::{Duration, UNIX_EPOCH};

use tonic::Request;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

use crate::auth::{BearerToken, ClientCredential};
use crate::compress::{Compression, compress, decompress};
use crate::hub::MAX_SECAGG_BYTES;
use crate::hub::{Task, TaskKind};
use crate::proto::federation as pb;
use crate::proto::federation::federation_client::FederationClient;
use crate::transport::{ClientTls, connect};
use crate::{MAX_CHUNK_BYTES, MESSAGE_LIMIT, NetError, PROTOCOL_VERSION};

type Rpc = FederationClient<InterceptedService<Channel, BearerToken>>;

/// Client-side limits and choices.
#[derive(Clone, Debug)]
pub struct ClientOptions {
    /// Largest task payload accepted, on the wire and decompressed.
    pub max_payload_bytes: u64,
    /// How uploads are sent.
    pub upload_compression: Compression,
    /// Size of each upload chunk.
    pub chunk_bytes: usize,
    /// Reported at Join, for the server's logs.
    pub client_software: String,
}

impl Default for ClientOptions {
    fn default() -> Self {
        Self {
            max_payload_bytes: 2 << 30,
            upload_compression: Compression::None,
            chunk_bytes: crate::DEFAULT_CHUNK_BYTES,
            client_software: format!("covla-net {}", env!("CARGO_PKG_VERSION")),
        }
    }
}

/// What the server answered to Join.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct JoinInfo {
    /// The id the server bound to this client's credential.
    pub client_id: String,
    /// The run's identifier.
    pub run_id: String,
    /// How often the background task heartbeats.
    pub heartbeat_interval: Duration,
}

/// What NextTask produced.
#[derive(Clone, Debug, PartialEq)]
pub enum Assignment {
    /// Work for a round.
    Task {
        /// The round to answer with `upload`.
        round: u64,
        /// The work.
        task: Task,
    },
    /// The run is over.
    Stop,
}

/// An async federation client; the heartbeat runs on the tokio runtime that called `join`.
#[derive(Debug)]
pub struct FedClient {
    rpc: Rpc,
    options: ClientOptions,
    heartbeat: Option<tokio::task::JoinHandle<()>>,
}

impl Drop for FedClient {
    fn drop(&mut self) {
        if let Some(h) = self.heartbeat.take() {
            h.abort();
        }
    }
}

impl FedClient {
    /// Connects to the credential's server over TLS (or loopback plain text for `http://`).
    pub async fn connect(
        credential: &ClientCredential,
        options: ClientOptions,
    ) -> Result<Self, NetError> {
        let tls = ClientTls::of(credential)?;
        let channel = connect(&credential.server_url, &tls).await?;
        let rpc = FederationClient::with_interceptor(channel, BearerToken::new(&credential.token)?)
            .max_decoding_message_size(MESSAGE_LIMIT)
            .max_encoding_message_size(MESSAGE_LIMIT);
        Ok(Self { rpc, options, heartbeat: None })
    }

    /// Joins the run and starts the background heartbeat.
    pub async fn join(
        &mut self,
        num_samples: u64,
        layout_digest: &str,
    ) -> Result<JoinInfo, NetError> {
        let req = pb::JoinRequest {
            protocol_version: PROTOCOL_VERSION,
            num_samples,
            layout_digest: layout_digest.to_owned(),
            client_software: self.options.client_software.clone(),
        };
        let reply = self.rpc.join(Request::new(req)).await.map_err(|s| NetError::rpc("Join", s))?;
        let reply = reply.into_inner();
        // A zero interval would spin; one second is the floor.
        let interval = Duration::from_millis(reply.heartbeat_interval_ms.max(1000));
        if let Some(h) = self.heartbeat.take() {
            h.abort();
        }
        let mut rpc = self.rpc.clone();
        self.heartbeat = Some(tokio::spawn(async move {
            let mut ticker = tokio::time::interval(interval);
            ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            loop {
                ticker.tick().await;
                if let Err(status) = rpc.heartbeat(pb::HeartbeatRequest {}).await {
                    tracing::warn!(%status, "heartbeat failed");
                }
            }
        }));
        Ok(JoinInfo {
            client_id: reply.client_id,
            run_id: reply.run_id,
            heartbeat_interval: interval,
        })
    }

    /// One heartbeat now; returns the server's latest round.
    pub async fn heartbeat(&mut self) -> Result<u64, NetError> {
        let reply = self
            .rpc
            .heartbeat(pb::HeartbeatRequest {})
            .await
            .map_err(|s| NetError::rpc("Heartbeat", s))?;
        Ok(reply.into_inner().server_round)
    }

    /// Waits for the task of a round after `after_round` (or STOP), reassembling its chunks.
    pub async fn next_task(&mut self, after_round: u64) -> Result<Assignment, NetError> {
        loop {
            let reply = self
                .rpc
                .next_task(pb::TaskRequest { after_round })
                .await
                .map_err(|s| NetError::rpc("NextTask", s))?;
            if let Some(assignment) = self.read_task(reply.into_inner()).await? {
                return Ok(assignment);
            }
        }
    }

    /// Reads one NextTask stream; `None` when the server's long poll ended without a task.
    async fn read_task(
        &self,
        mut stream: tonic::Streaming<pb::TaskChunk>,
    ) -> Result<Option<Assignment>, NetError> {
        let rpc_err = |s| NetError::rpc("NextTask", s);
        let header = match stream.message().await.map_err(rpc_err)? {
            None => return Ok(None),
            Some(pb::TaskChunk { body: Some(pb::task_chunk::Body::Header(h)) }) => h,
            Some(_) => {
                return Err(NetError::Protocol("task stream must start with a header".into()));
            }
        };
        let kind = match pb::TaskKind::try_from(header.kind) {
            Ok(pb::TaskKind::Stop) => return Ok(Some(Assignment::Stop)),
            Ok(k) => TaskKind::from_wire(k),
            Err(_) => None,
        }
        .ok_or_else(|| NetError::Protocol(format!("unknown task kind {}", header.kind)))?;
        if header.secagg.len() > MAX_SECAGG_BYTES {
            return Err(NetError::TooLarge {
                bytes: header.secagg.len() as u64,
                limit: MAX_SECAGG_BYTES as u64,
            });
        }
        let limit = self.options.max_payload_bytes;
        let declared = header.payload_bytes;
        if declared > limit {
            return Err(NetError::TooLarge { bytes: declared, limit });
        }
        // Reserved at the declared size (within this client's own limit, checked above): the
        // payload is copied once, not regrown; untouched capacity is only address space.
        let mut wire = crate::buffer::payload_buffer(usize::try_from(declared).unwrap_or(0));
        while let Some(chunk) = stream.message().await.map_err(rpc_err)? {
            let Some(pb::task_chunk::Body::Data(data)) = chunk.body else {
                return Err(NetError::Protocol("second header in a task stream".into()));
            };
            if wire.len() as u64 + data.len() as u64 > declared {
                return Err(NetError::Protocol(format!(
                    "task exceeds its declared {declared} bytes"
                )));
            }
            wire.extend_from_slice(&data);
        }
        if wire.len() as u64 != declared {
            return Err(NetError::Protocol(format!(
                "task stream ended after {} of {declared} bytes",
                wire.len()
            )));
        }
        let compression = pb::Compression::try_from(header.compression).map_err(|_| {
            NetError::Protocol(format!("unknown compression {}", header.compression))
        })?;
        let payload = decompress(wire, compression, limit)?;
        let deadline = UNIX_EPOCH + Duration::from_millis(header.deadline_unix_ms);
        let task = Task {
            kind,
            steps: header.steps,
            deadline,
            payload: payload.into(),
            slot: header.slot,
            base_round: header.base_round,
            secagg: header.secagg,
        };
        Ok(Some(Assignment::Task { round: header.round, task }))
    }

    /// Uploads the result of `round`; a refusal comes back as [`NetError::Rejected`]. The
    /// payload is taken by value: uncompressed, its chunks are slices of it, never a copy.
    pub async fn upload(
        &mut self,
        round: u64,
        payload: impl Into<bytes::Bytes>,
        metrics: &BTreeMap<String, f64>,
    ) -> Result<(), NetError> {
        let payload: bytes::Bytes = payload.into();
        let wire = match self.options.upload_compression {
            crate::Compression::None => payload,
            c => bytes::Bytes::from(compress(&payload, c)?),
        };
        let header = pb::UploadHeader {
            round,
            payload_bytes: wire.len() as u64,
            compression: self.options.upload_compression.wire().into(),
            metrics: metrics.iter().map(|(k, v)| (k.clone(), *v)).collect(),
        };
        let chunks = upload_chunks(header, wire, self.options.chunk_bytes);
        let reply = self
            .rpc
            .upload(Request::new(tokio_stream::iter(chunks)))
            .await
            .map_err(|s| NetError::rpc("Upload", s))?
            .into_inner();
        if reply.accepted {
            Ok(())
        } else {
            Err(NetError::Rejected { round, reason: reply.reason })
        }
    }
}

/// The messages of one upload: the header, then the payload in chunks.
pub fn upload_chunks(
    header: pb::UploadHeader,
    wire: impl Into<bytes::Bytes>,
    chunk_bytes: usize,
) -> Vec<pb::UploadChunk> {
    let wire: bytes::Bytes = wire.into();
    let step = chunk_bytes.clamp(1, MAX_CHUNK_BYTES);
    let mut chunks = vec![pb::UploadChunk { body: Some(pb::upload_chunk::Body::Header(header)) }];
    let mut start = 0;
    while start < wire.len() {
        let end = (start + step).min(wire.len());
        chunks.push(pb::UploadChunk {
            body: Some(pb::upload_chunk::Body::Data(wire.slice(start..end))),
        });
        start = end;
    }
    chunks
}

/// A synchronous federation client for the (synchronous) training code.
///
/// It owns a one-worker tokio runtime: the calls block the caller's thread, while the worker
/// keeps the heartbeat going during local training, which is the reason for a private runtime
/// rather than asking the caller to bring one.
#[derive(Debug)]
pub struct BlockingFedClient {
    // Dropped before the runtime so the heartbeat is aborted while the runtime still runs.
    client: FedClient,
    runtime: tokio::runtime::Runtime,
}

impl BlockingFedClient {
    /// Connects; see [`FedClient::connect`].
    pub fn connect(
        credential: &ClientCredential,
        options: ClientOptions,
    ) -> Result<Self, NetError> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("covla-net-client")
            .enable_all()
            .build()
            .map_err(NetError::Runtime)?;
        let client = runtime.block_on(FedClient::connect(credential, options))?;
        Ok(Self { client, runtime })
    }

    /// Joins; see [`FedClient::join`].
    pub fn join(&mut self, num_samples: u64, layout_digest: &str) -> Result<JoinInfo, NetError> {
        self.runtime.block_on(self.client.join(num_samples, layout_digest))
    }

    /// One heartbeat; see [`FedClient::heartbeat`].
    pub fn heartbeat(&mut self) -> Result<u64, NetError> {
        self.runtime.block_on(self.client.heartbeat())
    }

    /// Waits for the next task; see [`FedClient::next_task`].
    pub fn next_task(&mut self, after_round: u64) -> Result<Assignment, NetError> {
        self.runtime.block_on(self.client.next_task(after_round))
    }

    /// Uploads; see [`FedClient::upload`].
    pub fn upload(
        &mut self,
        round: u64,
        payload: impl Into<bytes::Bytes>,
        metrics: &BTreeMap<String, f64>,
    ) -> Result<(), NetError> {
        self.runtime.block_on(self.client.upload(round, payload, metrics))
    }
}
