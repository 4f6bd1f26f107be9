//! Experiment files (TOML). Every field has a default, so a file names only what it changes;
//! unknown fields are errors (a typo must not silently fall back to a default).
//!
//! Presets (`covla simulate --preset NAME`, or `preset = "NAME"` at the top of a file whose
//! other fields then override it) are embedded from `presets/*.toml`: see [`PRESETS`].

use std::path::PathBuf;

use covla_fed::StrategyConfig;
use covla_fed::admm::AdmmMode;
use covla_tabletop::Suite;
use serde::{Deserialize, Serialize};

use crate::{Result, RuntimeError};

/// A whole experiment: data, model, training, the runs side by side, evaluation, runtime.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ExperimentConfig {
    /// Preset this file starts from (its fields override the preset's).
    pub preset: Option<String>,
    /// Experiment name (the output folder's default name).
    pub name: String,
    /// Master seed: data order, initial weights, noise, participation, evaluation.
    pub seed: u64,
    /// Output folder (`runs/<name>` when empty).
    pub out_dir: Option<PathBuf>,
    /// Where the data comes from and how it is split.
    pub data: DataConfig,
    /// The policy.
    pub model: ModelConfig,
    /// A centralized pretraining stage on other tabletop suites before the runs, whose
    /// policy every run then fine-tunes (the paper's protocol: federate a pretrained VLA,
    /// never train from scratch). Cached in `<out_dir>/pretrain` and reused while its
    /// settings are unchanged.
    pub pretrain: Option<PretrainConfig>,
    /// Local training.
    pub train: TrainConfig,
    /// Federation: rounds, local steps, participation.
    pub federation: FederationConfig,
    /// The algorithms compared, each a run of its own.
    pub runs: Vec<RunConfig>,
    /// Closed-loop evaluation after training (tabletop data only).
    pub eval: EvalConfig,
    /// Devices, threads, checkpoints.
    pub runtime: RuntimeConfig,
}

impl Default for ExperimentConfig {
    fn default() -> Self {
        Self {
            preset: None,
            name: "experiment".into(),
            seed: 0,
            out_dir: None,
            data: DataConfig::default(),
            model: ModelConfig::default(),
            pretrain: None,
            train: TrainConfig::default(),
            federation: FederationConfig::default(),
            runs: Vec::new(),
            eval: EvalConfig::default(),
            runtime: RuntimeConfig::default(),
        }
    }
}

/// The pretraining stage (see [`ExperimentConfig::pretrain`]): the experiment's model, data
/// settings and optimiser, trained centralized on another suite's demonstrations (every task
/// pooled).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PretrainConfig {
    /// Tabletop suite pretrained on (not the experiment's own).
    pub suite: Suite,
    /// Expert demonstrations per task (default: `data.episodes_per_task`).
    pub episodes_per_task: Option<usize>,
    /// Centralized AdamW steps.
    pub steps: usize,
    /// Learning-rate warm-up of the stage (the runs' own is `train.warmup_steps`).
    pub warmup_steps: usize,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        Self { suite: Suite::Object, episodes_per_task: None, steps: 2400, warmup_steps: 50 }
    }
}

/// The data.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// `tabletop` (expert demonstrations recorded on first use) or `lerobot` (`path`).
    pub source: DataSource,
    /// Tabletop suite.
    pub suite: Suite,
    /// Tabletop: successful expert episodes per task.
    pub episodes_per_task: usize,
    /// Tabletop: camera side in pixels.
    pub resolution: usize,
    /// Tabletop: where the demonstrations are kept (default `<out_dir>/data/<suite>`);
    /// LeRobot: the dataset folder.
    pub path: Option<PathBuf>,
    /// Clients, one per task in task order (`None`: every task).
    pub clients: Option<usize>,
    /// Fraction of each client's episodes held out for open-loop evaluation.
    pub heldout_fraction: f64,
    /// Background threads decoding and batching per client.
    pub loader_workers: usize,
    /// Tabletop: record the suite once per named robot (`covla_tabletop::embodiment::BUILTIN`:
    /// canonical, opposite, wide-fast, side-small), each as its own LeRobot dataset in
    /// `<path or out_dir/data>/<suite>-<robot>` at that robot's rate and image size, one client
    /// per dataset; closed-loop evaluation runs every robot on the suite. Empty: one canonical
    /// dataset split one client per task.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub embodiments: Vec<String>,
}

impl Default for DataConfig {
    fn default() -> Self {
        Self {
            source: DataSource::Tabletop,
            suite: Suite::Spatial,
            episodes_per_task: 20,
            resolution: 64,
            path: None,
            clients: None,
            heldout_fraction: 0.1,
            loader_workers: 1,
            embodiments: Vec::new(),
        }
    }
}

/// Data sources.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DataSource {
    /// The built-in benchmark's expert demonstrations.
    Tabletop,
    /// A LeRobot dataset folder.
    Lerobot,
}

