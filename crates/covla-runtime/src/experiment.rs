//! `covla simulate`: every run of an experiment, one after another, each a federation of
//! in-process clients over the [`InMemory`] transport (the centralized run is one client
//! holding the pooled data), with per-round metrics, checkpoints, the trained policy saved as a
//! LeRobot folder, closed-loop evaluation on the tabletop, and a report.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use covla_data::sampler::SamplerConfig;
use covla_fed::{ClientInfo, StrategyConfig, StrategyState};
use covla_params::ParamSet;
use covla_policies::lora::LoraModel;
use covla_policies::nn::{self, Device};
use covla_policies::smolvla::Batch;
use covla_policies::tabletop::TabletopVla;
use covla_policies::tokenizer::LanguageTokenizer;
use covla_policies::train::{AdamWConfig, CosineWarmup, TrainSettings, VlaTrainer};
use covla_policies::vla::VlaPolicy;
use covla_report::{EventWriter, MetricsLog, Record};
use covla_tabletop::{EvalReport, RandomPolicy};
use serde::Serialize;

use covla_policies::write_atomic;

use crate::checkpoint;
use crate::config::{DataSource, ExperimentConfig, RunConfig};
use crate::coordinator::{Coordinator, InMemory, RoundOutcome};
use crate::data::{ClientData, DemoStamp, ensure_demos};
use crate::model::ModelSetup;
use crate::node::{ClientNode, DeviceWorker, SourceSlot};
use crate::source::DatasetSource;
use crate::{Result, RuntimeError};

/// Something worth telling the user while an experiment runs.
#[derive(Debug, Clone)]
pub enum Progress {
    /// A phase started (data, a run's evaluation, the report).
    Phase(String),
    /// A round of `run` finished.
    Round {
        /// Run label.
        run: String,
        /// Round (from 1).
        round: usize,
        /// Rounds in the run.
        rounds: usize,
        /// Mean global-model loss over the clients' data.
        loss: f64,
        /// Seconds the round took.
        seconds: f64,
    },
}

/// Options of one invocation.
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Continue each run from its checkpoint when one exists.
    pub resume: bool,
    /// Only these run labels (empty: all).
    pub only: Vec<String>,
    /// Stop after this many rounds of each run (a crash test; the run stays resumable).
    pub stop_after_rounds: Option<usize>,
}

/// One run's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct RunSummary {
    /// Label.
    pub label: String,
    /// Strategy name.
    pub strategy: String,
    /// Rounds done.
    pub rounds: usize,
    /// Final mean global-model loss over the clients' data.
    pub final_loss: f64,
    /// Closed-loop success rate over the suite (None without evaluation).
    pub success_rate: Option<f64>,
    /// Per-task success.
    pub task_success: Vec<(String, f64)>,
    /// Closed-loop episodes run, and how many succeeded (0 and 0 without evaluation).
    pub episodes: usize,
    /// See `episodes`.
    pub successes: usize,
    /// Bytes sent to / received from clients over the run.
    pub bytes_down: u64,
    /// See `bytes_down`.
    pub bytes_up: u64,
    /// Training wall time.
    pub train_seconds: f64,
    /// The saved policy.
    pub policy_dir: PathBuf,
    /// Extra results: for SoRA, the ranks kept after pruning (`sora_kept_rank_total` of
    /// `sora_rank_total`, `sora_kept_fraction`; the adapter parameters kept,
    /// `sora_kept_param_fraction`), and the saved adapter's size (`adapter_bytes`).
    pub metrics: BTreeMap<String, f64>,
}

/// The experiment's outcome.
#[derive(Debug, Clone, Serialize)]
pub struct ExperimentSummary {
    /// Name.
    pub name: String,
    /// Output folder.
    pub out_dir: PathBuf,
    /// Each run.
    pub runs: Vec<RunSummary>,
    /// The random policy's success (the floor), when evaluated.
    pub random_success: Option<f64>,
    /// The markdown report.
    pub report_path: PathBuf,
}

/// Everything the runs share: data split, model, tokenizer, normalisation.
pub struct Prepared {
    /// Clients' data.
    pub data: ClientData,
    /// The model every run starts from.
    pub model: ModelSetup,
    /// Tokenizer.
    pub tokenizer: Arc<LanguageTokenizer>,
    /// Devices the clients share.
    pub devices: Vec<Device>,
}

/// Resolves `runtime.devices`.
pub fn resolve_devices(names: &[String]) -> Result<Vec<Device>> {
    let mut out = Vec::new();
    for n in names {
        if n == "auto" {
            let k = nn::cuda_device_count();
            if k == 0 {
                out.push(Device::Cpu);
            } else {
                out.extend((0..k).map(Device::Cuda));
            }
        } else {
            out.push(Device::parse(n).ok_or_else(|| {
                RuntimeError::Config(format!("runtime.devices: `{n}` is not cpu, cuda or cuda:N"))
            })?);
        }
    }
    Ok(out)
}

