//! The gRPC federation service over a [`Hub`].

use std::collections::BTreeMap;
use std::pin::Pin;
use std::sync::Arc;

use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

use crate::auth::{AuthLayer, ClientId, TokenRegistry};
use crate::compress::decompress;
use crate::hub::{Hub, JoinRefusal, Offer, Received};
use crate::proto::federation as pb;
use crate::proto::federation::federation_server::{Federation, FederationServer};
use crate::transport::{RunningServer, ServerOptions, bind, server_builder};
use crate::{MESSAGE_LIMIT, NetError};

struct Service {
    hub: Hub,
    /// The registry the auth layer checks tokens against (shared, re-read), for each client's
    /// sample cap.
    registry: TokenRegistry,
    /// Open NextTask calls per client.
    streams: Arc<std::sync::Mutex<BTreeMap<String, usize>>>,
}

/// One open NextTask call of a client, counted until dropped.
struct StreamGuard {
    streams: Arc<std::sync::Mutex<BTreeMap<String, usize>>>,
    id: String,
}

impl Drop for StreamGuard {
    fn drop(&mut self) {
        let mut m = self.streams.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if let Some(n) = m.get_mut(&self.id) {
            *n = n.saturating_sub(1);
            if *n == 0 {
                m.remove(&self.id);
            }
        }
    }
}

impl Service {
    /// Counts a NextTask call of `id`, refused past the per-client limit.
    fn open_stream(&self, id: &str) -> Result<StreamGuard, Status> {
        let limit = self.hub.config().max_task_streams_per_client.max(1);
        let mut m = self.streams.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let n = m.entry(id.to_owned()).or_insert(0);
        if *n >= limit {
            tracing::warn!(client = id, limit, "refused: too many NextTask streams");
            return Err(Status::resource_exhausted(format!(
                "at most {limit} NextTask calls at once per client"
            )));
        }
        *n += 1;
        Ok(StreamGuard { streams: self.streams.clone(), id: id.to_owned() })
    }
}

fn caller<T>(req: &Request<T>) -> Result<String, Status> {
    // The auth layer runs before every method; no id means the service was mounted without it.
    req.extensions()
        .get::<ClientId>()
        .map(|c| c.0.clone())
        .ok_or_else(|| Status::internal("authentication layer missing"))
}

fn refused(call: &'static str, id: &str, reason: String) -> Status {
    tracing::warn!(client = id, call, %reason, "refused");
    Status::failed_precondition(reason)
}

type TaskStream = Pin<Box<dyn Stream<Item = Result<pb::TaskChunk, Status>> + Send>>;

#[tonic::async_trait]
impl Federation for Service {
    async fn join(&self, req: Request<pb::JoinRequest>) -> Result<Response<pb::JoinReply>, Status> {
        let id = caller(&req)?;
        let cap = self.registry.max_samples(&id);
        let reply = self.hub.join(&id, req.get_ref(), cap).map_err(|r| match r {
            JoinRefusal::Invalid(r) => refused("Join", &id, r),
            JoinRefusal::TooOften(r) => {
                tracing::warn!(client = id, reason = %r, "refused Join");
                Status::resource_exhausted(r)
            }
        })?;
        tracing::info!(client = id, num_samples = req.get_ref().num_samples, "joined");
        Ok(Response::new(reply))
    }

    async fn heartbeat(
        &self,
        req: Request<pb::HeartbeatRequest>,
    ) -> Result<Response<pb::HeartbeatReply>, Status> {
        let id = caller(&req)?;
        let server_round = self.hub.heartbeat(&id).map_err(|r| match r {
            JoinRefusal::Invalid(r) => refused("Heartbeat", &id, r),
            JoinRefusal::TooOften(r) => Status::resource_exhausted(r),
        })?;
        Ok(Response::new(pb::HeartbeatReply { server_round }))
    }

    type NextTaskStream = TaskStream;

    async fn next_task(
        &self,
        req: Request<pb::TaskRequest>,
    ) -> Result<Response<TaskStream>, Status> {
        let id = caller(&req)?;
        let _open = self.open_stream(&id)?;
        let offer = self
            .hub
            .next_task(&id, req.get_ref().after_round)
            .await
            .map_err(|r| refused("NextTask", &id, r))?;
        let chunks: Vec<Result<pb::TaskChunk, Status>> = match offer {
            // Long poll expired: an empty stream tells the client to ask again.
            None => Vec::new(),
            Some(Offer::Stop) => {
                let header =
                    pb::TaskHeader { kind: pb::TaskKind::Stop.into(), ..Default::default() };
                vec![Ok(header_chunk(header))]
            }
            Some(Offer::Task { header, wire }) => {
                let step = self.hub.config().chunk_bytes.clamp(1, crate::MAX_CHUNK_BYTES);
                let mut chunks = vec![Ok(header_chunk(header))];
                let mut start = 0;
                while start < wire.len() {
                    let end = (start + step).min(wire.len());
                    let data = pb::task_chunk::Body::Data(wire.slice(start..end));
                    chunks.push(Ok(pb::TaskChunk { body: Some(data) }));
                    start = end;
                }
                chunks
            }
        };
        Ok(Response::new(Box::pin(tokio_stream::iter(chunks))))
    }