/// The policy.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// The architecture trained from scratch when there is no `init`, its features taken from
    /// the dataset: `tiny`, the benchmark's tiny SmolVLA (hidden 64, 4 text layers, 2 vision
    /// layers), or `xvla-tiny`, a tiny X-VLA (two DaViT stages of 16/32 channels, a one-layer
    /// 32-wide BART, a 2-block 32-wide soft-prompted transformer; LeRobot's processors).
    pub preset: String,
    /// X-VLA's domain (embodiment) id of every client's data (`xvla_add_domain_id`), below the
    /// policy's `num_domains`; unset: the `init` folder's saved id, else 0.
    pub domain_id: Option<i64>,
    /// X-VLA: client `i`'s domain id (one embodiment per client, each below `num_domains`);
    /// empty: every client has `domain_id`. The pooled centralized run and evaluation use
    /// `domain_id`.
    pub client_domain_ids: Vec<i64>,
    /// A SmolVLA or X-VLA policy folder (covla's or LeRobot's, e.g. one `covla policy init` wrote or
    /// `runs/tabletop-spatial/runs/centralized/policy`) or a hub id in the Hugging Face cache
    /// (`lerobot/smolvla_base`): every run starts from its architecture and weights, with the
    /// dataset's features mapped onto its own. Nothing is downloaded.
    pub init: Option<PathBuf>,
    /// Dataset camera key -> the `init` policy's camera key (LeRobot's `rename_map`), e.g.
    /// `{ "observation.images.image" = "observation.images.camera1" }`.
    pub rename_map: std::collections::BTreeMap<String, String>,
    /// Overrides the policy's `train_expert_only` (LeRobot's default true: only the action
    /// expert and the projections train and travel).
    pub train_expert_only: Option<bool>,
    /// Overrides the policy's `freeze_vision_encoder` (used when `train_expert_only` is false).
    pub freeze_vision_encoder: Option<bool>,
    /// LoRA/SoRA adapters on the (frozen) base: only the adapters train and travel.
    pub lora: Option<LoraSettings>,
}

impl Default for ModelConfig {
    fn default() -> Self {
        Self {
            preset: "tiny".into(),
            domain_id: None,
            client_domain_ids: Vec::new(),
            init: None,
            rename_map: Default::default(),
            train_expert_only: None,
            freeze_vision_encoder: None,
            lora: None,
        }
    }
}

/// The architectures `model.preset` names.
pub const MODEL_PRESETS: [&str; 2] = ["tiny", "xvla-tiny"];

/// LoRA adapters (PEFT's semantics: ΔW = alpha/rank · B·A, B starting at zero).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoraSettings {
    /// Rank r of every adapter.
    pub rank: i64,
    /// PEFT's lora_alpha (the scale is alpha / rank).
    pub alpha: f64,
    /// Which linear layers get adapters.
    pub targets: LoraTargetSet,
    /// Add SoRA gates (f32, starting at 1) between A and B in the runs that soft-threshold
    /// them (Co-VLA's `sora` mode needs this); the other runs train plain LoRA.
    pub sora: bool,
}

impl Default for LoraSettings {
    fn default() -> Self {
        Self { rank: 8, alpha: 16.0, targets: LoraTargetSet::AllLinear, sora: false }
    }
}

impl LoraSettings {
    /// The policy crate's adapter config.
    pub fn to_lora_config(&self) -> covla_policies::lora::LoraConfig {
        use covla_policies::lora::{LoraConfig, LoraTargets};
        let targets = match self.targets {
            LoraTargetSet::AllLinear => LoraTargets::AllLinear,
            LoraTargetSet::LerobotDefault => LoraTargets::LeRobotDefault,
            LoraTargetSet::ExpertAndProjections => LoraTargets::ExpertAndProjections,
        };
        LoraConfig {
            lora_alpha: self.alpha,
            sora: self.sora,
            ..LoraConfig::new(self.rank, targets)
        }
    }
}

/// The named target sets of [`covla_policies::lora`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LoraTargetSet {
    /// Every linear layer, the VLM's included (the Co-VLA paper's choice).
    AllLinear,
    /// LeRobot's default: the expert's q/v projections and the state/action projections.
    LerobotDefault,
    /// Every linear layer of the action expert plus the state/action projections.
    ExpertAndProjections,
}

/// Local training (shared by every run; the centralized run uses it on the pooled data).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// Samples per step.
    pub batch_size: usize,
    /// Peak learning rate (AdamW).
    pub lr: f64,
    /// AdamW betas.
    pub betas: (f64, f64),
    /// AdamW weight decay.
    pub weight_decay: f64,
    /// Gradient-norm clip (0: none).
    pub grad_clip_norm: f64,
    /// Linear warmup steps of the cosine schedule (per client).
    pub warmup_steps: usize,
    /// Final learning rate of the cosine schedule.
    pub decay_lr: f64,
    /// Optimiser steps of the centralized run (`None`: set by `budget`).
    pub centralized_steps: Option<usize>,
    /// How the centralized run's steps compare with the federated runs'.
    pub budget: Budget,
}

/// The centralized run's budget against the federated runs' (`train.budget`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Budget {
    /// rounds × local_steps × clients steps: the samples every federated run sees in total.
    #[default]
    EqualSamples,
    /// rounds × local_steps steps: the sequential updates of each client and of the global
    /// model (the paper's round budget), on the pooled data.
    EqualDepth,
}

