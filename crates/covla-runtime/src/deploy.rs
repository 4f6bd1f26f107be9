//! The deployment of an experiment's run over covla-net's gRPC federation service: the same
//! protocol code as the simulation ([`Coordinator`] on the server, [`ClientNode`] on each
//! client), with [`GrpcTransport`] in place of the in-process transport.
//!
//! # Identities and indices
//!
//! A client's federation index (the `i` of the strategy's `broadcast(i)`, of its sampler seed
//! and of its noise stream) is the position of its credential's client id in the server's
//! registry file. The index travels in every broadcast, so a client learns it from its first
//! task; it never chooses it.
//!
//! # Rounds
//!
//! covla-net's hub numbers rounds from 1 (round 0 means "nothing yet"), the strategies from 0:
//! strategy round `r` is hub round `r + 1`, both ways.
//!
//! # Equality with the simulation
//!
//! Everything a round computes is a function of the broadcast and the client's own state
//! (local parameters, optimiser moments, schedule step, noise stream, data position, duals),
//! and the server aggregates uploads in index order, as the in-process transport does. So a
//! deployed client `i` that holds the same frames as simulated client `i` (`--task i` on the
//! same demonstration folder) gives a server model bit-identical to the simulation's on CPU.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

use covla_fed::{ClientInfo, StrategyState};
use covla_net::{
    Assignment, BlockingFedClient, BlockingFederationServer, ClientCredential, ClientOptions,
    HubConfig, NetError, RegistryFile, ServerOptions, ServerSecurity, Task, TaskKind,
    TokenRegistry,
};
use covla_params::ParamSet;
use covla_params::st::{self, Limits};
use covla_policies::nn::{self, Device};
use covla_policies::processor::{PolicyProcessors, TokenizerStep};
use covla_policies::smolvla::{SmolVlaConfig, SmolVlaPolicy, VlmConfig};
use covla_policies::tabletop::{save_policy_dir, tabletop_tokenizer_json, tiny_tabletop_config};
use covla_policies::tokenizer::{LanguageTokenizer, PadTo};
use covla_policies::train::SmolVlaTrainer;
use covla_report::{MetricsLog, Record};

use crate::RuntimeError;
use crate::checkpoint;
use crate::config::{DataSource, ExperimentConfig, RunConfig};
use crate::coordinator::{Coordinator, RoundOutcome, Transport};
use crate::data::ClientData;
use crate::experiment::{
    client_seed_state, host_modes, is_centralized, resolve_devices, sampler_config, train_settings,
};
use crate::node::{ClientNode, DeviceWorker, SourceSlot};
use crate::protocol::{ResultMsg, TaskMsg, decode_broadcast};
use crate::source::DatasetSource;

/// What can go wrong in a deployment.
#[derive(Debug, thiserror::Error)]
pub enum DeployError {
    /// From the runtime (config, data, strategy, training, checkpoints).
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    /// From the transport (TLS, credentials, refused calls).
    #[error("network: {0}")]
    Net(#[from] NetError),
}

/// Result with [`DeployError`].
pub type DeployResult<T> = std::result::Result<T, DeployError>;

impl From<covla_fed::FedError> for DeployError {
    fn from(e: covla_fed::FedError) -> Self {
        Self::Runtime(e.into())
    }
}

impl From<covla_policies::PolicyError> for DeployError {
    fn from(e: covla_policies::PolicyError) -> Self {
        Self::Runtime(e.into())
    }
}

impl From<covla_params::ParamError> for DeployError {
    fn from(e: covla_params::ParamError) -> Self {
        Self::Runtime(e.into())
    }
}

impl From<covla_data::DataError> for DeployError {
    fn from(e: covla_data::DataError) -> Self {
        Self::Runtime(e.into())
    }
}

/// Strategy round `r` as the hub's round number (see the module docs).
pub fn hub_round(strategy_round: u64) -> u64 {
    strategy_round + 1
}

/// [`Transport`] over a running federation server: tasks go to the clients' long polls, uploads
/// come back through the hub.
pub struct GrpcTransport<'a> {
    /// The server.
    pub server: &'a BlockingFederationServer,
    /// Client id of each federation index (the registry's order).
    pub ids: Vec<String>,
    /// How long clients have for a round.
    pub deadline: Duration,
    /// Fewest uploads a round needs (the coordinator's `min_clients`).
    pub min_uploads: usize,
}

