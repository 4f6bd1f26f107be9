//! The one model boundary every runtime path goes through (training, federation, evaluation,
//! serving): [`VlaArch`] (a policy before weights) and [`VlaPolicy`] (with weights), each over
//! SmolVLA and X-VLA, plus policy folders of either kind in and out ([`load_policy_dir`],
//! [`VlaPolicy::save_dir`]).
//!
//! What differs between the two lives here and nowhere else: the noise shape of sampling,
//! which adapters train, the tokenizer's newline rule, the pipeline's own steps
//! ([`ModelSteps`]) and the folder layout. An X-VLA folder carries its tokenizer in
//! [`TOKENIZER_SUBDIR`] (LeRobot's X-VLA names `facebook/bart-large`, which a random or
//! word-level policy is not), named by absolute path in the saved tokenizer step.

use std::path::{Path, PathBuf};

use covla_tabletop::rng::SplitMix64;

use crate::hub::{HubCache, resolve_file};
use crate::lora::{LoraConfig, LoraModel};
use crate::nn::{Device, Linear, ParamStore, Tensor};
use crate::processor::{ModelSteps, PolicyProcessors, TokenizerStep};
use crate::smolvla::config::{Feature, Ordered};
use crate::smolvla::{Batch, SmolVlaConfig, SmolVlaPolicy, VlmConfig};
use crate::tokenizer::{LanguageTokenizer, PadTo, TokenizerFiles};
use crate::train::TrainablePolicy;
use crate::xvla::{XVlaConfig, XVlaPolicy};
use crate::{PolicyError, Result};

/// Sub-folder of a covla X-VLA folder holding `tokenizer.json` and `tokenizer_config.json`.
pub const TOKENIZER_SUBDIR: &str = "tokenizer";

/// A policy's architecture without weights: its config (features fitted, switches applied).
#[derive(Debug, Clone)]
pub enum VlaArch {
    /// SmolVLA with its VLM config.
    SmolVla {
        /// Policy config.
        config: SmolVlaConfig,
        /// VLM config.
        vlm: VlmConfig,
    },
    /// X-VLA (its Florence-2 config is inside).
    XVla(XVlaConfig),
}

impl VlaArch {
    /// LeRobot's `type` (`smolvla`, `xvla`).
    pub fn name(&self) -> &'static str {
        match self {
            Self::SmolVla { .. } => "smolvla",
            Self::XVla(_) => "xvla",
        }
    }

    /// Input features in config order.
    pub fn input_features(&self) -> &Ordered<Feature> {
        match self {
            Self::SmolVla { config, .. } => &config.input_features,
            Self::XVla(c) => &c.input_features,
        }
    }

    /// Output features.
    pub fn output_features(&self) -> &Ordered<Feature> {
        match self {
            Self::SmolVla { config, .. } => &config.output_features,
            Self::XVla(c) => &c.output_features,
        }
    }

    /// Feature type -> normalisation mode.
    pub fn normalization_mapping(&self) -> &Ordered<String> {
        match self {
            Self::SmolVla { config, .. } => &config.normalization_mapping,
            Self::XVla(c) => &c.normalization_mapping,
        }
    }

    /// Actions per predicted chunk (the dataset's action deltas).
    pub fn chunk_size(&self) -> usize {
        match self {
            Self::SmolVla { config, .. } => config.chunk_size.max(0) as usize,
            Self::XVla(c) => c.chunk_size.max(0) as usize,
        }
    }

    /// Tokenizer length and padding from the config.
    pub fn tokenizer_settings(&self) -> Result<(usize, PadTo)> {
        match self {
            Self::SmolVla { config, .. } => {
                Ok((config.tokenizer_max_length, PadTo::parse(config.pad_language_to.as_deref())?))
            }
            Self::XVla(c) => Ok((c.tokenizer_max_length, PadTo::parse(Some(&c.pad_language_to))?)),
        }
    }

    /// The pipeline's own steps (X-VLA: domain `domain_id`).
    pub fn steps(&self, domain_id: i64) -> ModelSteps {
        match self {
            Self::SmolVla { .. } => ModelSteps::SmolVla,
            Self::XVla(_) => ModelSteps::XVla { domain_id },
        }
    }

    /// The language tokenizer of `files` with the config's length and padding and the
    /// policy's newline rule.
    pub fn language_tokenizer(&self, files: &TokenizerFiles) -> Result<LanguageTokenizer> {
        let (len, pad) = self.tokenizer_settings()?;
        let t = files.tokenizer(len, pad, &format!("{} tokenizer", self.name()))?;
        Ok(t.with_newline_rule(matches!(self, Self::SmolVla { .. })))
    }

    /// Sets the warmup of LeRobot's scheduler in the saved config.
    pub fn set_warmup_steps(&mut self, steps: usize) {
        match self {
            Self::SmolVla { config, .. } => config.scheduler_warmup_steps = steps,
            Self::XVla(c) => c.scheduler_warmup_steps = steps,
        }
    }

    /// A randomly initialised policy on `device`.
    pub fn build(&self, device: Device) -> Result<VlaPolicy> {
        Ok(match self {
            Self::SmolVla { config, vlm } => {
                VlaPolicy::SmolVla(SmolVlaPolicy::new(config.clone(), vlm.clone(), device)?)
            }
            Self::XVla(c) => VlaPolicy::XVla(XVlaPolicy::new(c.clone(), device)?),
        })
    }
}

