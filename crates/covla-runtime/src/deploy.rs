//! The deployment of an experiment's run over covla-net's gRPC federation service: the same
//! protocol code as the simulation ([`Coordinator`] on the server, [`ClientNode`] on each
//! client), with [`GrpcTransport`] in place of the in-process transport.
//!
//! # Identities and indices
//!
//! A client's federation index (the `i` of the strategy's `broadcast(i)`, of its sampler seed
//! and of its noise stream) is the slot of its credential's client id in the server's
//! registry file, assigned once when the credential is issued and kept through rotations,
//! so revoking or reordering entries moves no one. The index travels in every broadcast, so a
//! client learns it from its first task; it never chooses it.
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
//!
//! # Faults
//!
//! A client that loses the server (refused connections, reset streams, or a restarted hub
//! that answers "join first") connects and joins again with exponential backoff, for up to
//! [`ClientRunOptions::reconnect`] per outage. A server restarted with `resume` continues
//! after its checkpoint, so it may ask again for a round whose uploads it had received but
//! not checkpointed; each client keeps its states after its last two answered rounds (in
//! memory and in its state folder) and starts a round from the newest state of an earlier
//! round, so the repeated round computes what it computed the first time and the result stays
//! the simulation's. The server checkpoints after every round (ignoring
//! `runtime.checkpoint_every`), so it never goes back further than that.
//! A client that dies mid-round misses that round (the strategy's partial-participation rule
//! applies); started again on its state folder it rejoins at a later round with its duals.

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
use covla_params::st;
use covla_policies::nn::{self, Device};
use covla_policies::train::VlaTrainer;
use covla_report::{MetricsLog, Record};

use crate::RuntimeError;
use crate::checkpoint;
use crate::config::{DataSource, ExperimentConfig, RunConfig};
use crate::coordinator::{Coordinator, RoundOutcome, Transport};
use crate::data::ClientData;
use crate::experiment::{
    client_seed_state, is_centralized, resolve_devices, sampler_config, train_settings,
};
use crate::model::ModelSetup;
use crate::node::{ClientNode, DeviceWorker, SourceSlot};
use crate::protocol::{ResultMsg, TaskMsg};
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
    /// Client id of each federation index (the registry's slots).
    pub ids: Vec<String>,
    /// How long clients have for a round.
    pub deadline: Duration,
    /// Fewest uploads a round needs (the coordinator's `min_clients`).
    pub min_uploads: usize,
    /// Each client's last aggregated upload, as a hub round (absent: none yet): every task
    /// names it, so a client starts from the state the server holds from it, whatever it
    /// saved later (see [`run_client`]).
    pub client_rounds: BTreeMap<usize, u64>,
    /// Secure aggregation of the uploads (see [`crate::secure`]); `None`: plain uploads.
    pub secagg: Option<covla_secagg::rule::SecAggConfig>,
    /// The hub round of each client's training task in the last exchange.
    pub train_rounds: BTreeMap<usize, u64>,
    /// Scalars of the last exchange for the round's record (secure aggregation's phases).
    pub phase_metrics: BTreeMap<String, f64>,
    /// Distributed DP under secure aggregation: the run's settings and accountant (the
    /// clients clip and add the noise; the server accounts for it).
    pub dp: Option<(covla_fed::privacy::DpConfig, covla_fed::privacy::Accountant)>,
    /// Noised sums the clients have released under distributed DP: one per attempt that got
    /// as far as asking for masked inputs, since a failed attempt's masked, noised inputs were
    /// sent all the same (and a server claiming failures could otherwise average the noise
    /// away). The accountant charges these, not the rounds.
    pub dp_releases: u64,
    /// Whether secure aggregation weighs the mean by the clients' sample counts (the
    /// strategy's own weighting; never under DP).
    pub weighted: bool,
    /// What secure aggregation sums (the strategy's [`covla_fed::SecureSum`]).
    pub secure_sum: covla_fed::SecureSum,
}

impl GrpcTransport<'_> {
    /// A transport for `ids` (by federation index) with no round done yet.
    pub fn new(
        server: &BlockingFederationServer,
        ids: Vec<String>,
        deadline: Duration,
        min_uploads: usize,
    ) -> GrpcTransport<'_> {
        GrpcTransport {
            server,
            ids,
            deadline,
            min_uploads,
            client_rounds: BTreeMap::new(),
            secagg: None,
            train_rounds: BTreeMap::new(),
            phase_metrics: BTreeMap::new(),
            dp: None,
            dp_releases: 0,
            weighted: false,
            secure_sum: covla_fed::SecureSum::Difference,
        }
    }

    /// Whether the privacy budget allows another release (always, without DP or budget).
    pub fn budget_allows_a_release(&self) -> bool {
        self.dp.as_ref().is_none_or(|(dp, acc)| acc.check_budget(dp, self.dp_releases).is_ok())
    }

    /// Records the clients whose uploads `report` aggregated.
    pub fn record(&mut self, report: &covla_fed::AggregateReport) {
        for &i in &report.participants {
            if let Some(&r) = self.train_rounds.get(&i) {
                self.client_rounds.insert(i, r);
            }
        }
    }

    /// Which of `indices` name clients that joined and are connected.
    pub(crate) fn connected(&self, indices: impl Iterator<Item = usize>) -> Vec<usize> {
        let status: BTreeMap<String, bool> =
            self.server.hub().clients().into_iter().map(|c| (c.id, c.connected)).collect();
        indices
            .filter(|&i| self.ids.get(i).is_some_and(|id| status.get(id) == Some(&true)))
            .collect()
    }
}