impl Budget {
    /// Optimiser steps of the centralized run for `clients` clients.
    pub fn centralized_steps(self, rounds: usize, local_steps: usize, clients: usize) -> usize {
        match self {
            Self::EqualSamples => rounds * local_steps * clients,
            Self::EqualDepth => rounds * local_steps,
        }
    }
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            batch_size: 16,
            lr: 1e-3,
            betas: (0.9, 0.95),
            weight_decay: 1e-10,
            grad_clip_norm: 10.0,
            warmup_steps: 50,
            decay_lr: 5e-5,
            centralized_steps: None,
            budget: Budget::EqualSamples,
        }
    }
}

/// Rounds and participation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FederationConfig {
    /// Communication rounds.
    pub rounds: usize,
    /// Local optimiser steps per round (the paper's K).
    pub local_steps: usize,
    /// Fraction of clients drawn each round (seeded).
    pub participation: f64,
    /// Fewest uploads a round needs.
    pub min_clients: usize,
    /// Per-round deadline for a deployment's clients, seconds.
    pub round_deadline_s: f64,
    /// The element type uploads travel in: `"native"` (the exchanged state's own) or
    /// `"bf16"` (half an f32 upload's bytes; rounding perturbs the fixed point, measured in
    /// docs/benchmarks.md).
    #[serde(skip_serializing_if = "crate::protocol::UploadDtype::is_native")]
    pub upload_dtype: crate::protocol::UploadDtype,
}

impl Default for FederationConfig {
    fn default() -> Self {
        Self {
            rounds: 12,
            local_steps: 10,
            participation: 1.0,
            min_clients: 1,
            round_deadline_s: 600.0,
            upload_dtype: crate::protocol::UploadDtype::Native,
        }
    }
}

/// One algorithm of the comparison.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Name in tables and plots (default: the strategy's name).
    #[serde(default)]
    pub label: Option<String>,
    /// The strategy and its settings.
    pub strategy: StrategyConfig,
    /// Byzantine-robust aggregation in front of the strategy (`{ rule = "median" }`,
    /// `{ rule = "trimmed_mean", beta = 0.1 }`, `{ rule = "clip", radius = 10.0 }`,
    /// `{ rule = "krum", byzantine = 1 }`; default none).
    #[serde(default, skip_serializing_if = "is_none_rule")]
    pub robust: covla_fed::robust::RobustRule,
    /// Client-level differential privacy (`{ clip_norm = 1.0, noise_multiplier = 1.0,
    /// delta = 1e-5, max_epsilon = 8.0 }`): each upload's difference from the global model
    /// clipped to `clip_norm`, Gaussian noise of `noise_multiplier * clip_norm` on their sum,
    /// ε reported per round (`dp_epsilon`); with `max_epsilon` the run stops at the last round
    /// within budget. The noise seed is the experiment's.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub privacy: Option<covla_fed::privacy::DpConfig>,
    /// Secure aggregation of each round's mean (`{ range = 1.0, threshold = 6 }`): the
    /// uploads' differences from the global model, clipped per value to `range`, are
    /// encoded, masked and unmasked as the protocol does (`covla_secagg`), in one process
    /// under `covla simulate`, between the machines of a deployment (`crate::secure`);
    /// `secagg_bits`, `secagg_clipped_values` and the phases' times are logged per round.
    /// With `privacy` too, each client clips and adds its own noise share before masking
    /// (distributed DP, `covla_secagg::rule::NoiseShare`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub secagg: Option<covla_secagg::rule::SecAggConfig>,
}

/// The sampling rate every DP run is accounted at: 1, since participants are a fixed-size
/// draw from the experiment's public seed (`covla_fed::sim::sample_participants`), which
/// gives no privacy amplification. Claiming the Poisson rate `participation` would need the
/// server to sample each client independently with randomness no site knows; not built.
pub const ACCOUNTED_SAMPLING_RATE: f64 = 1.0;

fn is_none_rule(r: &covla_fed::robust::RobustRule) -> bool {
    *r == covla_fed::robust::RobustRule::None
}

impl RunConfig {
    /// The centralized baseline (no robust rule), labelled `label` or `centralized`.
    pub fn centralized(label: Option<String>) -> Self {
        Self {
            label,
            strategy: StrategyConfig::Centralized,
            robust: Default::default(),
            privacy: None,
            secagg: None,
        }
    }

    /// The label, or the strategy's name (with the robust rule when there is one).
    pub fn label(&self) -> String {
        self.label.clone().unwrap_or_else(|| {
            let mut l = match self.robust {
                covla_fed::robust::RobustRule::None => self.strategy.name().to_owned(),
                r => format!("{}+{}", self.strategy.name(), r.name()),
            };
            if self.privacy.is_some() {
                l.push_str("+dp");
            }
            if self.secagg.is_some() {
                l.push_str("+secagg");
            }
            l
        })
    }

    /// The accountant of this run's privacy, if it has any (see [`ACCOUNTED_SAMPLING_RATE`]).
    pub fn accountant(
        &self,
    ) -> Option<(covla_fed::privacy::DpConfig, covla_fed::privacy::Accountant)> {
        self.privacy.map(|dp| {
            (dp, covla_fed::privacy::Accountant::new(ACCOUNTED_SAMPLING_RATE, dp.noise_multiplier))
        })
    }

