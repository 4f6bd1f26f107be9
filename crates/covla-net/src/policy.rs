//! The policy-serving service: a simulator or robot loop asks a policy for action chunks.

use std::sync::Arc;
use std::time::Instant;

use bytes::Bytes;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;
use tonic::{Request, Response, Status};

use crate::NetError;
use crate::auth::{AuthLayer, BearerToken, ClientCredential, ClientId, TokenRegistry};
use crate::proto::policy as pb;
use crate::proto::policy::policy_client::PolicyClient as RpcClient;
use crate::proto::policy::policy_server::{Policy, PolicyServer};
use crate::transport::{ClientTls, RunningServer, ServerOptions, bind, connect, server_builder};

/// Default cap on one request: room for several 512x512 RGB cameras.
pub const DEFAULT_POLICY_MESSAGE_BYTES: usize = 16 << 20;

/// An image the policy expects, height-width-channel.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ImageSpec {
    /// Observation key.
    pub key: String,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Channels.
    pub channels: u32,
}

/// What the policy expects and produces.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PolicyDescription {
    /// Policy name.
    pub name: String,
    /// Every image the policy needs.
    pub images: Vec<ImageSpec>,
    /// State length.
    pub state_dim: u32,
    /// Action length.
    pub action_dim: u32,
    /// Actions predicted per inference.
    pub chunk_size: u32,
    /// Actions to execute before asking again.
    pub n_action_steps: u32,
}

/// One camera image of an observation.
#[derive(Clone, Debug, PartialEq)]
pub struct CameraImage {
    /// Observation key.
    pub key: String,
    /// Shape `[height, width, channels]`.
    pub shape: [usize; 3],
    /// u8 pixels, row-major HWC, `height * width * channels` bytes.
    pub data: Bytes,
}

/// A validated observation: images in the order of [`PolicyDescription::images`].
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    /// Session started by `reset`.
    pub session: String,
    /// One image per expected key, in the description's order.
    pub images: Vec<CameraImage>,
    /// Raw state, `state_dim` finite values.
    pub state: Vec<f32>,
    /// Task instruction.
    pub instruction: String,
}

/// A chunk of unnormalised actions.
#[derive(Clone, Debug, PartialEq)]
pub struct Actions {
    /// `steps * action_dim` values, row-major.
    pub actions: Vec<f32>,
    /// Number of actions.
    pub steps: u32,
    /// Action length.
    pub action_dim: u32,
}

/// Why a provider could not answer.
#[derive(Debug, thiserror::Error)]
pub enum ProviderError {
    /// The request is wrong (unknown session, ...): `InvalidArgument` to the caller.
    #[error("{0}")]
    Invalid(String),
    /// The policy failed: `Internal` to the caller.
    #[error("{0}")]
    Failed(String),
}

/// What `covla serve` plugs in: the policy, with its own normalisation and session state.
pub trait ActionProvider: Send + Sync + 'static {
    /// The description served by GetInfo; read once at start, it must not change.
    fn info(&self) -> PolicyDescription;
    /// Starts a new episode for `session` with the given noise seed.
    fn reset(&self, session: &str, seed: u64) -> Result<(), ProviderError>;
    /// Computes actions for one observation (called on a blocking thread).
    fn infer(&self, observation: Observation) -> Result<Actions, ProviderError>;
}

struct Service<P> {
    provider: Arc<P>,
    info: PolicyDescription,
    /// Infer calls admitted at once (running or waiting for the provider); more are shed.
    admitted: Arc<tokio::sync::Semaphore>,
}

/// Infer calls the policy service admits at once, running or queued behind the one that
/// holds the policy; a call beyond them is answered RESOURCE_EXHAUSTED at once, so a flood
/// neither parks unbounded blocking tasks (each holding its decoded images) nor delays the
/// callers already queued by more than this many inferences.
pub const MAX_QUEUED_INFERS: usize = 16;

/// Longest instruction accepted, in bytes (UTF-8). Task instructions are a sentence; the
/// policies keep at most their tokenizer's `tokenizer_max_length` tokens (48 for SmolVLA) of
/// it, so more would only cost tokenizing time.
pub const MAX_INSTRUCTION_BYTES: usize = 2048;

fn provider_status(e: ProviderError) -> Status {
    match e {
        ProviderError::Invalid(m) => Status::invalid_argument(m),
        ProviderError::Failed(m) => Status::internal(m),
    }
}

fn invalid(caller: &str, message: String) -> Status {
    tracing::warn!(client = caller, %message, "policy request refused");
    Status::invalid_argument(message)
}