impl Transport for GrpcTransport<'_> {
    fn exchange(
        &mut self,
        round: u64,
        tasks: Vec<(usize, TaskMsg)>,
    ) -> crate::Result<Vec<(usize, std::result::Result<ResultMsg, String>)>> {
        self.train_rounds.clear();
        self.phase_metrics.clear();
        if let Some(c) = self.secagg {
            return self.exchange_secure(round, tasks, &c);
        }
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
                            slot: i as u64,
                            base_round: self.client_rounds.get(&i).copied().unwrap_or(0),
                            secagg: bytes::Bytes::new(),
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
                    self.train_rounds.insert(i, hr);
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

/// The experiment's model without its data (the server holds none; only a LeRobot dataset's
/// metadata is read when `data.path` names one), as `experiment::prepare` resolves it, so a
/// deployment starts from the simulation's weights (and adapters).
pub fn model_setup(cfg: &ExperimentConfig) -> crate::Result<ModelSetup> {
    let tabletop = cfg.data.source == DataSource::Tabletop;
    let root = cfg.data.path.clone().unwrap_or_default();
    ModelSetup::resolve(cfg, tabletop, &root)
}

/// The largest broadcast or upload of a run whose exchanged state is `set`: its data, plus the
/// header the names, shapes and covla's metadata take.
pub fn payload_limit(set: &covla_params::ParamSet) -> u64 {
    set.nbytes() as u64 + 64 * 1024 + 512 * set.len() as u64
}

/// [`payload_limit`] of a run's exchanged state `set`, or under secure aggregation the masked
/// input if larger: four bytes a summed value whatever the exchanged dtype, and FlexLoRA sums
/// dense products rather than factors.
pub fn exchange_limit(set: &covla_params::ParamSet, run: &RunConfig) -> crate::Result<u64> {
    let plain = payload_limit(set);
    if run.secagg.is_none() {
        return Ok(plain);
    }
    let summed = run.strategy.secure_sum().reference(set)?.numel() as u64;
    Ok(plain.max(4 * summed + 1024))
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
    /// The registry file: who may join, and (by slot) each client's federation index.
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
    // Index = the entry's slot; a revoked client's slot stays empty (it never joins).
    let ids: Vec<String> = registry_file
        .ids_by_slot()?
        .into_iter()
        .enumerate()
        .map(|(i, id)| id.unwrap_or_else(|| format!("(revoked slot {i})")))
        .collect();
    let live = registry_file.clients.len();
    let n = ids.len();
    if live == 0 {
        return Err(
            RuntimeError::Config(format!("{} lists no clients", opts.registry.display())).into()
        );
    }
    let model = model_setup(cfg)?;
    let seed = cfg.seed;
    // Aggregation runs on host parameter sets; the server's model only carries them to disk.
    let mut policy = model.initial_policy(cfg, run, Device::Cpu)?;
    let (_, server_init) = crate::experiment::federated_init(&policy, run)?;
    let out = opts.out_dir.clone().unwrap_or_else(|| cfg.out_dir().join("deploy"));
    let run_dir = out.join("runs").join(&label);
    std::fs::create_dir_all(&run_dir).map_err(|e| RuntimeError::io(&run_dir, e))?;

    // A sample-weighted mean is only as honest as the counts the clients declare, so each
    // needs a cap the operator set (checked at every Join); refused before anyone waits.
    let probe = run.strategy.server(&server_init, &vec![ClientInfo { num_samples: 1 }; n])?;
    if probe.weights_by_samples() && run.privacy.is_none() {
        let uncapped: Vec<&str> = registry_file
            .clients
            .iter()
            .filter(|e| e.max_samples.is_none())
            .map(|e| e.id.as_str())
            .collect();
        if !uncapped.is_empty() {
            return Err(RuntimeError::Config(format!(
                "run {label} weighs clients by their sample counts, but {} of {} has no \
                 max_samples: without a cap one client could declare any count and own the \
                 mean. Set each client's cap with `covla credentials cap --client-id ID \
                 --max-samples N`",
                uncapped.join(", "),
                opts.registry.display()
            ))
            .into());
        }
    }
    drop(probe);
    let max_payload = exchange_limit(&server_init, run)?;
    let hub = HubConfig {
        run_id: format!("{}/{label}", cfg.name),
        // No payload in either direction is larger than the server's exchanged state (every
        // upload and broadcast is a subset of it) plus its safetensors header; a hostile
        // client cannot make the server buffer or decompress more than that.
        max_payload_bytes: max_payload,
        ..HubConfig::default()
    };
    // Kept to notice revocations: a revoked client's contribution leaves the strategy.
    let registry = TokenRegistry::watch(&opts.registry, covla_net::auth::REGISTRY_RELOAD)?;
    let server = BlockingFederationServer::start(
        &ServerOptions::new(opts.bind, opts.security.clone()),
        registry.clone(),
        hub,
    )?;
    let addr = server.local_addr().unwrap_or(opts.bind);
    progress(DeployProgress::Listening(addr));
    let min_clients = cfg.federation.min_clients.clamp(1, live);
    progress(DeployProgress::Phase(format!(
        "waiting for {live} client(s) (at least {min_clients})"
    )));
    match server.wait_for_clients(live, opts.join_timeout) {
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
    let rounds = run.rounds_within_budget(cfg.federation.rounds);
    let local_steps = cfg.federation.local_steps;
    // Under secure aggregation the transport hands the strategy what the server learns (the
    // mean of the masked uploads), so the strategy runs without the simulation's rule; with
    // privacy too, the clients clip and add the noise (distributed DP) and the transport
    // accounts for it.
    let plain = RunConfig {
        secagg: None,
        privacy: if run.secagg.is_some() { None } else { run.privacy },
        ..run.clone()
    };
    let mut strategy =
        plain.server(&server_init, &infos, cfg.seed, covla_fed::privacy::NoiseSource::Os)?;
    let secure_sum = strategy.secure_sum();
    if run.secagg.is_some() {
        strategy = Box::new(covla_fed::SummedServer::new(strategy)?);
    }
    let mut coord = Coordinator {
        server: strategy,
        local_steps,
        min_clients,
        upload_dtype: cfg.federation.upload_dtype,
    };

    let ckpt_dir = run_dir.join("checkpoint");
    let metrics_path = run_dir.join("metrics.jsonl");
    let mut start_round = 0usize;
    let mut bytes = (0u64, 0u64);
    let mut wall_offset = 0.0;
    let mut client_rounds = BTreeMap::new();
    let mut dp_releases = 0;
    // Checkpointed every round (see below).
    if opts.resume && checkpoint::resumable(&ckpt_dir, &metrics_path, 1)? {
        let ck = checkpoint::load(&ckpt_dir, &label, 0)?;
        coord.server.restore(&ck.server)?;
        start_round = ck.round;
        bytes = (ck.bytes_down, ck.bytes_up);
        wall_offset = ck.wall_s;
        client_rounds = ck.client_rounds;
        dp_releases = ck.dp_releases;
        progress(DeployProgress::Phase(format!("{label}: resumed after round {start_round}")));
    }
    let report = |e: covla_report::MetricsError| RuntimeError::Report(e.to_string());
    let mut log = if start_round > 0 {
        MetricsLog::resume(&metrics_path, start_round as u64)
    } else {
        MetricsLog::create(&metrics_path)
    }
    .map_err(report)?;
    let mut transport = GrpcTransport::new(
        &server,
        ids.clone(),
        Duration::from_secs_f64(cfg.federation.round_deadline_s.max(1.0)),
        min_clients,
    );
    transport.client_rounds = client_rounds;
    transport.dp_releases = dp_releases;
    transport.secagg = run.secagg.map(|sa| covla_secagg::rule::SecAggConfig { seed: 0, ..sa });
    if run.secagg.is_some() {
        transport.weighted = run.privacy.is_none() && coord.server.weights_by_samples();
        transport.secure_sum = secure_sum;
        transport.dp = run.accountant();
    }
    let t_run = Instant::now();
    let mut round = start_round;
    while round < rounds {
        // Retried secure-aggregation attempts spend budget too, so the rounds counted up
        // front may be more than it allows.
        if !transport.budget_allows_a_release() {
            progress(DeployProgress::Phase(format!(
                "{label}: privacy budget spent after {} noised release(s); stopping at \
                 round {round}",
                transport.dp_releases
            )));
            break;
        }
        // A client revoked during the run leaves the aggregate (Co-VLA's stale mean) and the
        // checkpoints from this round on.
        for (i, id) in ids.iter().enumerate() {
            if !registry.knows(id) && coord.server.retire(i)? {
                progress(DeployProgress::Phase(format!(
                    "{label}: {id} was revoked; its contribution leaves the model from round {}",
                    round + 1
                )));
            }
        }
        let t0 = Instant::now();
        // The simulation's draw, so both ask the same clients each round.
        let participants = covla_fed::sim::sample_participants(
            n,
            cfg.federation.participation,
            &mut covla_fed::sim::rng(covla_tabletop::rng::derive_seed(seed, &[2, round as u64])),
        );
        let outcome = coord.round(&participants, &mut transport)?;
        transport.record(&outcome.report);
        round += 1;
        bytes.0 += outcome.bytes_down;
        bytes.1 += outcome.bytes_up;
        let rec = Record {
            run: label.clone(),
            round: round as u64,
            step: (round * local_steps) as u64,
            wall_s: wall_offset + t_run.elapsed().as_secs_f64(),
            values: {
                let mut v = round_values(&outcome);
                v.extend(std::mem::take(&mut transport.phase_metrics));
                v
            },
        };
        log.log(&rec).map_err(report)?;
        // Every round, whatever `runtime.checkpoint_every` says: a client can redo only the
        // one round a restarted server may not have checkpointed (see "Faults" above), and a
        // deployment's rounds are long next to writing the server state.
        {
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
                    client_rounds: transport.client_rounds.clone(),
                    dp_releases: transport.dp_releases,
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
    policy.store_mut().assign_paramset(&coord.server.global())?;
    crate::experiment::finish_lora(
        &mut policy,
        &run_dir.join("adapter"),
        &crate::experiment::init_name(cfg),
        crate::experiment::saves_adapter(run),
    )?;
    let policy_dir = run_dir.join("policy");
    let with_processors = match &opts.stats {
        Some(path) => {
            let stats = read_stats(path)?;
            model.save_policy(&policy_dir, &policy, &stats)?;
            true
        }
        None => {
            policy.save_bare(&policy_dir)?;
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
    let value = covla_data::meta::read_json(path)?;
    Ok(covla_data::meta::stats_from_json(path, &value)?)
}

fn round_values(o: &RoundOutcome) -> BTreeMap<String, f64> {
    // The server has no data, so instead of the global model's loss it logs each client's own.
    let mut v = o.values();
    for (i, m) in &o.client_metrics {
        if let Some(l) = m.get("train_loss") {
            v.insert(format!("client_{i:02}_train_loss"), *l);
        }
    }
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
    /// How long one outage may last (server down, restarting, or restarted and no longer
    /// knowing this client) before the client gives up; zero: fail at the first error.
    pub reconnect: Duration,
    /// Fault injection for tests: on receiving its Nth training task the client neither trains nor
    /// uploads, and blocks (still heartbeating) until it is killed.
    pub hang_after_task: Option<usize>,
    /// Fault injection for tests: the process exits with [`CRASH_EXIT_CODE`] at this point
    /// of its Nth training task (secure aggregation's other phases are not counted), as a
    /// kill would stop it.
    pub crash_at: Option<(ClientCrash, usize)>,
    /// Fault injection for tests: a hostile client whose secure-aggregation answers of one
    /// phase are wrong, to show that the server leaves it out instead of failing the round.
    pub garble: Option<Garble>,
    /// The federation's `meta/stats.json` (the file the server saves its processors from), so
    /// every site normalises alike; `None`: this site's own dataset's stats.
    pub stats: Option<PathBuf>,
}

/// Which secure-aggregation answer a hostile test client spoils ([`ClientRunOptions::garble`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Garble {
    /// Keys advertising one public key twice (the mask-agreement key replaced by the
    /// share-encryption key), as a client replaying a key would.
    Keys,
    /// Shares cut by one byte: they do not parse.
    Shares,
    /// A byte of the unmasking answer's last share flipped (in a round without dropouts): it
    /// parses, but rebuilds a wrong secret.
    Unmasking,
}

impl std::str::FromStr for Garble {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "keys" => Ok(Self::Keys),
            "shares" => Ok(Self::Shares),
            "unmasking" => Ok(Self::Unmasking),
            _ => Err(format!("{s:?}: one of keys, shares, unmasking")),
        }
    }
}

/// Exit status of a client stopped by [`ClientRunOptions::crash_at`].
pub const CRASH_EXIT_CODE: i32 = 86;

/// Where [`ClientRunOptions::crash_at`] stops a client within a round.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClientCrash {
    /// After local training, before the state is saved.
    Trained,
    /// After the state is saved, before the upload.
    Saved,
    /// After the server accepted the upload.
    Uploaded,
}

impl std::str::FromStr for ClientCrash {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "trained" => Ok(Self::Trained),
            "saved" => Ok(Self::Saved),
            "uploaded" => Ok(Self::Uploaded),
            _ => Err(format!("crash point {s:?}: one of trained, saved, uploaded")),
        }
    }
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
/// The state from before the latest answered round: a server resumed from the checkpoint
/// before that round asks for it again, and the client must start it from here.
const PREV_STATE_FILE: &str = "client_state.prev.safetensors";
const K_INDEX: &str = "deploy.index";
const K_ROUND: &str = "deploy.hub_round";
/// First pause between reconnection attempts; it doubles up to [`MAX_BACKOFF`].
const FIRST_BACKOFF: Duration = Duration::from_millis(250);
/// Longest pause between reconnection attempts.
const MAX_BACKOFF: Duration = Duration::from_secs(4);

fn save_client_state(
    dir: &Path,
    file: &str,
    index: usize,
    state: &StrategyState,
    hub_round: u64,
) -> crate::Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| RuntimeError::io(dir, e))?;
    let mut st = state.clone();
    st.scalars.insert(K_INDEX.into(), index as f64);
    st.scalars.insert(K_ROUND.into(), hub_round as f64);
    let (set, meta) = st.flatten()?;
    // covla-params saves through covla-fs: never half-written, and the rename is durable
    // before the upload that depends on it leaves.
    st::save(&set, &meta, &dir.join(file))?;
    Ok(())
}