/// A SmolVLA or an X-VLA with its weights.
#[derive(Debug)]
pub enum VlaPolicy {
    /// SmolVLA.
    SmolVla(SmolVlaPolicy),
    /// X-VLA.
    XVla(XVlaPolicy),
}

impl From<SmolVlaPolicy> for VlaPolicy {
    fn from(p: SmolVlaPolicy) -> Self {
        Self::SmolVla(p)
    }
}

impl From<XVlaPolicy> for VlaPolicy {
    fn from(p: XVlaPolicy) -> Self {
        Self::XVla(p)
    }
}

impl VlaPolicy {
    /// LeRobot's `type`.
    pub fn name(&self) -> &'static str {
        match self {
            Self::SmolVla(_) => "smolvla",
            Self::XVla(_) => "xvla",
        }
    }

    /// The architecture (config) of the policy.
    pub fn arch(&self) -> VlaArch {
        match self {
            Self::SmolVla(p) => {
                VlaArch::SmolVla { config: p.config.clone(), vlm: p.vlm_config.clone() }
            }
            Self::XVla(p) => VlaArch::XVla(p.config.clone()),
        }
    }

    /// The variables.
    pub fn store(&self) -> &ParamStore {
        match self {
            Self::SmolVla(p) => &p.store,
            Self::XVla(p) => &p.store,
        }
    }

    /// The variables, mutably.
    pub fn store_mut(&mut self) -> &mut ParamStore {
        match self {
            Self::SmolVla(p) => &mut p.store,
            Self::XVla(p) => &mut p.store,
        }
    }

    /// Input features in config order.
    pub fn input_features(&self) -> &Ordered<Feature> {
        match self {
            Self::SmolVla(p) => &p.config.input_features,
            Self::XVla(p) => &p.config.input_features,
        }
    }

    /// Camera keys in config order.
    pub fn image_features(&self) -> Vec<String> {
        self.input_features().keys_of_type("VISUAL")
    }

    /// Actions per predicted chunk.
    pub fn chunk_size(&self) -> i64 {
        match self {
            Self::SmolVla(p) => p.config.chunk_size,
            Self::XVla(p) => p.config.chunk_size,
        }
    }

    /// Actions executed per predicted chunk.
    pub fn n_action_steps(&self) -> usize {
        match self {
            Self::SmolVla(p) => p.config.n_action_steps,
            Self::XVla(p) => p.config.n_action_steps,
        }
    }

    /// The real action width (what a robot receives).
    pub fn action_dim(&self) -> Result<usize> {
        match self {
            Self::SmolVla(p) => p.config.action_dim(),
            Self::XVla(p) => Ok(p.action_space.real_dim().max(0) as usize),
        }
    }

    /// Shape of the sampling noise for `b` observations: SmolVLA (b, chunk, max_action_dim),
    /// X-VLA (b, chunk, the action space's width).
    pub fn noise_shape(&self, b: i64) -> [i64; 3] {
        match self {
            Self::SmolVla(p) => [b, p.config.chunk_size, p.config.max_action_dim],
            Self::XVla(p) => [b, p.config.chunk_size, p.action_space.dim_action()],
        }
    }

    /// One action chunk per observation, (B, chunk, real action width), from `noise` of
    /// [`Self::noise_shape`] (drawn from libtorch without).
    pub fn predict_action_chunk(&self, batch: &Batch, noise: Option<&Tensor>) -> Result<Tensor> {
        match self {
            Self::SmolVla(p) => p.predict_action_chunk(batch, noise),
            Self::XVla(p) => p.predict_action_chunk(batch, noise),
        }
    }

    /// The training loss of `batch` in evaluation mode (no dropout), every random draw from
    /// `rng` as in [`TrainablePolicy::training_loss`]; no gradient is kept.
    pub fn eval_loss(&self, batch: &Batch, rng: &mut SplitMix64) -> Result<f64> {
        let _g = tch::no_grad_guard();
        let loss = match self {
            Self::SmolVla(p) => p.training_loss(batch, Some(rng))?,
            Self::XVla(p) => p.drawn_loss(batch, rng, false)?,
        };
        Ok(loss.f_to_kind(crate::nn::Kind::Double)?.f_double_value(&[])?)
    }

    /// Loads `model.safetensors` into the variables (strict).
    pub fn load_weights(&mut self, path: &Path) -> Result<()> {
        match self {
            Self::SmolVla(p) => p.load_weights(path),
            Self::XVla(p) => p.load_weights(path),
        }
    }

    /// Redraws every weight from `seed` ([`ParamStore::reinit_seeded`]).
    pub fn reinit_seeded(&mut self, seed: u64) -> Result<()> {
        match self {
            Self::SmolVla(p) => p.store.reinit_seeded(seed),
            Self::XVla(p) => p.reinit_seeded(seed),
        }
    }

    /// Attaches adapters for federated fine-tuning. SmolVLA: only adapters train, those whose
    /// output never reaches the loss stay frozen
    /// ([`SmolVlaPolicy::freeze_prefix_only_adapters`]); X-VLA: adapters with the soft
    /// prompts and the action encoder and decoder.
    pub fn add_federated_lora(&mut self, cfg: &LoraConfig) -> Result<Vec<String>> {
        match self {
            Self::SmolVla(p) => {
                let done = p.add_lora(cfg)?;
                p.freeze_prefix_only_adapters();
                Ok(done)
            }
            Self::XVla(p) => p.add_lora(cfg),
        }
    }

    /// Writes a complete LeRobot policy folder (weights, config, processors in the policy's
    /// pipeline order, tokenizer), replacing `dir` atomically. `domain_id` is X-VLA's saved
    /// `xvla_add_domain_id` step.
    pub fn save_dir(
        &self,
        dir: &Path,
        tokenizer: &TokenizerFiles,
        processors: &PolicyProcessors,
        domain_id: i64,
    ) -> Result<()> {
        match self {
            Self::SmolVla(p) => crate::pretrained::save_policy_dir(dir, p, tokenizer, processors),
            Self::XVla(p) => save_xvla_dir(dir, p, tokenizer, processors, domain_id),
        }
    }

    /// Writes `config.json` and `model.safetensors` only (no processors, no tokenizer),
    /// replacing `dir` atomically.
    pub fn save_bare(&self, dir: &Path) -> Result<()> {
        crate::write_dir_atomic(dir, |tmp| match self {
            Self::SmolVla(p) => p.save(tmp),
            Self::XVla(p) => p.save(tmp),
        })
    }

    /// The processors `save_dir` writes for `stats` (the dataset's, keyed by policy feature),
    /// with the tokenizer step when `tokenizer` is set.
    pub fn processors(
        &self,
        stats: &covla_data::meta::Stats,
        tokenizer: bool,
    ) -> Result<PolicyProcessors> {
        let arch = self.arch();
        let step = if tokenizer {
            let (max_length, padding) = arch.tokenizer_settings()?;
            Some(TokenizerStep { tokenizer_name: None, max_length, padding })
        } else {
            None
        };
        PolicyProcessors::from_features(
            arch.input_features(),
            arch.output_features(),
            arch.normalization_mapping(),
            stats,
            step,
        )
    }
}