/// Records or opens the data and builds the model config for it.
pub fn prepare(cfg: &ExperimentConfig, progress: &mut dyn FnMut(Progress)) -> Result<Prepared> {
    let out = cfg.out_dir();
    let (roots, tabletop) = match cfg.data.source {
        DataSource::Tabletop => {
            let robots: Vec<Option<&str>> = if cfg.data.embodiments.is_empty() {
                vec![None]
            } else {
                cfg.data.embodiments.iter().map(|e| Some(e.as_str())).collect()
            };
            let mut roots = Vec::new();
            for (k, robot) in robots.into_iter().enumerate() {
                let (root, seed, resolution) = match robot {
                    None => (
                        cfg.data
                            .path
                            .clone()
                            .unwrap_or_else(|| out.join("data").join(cfg.data.suite.name())),
                        cfg.seed,
                        cfg.data.resolution,
                    ),
                    Some(name) => (
                        cfg.data
                            .path
                            .clone()
                            .unwrap_or_else(|| out.join("data"))
                            .join(format!("{}-{name}", cfg.data.suite.name())),
                        // Each robot records its own episodes, as separate labs would.
                        cfg.seed.wrapping_add(1_000_003 * k as u64),
                        covla_tabletop::embodiment::builtin(name)?.resolution,
                    ),
                };
                let stamp = DemoStamp {
                    suite: cfg.data.suite,
                    episodes_per_task: cfg.data.episodes_per_task,
                    seed,
                    resolution,
                    embodiment: robot.map(str::to_owned),
                };
                progress(Progress::Phase(format!("expert demonstrations in {}", root.display())));
                ensure_demos(&stamp, &root)?;
                roots.push(root);
            }
            (roots, true)
        }
        DataSource::Lerobot => {
            let p = cfg.data.path.clone().ok_or_else(|| {
                RuntimeError::Config("data.source = \"lerobot\" needs data.path".into())
            })?;
            (vec![p], false)
        }
    };
    let model = ModelSetup::resolve(cfg, tabletop, &roots[0])?;
    let data = if cfg.data.embodiments.is_empty() {
        ClientData::open(
            &roots[0],
            model.chunk_size(),
            cfg.data.heldout_fraction,
            cfg.seed,
            cfg.data.clients,
        )?
    } else {
        ClientData::open_by_dataset(
            &roots,
            model.chunk_size(),
            cfg.data.heldout_fraction,
            cfg.seed,
        )?
    };
    let tokenizer = Arc::new(model.language_tokenizer()?);
    let devices = resolve_devices(&cfg.runtime.devices)?;
    Ok(Prepared { data, model, tokenizer, devices })
}

/// Local-training settings of a run with `total_steps` optimiser steps per client.
pub fn train_settings(cfg: &ExperimentConfig, total_steps: usize, seed: u64) -> TrainSettings {
    let t = &cfg.train;
    TrainSettings {
        adamw: AdamWConfig {
            lr: t.lr,
            betas: t.betas,
            eps: 1e-8,
            weight_decay: t.weight_decay,
            grad_clip_norm: t.grad_clip_norm,
        },
        schedule: Some(CosineWarmup {
            peak_lr: t.lr,
            decay_lr: t.decay_lr,
            warmup_steps: t.warmup_steps,
            decay_steps: total_steps.max(1),
        }),
        grad_accumulation: 1,
        noise_seed: Some(seed),
    }
}

/// The sampler of client `client` (`usize::MAX`: the centralized run's pooled data).
pub fn sampler_config(
    cfg: &ExperimentConfig,
    host_norm: &covla_data::normalize::Normalizer,
    client: usize,
) -> SamplerConfig {
    SamplerConfig {
        batch_size: cfg.train.batch_size,
        seed: covla_tabletop::rng::derive_seed(cfg.seed, &[1, client as u64]),
        num_workers: cfg.data.loader_workers,
        normalizer: Some(host_norm.clone()),
        ..SamplerConfig::default()
    }
}