fn load_client_state(dir: &Path, file: &str) -> crate::Result<Option<(StrategyState, usize, u64)>> {
    let path = dir.join(file);
    if !path.is_file() {
        return Ok(None);
    }
    let (set, meta) = st::load(&path)
        .map_err(|e| RuntimeError::Checkpoint(format!("{}: {e}", path.display())))?;
    let mut st = StrategyState::unflatten(&set, &meta)?;
    let mut take = |k: &str| {
        st.scalars
            .remove(k)
            .ok_or_else(|| RuntimeError::Checkpoint(format!("{}: lacks `{k}`", path.display())))
    };
    let (index, round) = (take(K_INDEX)? as usize, take(K_ROUND)? as u64);
    Ok(Some((st, index, round)))
}

/// Whether a failed call may succeed once the server is back: it is down or restarting
/// (refused connections, reset streams), or it restarted and no longer knows this client
/// (its hub answers "join first"), or it asks the client to slow down (RESOURCE_EXHAUSTED).
/// Refused credentials, versions or uploads are final.
pub fn is_transient(e: &NetError) -> bool {
    use tonic::Code;
    match e {
        NetError::Transport { .. } => true,
        NetError::Rpc { status, .. } => match status.code() {
            // Unknown and Internal are what hyper and h2 report for a connection cut
            // mid-stream; the server's own errors use the other codes.
            Code::Unavailable
            | Code::Unknown
            | Code::Internal
            | Code::Cancelled
            | Code::Aborted
            | Code::DeadlineExceeded
            // The server's rate limits (joins per minute, NextTask calls): back off, retry.
            | Code::ResourceExhausted => true,
            Code::FailedPrecondition => status.message() == "join first",
            _ => false,
        },
        _ => false,
    }
}