fn caller<T>(req: &Request<T>) -> String {
    req.extensions().get::<ClientId>().map(|c| c.0.clone()).unwrap_or_default()
}

/// The provider's key of a caller's session: the authenticated identity and the name, length-
/// prefixed so no (id, name) pair can spell another's. Sessions are per caller: one caller
/// can neither reset nor drive another's episode by reusing its session name.
fn session_key(who: &str, session: &str) -> String {
    format!("{}:{who}/{session}", who.len())
}

/// The caller a provider's session key belongs to (see `session_key`), so a provider can
/// hold each caller to its own quota of sessions.
pub fn session_owner(key: &str) -> &str {
    key.split_once(':').and_then(|(n, rest)| rest.get(..n.parse::<usize>().ok()?)).unwrap_or("")
}

/// Checks a request against the description and orders its images as the description does.
pub fn validate(info: &PolicyDescription, req: pb::InferRequest) -> Result<Observation, String> {
    if req.session.is_empty() {
        return Err("session is empty".to_owned());
    }
    if req.state.len() != info.state_dim as usize {
        return Err(format!(
            "state has {} values, the policy expects {}",
            req.state.len(),
            info.state_dim
        ));
    }
    if req.instruction.len() > MAX_INSTRUCTION_BYTES {
        return Err(format!(
            "instruction has {} bytes, at most {MAX_INSTRUCTION_BYTES} are accepted",
            req.instruction.len()
        ));
    }
    if let Some(i) = req.state.iter().position(|v| !v.is_finite()) {
        return Err(format!("state[{i}] is not finite ({})", req.state[i]));
    }
    let mut given: Vec<Option<pb::Image>> = req.images.into_iter().map(Some).collect();
    let mut images = Vec::with_capacity(info.images.len());
    for spec in &info.images {
        let mut matches =
            given.iter_mut().filter(|g| g.as_ref().is_some_and(|g| g.key == spec.key));
        let Some(image) = matches.next().and_then(Option::take) else {
            return Err(format!("image {:?} is missing", spec.key));
        };
        if matches.next().is_some() {
            return Err(format!("image {:?} is given twice", spec.key));
        }
        let got = (image.height, image.width, image.channels);
        if got != (spec.height, spec.width, spec.channels) {
            return Err(format!(
                "image {:?} is {}x{}x{} (HWC), the policy expects {}x{}x{}",
                spec.key, got.0, got.1, got.2, spec.height, spec.width, spec.channels
            ));
        }
        let shape = [image.height as usize, image.width as usize, image.channels as usize];
        let expected = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        if expected != Some(image.data.len()) {
            return Err(format!(
                "image {:?} has {} bytes, {}x{}x{} needs {}",
                spec.key,
                image.data.len(),
                shape[0],
                shape[1],
                shape[2],
                expected.map_or_else(|| "more than fits in memory".to_owned(), |n| n.to_string())
            ));
        }
        images.push(CameraImage { key: image.key, shape, data: image.data });
    }
    if let Some(extra) = given.into_iter().flatten().next() {
        return Err(format!("image {:?} is not one the policy takes", extra.key));
    }
    Ok(Observation { session: req.session, images, state: req.state, instruction: req.instruction })
}

#[tonic::async_trait]
impl<P: ActionProvider> Policy for Service<P> {
    async fn get_info(
        &self,
        _req: Request<pb::InfoRequest>,
    ) -> Result<Response<pb::PolicyInfo>, Status> {
        let i = &self.info;
        Ok(Response::new(pb::PolicyInfo {
            name: i.name.clone(),
            image_keys: i
                .images
                .iter()
                .map(|s| pb::ImageSpec {
                    key: s.key.clone(),
                    height: s.height,
                    width: s.width,
                    channels: s.channels,
                })
                .collect(),
            state_dim: i.state_dim,
            action_dim: i.action_dim,
            chunk_size: i.chunk_size,
            n_action_steps: i.n_action_steps,
        }))
    }

    async fn reset(
        &self,
        req: Request<pb::ResetRequest>,
    ) -> Result<Response<pb::ResetReply>, Status> {
        let who = caller(&req);
        let r = req.into_inner();
        if r.session.is_empty() {
            return Err(invalid(&who, "session is empty".to_owned()));
        }
        self.provider.reset(&session_key(&who, &r.session), r.seed).map_err(provider_status)?;
        Ok(Response::new(pb::ResetReply {}))
    }