impl Transport for GrpcTransport<'_> {
    fn exchange(
        &mut self,
        round: u64,
        tasks: Vec<(usize, TaskMsg)>,
    ) -> crate::Result<Vec<(usize, std::result::Result<ResultMsg, String>)>> {
        let status: BTreeMap<String, bool> =
            self.server.hub().clients().into_iter().map(|c| (c.id, c.connected)).collect();
        let deadline = SystemTime::now() + self.deadline;
        let mut out: Vec<(usize, std::result::Result<ResultMsg, String>)> = Vec::new();
        let mut sent: BTreeMap<String, usize> = BTreeMap::new();
        let mut dispatch = Vec::new();
        for (i, t) in tasks {
            let id = self.ids.get(i).ok_or_else(|| {
                RuntimeError::Protocol(format!(
                    "task for client {i}, the registry has {}",
                    self.ids.len()
                ))
            })?;
            match status.get(id) {
                None => out.push((i, Err(format!("client {id:?} has not joined")))),
                // Dispatched anyway it would only hold the round until the deadline.
                Some(false) => out.push((i, Err(format!("client {id:?} is disconnected")))),
                Some(true) => {
                    sent.insert(id.clone(), i);
                    dispatch.push((
                        id.clone(),
                        Task {
                            kind: TaskKind::Train,
                            steps: t.steps as u64,
                            deadline,
                            payload: t.payload,
                        },
                    ));
                }
            }
        }
        if !dispatch.is_empty() {
            let hr = hub_round(round);
            let net = |e: NetError| RuntimeError::Protocol(format!("round {round}: {e}"));
            self.server.dispatch(hr, dispatch).map_err(net)?;
            let got =
                self.server.collect(hr, deadline, self.min_uploads.min(sent.len())).map_err(net)?;
            for (id, r) in got {
                if let Some(i) = sent.remove(&id) {
                    out.push((i, Ok(ResultMsg { round, payload: r.payload, metrics: r.metrics })));
                }
            }
            for (id, i) in sent {
                out.push((
                    i,
                    Err(format!("client {id:?}: no upload by the deadline (late or gone)")),
                ));
            }
        }
        // Index order, as the in-process transport: aggregation sums in this order.
        out.sort_by_key(|(i, _)| *i);
        Ok(out)
    }
}

/// The policy's config, VLM config and `tokenizer.json` of an experiment, without its data
/// (the server holds none): for tabletop data, the tiny config over the tabletop vocabulary,
/// as `experiment::prepare` builds it.
pub fn model_config(cfg: &ExperimentConfig) -> crate::Result<(SmolVlaConfig, VlmConfig, String)> {
    if cfg.data.source != DataSource::Tabletop {
        // `experiment::tiny_for_dataset` reads the dataset's meta; it is private for now.
        return Err(RuntimeError::Config(
            "a deployment supports data.source = \"tabletop\" only for now".into(),
        ));
    }
    let json = tabletop_tokenizer_json()?;
    let tok = LanguageTokenizer::from_json(&json, None, 24, PadTo::Longest, "tabletop")?;
    let (mut config, vlm) = tiny_tabletop_config(cfg.data.resolution, tok.vocab_size());
    config.scheduler_warmup_steps = cfg.train.warmup_steps;
    Ok((config, vlm, json))
}