    /// The server half of the run's strategy, behind its robust rule and its privacy:
    /// central DP, or with secure aggregation the protocol with each client's noise share
    /// inside it (distributed DP). `seed` seeds the simulation's noise and masks; `noise` says
    /// whether central DP's noise comes from that seed (`covla simulate`) or from the OS
    /// (a deployment, where every site knows the seed).
    ///
    /// The accountant's sampling rate is 1 whatever `federation.participation` says: the
    /// runtime draws a fixed number of participants from the public seed, which every site
    /// can recompute, so no amplification by (secret, Poisson) sampling may be claimed.
    pub fn server(
        &self,
        init: &covla_fed::ParamSet,
        clients: &[covla_fed::ClientInfo],
        seed: u64,
        noise: covla_fed::privacy::NoiseSource,
    ) -> std::result::Result<Box<dyn covla_fed::ServerStrategy>, covla_fed::FedError> {
        let s = covla_fed::robust::RobustServer::wrap(
            self.strategy.server(init, clients)?,
            self.robust,
        )?;
        let dp = self.privacy.map(|dp| covla_fed::privacy::DpConfig { seed: dp.seed ^ seed, ..dp });
        Ok(match (self.secagg, dp) {
            // Under secure aggregation each client clips and adds its noise share before
            // masking (distributed DP), inside the protocol.
            (Some(sa), dp) => Box::new(covla_secagg::rule::wrap_private(
                s,
                covla_secagg::rule::SecAggConfig { seed: sa.seed ^ seed, ..sa },
                dp.map(|d| (d, ACCOUNTED_SAMPLING_RATE)),
            )?),
            (None, Some(dp)) => Box::new(
                covla_fed::privacy::DpServer::new(s, dp, ACCOUNTED_SAMPLING_RATE)?
                    .with_noise(noise),
            ),
            (None, None) => s,
        })
    }

    /// Rounds this run may take of `rounds`: all of them, or under `privacy.max_epsilon` the
    /// most whose ε stays within budget.
    pub fn rounds_within_budget(&self, rounds: usize) -> usize {
        let Some((dp, max)) = self.privacy.and_then(|dp| Some((dp, dp.max_epsilon?))) else {
            return rounds;
        };
        covla_fed::privacy::Accountant::new(ACCOUNTED_SAMPLING_RATE, dp.noise_multiplier)
            .max_rounds(max, dp.delta, rounds as u64) as usize
    }

    /// The adapters this run trains: `model.lora`, with SoRA gates only where the strategy
    /// soft-thresholds them (Co-VLA's `sora` mode), so the other runs of one experiment train
    /// plain LoRA of the same rank and the comparison stays like for like.
    pub fn lora(&self, model: &ModelConfig) -> Option<LoraSettings> {
        let mut l = model.lora.clone()?;
        l.sora &= self.uses_gates();
        Some(l)
    }

    /// Whether the strategy soft-thresholds SoRA gates.
    pub fn uses_gates(&self) -> bool {
        matches!(&self.strategy, StrategyConfig::CoVla(c) if c.mode == AdmmMode::Sora)
    }

    /// Whether the strategy works on LoRA factors (Co-VLA lora/sora modes, FLoRA, FlexLoRA).
    pub fn needs_lora(&self) -> bool {
        match &self.strategy {
            StrategyConfig::CoVla(c) => c.mode != AdmmMode::Full,
            StrategyConfig::Flora(_) | StrategyConfig::FlexLora(_) => true,
            _ => false,
        }
    }
}

/// Closed-loop evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Episodes per task (0: no closed-loop evaluation).
    pub episodes_per_task: usize,
    /// Seed of the initial states (distinct from the demonstrations').
    pub seed: u64,
    /// Environments stepped in lock step (the policy's batch).
    pub batch_size: usize,
    /// Also evaluate the random policy as the floor.
    pub random_baseline: bool,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self { episodes_per_task: 10, seed: 1000, batch_size: 50, random_baseline: true }
    }
}

/// Devices and bookkeeping.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RuntimeConfig {
    /// Devices clients time-share: `["cpu"]`, `["cuda:0", "cuda:1"]`, or `["auto"]` (every
    /// CUDA device, else the CPU).
    pub devices: Vec<String>,
    /// libtorch intra-op threads.
    pub threads: usize,
    /// Checkpoint every this many rounds (0: only at the end).
    pub checkpoint_every: usize,
}

impl Default for RuntimeConfig {
    fn default() -> Self {
        Self { devices: vec!["auto".into()], threads: 2, checkpoint_every: 4 }
    }
}