impl TrainablePolicy for VlaPolicy {
    fn store(&self) -> &ParamStore {
        VlaPolicy::store(self)
    }

    fn store_mut(&mut self) -> &mut ParamStore {
        VlaPolicy::store_mut(self)
    }

    fn training_loss(&self, batch: &Batch, rng: Option<&mut SplitMix64>) -> Result<Tensor> {
        match self {
            Self::SmolVla(p) => p.training_loss(batch, rng),
            Self::XVla(p) => p.training_loss(batch, rng),
        }
    }

    fn optim_group(&self, name: &str) -> (f64, f64) {
        match self {
            Self::SmolVla(p) => p.optim_group(name),
            Self::XVla(p) => p.optim_group(name),
        }
    }
}

impl LoraModel for VlaPolicy {
    fn lora_parts(&mut self) -> (&mut ParamStore, Vec<&mut Linear>) {
        match self {
            Self::SmolVla(p) => p.lora_parts(),
            Self::XVla(p) => p.lora_parts(),
        }
    }

    fn lora_store(&self) -> &ParamStore {
        VlaPolicy::store(self)
    }

    fn add_lora(&mut self, cfg: &LoraConfig) -> Result<Vec<String>> {
        match self {
            Self::SmolVla(p) => p.add_lora(cfg),
            Self::XVla(p) => p.add_lora(cfg),
        }
    }
}