/// The experiment's initial model on `device`, as `experiment::initial_policy` makes it.
pub fn initial_model(
    config: &SmolVlaConfig,
    vlm: &VlmConfig,
    seed: u64,
    device: Device,
) -> crate::Result<SmolVlaPolicy> {
    nn::manual_seed(seed);
    let mut p = SmolVlaPolicy::new(config.clone(), vlm.clone(), device)?;
    p.store.reinit_seeded(seed)?;
    Ok(p)
}

/// The run labelled `label`, refused when it is the centralized baseline (nothing to federate).
pub fn find_run<'a>(cfg: &'a ExperimentConfig, label: &str) -> crate::Result<&'a RunConfig> {
    let run = cfg.runs.iter().find(|r| r.label() == label).ok_or_else(|| {
        RuntimeError::Config(format!(
            "no run `{label}` (runs: {})",
            cfg.runs.iter().map(RunConfig::label).collect::<Vec<_>>().join(", ")
        ))
    })?;
    if is_centralized(run) {
        return Err(RuntimeError::Config(format!(
            "run `{label}` is centralized: nothing to deploy"
        )));
    }
    Ok(run)
}

/// How `covla server` runs.
#[derive(Debug, Clone)]
pub struct ServerRunOptions {
    /// Address to listen on (port 0: any free port).
    pub bind: SocketAddr,
    /// TLS, or plain text on loopback.
    pub security: ServerSecurity,
    /// The registry file: who may join, and (by position) each client's federation index.
    pub registry: PathBuf,
    /// Continue from the run's checkpoint when there is one.
    pub resume: bool,
    /// Output folder (default `<experiment out_dir>/deploy`).
    pub out_dir: Option<PathBuf>,
    /// A LeRobot `meta/stats.json` of the clients' data, for the saved policy's normalisers.
    pub stats: Option<PathBuf>,
    /// How long to wait for every registered client before round 1 (then `min_clients` do).
    pub join_timeout: Duration,
}

/// Something worth telling the user while a deployment runs.
#[derive(Debug, Clone)]
pub enum DeployProgress {
    /// The server listens on this address.
    Listening(SocketAddr),
    /// A phase started or something happened.
    Phase(String),
    /// A round finished.
    Round {
        /// Round (from 1).
        round: usize,
        /// Rounds in the run.
        rounds: usize,
        /// Uploads aggregated.
        used: usize,
        /// Clients dropped, with the reason.
        rejected: Vec<(usize, String)>,
        /// Seconds the round took.
        seconds: f64,
    },
}

/// What a served run did.
#[derive(Debug, Clone)]
pub struct DeploySummary {
    /// Run label.
    pub label: String,
    /// Rounds done.
    pub rounds: usize,
    /// Bytes sent to / received from clients.
    pub bytes_down: u64,
    /// See `bytes_down`.
    pub bytes_up: u64,
    /// Training wall time, seconds.
    pub train_seconds: f64,
    /// The saved global model.
    pub policy_dir: PathBuf,
    /// Whether normalisers were saved with it (needs `stats`).
    pub with_processors: bool,
}