/// Embedded presets: (name, TOML text, one-line description).
pub const PRESETS: &[(&str, &str, &str)] = &[
    (
        "tabletop-spatial",
        include_str!("../presets/tabletop-spatial.toml"),
        "the README's main job: a tiny SmolVLA pretrained centralized on the object suite, then fine-tuned on the spatial suite by 10 clients (one task each): Co-VLA vs FedAvg vs DiLoCo vs centralized, beside the pretrained policy, on 2 CPU cores",
    ),
    (
        "tabletop-smoke",
        include_str!("../presets/tabletop-smoke.toml"),
        "seconds-long version of tabletop-spatial for tests (3 clients, 2 rounds)",
    ),
    (
        "libero-paper",
        include_str!("../presets/libero-paper.toml"),
        "the paper's LIBERO setting: 10 clients one task each, 100 local steps, rho 1e-4, alpha 1.8, DiLoCo 0.7/0.9",
    ),
    (
        "tabletop-lora",
        include_str!("../presets/tabletop-lora.toml"),
        "LoRA/SoRA fine-tuning of the main job's pretrained policy (model.init) on the spatial suite, 10 clients: Co-VLA lora and sora, FLoRA, FlexLoRA, FedAvg",
    ),
    (
        "tabletop-ablations",
        include_str!("../presets/tabletop-ablations.toml"),
        "the main job's ablations on its pretrained policy: FedAvg with a persisted local optimiser, Co-VLA warm-started from its own iterate",
    ),
    (
        "tabletop-xvla",
        include_str!("../presets/tabletop-xvla.toml"),
        "the main job with the tiny X-VLA (LeRobot's X-VLA processors): tabletop spatial suite, 10 clients, Co-VLA vs FedAvg vs centralized",
    ),
    (
        "tabletop-embodiments",
        include_str!("../presets/tabletop-embodiments.toml"),
        "cross-embodiment: the spatial suite recorded by four tabletop robots (camera pose and field of view, action axes and scale, control rate, image size), one LeRobot dataset and one client per robot, on the main job's pretrained policy",
    ),
    (
        "libero-paper-lora",
        include_str!("../presets/libero-paper-lora.toml"),
        "libero-paper with the paper's LoRA fine-tuning: rank 64 on all linear layers, lr 1e-3, Co-VLA lora/sora, FLoRA, FlexLoRA, FedAvg, DiLoCo",
    ),
];