    async fn upload(
        &self,
        req: Request<Streaming<pb::UploadChunk>>,
    ) -> Result<Response<pb::UploadReply>, Status> {
        let id = caller(&req)?;
        let mut stream = req.into_inner();
        let (round, outcome) = receive_upload(&self.hub, &id, &mut stream).await?;
        let reply = match outcome {
            Ok(()) => {
                tracing::info!(client = id, round, "upload accepted");
                pb::UploadReply { accepted: true, reason: String::new() }
            }
            Err(reason) => {
                tracing::warn!(client = id, round, %reason, "upload refused");
                pb::UploadReply { accepted: false, reason }
            }
        };
        Ok(Response::new(reply))
    }
}

fn header_chunk(header: pb::TaskHeader) -> pb::TaskChunk {
    pb::TaskChunk { body: Some(pb::task_chunk::Body::Header(header)) }
}

/// Reads and checks one upload. Transport failures are `Err(Status)`; protocol or policy
/// refusals are `Ok((round, Err(reason)))` so the client learns why.
async fn receive_upload(
    hub: &Hub,
    id: &str,
    stream: &mut Streaming<pb::UploadChunk>,
) -> Result<(u64, Result<(), String>), Status> {
    // The header too must come within the idle timeout: an Upload call that never sends
    // one would otherwise hold its stream (and the client's connection) forever.
    let idle = hub.config().upload_idle_timeout;
    let first = match tokio::time::timeout(idle, stream.message()).await {
        Ok(first) => first?,
        Err(_) => {
            return Ok((
                0,
                Err(format!(
                    "no upload header within {} s; the upload was dropped",
                    idle.as_secs_f64()
                )),
            ));
        }
    };
    let header = match first {
        Some(pb::UploadChunk { body: Some(pb::upload_chunk::Body::Header(h)) }) => h,
        _ => return Ok((0, Err("the first message must be the upload header".to_owned()))),
    };
    let round = header.round;
    let slot = match hub.begin_upload(id, &header) {
        Ok(slot) => slot,
        Err(reason) => return Ok((round, Err(reason))),
    };
    let declared = header.payload_bytes;
    // Reserved at the declared size (at most max_payload_bytes, checked by begin_upload), so
    // the payload is copied once, not regrown; untouched capacity is only address space, so
    // a client that declares much and sends little costs no memory.
    let mut wire = crate::buffer::payload_buffer(usize::try_from(declared).unwrap_or(0));
    loop {
        // Each message must come within the idle timeout and before the round's deadline.
        let left = slot.deadline.duration_since(std::time::SystemTime::now()).unwrap_or_default();
        let wait = idle.min(left);
        let chunk = match tokio::time::timeout(wait, stream.message()).await {
            Ok(next) => next?,
            Err(_) if wait < idle => {
                return Ok((
                    round,
                    Err(format!("the deadline of round {round} passed while uploading")),
                ));
            }
            Err(_) => {
                return Ok((
                    round,
                    Err(format!(
                        "no upload data for {} s; the upload was dropped",
                        idle.as_secs_f64()
                    )),
                ));
            }
        };
        let Some(chunk) = chunk else { break };
        let Some(pb::upload_chunk::Body::Data(data)) = chunk.body else {
            return Ok((round, Err("a second header arrived mid-upload".to_owned())));
        };
        if wire.len() as u64 + data.len() as u64 > declared {
            return Ok((round, Err(format!("more than the declared {declared} bytes arrived"))));
        }
        wire.extend_from_slice(&data);
    }
    if wire.len() as u64 != declared {
        let got = wire.len();
        return Ok((round, Err(format!("stream ended after {got} of {declared} declared bytes"))));
    }
    let compression = pb::Compression::try_from(header.compression).unwrap_or_default();
    let limit = hub.config().max_payload_bytes;
    // Decompression of large payloads is CPU-bound; keep it off the async workers.
    let payload = tokio::task::spawn_blocking(move || decompress(wire, compression, limit))
        .await
        .map_err(|e| Status::internal(format!("decompression task failed: {e}")))?;
    let payload = match payload {
        Ok(p) => p,
        Err(e) => return Ok((round, Err(e.to_string()))),
    };
    let metrics: BTreeMap<String, f64> = header.metrics.into_iter().collect();
    Ok((round, slot.commit(Received { payload, metrics })))
}

/// Serves the federation service for `hub` on the current tokio runtime; every call must carry
/// a token from `registry`.
pub async fn serve_federation(
    options: &ServerOptions,
    registry: TokenRegistry,
    hub: Hub,
) -> Result<RunningServer, NetError> {
    let mut builder = server_builder(options)?;
    let service = FederationServer::new(Service {
        hub,
        registry: registry.clone(),
        streams: Default::default(),
    })
    .max_decoding_message_size(MESSAGE_LIMIT)
    .max_encoding_message_size(MESSAGE_LIMIT);
    let gate = crate::transport::ConnectionGate::new(options.limits.max_connections_per_client);
    let auth = AuthLayer::new(Arc::new(registry), "federation").with_gate(gate.clone());
    let service = tonic::service::interceptor::InterceptedService::new(service, auth);
    let (incoming, addr) = bind(options.bind, &options.limits, &gate).await?;
    let router = builder.add_service(service);
    tracing::info!(%addr, "federation server listening");
    Ok(RunningServer::spawn(addr, move |rx| async move {
        router
            .serve_with_incoming_shutdown(incoming, async {
                let _ = rx.await;
            })
            .await
    }))
}