/// Serves run `run_label` of `cfg` to the clients in the registry until its last round, then
/// sends STOP and saves the global model under `<out>/runs/<label>/policy`.
pub fn serve_experiment(
    cfg: &ExperimentConfig,
    run_label: &str,
    opts: &ServerRunOptions,
    progress: &mut dyn FnMut(DeployProgress),
) -> DeployResult<DeploySummary> {
    nn::set_num_threads(cfg.runtime.threads.max(1));
    let run = find_run(cfg, run_label)?;
    let label = run.label();
    let registry_file = RegistryFile::load(&opts.registry)?;
    let ids: Vec<String> = registry_file.clients.iter().map(|e| e.id.clone()).collect();
    let n = ids.len();
    if n == 0 {
        return Err(
            RuntimeError::Config(format!("{} lists no clients", opts.registry.display())).into()
        );
    }
    let (config, vlm, tokenizer_json) = model_config(cfg)?;
    let seed = cfg.seed;
    // Aggregation runs on host parameter sets; the server's model only carries them to disk.
    let mut policy = initial_model(&config, &vlm, seed, Device::Cpu)?;
    let init: ParamSet = policy.store.to_paramset(|_, p| p.trainable)?;
    let out = opts.out_dir.clone().unwrap_or_else(|| cfg.out_dir().join("deploy"));
    let run_dir = out.join("runs").join(&label);
    std::fs::create_dir_all(&run_dir).map_err(|e| RuntimeError::io(&run_dir, e))?;

    let hub = HubConfig { run_id: format!("{}/{label}", cfg.name), ..HubConfig::default() };
    let server = BlockingFederationServer::start(
        &ServerOptions { bind: opts.bind, security: opts.security.clone() },
        TokenRegistry::new(&registry_file)?,
        hub,
    )?;
    let addr = server.local_addr().unwrap_or(opts.bind);
    progress(DeployProgress::Listening(addr));
    let min_clients = cfg.federation.min_clients.clamp(1, n);
    progress(DeployProgress::Phase(format!("waiting for {n} client(s) (at least {min_clients})")));
    match server.wait_for_clients(n, opts.join_timeout) {
        Ok(_) => {}
        Err(NetError::NotEnoughClients { have, .. }) if have >= min_clients => {}
        Err(e) => return Err(e.into()),
    }
    // The strategy is built after the joins: its weights are the joined clients' sample
    // counts; a client absent at the start counts 0 samples.
    let joined: BTreeMap<String, u64> =
        server.hub().clients().into_iter().map(|c| (c.id, c.num_samples)).collect();
    let infos: Vec<ClientInfo> = ids
        .iter()
        .map(|id| ClientInfo { num_samples: joined.get(id).copied().unwrap_or(0) })
        .collect();
    progress(DeployProgress::Phase(format!(
        "{label}: clients {}",
        ids.iter()
            .zip(&infos)
            .enumerate()
            .map(|(i, (id, c))| format!("{i}={id} ({} samples)", c.num_samples))
            .collect::<Vec<_>>()
            .join(", ")
    )));
    let rounds = cfg.federation.rounds;
    let local_steps = cfg.federation.local_steps;
    let mut coord =
        Coordinator { server: run.strategy.server(&init, &infos)?, local_steps, min_clients };

    let ckpt_dir = run_dir.join("checkpoint");
    let metrics_path = run_dir.join("metrics.jsonl");
    let mut start_round = 0usize;
    let mut bytes = (0u64, 0u64);
    let mut wall_offset = 0.0;
    if opts.resume && checkpoint::exists(&ckpt_dir) {
        let ck = checkpoint::load(&ckpt_dir, &label, 0)?;
        coord.server.restore(&ck.server)?;
        start_round = ck.round;
        bytes = (ck.bytes_down, ck.bytes_up);
        wall_offset = ck.wall_s;
        progress(DeployProgress::Phase(format!("{label}: resumed after round {start_round}")));
    }
    let report = |e: covla_report::MetricsError| RuntimeError::Report(e.to_string());
    let mut log = if start_round > 0 {
        MetricsLog::resume(&metrics_path, start_round as u64)
    } else {
        MetricsLog::create(&metrics_path)
    }
    .map_err(report)?;
    let mut transport = GrpcTransport {
        server: &server,
        ids: ids.clone(),
        deadline: Duration::from_secs_f64(cfg.federation.round_deadline_s.max(1.0)),
        min_uploads: min_clients,
    };
    let t_run = Instant::now();
    let mut round = start_round;
    while round < rounds {
        let t0 = Instant::now();
        // The simulation's draw, so both ask the same clients each round.
        let participants = covla_fed::sim::sample_participants(
            n,
            cfg.federation.participation,
            &mut covla_fed::sim::rng(covla_tabletop::rng::derive_seed(seed, &[2, round as u64])),
        );
        let outcome = coord.round(&participants, &mut transport)?;
        round += 1;
        bytes.0 += outcome.bytes_down;
        bytes.1 += outcome.bytes_up;
        let rec = Record {
            run: label.clone(),
            round: round as u64,
            step: (round * local_steps) as u64,
            wall_s: wall_offset + t_run.elapsed().as_secs_f64(),
            values: round_values(&outcome),
        };
        log.log(&rec).map_err(report)?;
        let every = cfg.runtime.checkpoint_every;
        if round == rounds || (every > 0 && round.is_multiple_of(every)) {
            // Clients checkpoint their own state; the server's holds the strategy's only.
            checkpoint::save(
                &ckpt_dir,
                &checkpoint::Checkpoint {
                    label: label.clone(),
                    round,
                    server: coord.server.state()?,
                    clients: Vec::new(),
                    bytes_down: bytes.0,
                    bytes_up: bytes.1,
                    wall_s: wall_offset + t_run.elapsed().as_secs_f64(),
                },
            )?;
        }
        progress(DeployProgress::Round {
            round,
            rounds,
            used: outcome.report.participants.len(),
            rejected: outcome.rejected.clone(),
            seconds: t0.elapsed().as_secs_f64(),
        });
    }
    let train_seconds = wall_offset + t_run.elapsed().as_secs_f64();
    let stopped_at = SystemTime::now();
    server.stop();
    policy.store.assign_paramset(&coord.server.global())?;
    let policy_dir = run_dir.join("policy");
    let with_processors = match &opts.stats {
        Some(path) => {
            let stats = read_stats(path)?;
            let procs = PolicyProcessors::from_dataset_stats(
                &policy.config,
                &stats,
                Some(TokenizerStep {
                    tokenizer_name: Some(covla_policies::tabletop::VLM_SUBDIR.into()),
                    max_length: policy.config.tokenizer_max_length,
                    padding: PadTo::Longest,
                }),
            )?;
            save_policy_dir(&policy_dir, &policy, &tokenizer_json, &procs)?;
            true
        }
        None => {
            policy.save(&policy_dir)?;
            progress(DeployProgress::Phase(format!(
                "saved the weights only in {} (no --stats: no normalisers)",
                policy_dir.display()
            )));
            false
        }
    };
    // Clients between an upload and their next poll would find the server gone and fail;
    // give every connected one a moment to collect its STOP.
    let grace = Instant::now() + Duration::from_secs(10);
    while Instant::now() < grace
        && server.hub().clients().iter().any(|c| c.connected && c.last_seen < stopped_at)
    {
        std::thread::sleep(Duration::from_millis(100));
    }
    server.shutdown()?;
    Ok(DeploySummary {
        label,
        rounds: round,
        bytes_down: bytes.0,
        bytes_up: bytes.1,
        train_seconds,
        policy_dir,
        with_processors,
    })
}