impl ExperimentConfig {
    /// Parses a file's text, applying its `preset` first when it names one.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self> {
        let value: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| RuntimeError::Config(format!("{origin}: {e}")))?;
        let merged = resolve_presets(value, origin, 0)?;
        let cfg: Self = merged
            .try_into()
            .map_err(|e: toml::de::Error| RuntimeError::Config(format!("{origin}: {e}")))?;
        cfg.validate(origin)?;
        Ok(cfg)
    }

    /// An embedded preset.
    pub fn preset(name: &str) -> Result<Self> {
        Self::from_toml(&format!("preset = \"{name}\""), &format!("preset {name}"))
    }

    /// Reads a file.
    pub fn from_file(path: &std::path::Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| RuntimeError::io(path, e))?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// Checks ranges and consistency, naming the field.
    pub fn validate(&self, origin: &str) -> Result<()> {
        let bad = |m: String| Err(RuntimeError::Config(format!("{origin}: {m}")));
        if self.runs.is_empty() {
            return bad("no [[runs]]: name at least one strategy".into());
        }
        let mut labels: Vec<String> = self.runs.iter().map(RunConfig::label).collect();
        labels.sort();
        if let Some(w) = labels.windows(2).find(|w| w[0] == w[1]) {
            return bad(format!("two runs are labelled `{}`; give them distinct `label`s", w[0]));
        }
        for r in &self.runs {
            if let StrategyConfig::CoVla(c) = &r.strategy {
                c.validate().map_err(|e| RuntimeError::Config(format!("{origin}: {e}")))?;
            }
            r.robust
                .validate()
                .map_err(|e| RuntimeError::Config(format!("{origin}: run `{}`: {e}", r.label())))?;
            let at =
                |m: String| RuntimeError::Config(format!("{origin}: run `{}`: {m}", r.label()));
            // What privacy and secure aggregation cannot carry is named before the LoRA
            // settings are.
            let rules: Vec<&str> = [
                r.privacy.as_ref().map(|_| "privacy"),
                r.secagg.as_ref().map(|_| "secure aggregation"),
            ]
            .into_iter()
            .flatten()
            .collect();
            if !rules.is_empty()
                && matches!(r.strategy, StrategyConfig::Centralized | StrategyConfig::Flora(_))
            {
                return Err(at(format!(
                    "{} works on clients' uploads in the global model's layout: the centralized \
                     baseline has none, FLoRA uploads stacked factors",
                    rules.join(" and ")
                )));
            }
            self.validate_lora(r).map_err(at)?;
            if let Some(sa) = &r.secagg {
                sa.validate().map_err(|e| at(e.to_string()))?;
                if !self.federation.upload_dtype.is_native() {
                    return Err(at("federation.upload_dtype: under secure aggregation the \
                         upload is the masked fixed-point input, not the model's values; \
                         leave it native"
                        .into()));
                }
                if r.robust != covla_fed::robust::RobustRule::None {
                    return Err(at(format!(
                        "robust = {} needs each client's upload, and secure aggregation shows \
                         the server only their sum: use one of the two",
                        r.robust.name()
                    )));
                }
            }
            if let Some(dp) = &r.privacy {
                dp.validate().map_err(|e| at(e.to_string()))?;
            }
        }
        if self.federation.rounds == 0 || self.federation.local_steps == 0 {
            return bad("federation.rounds and federation.local_steps must be at least 1".into());
        }
        if !(self.federation.participation > 0.0 && self.federation.participation <= 1.0) {
            return bad(format!(
                "federation.participation must be in (0, 1], got {}",
                self.federation.participation
            ));
        }
        if self.train.batch_size == 0 {
            return bad("train.batch_size must be at least 1".into());
        }
        if !(self.train.lr.is_finite() && self.train.lr > 0.0) {
            return bad(format!("train.lr must be positive, got {}", self.train.lr));
        }
        if self.data.source == DataSource::Lerobot && self.data.path.is_none() {
            return bad("data.source = \"lerobot\" needs data.path".into());
        }
        if !self.data.embodiments.is_empty() {
            if self.data.source != DataSource::Tabletop {
                return bad("data.embodiments records tabletop robots: data.source must be \
                            tabletop"
                    .into());
            }
            if self.data.clients.is_some() {
                return bad("data.clients counts tasks; with data.embodiments there is one \
                            client per robot"
                    .into());
            }
            for (i, e) in self.data.embodiments.iter().enumerate() {
                if let Err(err) = covla_tabletop::embodiment::builtin(e) {
                    return bad(format!("data.embodiments[{i}]: {err}"));
                }
                if self.data.embodiments[..i].contains(e) {
                    return bad(format!("data.embodiments names {e:?} twice"));
                }
            }
        }
        if let Some(p) = &self.pretrain {
            if self.data.source != DataSource::Tabletop {
                return bad("[pretrain] trains on tabletop suites: data.source must be tabletop \
                            (pretrain a LeRobot dataset's policy separately and set model.init)"
                    .into());
            }
            if self.model.init.is_some() {
                return bad("[pretrain] and model.init both set: the stage makes the init".into());
            }
            if p.steps == 0 {
                return bad("[pretrain] steps must be at least 1".into());
            }
            if labels.iter().any(|l| l == crate::experiment::PRETRAINED_LABEL) {
                return bad(format!(
                    "a run is labelled `{}`, the row of the pretrained policy itself",
                    crate::experiment::PRETRAINED_LABEL
                ));
            }
            if p.suite == self.data.suite {
                return bad(format!(
                    "[pretrain] suite is the experiment's own suite `{}`: pretrain on another",
                    self.data.suite.name()
                ));
            }
        }
        if self.runtime.devices.is_empty() {
            return bad("runtime.devices is empty".into());
        }
        if !MODEL_PRESETS.contains(&self.model.preset.as_str()) {
            return bad(format!(
                "model.preset `{}` is unknown (known: {})",
                self.model.preset,
                MODEL_PRESETS.join(", ")
            ));
        }
        if let Some(d) = self.model.domain_id.filter(|d| *d < 0) {
            return bad(format!("model.domain_id must be >= 0, got {d}"));
        }
        if let Some(d) = self.model.client_domain_ids.iter().find(|d| **d < 0) {
            return bad(format!("model.client_domain_ids must be >= 0, got {d}"));
        }
        Ok(())
    }

    /// The LoRA requirements of one run: its strategy's against its adapters.
    fn validate_lora(&self, r: &RunConfig) -> std::result::Result<(), String> {
        let lora = self.model.lora.as_ref();
        if let Some(l) = lora {
            if l.rank < 1 {
                return Err(format!("lora.rank must be at least 1, got {}", l.rank));
            }
            if !(l.alpha.is_finite() && l.alpha > 0.0) {
                return Err(format!("lora.alpha must be positive, got {}", l.alpha));
            }
        }
        let Some(l) = lora else {
            return if r.needs_lora() {
                Err(format!(
                    "strategy `{}`{} trains LoRA factors: set [model.lora]",
                    r.strategy.name(),
                    match &r.strategy {
                        StrategyConfig::CoVla(c) => format!(" in mode {:?}", c.mode),
                        _ => String::new(),
                    }
                ))
            } else {
                Ok(())
            };
        };
        match &r.strategy {
            StrategyConfig::CoVla(c) if c.mode == AdmmMode::Sora && !l.sora => {
                Err("co_vla mode \"sora\" soft-thresholds SoRA gates: set lora.sora = true".into())
            }
            StrategyConfig::Flora(s) | StrategyConfig::FlexLora(s) => {
                // The server rebuilds s·B·A with its own alpha: it must be the model's.
                if (s.lora_alpha - l.alpha).abs() > 1e-12 * l.alpha.abs() {
                    return Err(format!(
                        "strategy lora_alpha {} differs from lora.alpha {}",
                        s.lora_alpha, l.alpha
                    ));
                }
                Ok(())
            }
            _ => Ok(()),
        }
    }

    /// The output folder.
    pub fn out_dir(&self) -> PathBuf {
        self.out_dir.clone().unwrap_or_else(|| PathBuf::from("runs").join(&self.name))
    }

    /// Serialises back to TOML (written beside the results).
    pub fn to_toml(&self) -> Result<String> {
        toml::to_string_pretty(self).map_err(|e| RuntimeError::Config(e.to_string()))
    }
}