/// The client's states after the rounds it answered last, oldest first, at most two, each
/// with its hub round (0: the state before any round). Each task names the round whose
/// upload the server last aggregated from this client, and the round starts from the state
/// after that one: a round asked again (by a server resumed from an older checkpoint), an
/// upload lost in a crash or refused, all start from the state the server holds.
#[derive(Debug, Default)]
struct History {
    entries: Vec<(u64, StrategyState)>,
}

impl History {
    /// The state after hub round `round`.
    fn at(&self, round: u64) -> Option<&StrategyState> {
        self.entries.iter().find(|(r, _)| *r == round).map(|(_, st)| st)
    }

    /// Drops the states after `round` (the newest the server aggregated): their uploads were
    /// lost, refused, or belong to rounds the server is redoing. Returns their rounds.
    fn keep_through(&mut self, round: u64) -> Vec<u64> {
        let dropped = self.entries.iter().map(|e| e.0).filter(|r| *r > round).collect();
        self.entries.retain(|(r, _)| *r <= round);
        dropped
    }

    /// Records the state after `round`; states of later rounds belong to a timeline the
    /// server abandoned.
    fn push(&mut self, round: u64, state: StrategyState) {
        self.entries.retain(|(r, _)| *r < round);
        self.entries.push((round, state));
        let extra = self.entries.len().saturating_sub(2);
        self.entries.drain(..extra);
    }