fn read_stats(path: &Path) -> crate::Result<covla_data::meta::Stats> {
    let text = std::fs::read_to_string(path).map_err(|e| RuntimeError::io(path, e))?;
    let value: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| RuntimeError::Config(format!("{}: {e}", path.display())))?;
    Ok(covla_data::meta::stats_from_json(path, &value)?)
}

fn round_values(o: &RoundOutcome) -> BTreeMap<String, f64> {
    let mut v = BTreeMap::new();
    for (k, x) in &o.report.metrics {
        v.insert(k.clone(), *x);
    }
    let local: Vec<f64> =
        o.client_metrics.values().filter_map(|m| m.get("train_loss").copied()).collect();
    if !local.is_empty() {
        v.insert("local_train_loss".into(), local.iter().sum::<f64>() / local.len() as f64);
    }
    for (i, m) in &o.client_metrics {
        if let Some(l) = m.get("train_loss") {
            v.insert(format!("client_{i:02}_train_loss"), *l);
        }
    }
    v.insert("participants".into(), o.report.participants.len() as f64);
    v.insert("rejected".into(), o.rejected.len() as f64);
    v.insert("bytes_down".into(), o.bytes_down as f64);
    v.insert("bytes_up".into(), o.bytes_up as f64);
    v.insert("time_broadcast_s".into(), o.time_broadcast_s);
    v.insert("time_local_s".into(), o.time_exchange_s);
    v.insert("time_aggregate_s".into(), o.time_aggregate_s);
    v
}