/// Applies the `preset` a table names, recursively (a preset may start from another, as
/// `libero-paper-lora` does from `libero-paper`).
fn resolve_presets(value: toml::Table, origin: &str, depth: usize) -> Result<toml::Table> {
    let Some(name) = value.get("preset").and_then(|p| p.as_str()).map(str::to_owned) else {
        return Ok(value);
    };
    if depth > PRESETS.len() {
        return Err(RuntimeError::Config(format!("{origin}: presets name each other in a cycle")));
    }
    let (_, base, _) = PRESETS.iter().find(|(n, _, _)| *n == name).ok_or_else(|| {
        RuntimeError::Config(format!(
            "{origin}: unknown preset `{name}` (known: {})",
            PRESETS.iter().map(|p| p.0).collect::<Vec<_>>().join(", ")
        ))
    })?;
    let base: toml::Table = base
        .parse()
        .map_err(|e: toml::de::Error| RuntimeError::Config(format!("preset {name}: {e}")))?;
    let mut base = resolve_presets(base, &format!("preset {name}"), depth + 1)?;
    merge(&mut base, value);
    Ok(base)
}

/// Overlays `top` on `base`: tables merge key by key, everything else (arrays included, so a
/// file's `[[runs]]` replaces the preset's) is replaced.
fn merge(base: &mut toml::Table, top: toml::Table) {
    for (k, v) in top {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(t)) => merge(b, t),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_parse_and_validate() {
        for (name, _, _) in PRESETS {
            let c = ExperimentConfig::preset(name).unwrap();
            assert!(!c.runs.is_empty(), "{name}");
        }
    }

    /// The README's DP measurement config: four private Co-VLA runs whose ε budgets allow
    /// 24, 24, 24 and 23 of the main job's rounds.
    #[test]
    fn the_dp_example_config_parses_with_its_budgets() {
        let c = ExperimentConfig::from_toml(
            include_str!("../../../examples/configs/tabletop_dp.toml"),
            "tabletop_dp.toml",
        )
        .unwrap();
        let rounds: Vec<usize> =
            c.runs.iter().map(|r| r.rounds_within_budget(c.federation.rounds)).collect();
        assert_eq!(rounds, [24, 24, 24, 23]);
        assert!(c.runs.iter().all(|r| r.privacy.is_some()));
    }

    #[test]
    fn the_distributed_dp_example_config_parses() {
        let c = ExperimentConfig::from_toml(
            include_str!("../../../examples/configs/tabletop_dp_secagg.toml"),
            "tabletop_dp_secagg.toml",
        )
        .unwrap();
        assert_eq!(c.runs.len(), 4);
        assert!(c.runs.iter().all(|r| r.secagg.is_some() && r.privacy.is_some()));
    }

    #[test]
    fn the_flexlora_secagg_example_config_parses() {
        let c = ExperimentConfig::from_toml(
            include_str!("../../../examples/configs/tabletop_lora_secagg.toml"),
            "tabletop_lora_secagg.toml",
        )
        .unwrap();
        let labels: Vec<String> = c.runs.iter().map(RunConfig::label).collect();
        assert_eq!(labels, ["flexlora", "flexlora+secagg"]);
        // The LoRA table at 30 rounds, SoRA among its seven runs.
        let c = ExperimentConfig::from_toml(
            include_str!("../../../examples/configs/tabletop_lora_30.toml"),
            "tabletop_lora_30.toml",
        )
        .unwrap();
        assert_eq!((c.federation.rounds, c.runs.len()), (30, 7));
        assert!(c.runs.iter().any(RunConfig::uses_gates));
    }

    #[test]
    fn the_secagg_example_config_parses() {
        let c = ExperimentConfig::from_toml(
            include_str!("../../../examples/configs/tabletop_secagg.toml"),
            "tabletop_secagg.toml",
        )
        .unwrap();
        let labels: Vec<String> = c.runs.iter().map(RunConfig::label).collect();
        assert_eq!(labels, ["co_vla", "co_vla+secagg"]);
        let mut central = c.clone();
        central.runs[1].strategy = StrategyConfig::Centralized;
        let e = central.validate("t").unwrap_err().to_string();
        assert!(e.contains("secure aggregation"), "{e}");
        let mut robust = c.clone();
        robust.runs[1].robust = covla_fed::robust::RobustRule::TrimmedMean { beta: 0.1 };
        let e = robust.validate("t").unwrap_err().to_string();
        assert!(e.contains("only their sum"), "{e}");
        let mut flora = c.clone();
        flora.runs[1].strategy = StrategyConfig::Flora(Default::default());
        let e = flora.validate("t").unwrap_err().to_string();
        assert!(e.contains("stacked factors"), "{e}");
        // FlexLoRA's dense products go through the protocol: it asks only for its adapters.
        let mut flex = c.clone();
        flex.runs[1].strategy = StrategyConfig::FlexLora(Default::default());
        let e = flex.validate("t").unwrap_err().to_string();
        assert!(e.contains("[model.lora]"), "{e}");
    }

    #[test]
    fn file_overrides_preset_and_typos_are_errors() {
        let c = ExperimentConfig::from_toml(
            "preset = \"tabletop-spatial\"\n[federation]\nrounds = 3\n",
            "t",
        )
        .unwrap();
        assert_eq!(c.federation.rounds, 3);
        let base = ExperimentConfig::preset("tabletop-spatial").unwrap();
        assert_eq!(c.federation.local_steps, base.federation.local_steps);
        assert_eq!(c.runs, base.runs);
        let e = ExperimentConfig::from_toml(
            "preset = \"tabletop-spatial\"\n[federation]\nround = 3\n",
            "t",
        )
        .unwrap_err();
        assert!(e.to_string().contains("round"), "{e}");
        let e = ExperimentConfig::from_toml("preset = \"nope\"", "t").unwrap_err();
        assert!(e.to_string().contains("unknown preset"), "{e}");
        let e = ExperimentConfig::from_toml(
            "preset = \"tabletop-spatial\"\n[federation]\nparticipation = 0\n",
            "t",
        )
        .unwrap_err();
        assert!(e.to_string().contains("participation"), "{e}");
    }

    #[test]
    fn the_centralized_budget_is_equal_samples_unless_equal_depth_is_asked_for() {
        let c = ExperimentConfig::preset("tabletop-spatial").unwrap();
        assert_eq!(c.train.budget, Budget::EqualSamples);
        assert_eq!(c.train.budget.centralized_steps(24, 10, 10), 2400);
        let c = ExperimentConfig::from_toml(
            "preset = \"tabletop-spatial\"\n[train]\nbudget = \"equal_depth\"\n",
            "t",
        )
        .unwrap();
        assert_eq!(c.train.budget, Budget::EqualDepth);
        assert_eq!(c.train.budget.centralized_steps(24, 10, 10), 240);
        let e = ExperimentConfig::from_toml(
            "preset = \"tabletop-spatial\"\n[train]\nbudget = \"equal\"\n",
            "t",
        )
        .unwrap_err();
        assert!(e.to_string().contains("equal_depth"), "{e}");
    }

    #[test]
    fn lora_presets_inherit_and_carry_the_paper_ranks() {
        let c = ExperimentConfig::preset("libero-paper-lora").unwrap();
        let base = ExperimentConfig::preset("libero-paper").unwrap();
        assert_eq!(c.data, base.data);
        assert_eq!(c.federation.local_steps, 100);
        assert_eq!(c.federation.rounds, 2500);
        let l = c.model.lora.clone().unwrap();
        assert_eq!(
            (l.rank, l.targets, c.train.lr, c.train.batch_size),
            (64, LoraTargetSet::AllLinear, 1e-3, 32)
        );
        // Gates only where the strategy soft-thresholds them.
        let gated: Vec<bool> = c.runs.iter().map(|r| r.lora(&c.model).unwrap().sora).collect();
        assert_eq!(gated.iter().filter(|g| **g).count(), 1);
        let t = ExperimentConfig::preset("tabletop-lora").unwrap();
        assert_eq!(t.data.suite, Suite::Spatial);
        assert_eq!(t.runs.len(), 5);
        // The main job pretrains on another suite; its stage's policy is this preset's base.
        let main = ExperimentConfig::preset("tabletop-spatial").unwrap();
        let stage = main.pretrain.as_ref().unwrap();
        assert_eq!(stage.suite, Suite::Object);
        assert_eq!(
            t.model.init.as_deref(),
            Some(main.out_dir().join("pretrain/runs/centralized/policy").as_path())
        );
        let back = ExperimentConfig::from_toml(&t.to_toml().unwrap(), "t").unwrap();
        assert_eq!(back, t);
    }

    #[test]
    fn runs_take_a_robust_rule() {
        let mut c = ExperimentConfig::preset("tabletop-spatial").unwrap();
        let text = c.to_toml().unwrap().replace(
            "[[runs]]\nstrategy = { name = \"fedavg\" }",
            "[[runs]]\nstrategy = { name = \"fedavg\" }\nrobust = { rule = \"trimmed_mean\", beta = 0.2 }",
        );
        let toml_runs = format!(
            "{}\n[[runs]]\nstrategy = {{ name = \"fedavg\" }}\nrobust = {{ rule = \"median\" }}\n",
            text
        );
        let back = ExperimentConfig::from_toml(&toml_runs, "t").unwrap();
        let r = back.runs.last().unwrap();
        assert_eq!(r.robust, covla_fed::robust::RobustRule::Median);
        assert_eq!(r.label(), "fedavg+median");
        c.runs = back.runs.clone();
        let again = ExperimentConfig::from_toml(&c.to_toml().unwrap(), "t").unwrap();
        assert_eq!(again.runs, back.runs);
        for bad in [r#"{ rule = "trimmed_mean", beta = 0.7 }"#, r#"{ rule = "mean_of_medians" }"#] {
            let text =
                format!("{text}\n[[runs]]\nstrategy = {{ name = \"fedavg\" }}\nrobust = {bad}\n");
            assert!(ExperimentConfig::from_toml(&text, "t").is_err(), "{bad}");
        }
    }

    #[test]
    fn round_trips_through_toml() {
        let c = ExperimentConfig::preset("tabletop-spatial").unwrap();
        let back = ExperimentConfig::from_toml(&c.to_toml().unwrap(), "t").unwrap();
        assert_eq!(back, c);
    }
}