/// The `type` of a policy folder's `config.json` (`smolvla` when absent, as LeRobot's
/// SmolVLA folders before `type` was written).
pub fn policy_type(dir: &Path) -> Result<String> {
    let path = dir.join("config.json");
    let text = std::fs::read_to_string(&path).map_err(|e| PolicyError::io(&path, e))?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| PolicyError::Json {
        path: path.display().to_string(),
        message: e.to_string(),
    })?;
    Ok(v.get("type").and_then(|t| t.as_str()).unwrap_or("smolvla").to_string())
}

/// A loaded policy folder of either kind with its tokenizer, processors and pipeline steps.
#[derive(Debug)]
pub struct LoadedPolicy {
    /// The policy.
    pub policy: VlaPolicy,
    /// Its tokenizer with the saved length, padding and the policy's newline rule.
    pub tokenizer: LanguageTokenizer,
    /// Normaliser and unnormaliser (`None` without `policy_preprocessor.json`).
    pub processors: Option<PolicyProcessors>,
    /// The pipeline's own steps (X-VLA's saved domain id).
    pub steps: ModelSteps,
    /// The folder read.
    pub dir: PathBuf,
}

/// Loads a policy folder (covla's or LeRobot's) of any supported `type`.
pub fn load_policy_dir(dir: &Path, device: Device) -> Result<LoadedPolicy> {
    match policy_type(dir)?.as_str() {
        "smolvla" => {
            let p = crate::pretrained::load_policy_dir(dir, device)?;
            Ok(LoadedPolicy {
                policy: VlaPolicy::SmolVla(p.policy),
                tokenizer: p.tokenizer,
                processors: p.processors,
                steps: ModelSteps::SmolVla,
                dir: p.dir,
            })
        }
        "xvla" => {
            let files = XVlaFiles::resolve(dir)?;
            let tokenizer = files.tokenizer()?;
            let policy = XVlaPolicy::load(dir, device)?;
            Ok(LoadedPolicy {
                policy: VlaPolicy::XVla(policy),
                tokenizer,
                processors: files.processors,
                steps: files.steps,
                dir: dir.to_path_buf(),
            })
        }
        other => Err(PolicyError::Config(format!(
            "{}: policy type `{other}` is not supported (smolvla, xvla)",
            dir.display()
        ))),
    }
}