/// Redraws every LoRA A from the seed on the host, with a stream per tensor name (PEFT's
/// kaiming-uniform, U(−1/√in, 1/√in)): `add_lora` draws from libtorch's global generator,
/// which other threads (or a second model being built) may advance between a `manual_seed`
/// and the draw, and a server and its clients in other processes must agree on A. B stays
/// zero and gates one, so the adapted model starts as the base, as in PEFT.
pub(crate) fn seed_adapters(p: &mut VlaPolicy, seed: u64) -> Result<()> {
    let adapters = p.adapter_params()?;
    let mut redrawn = ParamSet::new();
    for (name, t) in adapters.iter() {
        if !name.ends_with(covla_fed::lora::A_SUFFIX) {
            continue;
        }
        let &[_, fan_in] = t.shape() else {
            return Err(RuntimeError::Config(format!("`{name}` is not a matrix: {:?}", t.shape())));
        };
        let bound = 1.0 / (fan_in.max(1) as f64).sqrt();
        let h = name.bytes().fold(0xcbf2_9ce4_8422_2325_u64, |h, b| {
            (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
        });
        let mut rng =
            covla_tabletop::rng::SplitMix64::new(covla_tabletop::rng::derive_seed(seed, &[3, h]));
        let vals: Vec<f64> =
            (0..t.numel()).map(|_| (2.0 * f64::from(rng.next_f32()) - 1.0) * bound).collect();
        redrawn.insert(
            name,
            t.shape().to_vec(),
            t.role(),
            covla_params::Data::from_f64(t.dtype(), &vals),
        )?;
    }
    p.store_mut().assign_paramset(&redrawn)?;
    Ok(())
}

/// What a run exchanges and what its server starts from: the trainable variables (x^0 of
/// every client; LoRA A/B and SoRA gates when adapters are on), and for FLoRA, which merges
/// the clients' stacked adapters into the base every round, also the frozen base weights of
/// the adapted layers.
pub fn federated_init(policy: &VlaPolicy, run: &RunConfig) -> Result<(ParamSet, ParamSet)> {
    let params = policy.store().to_paramset(|_, p| p.trainable)?;
    let server = if matches!(run.strategy, StrategyConfig::Flora(_)) {
        let bases: std::collections::BTreeSet<String> = covla_fed::lora::modules(&params)?
            .iter()
            .map(covla_fed::lora::LoraModule::base)
            .collect();
        policy.store().to_paramset(|n, p| p.trainable || bases.contains(n))?
    } else {
        params.clone()
    };
    Ok((params, server))
}

/// Turns a trained policy whose adapters hold the run's result into the folder's form: the
/// PEFT adapter saved into `adapter_dir` (SoRA: zero-gated ranks pruned), then the adapters
/// merged into the base so the policy folder is a plain SmolVLA or X-VLA. Returns metrics for the
/// summary (SoRA: the kept ranks); does nothing without adapters.
pub fn finish_lora(
    policy: &mut VlaPolicy,
    adapter_dir: &Path,
    base_name: &str,
    save_adapter: bool,
) -> Result<BTreeMap<String, f64>> {
    let mut metrics = BTreeMap::new();
    let adapters = policy.adapter_params()?;
    if adapters.is_empty() {
        return Ok(metrics);
    }
    // Gates that trained (the frozen prefix-only adapters keep theirs at 1 and B at 0).
    let trained = policy
        .store()
        .to_paramset(|n, p| p.trainable && covla_policies::smolvla::policy::is_adapter_key(n))?;
    let ranks = covla_policies::lora::gate_ranks(&trained);
    if !ranks.is_empty() {
        let full: usize = trained
            .iter()
            .filter(|(n, _)| n.ends_with(covla_fed::lora::GATE_SUFFIX))
            .map(|(_, t)| t.numel())
            .sum();
        let kept: usize = ranks.values().sum();
        metrics.insert("sora_rank_total".into(), full as f64);
        metrics.insert("sora_kept_rank_total".into(), kept as f64);
        metrics.insert("sora_kept_fraction".into(), kept as f64 / full.max(1) as f64);
        metrics.insert(
            "sora_modules_pruned_away".into(),
            ranks.values().filter(|r| **r == 0).count() as f64,
        );
        // A rank of a layer carries a row of A, a column of B and its gate: in + out + 1
        // values, so the parameters kept weigh each layer's ranks by its size.
        let (mut kept_params, mut all_params) = (0usize, 0usize);
        for (key, &r) in &ranks {
            let a = trained.get(&format!("{key}{}", covla_fed::lora::A_SUFFIX));
            let b = trained.get(&format!("{key}{}", covla_fed::lora::B_SUFFIX));
            if let (Some(a), Some(b)) = (a, b) {
                let per_rank = a.shape().get(1).copied().unwrap_or(0)
                    + b.shape().first().copied().unwrap_or(0)
                    + 1;
                let full_rank = a.shape().first().copied().unwrap_or(0);
                kept_params += r * per_rank;
                all_params += full_rank * per_rank;
            }
        }
        metrics.insert("sora_adapter_params_kept".into(), kept_params as f64);
        metrics.insert("sora_adapter_params_total".into(), all_params as f64);
        metrics.insert(
            "sora_kept_param_fraction".into(),
            kept_params as f64 / all_params.max(1) as f64,
        );
    }
    if save_adapter && (ranks.is_empty() || ranks.values().any(|r| *r > 0)) {
        save_adapter_atomic(policy, adapter_dir, base_name)?;
        let file = adapter_dir.join("adapter_model.safetensors");
        let bytes = std::fs::metadata(&file).map_err(|e| RuntimeError::io(&file, e))?.len();
        metrics.insert("adapter_bytes".into(), bytes as f64);
    }
    // Zero gates contribute nothing to B·diag(g)·A, so merging the unpruned adapter equals
    // merging the pruned one.
    policy.merge_lora()?;
    Ok(metrics)
}

/// `save_peft_adapter` through `covla_policies::write_dir_atomic` (built beside, swapped in).
fn save_adapter_atomic(policy: &mut VlaPolicy, dir: &Path, base_name: &str) -> Result<()> {
    Ok(covla_policies::write_dir_atomic(dir, |tmp| policy.save_peft_adapter(tmp, base_name))?)
}

/// Deterministic evaluation inputs of one client: a fixed batch, and the seed of the noise
/// and times its loss draws (the same every round).
pub(crate) struct EvalProbe {
    batch: Batch,
    seed: u64,
}

fn probe(src: &DatasetSource, size: usize, seed: u64) -> Result<EvalProbe> {
    Ok(EvalProbe { batch: src.fixed_batch(size)?, seed })
}

/// Every client's evaluation probe, seeded with the experiment's seed (what a run that
/// trains nothing evaluates: the pretrained row, the cross-task matrix).
pub(crate) fn client_probes(
    cfg: &ExperimentConfig,
    prep: &Prepared,
    host_norm: &covla_data::normalize::Normalizer,
    device: Device,
) -> Result<Vec<EvalProbe>> {
    (0..prep.data.clients.len())
        .map(|c| {
            let src = data_source(cfg, prep, host_norm, Some(c), device)?;
            probe(&src, cfg.train.batch_size.max(8), cfg.seed ^ c as u64)
        })
        .collect()
}

pub(crate) fn global_losses(policy: &VlaPolicy, probes: &[EvalProbe]) -> Result<Vec<f64>> {
    probes
        .iter()
        .map(|p| {
            let mut rng = covla_tabletop::rng::SplitMix64::new(p.seed);
            Ok(policy.eval_loss(&p.batch, &mut rng)?)
        })
        .collect()
}

/// Runs the whole experiment and writes its report.
pub fn run_experiment(
    cfg: &ExperimentConfig,
    opts: &RunOptions,
    progress: &mut dyn FnMut(Progress),
) -> Result<ExperimentSummary> {
    nn::set_num_threads(cfg.runtime.threads.max(1));
    let out = cfg.out_dir();
    std::fs::create_dir_all(&out).map_err(|e| RuntimeError::io(&out, e))?;
    write_atomic(&out.join("config.toml"), cfg.to_toml()?.as_bytes())?;
    let staged = with_pretrained_init(cfg, opts, progress)?;
    let cfg = staged.as_ref();
    let prep = prepare(cfg, progress)?;
    let mut runs = Vec::new();
    for run in &cfg.runs {
        if !opts.only.is_empty() && !opts.only.contains(&run.label()) {
            continue;
        }
        runs.push(run_one(cfg, &prep, run, opts, progress)?);
    }
    let wanted = |l: &str| opts.only.is_empty() || opts.only.iter().any(|o| o == l);
    if cfg.pretrain.is_some() && wanted(PRETRAINED_LABEL) {
        runs.push(evaluate_init(cfg, &prep, progress)?);
    }
    let tabletop = cfg.data.source == DataSource::Tabletop && cfg.eval.episodes_per_task > 0;
    let random_success = if tabletop && cfg.eval.random_baseline {
        let mut p = RandomPolicy::new();
        Some(closed_loop(cfg, &mut p)?.success_rate)
    } else {
        None
    };
    progress(Progress::Phase("report".into()));
    let report_path = crate::report::write_report(cfg, &out, &runs, random_success)?;
    let summary = ExperimentSummary {
        name: cfg.name.clone(),
        out_dir: out.clone(),
        runs,
        random_success,
        report_path,
    };
    let json =
        serde_json::to_string_pretty(&summary).map_err(|e| RuntimeError::Report(e.to_string()))?;
    write_atomic(&out.join("summary.json"), json.as_bytes())?;
    Ok(summary)
}

/// Closed-loop evaluation of a policy on the experiment's suite: once with the canonical
/// robot, or once per robot of `data.embodiments` (task ids then read `<robot>/<task>`).
pub fn closed_loop(
    cfg: &ExperimentConfig,
    policy: &mut dyn covla_tabletop::Policy,
) -> Result<EvalReport> {
    let mut ec = covla_tabletop::EvalConfig {
        episodes_per_task: cfg.eval.episodes_per_task,
        seed: cfg.eval.seed,
        batch_size: cfg.eval.batch_size.max(1),
        threads: 1,
        env: covla_tabletop::EnvConfig {
            resolution: cfg.data.resolution,
            ..covla_tabletop::EnvConfig::default()
        },
        ..covla_tabletop::EvalConfig::default()
    };
    let tasks: Vec<covla_tabletop::Task> = match cfg.data.clients {
        Some(n) => cfg.data.suite.tasks().into_iter().take(n).collect(),
        None => cfg.data.suite.tasks(),
    };
    let reports = if cfg.data.embodiments.is_empty() {
        covla_tabletop::eval::evaluate_tasks(policy, &tasks, &ec)?
    } else {
        let mut all = Vec::new();
        for name in &cfg.data.embodiments {
            ec.env = covla_tabletop::embodiment::builtin(name)?;
            for mut t in covla_tabletop::eval::evaluate_tasks(policy, &tasks, &ec)? {
                t.task_id = format!("{name}/{}", t.task_id);
                all.push(t);
            }
        }
        all
    };
    let success_rate =
        reports.iter().map(|t| t.success_rate).sum::<f64>() / reports.len().max(1) as f64;
    Ok(EvalReport {
        policy: policy.name(),
        seed: ec.seed,
        episodes_per_task: ec.episodes_per_task,
        resolution: ec.env.resolution,
        success_rate,
        suites: vec![covla_tabletop::eval::SuiteReport {
            suite: cfg.data.suite,
            success_rate,
            tasks: reports,
        }],
        env_steps: 0,
        policy_calls: 0,
        wall_seconds: 0.0,
    })
}

/// Whether a run is the centralized baseline.
pub fn is_centralized(run: &RunConfig) -> bool {
    matches!(run.strategy, StrategyConfig::Centralized)
}

/// Rounds, local steps and clients of a run.
pub fn run_shape(
    cfg: &ExperimentConfig,
    prep: &Prepared,
    run: &RunConfig,
) -> (usize, usize, usize) {
    let n = prep.data.clients.len();
    let rounds = cfg.federation.rounds;
    if is_centralized(run) {
        let total = cfg.train.centralized_steps.unwrap_or_else(|| {
            cfg.train.budget.centralized_steps(rounds, cfg.federation.local_steps, n)
        });
        // The same number of rounds, so curves line up; each "round" is a slice of steps.
        (rounds, total.div_ceil(rounds).max(1), 1)
    } else {
        (run.rounds_within_budget(rounds), cfg.federation.local_steps, n)
    }
}

/// Client `client`'s training frames as a batch source; `None`: every client's, pooled.
pub(crate) fn data_source(
    cfg: &ExperimentConfig,
    prep: &Prepared,
    host_norm: &covla_data::normalize::Normalizer,
    client: Option<usize>,
    device: Device,
) -> Result<DatasetSource> {
    let (parts, stream, steps) = match client {
        Some(c) => (
            vec![(prep.data.dataset_of(c)?.clone(), prep.data.train_frames(c)?)],
            c,
            prep.model.steps_for(c)?,
        ),
        None => (prep.data.pooled_frames()?, usize::MAX, prep.model.steps()),
    };
    Ok(DatasetSource::of_parts(
        parts,
        sampler_config(cfg, host_norm, stream),
        prep.tokenizer.clone(),
        device,
    )?
    .renamed(prep.model.rename.clone())
    .with_steps(steps))
}

/// A run's closed-loop results (all empty without evaluation).
#[derive(Default)]
struct Success {
    rate: Option<f64>,
    per_task: Vec<(String, f64)>,
    episodes: usize,
    successes: usize,
}

/// Closed-loop success of `policy` on the experiment's suite (tabletop data with evaluation
/// episodes only; otherwise none), written to `run_dir/closed_loop.json`.
fn evaluate_closed_loop(
    cfg: &ExperimentConfig,
    prep: &Prepared,
    policy: VlaPolicy,
    run_dir: &Path,
    label: &str,
    progress: &mut dyn FnMut(Progress),
) -> Result<Success> {
    if cfg.data.source != DataSource::Tabletop || cfg.eval.episodes_per_task == 0 {
        return Ok(Success::default());
    }
    progress(Progress::Phase(format!("{label}: closed-loop evaluation")));
    let procs = prep.model.processors(&policy, prep.data.stats()?, false)?;
    let mut p = TabletopVla::renamed(policy, (*prep.tokenizer).clone(), &prep.model.rename)?
        .with_processors(procs)
        .with_steps(prep.model.steps());
    let rep = closed_loop(cfg, &mut p)?;
    let json =
        serde_json::to_string_pretty(&rep).map_err(|e| RuntimeError::Report(e.to_string()))?;
    write_atomic(&run_dir.join("closed_loop.json"), json.as_bytes())?;
    let tasks = || rep.suites.iter().flat_map(|s| s.tasks.iter());
    Ok(Success {
        rate: Some(rep.success_rate),
        per_task: tasks().map(|t| (t.task_id.clone(), t.success_rate)).collect(),
        episodes: tasks().map(|t| t.episodes).sum(),
        successes: tasks().map(|t| t.successes).sum(),
    })
}

/// The label of the row that evaluates the pretraining stage's policy as it is.
pub const PRETRAINED_LABEL: &str = "pretrained";

/// The pretrained policy every run starts from, evaluated as the runs are (loss on each
/// client's fixed batch, closed-loop success) before any federated round.
fn evaluate_init(
    cfg: &ExperimentConfig,
    prep: &Prepared,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunSummary> {
    let label = PRETRAINED_LABEL.to_owned();
    let run = RunConfig::centralized(Some(label.clone()));
    let run_dir = cfg.out_dir().join("runs").join(&label);
    std::fs::create_dir_all(&run_dir).map_err(|e| RuntimeError::io(&run_dir, e))?;
    let device = prep.devices.first().copied().unwrap_or_default();
    let policy = prep.model.initial_policy(cfg, &run, device)?;
    let host_norm = prep.data.host_normalizer(&prep.model.host_modes()?)?;
    let probes = client_probes(cfg, prep, &host_norm, device)?;
    let losses = global_losses(&policy, &probes)?;
    let final_loss = losses.iter().sum::<f64>() / losses.len().max(1) as f64;
    let ok = evaluate_closed_loop(cfg, prep, policy, &run_dir, &label, progress)?;
    Ok(RunSummary {
        label,
        strategy: PRETRAINED_LABEL.into(),
        rounds: 0,
        final_loss,
        success_rate: ok.rate,
        task_success: ok.per_task,
        episodes: ok.episodes,
        successes: ok.successes,
        bytes_down: 0,
        bytes_up: 0,
        train_seconds: 0.0,
        policy_dir: cfg.model.init.clone().unwrap_or_default(),
        metrics: BTreeMap::new(),
    })
}

/// `cfg` with `model.init` set to its pretraining stage's policy when it has a `[pretrain]`
/// stage (trained now or reused), `cfg` itself otherwise.
pub(crate) fn with_pretrained_init<'a>(
    cfg: &'a ExperimentConfig,
    opts: &RunOptions,
    progress: &mut dyn FnMut(Progress),
) -> Result<std::borrow::Cow<'a, ExperimentConfig>> {
    Ok(match &cfg.pretrain {
        Some(p) => {
            let mut c = cfg.clone();
            c.model.init = Some(pretrain_stage(cfg, p, opts, progress)?);
            std::borrow::Cow::Owned(c)
        }
        None => std::borrow::Cow::Borrowed(cfg),
    })
}