/// How `covla client` runs.
#[derive(Debug, Clone)]
pub struct ClientRunOptions {
    /// The LeRobot dataset this site trains on.
    pub data_dir: PathBuf,
    /// Train on this client split's frames only (one task of the dataset); `None`: every
    /// split's training frames.
    pub task: Option<usize>,
    /// Where the client keeps its state between rounds (restored on start when present).
    pub state_dir: Option<PathBuf>,
    /// Stop after answering this many tasks (a crash test; the state stays resumable).
    pub stop_after: Option<usize>,
}

/// What a client did.
#[derive(Debug, Clone)]
pub struct ClientSummary {
    /// Federation index (None when no task came).
    pub index: Option<usize>,
    /// Rounds answered and accepted in this process.
    pub rounds: usize,
    /// Whether the server sent STOP (false: `stop_after` ended it).
    pub stopped: bool,
}

const STATE_FILE: &str = "client_state.safetensors";
const K_INDEX: &str = "deploy.index";
const K_ROUND: &str = "deploy.hub_round";

fn save_client_state(dir: &Path, node: &ClientNode, hub_round: u64) -> crate::Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| RuntimeError::io(dir, e))?;
    let mut st = node.state()?;
    st.scalars.insert(K_INDEX.into(), node.id as f64);
    st.scalars.insert(K_ROUND.into(), hub_round as f64);
    let (set, meta) = st.flatten()?;
    // covla-params saves through a temporary sibling and a rename: never half-written.
    st::save(&set, &meta, &dir.join(STATE_FILE))?;
    Ok(())
}

fn load_client_state(dir: &Path) -> crate::Result<Option<(StrategyState, usize, u64)>> {
    let path = dir.join(STATE_FILE);
    if !path.is_file() {
        return Ok(None);
    }
    let (set, meta) = st::load(&path)
        .map_err(|e| RuntimeError::Checkpoint(format!("{}: {e}", path.display())))?;
    let st = StrategyState::unflatten(&set, &meta)?;
    let get = |k: &str| {
        st.scalars
            .get(k)
            .copied()
            .ok_or_else(|| RuntimeError::Checkpoint(format!("{}: lacks `{k}`", path.display())))
    };
    let (index, round) = (get(K_INDEX)? as usize, get(K_ROUND)? as u64);
    Ok(Some((st, index, round)))
}