    fn oldest(&self) -> u64 {
        self.entries.first().map_or(0, |e| e.0)
    }

    fn rounds(&self) -> Vec<u64> {
        self.entries.iter().map(|e| e.0).collect()
    }

    /// Writes both states, the older first: a crash between the two writes leaves the
    /// previous pair's newer state as the older one, which is still a state the server knows.
    fn save(&self, dir: &Path, index: usize) -> crate::Result<()> {
        let files = [PREV_STATE_FILE, STATE_FILE];
        let skip = files.len().saturating_sub(self.entries.len());
        for (file, (round, state)) in files.iter().skip(skip).zip(&self.entries) {
            save_client_state(dir, file, index, state, *round)?;
        }
        Ok(())
    }
}

/// Connects and joins, retrying transient failures with exponential backoff for at most
/// `budget`.
fn join_with_retry(
    credential: &ClientCredential,
    num_samples: u64,
    max_payload: u64,
    budget: Duration,
    progress: &mut dyn FnMut(DeployProgress),
) -> DeployResult<(BlockingFedClient, covla_net::JoinInfo)> {
    let give_up = Instant::now() + budget;
    let mut pause = FIRST_BACKOFF;
    loop {
        let options = ClientOptions { max_payload_bytes: max_payload, ..ClientOptions::default() };
        let attempt = BlockingFedClient::connect(credential, options)
            .and_then(|mut c| c.join(num_samples, "").map(|info| (c, info)));
        let e = match attempt {
            Ok(joined) => return Ok(joined),
            Err(e) => e,
        };
        let left = give_up.saturating_duration_since(Instant::now());
        if !is_transient(&e) || left.is_zero() {
            return Err(e.into());
        }
        let wait = pause.min(left);
        progress(DeployProgress::Phase(format!(
            "server unreachable ({e}); retrying in {:.2} s",
            wait.as_secs_f64()
        )));
        std::thread::sleep(wait);
        pause = (pause * 2).min(MAX_BACKOFF);
    }
}