/// Runs the pretraining stage (centralized on `p.suite`) in `<out_dir>/pretrain`, or reuses
/// the policy a finished stage of the same settings left there; returns its policy folder.
fn pretrain_stage(
    cfg: &ExperimentConfig,
    p: &crate::config::PretrainConfig,
    opts: &RunOptions,
    progress: &mut dyn FnMut(Progress),
) -> Result<PathBuf> {
    let mut c = cfg.clone();
    c.preset = None;
    c.pretrain = None;
    c.name = format!("{}-pretrain", cfg.name);
    c.out_dir = Some(cfg.out_dir().join("pretrain"));
    c.data.suite = p.suite;
    c.data.path = None;
    c.data.clients = None;
    c.data.embodiments.clear();
    c.data.episodes_per_task = p.episodes_per_task.unwrap_or(cfg.data.episodes_per_task);
    c.train.warmup_steps = p.warmup_steps;
    c.train.centralized_steps = Some(p.steps);
    c.eval.episodes_per_task = 0;
    c.eval.random_baseline = false;
    c.runs = vec![RunConfig::centralized(None)];
    let out = c.out_dir();
    let policy = out.join("runs").join("centralized").join("policy");
    let settings = c.to_toml()?;
    let same = std::fs::read_to_string(out.join("config.toml")).is_ok_and(|t| t == settings);
    if same && out.join("summary.json").is_file() && policy.join("model.safetensors").is_file() {
        progress(Progress::Phase(format!(
            "pretrained policy reused from {} (same settings)",
            policy.display()
        )));
        return Ok(policy);
    }
    progress(Progress::Phase(format!(
        "pretraining: centralized on the {} suite, {} steps",
        p.suite.name(),
        p.steps
    )));
    let stage =
        RunOptions { resume: opts.resume && same, only: Vec::new(), stop_after_rounds: None };
    run_experiment(&c, &stage, progress)?;
    Ok(policy)
}