    async fn infer(
        &self,
        req: Request<pb::InferRequest>,
    ) -> Result<Response<pb::ActionChunk>, Status> {
        let who = caller(&req);
        let mut observation =
            validate(&self.info, req.into_inner()).map_err(|m| invalid(&who, m))?;
        observation.session = session_key(&who, &observation.session);
        let Ok(permit) = Arc::clone(&self.admitted).try_acquire_owned() else {
            tracing::warn!(client = who, "policy busy: Infer shed");
            return Err(Status::resource_exhausted(format!(
                "the policy server is busy ({MAX_QUEUED_INFERS} inferences queued); retry"
            )));
        };
        let provider = Arc::clone(&self.provider);
        let start = Instant::now();
        // Inference is long and synchronous (libtorch): keep it off the async workers.
        let actions = tokio::task::spawn_blocking(move || {
            let _permit = permit;
            provider.infer(observation)
        })
        .await
        .map_err(|e| Status::internal(format!("inference task failed: {e}")))?
        .map_err(provider_status)?;
        let latency_ms = start.elapsed().as_secs_f64() * 1e3;
        let expected = actions.steps as usize * actions.action_dim as usize;
        if actions.action_dim != self.info.action_dim || actions.actions.len() != expected {
            tracing::error!(
                steps = actions.steps,
                action_dim = actions.action_dim,
                len = actions.actions.len(),
                "provider returned a malformed action chunk"
            );
            return Err(Status::internal("policy returned a malformed action chunk"));
        }
        Ok(Response::new(pb::ActionChunk {
            actions: actions.actions,
            steps: actions.steps,
            action_dim: actions.action_dim,
            latency_ms,
        }))
    }
}

/// Serves `provider` on the current tokio runtime; every call must carry a token from
/// `registry`; requests larger than `max_message_bytes` are refused by the transport.
pub async fn serve_policy<P: ActionProvider>(
    options: &ServerOptions,
    registry: TokenRegistry,
    provider: Arc<P>,
    max_message_bytes: usize,
) -> Result<RunningServer, NetError> {
    let mut builder = server_builder(options)?;
    let info = provider.info();
    let admitted = Arc::new(tokio::sync::Semaphore::new(MAX_QUEUED_INFERS));
    let service = PolicyServer::new(Service { provider, info, admitted })
        .max_decoding_message_size(max_message_bytes)
        .max_encoding_message_size(max_message_bytes);
    let gate = crate::transport::ConnectionGate::new(options.limits.max_connections_per_client);
    let auth = AuthLayer::new(Arc::new(registry), "policy").with_gate(gate.clone());
    let service = InterceptedService::new(service, auth);
    let (incoming, addr) = bind(options.bind, &options.limits, &gate).await?;
    let router = builder.add_service(service);
    tracing::info!(%addr, "policy server listening");
    Ok(RunningServer::spawn(addr, move |rx| async move {
        router
            .serve_with_incoming_shutdown(incoming, async {
                let _ = rx.await;
            })
            .await
    }))
}

/// A policy-service client (for Rust callers and tests; Python callers use the proto).
#[derive(Debug, Clone)]
pub struct PolicyClient {
    rpc: RpcClient<InterceptedService<Channel, BearerToken>>,
}

impl PolicyClient {
    /// Connects to the credential's server.
    pub async fn connect(
        credential: &ClientCredential,
        max_message_bytes: usize,
    ) -> Result<Self, NetError> {
        let tls = ClientTls::of(credential)?;
        let channel = connect(&credential.server_url, &tls).await?;
        let rpc = RpcClient::with_interceptor(channel, BearerToken::new(&credential.token)?)
            .max_decoding_message_size(max_message_bytes)
            .max_encoding_message_size(max_message_bytes);
        Ok(Self { rpc })
    }

    /// GetInfo.
    pub async fn info(&mut self) -> Result<pb::PolicyInfo, NetError> {
        Ok(self
            .rpc
            .get_info(pb::InfoRequest {})
            .await
            .map_err(|s| NetError::rpc("GetInfo", s))?
            .into_inner())
    }

    /// Reset.
    pub async fn reset(&mut self, session: &str, seed: u64) -> Result<(), NetError> {
        let req = pb::ResetRequest { session: session.to_owned(), seed };
        self.rpc.reset(req).await.map_err(|s| NetError::rpc("Reset", s))?;
        Ok(())
    }

    /// Infer.
    pub async fn infer(&mut self, req: pb::InferRequest) -> Result<pb::ActionChunk, NetError> {
        Ok(self.rpc.infer(req).await.map_err(|s| NetError::rpc("Infer", s))?.into_inner())
    }
}