/// Where an X-VLA folder's parts are, before any weight is read.
#[derive(Debug)]
pub struct XVlaFiles {
    /// Its `config.json`.
    pub config: XVlaConfig,
    /// The saved processors.
    pub processors: Option<PolicyProcessors>,
    /// The saved pipeline's own steps.
    pub steps: ModelSteps,
    /// `tokenizer.json`.
    pub tokenizer_json: PathBuf,
}

impl XVlaFiles {
    /// The tokenizer is the folder's own [`TOKENIZER_SUBDIR`], else the saved tokenizer step's
    /// `tokenizer_name`, else the config's, as a folder or a hub id in the cache.
    pub fn resolve(dir: &Path) -> Result<Self> {
        let config = XVlaConfig::from_file(&dir.join("config.json"))?;
        let pre = dir.join("policy_preprocessor.json");
        let (processors, steps) = if pre.is_file() {
            (Some(PolicyProcessors::load(dir)?), ModelSteps::from_pipeline(&pre)?)
        } else {
            (None, ModelSteps::XVla { domain_id: 0 })
        };
        let own = dir.join(TOKENIZER_SUBDIR).join("tokenizer.json");
        let tokenizer_json = if own.is_file() {
            own
        } else {
            let step = processors.as_ref().and_then(|p| p.tokenizer.as_ref());
            let name = step
                .and_then(|s| s.tokenizer_name.clone())
                .unwrap_or_else(|| config.tokenizer_name.clone());
            let cache = HubCache::from_env().unwrap_or_else(|_| HubCache::new(""));
            let path = resolve_file(&name, &cache, "tokenizer.json").map_err(|e| {
                PolicyError::Config(format!(
                    "{}: no {TOKENIZER_SUBDIR}/tokenizer.json and the tokenizer `{name}` is \
                     not in the Hugging Face cache: {e}",
                    dir.display()
                ))
            })?;
            let _ = resolve_file(&name, &cache, "tokenizer_config.json");
            path
        };
        Ok(Self { config, processors, steps, tokenizer_json })
    }

    /// Tokenizer length and padding: the saved tokenizer step's, else the config's.
    pub fn tokenizer_settings(&self) -> Result<(usize, PadTo)> {
        match self.processors.as_ref().and_then(|p| p.tokenizer.as_ref()) {
            Some(s) => Ok((s.max_length, s.padding)),
            None => VlaArch::XVla(self.config.clone()).tokenizer_settings(),
        }
    }

    /// The tokenizer with the saved settings, without the newline rule.
    pub fn tokenizer(&self) -> Result<LanguageTokenizer> {
        let (len, pad) = self.tokenizer_settings()?;
        Ok(LanguageTokenizer::from_file(&self.tokenizer_json, len, pad)?.with_newline_rule(false))
    }
}

/// [`VlaPolicy::save_dir`] for X-VLA: `config.json` (its `tokenizer_name` the folder's own
/// [`TOKENIZER_SUBDIR`] by absolute path, as LeRobot resolves names against its working
/// directory), `model.safetensors`, both pipelines in LeRobot's X-VLA order, the tokenizer.
fn save_xvla_dir(
    dir: &Path,
    policy: &XVlaPolicy,
    tokenizer: &TokenizerFiles,
    processors: &PolicyProcessors,
    domain_id: i64,
) -> Result<()> {
    crate::write_dir_atomic(dir, |tmp| {
        let name = std::path::absolute(dir)
            .map_err(|e| PolicyError::io(dir, e))?
            .join(TOKENIZER_SUBDIR)
            .display()
            .to_string();
        policy.save_weights(tmp)?;
        let mut config = policy.config.clone();
        config.tokenizer_name = name.clone();
        let cfg = tmp.join("config.json");
        std::fs::write(&cfg, config.to_json()?).map_err(|e| PolicyError::io(&cfg, e))?;
        processors.save_pipelines(tmp, Some(&name), ModelSteps::XVla { domain_id })?;
        tokenizer.write(&tmp.join(TOKENIZER_SUBDIR))
    })
}