/// Runs a federated client of run `run_label`: joins the credential's server, answers each
/// round's task with the run's client strategy on its own data, and returns at STOP.
pub fn run_client(
    cfg: &ExperimentConfig,
    run_label: &str,
    credential: &ClientCredential,
    opts: &ClientRunOptions,
    progress: &mut dyn FnMut(DeployProgress),
) -> DeployResult<ClientSummary> {
    nn::set_num_threads(cfg.runtime.threads.max(1));
    let run = find_run(cfg, run_label)?;
    let (config, vlm, tokenizer_json) = model_config(cfg)?;
    let data = ClientData::open(
        &opts.data_dir,
        config.chunk_size as usize,
        cfg.data.heldout_fraction,
        cfg.seed,
        None,
    )?;
    let frames = match opts.task {
        Some(i) => data.train_frames(i)?,
        None => data.pooled_frames()?,
    };
    let tokenizer = Arc::new(LanguageTokenizer::from_json(
        &tokenizer_json,
        None,
        config.tokenizer_max_length,
        PadTo::Longest,
        "experiment tokenizer",
    )?);
    let host_norm = data.host_normalizer(&host_modes(&config)?)?;
    let device = resolve_devices(&cfg.runtime.devices)?.first().copied().unwrap_or_default();
    let seed = cfg.seed;
    let total_local = cfg.federation.rounds * cfg.federation.local_steps;
    let mut worker = DeviceWorker {
        device,
        trainer: SmolVlaTrainer::new(
            initial_model(&config, &vlm, seed, device)?,
            SourceSlot::default(),
            train_settings(cfg, total_local, seed),
        ),
    };
    let init: ParamSet = worker.trainer.policy.store.to_paramset(|_, p| p.trainable)?;
    let mut saved = match &opts.state_dir {
        Some(d) => load_client_state(d)?,
        None => None,
    };
    let mut after_round = saved.as_ref().map_or(0, |s| s.2);
    let mut client = BlockingFedClient::connect(credential, ClientOptions::default())?;
    let info = client.join(frames.len() as u64, "")?;
    progress(DeployProgress::Phase(format!(
        "joined run {} as {} with {} samples{}",
        info.run_id,
        info.client_id,
        frames.len(),
        if saved.is_some() {
            format!(", state of round {after_round} restored")
        } else {
            String::new()
        }
    )));
    let mut node: Option<ClientNode> = None;
    let mut answered = 0usize;
    let mut frames = Some(frames);
    loop {
        if opts.stop_after.is_some_and(|s| answered >= s) {
            return Ok(ClientSummary {
                index: node.map(|n| n.id),
                rounds: answered,
                stopped: false,
            });
        }
        let (round, task) = match client.next_task(after_round)? {
            Assignment::Stop => break,
            Assignment::Task { round, task } => (round, task),
        };
        if round == 0 {
            return Err(RuntimeError::Protocol("a task for hub round 0".into()).into());
        }
        let n = match &mut node {
            Some(n) => n,
            None => {
                let (_, index) = decode_broadcast(&task.payload, Limits::default())?;
                let src = DatasetSource::new(
                    data.ds.clone(),
                    frames.take().unwrap_or_default(),
                    sampler_config(cfg, &host_norm, index),
                    tokenizer.clone(),
                    device,
                )?;
                let num_samples = covla_policies::train::BatchSource::num_samples(&src);
                let mut fresh = ClientNode {
                    id: index,
                    strategy: run.strategy.client(index)?,
                    source: Some(src),
                    params: init.clone(),
                    trainer_state: client_seed_state(index),
                    num_samples,
                };
                if let Some((st, saved_index, _)) = saved.take() {
                    if saved_index != index {
                        return Err(RuntimeError::Checkpoint(format!(
                            "the saved state is client {saved_index}'s, the server addresses \
                             this credential as client {index}"
                        ))
                        .into());
                    }
                    fresh.restore(&st)?;
                }
                node.insert(fresh)
            }
        };
        let before = n.state()?;
        let msg = TaskMsg { round: round - 1, steps: task.steps as usize, payload: task.payload };
        let result = n.handle(&msg, &mut worker)?;
        after_round = round;
        match client.upload(round, &result.payload, &result.metrics) {
            Ok(()) => {
                answered += 1;
                if let Some(d) = &opts.state_dir {
                    save_client_state(d, n, round)?;
                }
                progress(DeployProgress::Phase(format!(
                    "round {round}: uploaded ({:.1} s of local training)",
                    result.metrics.get("time_train_s").copied().unwrap_or(0.0)
                )));
            }
            Err(NetError::Rejected { reason, .. }) => {
                // The server did not take this round: back to the state it knows about.
                n.restore(&before)?;
                progress(DeployProgress::Phase(format!("round {round}: upload refused: {reason}")));
            }
            Err(e) => return Err(e.into()),
        }
    }
    Ok(ClientSummary { index: node.map(|n| n.id), rounds: answered, stopped: true })
}