/// Runs a federated client of run `run_label`: joins the credential's server, answers each
/// round's task with the run's client strategy on its own data, and returns at STOP.
///
/// A transient failure (see [`is_transient`]) makes it reconnect and join again, for up to
/// `opts.reconnect` per outage. A server resumed from its checkpoint may ask again for a
/// round this client already answered (it crashed before checkpointing that round); the
/// client then starts the round again from its state before it, which it keeps (in memory and
/// in the state folder) for that reason, so no round is lost or applied twice.
pub fn run_client(
    cfg: &ExperimentConfig,
    run_label: &str,
    credential: &ClientCredential,
    opts: &ClientRunOptions,
    progress: &mut dyn FnMut(DeployProgress),
) -> DeployResult<ClientSummary> {
    nn::set_num_threads(cfg.runtime.threads.max(1));
    let run = find_run(cfg, run_label)?;
    let model = model_setup(cfg)?;
    let data = ClientData::open(
        &opts.data_dir,
        model.chunk_size(),
        cfg.data.heldout_fraction,
        cfg.seed,
        None,
    )?;
    let frames = match opts.task {
        Some(i) => vec![(data.dataset_of(i)?.clone(), data.train_frames(i)?)],
        None => data.pooled_frames()?,
    };
    let tokenizer = Arc::new(model.language_tokenizer()?);
    let host_norm = match &opts.stats {
        Some(p) => covla_data::normalize::Normalizer::new(&read_stats(p)?, &model.host_modes()?)?,
        None => data.host_normalizer(&model.host_modes()?)?,
    };
    let device = resolve_devices(&cfg.runtime.devices)?.first().copied().unwrap_or_default();
    let seed = cfg.seed;
    let total_local = run.rounds_within_budget(cfg.federation.rounds) * cfg.federation.local_steps;
    let mut worker = DeviceWorker {
        device,
        trainer: VlaTrainer::new(
            model.initial_policy(cfg, run, device)?,
            SourceSlot::default(),
            train_settings(cfg, total_local, seed),
        ),
    };
    let (init, server_view) = crate::experiment::federated_init(&worker.trainer.policy, run)?;
    let max_payload = exchange_limit(&server_view, run)?;
    drop(server_view);
    let mut history = History::default();
    let mut saved_index = None;
    if let Some(d) = &opts.state_dir {
        for file in [PREV_STATE_FILE, STATE_FILE] {
            if let Some((st, index, round)) = load_client_state(d, file)? {
                if saved_index.is_some_and(|i| i != index) {
                    return Err(RuntimeError::Checkpoint(format!(
                        "{}: the state files are of different clients",
                        d.display()
                    ))
                    .into());
                }
                saved_index = Some(index);
                history.push(round, st);
            }
        }
    }
    let num_samples: u64 = frames.iter().map(|(_, f)| f.len() as u64).sum();
    let rejoin = |progress: &mut dyn FnMut(DeployProgress)| {
        join_with_retry(credential, num_samples, max_payload, opts.reconnect, progress)
    };
    let (mut client, info) = rejoin(progress)?;
    progress(DeployProgress::Phase(format!(
        "joined run {} as {} with {num_samples} samples{}",
        info.run_id,
        info.client_id,
        if history.entries.is_empty() {
            String::new()
        } else {
            format!(", states after rounds {:?} restored", history.rounds())
        }
    )));
    let mut node: Option<ClientNode> = None;
    // The hub round whose state the node holds (None: fresh, or unknown after a failure).
    let mut node_round: Option<u64> = None;
    // A restarted client (or server) may owe the round after its oldest state again.
    let mut after_round = history.oldest();
    let mut answered = 0usize;
    let mut received = 0usize;
    let mut frames = Some(frames);
    let mut phases = crate::secure::ClientPhases::new(run.privacy, run.strategy.secure_sum());
    loop {
        if opts.stop_after.is_some_and(|s| answered >= s) {
            return Ok(ClientSummary {
                index: node.map(|n| n.id),
                rounds: answered,
                stopped: false,
            });
        }
        let (round, task) = match client.next_task(after_round) {
            Ok(Assignment::Stop) => break,
            Ok(Assignment::Task { round, task }) => (round, task),
            Err(e) if is_transient(&e) && !opts.reconnect.is_zero() => {
                progress(DeployProgress::Phase(format!("lost the server ({e}); reconnecting")));
                drop(client);
                client = rejoin(progress)?.0;
                after_round = after_round.min(history.oldest());
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        if round == 0 {
            return Err(RuntimeError::Protocol("a task for hub round 0".into()).into());
        }
        let phase = matches!(
            task.kind,
            TaskKind::SecAggKeys | TaskKind::SecAggShares | TaskKind::SecAggUnmask
        );
        // A secure-aggregation phase is answered here. So is a training task of a session this
        // client does not hold (it restarted mid-round): at once and empty, without training,
        // so the server counts it as dropped instead of waiting for the deadline.
        let answer = if phase {
            let mut a = phases.answer(task.kind, &task.secagg);
            if let Ok(bytes) = &mut a {
                match (opts.garble, task.kind) {
                    (Some(Garble::Keys), TaskKind::SecAggKeys) => {
                        // The message ends with the two public keys and the commitment.
                        if let Some(at) = bytes.len().checked_sub(96) {
                            bytes.copy_within(at..at + 32, at + 32);
                        }
                    }
                    (Some(Garble::Shares), TaskKind::SecAggShares) => {
                        bytes.pop();
                    }
                    (Some(Garble::Unmasking), TaskKind::SecAggUnmask) => {
                        // The answer ends with its last share of a survivor's secret, then
                        // the (two-byte) count of shares for dropped clients, 0 without any.
                        let n = bytes.len();
                        if let Some(b) = n.checked_sub(3).and_then(|i| bytes.get_mut(i)) {
                            *b ^= 0x5a;
                        }
                    }
                    _ => {}
                }
            }
            Some(a)
        } else if task.secagg.is_empty() {
            None
        } else {
            phases.receive(&task.secagg).err().map(Err)
        };
        if let Some(answer) = answer {
            let payload = answer.unwrap_or_else(|e| {
                progress(DeployProgress::Phase(format!("round {round}: {e}; answering empty")));
                Vec::new()
            });
            after_round = round;
            match client.upload(round, payload, &BTreeMap::new()) {
                Ok(()) | Err(NetError::Rejected { .. }) => {}
                Err(e) if is_transient(&e) && !opts.reconnect.is_zero() => {
                    progress(DeployProgress::Phase(format!(
                        "round {round}: answer failed ({e}); reconnecting"
                    )));
                    drop(client);
                    client = rejoin(progress)?.0;
                    after_round = history.oldest();
                }
                Err(e) => return Err(e.into()),
            }
            continue;
        }
        received += 1;
        if opts.hang_after_task == Some(received) {
            progress(DeployProgress::Phase(format!(
                "fault injection: holding the task of round {round} until killed"
            )));
            loop {
                std::thread::sleep(Duration::from_secs(3600));
            }
        }
        let crash = |point: ClientCrash, progress: &mut dyn FnMut(DeployProgress)| {
            if opts.crash_at == Some((point, received)) {
                progress(DeployProgress::Phase(format!(
                    "fault injection: crashing at {point:?} in round {round}"
                )));
                // Exits at once, as a kill would stop it: no later line of this loop runs
                // (exit skips destructors; nothing is buffered that a kill would lose).
                std::process::exit(CRASH_EXIT_CODE);
            }
        };
        let n = match &mut node {
            Some(n) => n,
            None => {
                let index = usize::try_from(task.slot).map_err(|_| {
                    RuntimeError::Protocol(format!("federation slot {} out of range", task.slot))
                })?;
                if let Some(saved) = saved_index.filter(|s| *s != index) {
                    return Err(RuntimeError::Checkpoint(format!(
                        "the saved state is client {saved}'s, the server addresses this \
                         credential as client {index}"
                    ))
                    .into());
                }
                let src = DatasetSource::of_parts(
                    frames.take().unwrap_or_default(),
                    sampler_config(cfg, &host_norm, index),
                    tokenizer.clone(),
                    device,
                )?
                .renamed(model.rename.clone())
                .with_steps(model.steps_for(index)?);
                let num_samples = covla_policies::train::BatchSource::num_samples(&src);
                let fresh = ClientNode {
                    id: index,
                    strategy: run.strategy.client(index)?,
                    source: Some(src),
                    params: init.clone(),
                    trainer_state: client_seed_state(index),
                    num_samples,
                };
                if history.entries.is_empty() {
                    history.push(0, fresh.state()?);
                    node_round = Some(0);
                }
                node.insert(fresh)
            }
        };
        // The server says which of this client's states it holds (its last aggregated
        // upload); states after it were never aggregated and are dropped, so the client's
        // state and the server's view of it agree after any crash on either side.
        let base_round = task.base_round;
        if base_round >= round {
            return Err(RuntimeError::Protocol(format!(
                "the task for round {round} builds on this client's round {base_round}"
            ))
            .into());
        }
        let dropped = history.keep_through(base_round);
        let Some(base) = history.at(base_round) else {
            return Err(RuntimeError::Checkpoint(format!(
                "the server holds this client's state after round {base_round}, but this \
                 client keeps its states after rounds {:?} only (was its state folder lost, \
                 or the server resumed from an older checkpoint?)",
                history.rounds()
            ))
            .into());
        };
        if dropped.contains(&round) {
            progress(DeployProgress::Phase(format!(
                "round {round} again (its upload never reached the server's model): starting \
                 from the state after round {base_round}"
            )));
        } else if !dropped.is_empty() {
            progress(DeployProgress::Phase(format!(
                "round {round}: starting from the state after round {base_round}, which the \
                 server holds (the states after rounds {dropped:?} were never aggregated)"
            )));
        }
        if node_round != Some(base_round) {
            n.restore(base)?;
        }
        let msg = TaskMsg {
            round: if task.secagg.is_empty() {
                round - 1
            } else {
                crate::secure::strategy_round(round)
            },
            steps: task.steps as usize,
            client: n.id,
            payload: task.payload,
            upload_dtype: cfg.federation.upload_dtype,
        };
        let result = if task.secagg.is_empty() {
            n.handle(&msg, &mut worker)?
        } else {
            let mut r = n.handle_with(&msg, &mut worker, |up, bc| phases.mask(up, bc))?;
            r.metrics = phases.clear_metrics(&r.metrics);
            r
        };
        crash(ClientCrash::Trained, progress);
        history.push(round, n.state()?);
        node_round = Some(round);
        after_round = round;
        // Saved before the upload: once the server has the upload, the state it came from
        // is on disk; a crash before the upload lands leaves a state the next task's base
        // round tells the client to drop.
        if let Some(d) = &opts.state_dir {
            history.save(d, n.id)?;
        }
        crash(ClientCrash::Saved, progress);
        match client.upload(round, result.payload, &result.metrics) {
            Ok(()) => {
                crash(ClientCrash::Uploaded, progress);
                answered += 1;
                // Under secure aggregation hub rounds count phases and attempts too.
                let what = if task.secagg.is_empty() {
                    String::new()
                } else {
                    format!(
                        " (round {} of the run, masked)",
                        crate::secure::strategy_round(round) + 1
                    )
                };
                progress(DeployProgress::Phase(format!(
                    "round {round}{what}: uploaded ({:.1} s of local training)",
                    result.metrics.get("time_train_s").copied().unwrap_or(0.0)
                )));
            }
            Err(NetError::Rejected { reason, .. }) => {
                // The next task's base round tells where to start from.
                progress(DeployProgress::Phase(format!("round {round}: upload refused: {reason}")));
            }
            Err(e) if is_transient(&e) && !opts.reconnect.is_zero() => {
                // The server may or may not have taken it. Keeping the new state is right if it
                // did (it asks for the next round) and harmless if it did not and restarts
                // (it asks for this round again, which starts from the state before).
                progress(DeployProgress::Phase(format!(
                    "round {round}: upload failed ({e}); reconnecting"
                )));
                drop(client);
                client = rejoin(progress)?.0;
                after_round = history.oldest();
            }
            Err(e) => return Err(e.into()),
        }
    }
    Ok(ClientSummary { index: node.map(|n| n.id), rounds: answered, stopped: true })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn marked(v: f64) -> StrategyState {
        let mut st = StrategyState::default();
        st.scalars.insert("mark".into(), v);
        st
    }

    fn mark(h: &History, round: u64) -> Option<f64> {
        h.at(round).map(|st| st.scalars["mark"])
    }

    #[test]
    fn a_round_starts_from_the_state_the_server_holds() {
        let mut h = History::default();
        h.push(0, marked(0.0));
        h.push(1, marked(1.0));
        h.push(2, marked(2.0));
        // Two states kept: after rounds 1 and 2.
        assert_eq!(h.rounds(), vec![1, 2]);
        assert_eq!(mark(&h, 2), Some(2.0));
        // A server resumed after round 1 (or one that never got round 2's upload) asks for
        // round 2 or 3 on round 1: the state after round 2 is dropped.
        assert_eq!(h.keep_through(1), vec![2]);
        assert_eq!(mark(&h, 1), Some(1.0));
        assert_eq!(h.rounds(), vec![1]);
        h.push(3, marked(3.0));
        assert_eq!(h.rounds(), vec![1, 3]);
        // The server aggregated round 3: nothing is dropped, both states stay.
        assert_eq!(h.keep_through(3), Vec::<u64>::new());
        assert_eq!(h.rounds(), vec![1, 3]);
        // A base older than every state kept is not there.
        assert_eq!(h.keep_through(0), vec![1, 3]);
        assert_eq!(mark(&h, 0), None);
    }

    #[test]
    fn only_outages_are_transient() {
        let rpc = |status| NetError::Rpc { call: "NextTask", status: Box::new(status) };
        assert!(is_transient(&rpc(tonic::Status::unavailable("connection refused"))));
        assert!(is_transient(&rpc(tonic::Status::unknown("transport error"))));
        assert!(is_transient(&rpc(tonic::Status::failed_precondition("join first"))));
        assert!(is_transient(&rpc(tonic::Status::resource_exhausted("30 joins per minute"))));
        assert!(!is_transient(&rpc(tonic::Status::failed_precondition("protocol version 2"))));
        assert!(!is_transient(&rpc(tonic::Status::unauthenticated("invalid credentials"))));
        assert!(!is_transient(&NetError::Rejected { round: 1, reason: "late".into() }));
    }
}