fn run_one(
    cfg: &ExperimentConfig,
    prep: &Prepared,
    run: &RunConfig,
    opts: &RunOptions,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunSummary> {
    let label = run.label();
    let run_dir = cfg.out_dir().join("runs").join(&label);
    std::fs::create_dir_all(&run_dir).map_err(|e| RuntimeError::io(&run_dir, e))?;
    let (rounds, local_steps, n_clients) = run_shape(cfg, prep, run);
    progress(Progress::Phase(format!(
        "{label}: {n_clients} client(s), {rounds} rounds x {local_steps} local steps"
    )));
    let seed = cfg.seed;
    // The initial model: the same for every run of the experiment (seeded by initial_policy).
    let make_policy = |device: Device| prep.model.initial_policy(cfg, run, device);
    let host_norm = prep.data.host_normalizer(&prep.model.host_modes()?)?;
    let device0 = prep.devices.first().copied().unwrap_or_default();
    let total_local = rounds * local_steps;
    let mut workers = Vec::new();
    for (w, &d) in prep.devices.iter().enumerate() {
        let settings = train_settings(cfg, total_local, seed);
        let _ = w;
        workers.push(DeviceWorker {
            device: d,
            trainer: VlaTrainer::new(make_policy(d)?, SourceSlot::default(), settings),
        });
    }
    let (init, server_init) = federated_init(&workers[0].trainer.policy, run)?;
    // Clients' data: one per task, or everything pooled for the centralized run.
    let mut nodes = Vec::new();
    let mut probes = Vec::new();
    for c in 0..prep.data.clients.len() {
        let src = data_source(cfg, prep, &host_norm, Some(c), device0)?;
        probes.push(probe(&src, cfg.train.batch_size.max(8), seed ^ c as u64)?);
        if !is_centralized(run) {
            nodes.push((c, src));
        }
    }
    if is_centralized(run) {
        nodes.push((0, data_source(cfg, prep, &host_norm, None, device0)?));
    }
    let infos: Vec<ClientInfo> = nodes
        .iter()
        .map(|(_, s)| ClientInfo {
            num_samples: covla_policies::train::BatchSource::num_samples(s),
        })
        .collect();
    let server =
        run.server(&server_init, &infos, cfg.seed, covla_fed::privacy::NoiseSource::Seeded)?;
    let mut nodes: Vec<ClientNode> = nodes
        .into_iter()
        .enumerate()
        .map(|(i, (_, src))| {
            let num_samples = covla_policies::train::BatchSource::num_samples(&src);
            Ok(ClientNode {
                id: i,
                strategy: run.strategy.client(i)?,
                source: Some(src),
                params: init.clone(),
                trainer_state: client_seed_state(i),
                num_samples,
            })
        })
        .collect::<Result<_>>()?;
    let mut coord = Coordinator {
        server,
        local_steps,
        min_clients: if is_centralized(run) {
            1
        } else {
            cfg.federation.min_clients.min(n_clients)
        },
        upload_dtype: cfg.federation.upload_dtype,
    };
    // Resume.
    let ckpt_dir = run_dir.join("checkpoint");
    let metrics_path = run_dir.join("metrics.jsonl");
    let mut start_round = 0usize;
    let mut bytes = (0u64, 0u64);
    let mut wall_offset = 0.0;
    let every = cfg.runtime.checkpoint_every;
    if opts.resume && checkpoint::resumable(&ckpt_dir, &metrics_path, every)? {
        let ck = checkpoint::load(&ckpt_dir, &label, nodes.len())?;
        coord.server.restore(&ck.server)?;
        for (node, st) in nodes.iter_mut().zip(&ck.clients) {
            node.restore(st)?;
        }
        start_round = ck.round;
        bytes = (ck.bytes_down, ck.bytes_up);
        wall_offset = ck.wall_s;
        progress(Progress::Phase(format!("{label}: resumed after round {start_round}")));
    }
    let mut log = if start_round > 0 {
        MetricsLog::resume(&metrics_path, start_round as u64)
    } else {
        MetricsLog::create(&metrics_path)
    }
    .map_err(|e| RuntimeError::Report(e.to_string()))?;
    let mut tb = EventWriter::create(&cfg.out_dir().join("tensorboard").join(&label))
        .map_err(|e| RuntimeError::Report(e.to_string()))?;
    let t_run = Instant::now();
    let mut last_loss = f64::NAN;
    let rng_round = |r: usize| {
        covla_fed::sim::sample_participants(
            n_clients,
            if is_centralized(run) { 1.0 } else { cfg.federation.participation },
            &mut covla_fed::sim::rng(covla_tabletop::rng::derive_seed(seed, &[2, r as u64])),
        )
    };
    let mut round = start_round;
    while round < rounds {
        if opts.stop_after_rounds.is_some_and(|s| round >= start_round + s) {
            break;
        }
        let t0 = Instant::now();
        let participants = rng_round(round);
        let outcome = {
            let mut tr = InMemory { nodes: &mut nodes, workers: &mut workers };
            coord.round(&participants, &mut tr)?
        };
        // The global model's loss on each client's fixed batch.
        let t_eval = Instant::now();
        let z = coord.server.global();
        use covla_fed::LocalTrainer;
        workers[0].trainer.load(&z).map_err(|e| RuntimeError::Train(e.to_string()))?;
        let losses = global_losses(&workers[0].trainer.policy, &probes)?;
        last_loss = losses.iter().sum::<f64>() / losses.len().max(1) as f64;
        round += 1;
        bytes.0 += outcome.bytes_down;
        bytes.1 += outcome.bytes_up;
        let values = round_values(&outcome, &losses, last_loss, t_eval.elapsed().as_secs_f64());
        let step = (round * local_steps) as u64;
        let rec = Record {
            run: label.clone(),
            round: round as u64,
            step,
            wall_s: wall_offset + t_run.elapsed().as_secs_f64(),
            values: values.clone(),
        };
        log.log(&rec).map_err(|e| RuntimeError::Report(e.to_string()))?;
        let tb_vals: Vec<(&str, f64)> = values
            .iter()
            .filter(|(k, _)| !k.starts_with("client_"))
            .map(|(k, v)| (k.as_str(), *v))
            .collect();
        tb.add_scalars(round as u64, &tb_vals).map_err(|e| RuntimeError::Report(e.to_string()))?;
        tb.flush().map_err(|e| RuntimeError::Report(e.to_string()))?;
        let every = cfg.runtime.checkpoint_every;
        if round == rounds || (every > 0 && round.is_multiple_of(every)) {
            let clients = nodes.iter().map(ClientNode::state).collect::<Result<Vec<_>>>()?;
            checkpoint::save(
                &ckpt_dir,
                &checkpoint::Checkpoint {
                    label: label.clone(),
                    round,
                    server: coord.server.state()?,
                    clients,
                    bytes_down: bytes.0,
                    bytes_up: bytes.1,
                    wall_s: wall_offset + t_run.elapsed().as_secs_f64(),
                    client_rounds: BTreeMap::new(),
                    dp_releases: 0,
                },
            )?;
        }
        progress(Progress::Round {
            run: label.clone(),
            round,
            rounds,
            loss: last_loss,
            seconds: t0.elapsed().as_secs_f64(),
        });
    }
    let train_seconds = wall_offset + t_run.elapsed().as_secs_f64();
    // The trained policy: the server's global model in a LeRobot folder.
    let mut worker0 = workers.swap_remove(0);
    {
        use covla_fed::LocalTrainer;
        worker0
            .trainer
            .load(&coord.server.global())
            .map_err(|e| RuntimeError::Train(e.to_string()))?;
    }
    let mut policy = worker0.trainer.policy;
    let mut metrics =
        finish_lora(&mut policy, &run_dir.join("adapter"), &init_name(cfg), saves_adapter(run))?;
    // The logged curve, resumed rounds included.
    let logged =
        covla_report::read_jsonl(&metrics_path).map_err(|e| RuntimeError::Report(e.to_string()))?;
    let curve: Vec<f64> =
        logged.iter().filter_map(|r| r.values.get("global_loss").copied()).collect();
    // The privacy spent over the whole run, at the run's δ (infinite without noise).
    if let Some(dp) = run.privacy {
        let q = cfg.federation.participation.clamp(f64::MIN_POSITIVE, 1.0);
        let acc = covla_fed::privacy::Accountant::new(q, dp.noise_multiplier);
        metrics.insert("dp_epsilon".into(), acc.epsilon(round as u64, dp.delta));
        metrics.insert("dp_delta".into(), dp.delta);
    }
    if let Some(k) = crate::report::plateau_round(&curve, crate::report::PLATEAU_TOLERANCE) {
        metrics.insert("plateau_round".into(), k as f64);
    }
    let policy_dir = run_dir.join("policy");
    prep.model.save_policy(&policy_dir, &policy, prep.data.stats()?)?;
    let ok = if round >= rounds {
        evaluate_closed_loop(cfg, prep, policy, &run_dir, &label, progress)?
    } else {
        Success::default()
    };
    Ok(RunSummary {
        label,
        strategy: run.strategy.name().into(),
        rounds: round,
        final_loss: last_loss,
        success_rate: ok.rate,
        task_success: ok.per_task,
        episodes: ok.episodes,
        successes: ok.successes,
        bytes_down: bytes.0,
        bytes_up: bytes.1,
        train_seconds,
        policy_dir,
        metrics,
    })
}

/// What a saved adapter names as its base model: `model.init`, or covla's tiny preset.
pub fn init_name(cfg: &ExperimentConfig) -> String {
    match &cfg.model.init {
        Some(p) => p.display().to_string(),
        None => format!("covla/{}", cfg.model.preset),
    }
}

/// Whether the trained adapters carry the run's result: not for FLoRA, whose global model is
/// the merged base with a zero adapter.
pub fn saves_adapter(run: &RunConfig) -> bool {
    !matches!(run.strategy, StrategyConfig::Flora(_))
}

/// A client's initial trainer state: a fresh optimiser whose noise stream is the client's own.
pub fn client_seed_state(client: usize) -> StrategyState {
    let mut st = StrategyState::default();
    st.scalars.insert("step".into(), 0.0);
    st.scalars.insert("noise_stream".into(), client as f64);
    st
}

fn round_values(o: &RoundOutcome, losses: &[f64], mean: f64, eval_s: f64) -> BTreeMap<String, f64> {
    let mut v = o.values();
    v.insert("global_loss".into(), mean);
    for (i, l) in losses.iter().enumerate() {
        v.insert(format!("client_{i:02}_global_loss"), *l);
    }
    v.insert("time_eval_s".into(), eval_s);
    v
}
