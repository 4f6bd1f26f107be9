//! The one model boundary of every command that trains (`simulate`, `train`, `server`,
//! `client`): which SmolVLA an experiment federates, resolved once into its configs, its
//! tokenizer, the weights it starts from and how the dataset's features reach it.
//!
//! - No `model.init`: the `tiny` preset, trained from scratch, fitted to the data (the
//!   tabletop's, or a LeRobot dataset's cameras, state and action with a word-level
//!   tokenizer over its tasks).
//! - `model.init` = a SmolVLA policy folder (covla's or LeRobot's) or a hub id in the Hugging
//!   Face cache (`lerobot/smolvla_base`): its architecture, VLM and tokenizer, its weights as
//!   the start, and the dataset's features mapped onto its own
//!   ([`covla_policies::features::fit_to_dataset`], with `model.rename_map`).
//!
//! Normalisation is one rule everywhere (training, evaluation, the saved processors and
//! serving): the statistics of the dataset the federation is defined on (`meta/stats.json`,
//! LeRobot's aggregate over every episode of every client), renamed like the features, frozen
//! before round 0. In a deployment the operator hands the federation's `stats.json` to the
//! server (`covla server --stats`, for the saved processors) and to every client (`covla client
//! --stats`), so no frames or per-client statistics travel; a client given none normalises
//! with its own dataset's stats. Building that file from per-client summaries (counts, sums,
//! sums of squares, extrema, quantile sketches) is not implemented yet.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use covla_data::normalize::NormMode as HostNorm;
use covla_policies::features::{RenameMap, fit_to_dataset, rename_stats};
use covla_policies::nn::{self, Device};
use covla_policies::pretrained::resolve_policy;
use covla_policies::processor::{PolicyProcessors, TokenizerStep};
use covla_policies::smolvla::{SmolVlaConfig, SmolVlaPolicy, VlmConfig};
use covla_policies::tabletop::{tabletop_tokenizer_json, tiny_tabletop_config};
use covla_policies::tokenizer::{LanguageTokenizer, PadTo, TokenizerFiles};

use crate::config::{ExperimentConfig, RunConfig};
use crate::{Result, RuntimeError};

/// The model an experiment trains, resolved.
#[derive(Debug, Clone)]
pub struct ModelSetup {
    /// Policy config, features fitted to the data, training switches applied.
    pub config: SmolVlaConfig,
    /// VLM config.
    pub vlm: VlmConfig,
    /// Tokenizer files (written into every saved policy folder).
    pub tokenizer: TokenizerFiles,
    /// `model.safetensors` of `model.init`, loaded as the initial weights.
    pub init_weights: Option<PathBuf>,
    /// Dataset feature key -> policy feature key.
    pub rename: RenameMap,
}

fn cfg_err(m: String) -> RuntimeError {
    RuntimeError::Config(m)
}

impl ModelSetup {
    /// Resolves `cfg.model` for the data at `root` (`tabletop`: the built-in benchmark's).
    /// Only the dataset's metadata is read, so a deployment's server needs no episodes.
    pub fn resolve(cfg: &ExperimentConfig, tabletop: bool, root: &Path) -> Result<Self> {
        let m = &cfg.model;
        let mut setup = match &m.init {
            None => {
                if !m.rename_map.is_empty() {
                    return Err(cfg_err(
                        "model.rename_map maps onto a pretrained policy's cameras: set model.init"
                            .into(),
                    ));
                }
                if tabletop { tiny_tabletop(cfg)? } else { tiny_for_dataset(root)? }
            }
            Some(init) => pretrained(init, tabletop, root, &m.rename_map)?,
        };
        let c = &mut setup.config;
        c.scheduler_warmup_steps = cfg.train.warmup_steps;
        if let Some(v) = m.train_expert_only {
            c.train_expert_only = v;
        }
        if let Some(v) = m.freeze_vision_encoder {
            c.freeze_vision_encoder = v;
        }
        Ok(setup)
    }

    /// The language tokenizer with the policy's length and padding.
    pub fn language_tokenizer(&self) -> Result<LanguageTokenizer> {
        let pad = PadTo::parse(self.config.pad_language_to.as_deref())?;
        Ok(self.tokenizer.tokenizer(
            self.config.tokenizer_max_length,
            pad,
            "experiment tokenizer",
        )?)
    }

    /// The host-side normalisation mode of every feature, keyed by the dataset's keys.
    pub fn host_modes(&self) -> Result<BTreeMap<String, HostNorm>> {
        let back: BTreeMap<&str, &str> =
            self.rename.iter().map(|(d, p)| (p.as_str(), d.as_str())).collect();
        let c = &self.config;
        let mut out = BTreeMap::new();
        for (key, f) in c.input_features.0.iter().chain(&c.output_features.0) {
            let mode = c
                .normalization_mapping
                .0
                .iter()
                .find(|(k, _)| *k == f.kind)
                .map_or("IDENTITY", |(_, m)| m.as_str());
            let data_key = back.get(key.as_str()).copied().unwrap_or(key);
            out.insert(data_key.to_owned(), mode.parse::<HostNorm>()?);
        }
        Ok(out)
    }

    /// The processors a saved policy carries: the normaliser and unnormaliser over `stats`
    /// (the dataset's, renamed to the policy's keys) and, with `tokenizer`, the tokenizer step.
    pub fn processors(
        &self,
        policy: &SmolVlaPolicy,
        stats: &covla_data::meta::Stats,
        tokenizer: bool,
    ) -> Result<PolicyProcessors> {
        // The name is the saved folder's own VLM_SUBDIR, which `save_policy_dir` fills in.
        let step = tokenizer.then(|| TokenizerStep {
            tokenizer_name: None,
            max_length: policy.config.tokenizer_max_length,
            padding: PadTo::parse(policy.config.pad_language_to.as_deref())
                .unwrap_or(PadTo::Longest),
        });
        Ok(PolicyProcessors::from_dataset_stats(
            &policy.config,
            &rename_stats(stats, &self.rename),
            step,
        )?)
    }

    /// The initial model of `run` on `device`, the same weights for every client of the run
    /// (and, without LoRA, for every run): `model.init`'s weights, or drawn from the seed;
    /// then `model.lora`'s adapters attached (only they train) with host-seeded A.
    pub fn initial_policy(
        &self,
        cfg: &ExperimentConfig,
        run: &RunConfig,
        device: Device,
    ) -> Result<SmolVlaPolicy> {
        let seed = cfg.seed;
        nn::manual_seed(seed);
        let mut p = SmolVlaPolicy::new(self.config.clone(), self.vlm.clone(), device)?;
        match &self.init_weights {
            Some(w) => p.load_weights(w).map_err(|e| {
                cfg_err(format!("model.init: its weights do not fit its own config: {e}"))
            })?,
            None => p.store.reinit_seeded(seed)?,
        }
        if let Some(l) = run.lora(&cfg.model) {
            nn::manual_seed(seed);
            p.add_lora(&l.to_lora_config())?;
            crate::experiment::freeze_prefix_only_adapters(&mut p);
            crate::experiment::seed_adapters(&mut p, seed)?;
        }
        Ok(p)
    }
}

fn tiny_tabletop(cfg: &ExperimentConfig) -> Result<ModelSetup> {
    let json = tabletop_tokenizer_json()?;
    let tok = LanguageTokenizer::from_json(&json, None, 24, PadTo::Longest, "tabletop")?;
    let (config, vlm) = tiny_tabletop_config(cfg.data.resolution, tok.vocab_size());
    Ok(ModelSetup {
        config,
        vlm,
        tokenizer: TokenizerFiles::from_json(json),
        init_weights: None,
        rename: RenameMap::new(),
    })
}

/// The tiny config with a LeRobot dataset's cameras, state and action, and a word-level
/// tokenizer over its tasks.
fn tiny_for_dataset(root: &Path) -> Result<ModelSetup> {
    use covla_policies::smolvla::config::{Feature, Ordered};
    let meta = covla_data::DatasetMeta::read(root)?;
    let tasks: Vec<&str> = meta.tasks.values().map(String::as_str).collect();
    let json = covla_policies::tokenizer::word_level_json(tasks.iter().copied())?;
    let longest = tasks.iter().map(|t| t.split_whitespace().count()).max().unwrap_or(0) + 4;
    let tok = LanguageTokenizer::from_json(&json, None, longest, PadTo::Longest, "dataset")?;
    let (mut c, vlm) = tiny_tabletop_config(64, tok.vocab_size());
    let mut inputs = Vec::new();
    for key in meta.info.camera_keys() {
        let f = &meta.info.features[&key];
        let (ch, h, w) = f.chw().ok_or_else(|| {
            cfg_err(format!("{}: camera `{key}` has no CHW shape", root.display()))
        })?;
        inputs.push((key.clone(), Feature { kind: "VISUAL".into(), shape: vec![ch, h, w] }));
    }
    let dim = |k: &str| -> Result<usize> {
        meta.info
            .features
            .get(k)
            .and_then(|f| f.shape.first().copied())
            .ok_or_else(|| cfg_err(format!("{}: no `{k}` feature", root.display())))
    };
    inputs.push((
        "observation.state".into(),
        Feature { kind: "STATE".into(), shape: vec![dim("observation.state")?] },
    ));
    c.input_features = Ordered(inputs);
    c.output_features = Ordered(vec![(
        "action".into(),
        Feature { kind: "ACTION".into(), shape: vec![dim("action")?] },
    )]);
    c.tokenizer_max_length = longest;
    Ok(ModelSetup {
        config: c,
        vlm,
        tokenizer: TokenizerFiles::from_json(json),
        init_weights: None,
        rename: RenameMap::new(),
    })
}

/// `model.init` resolved; the tabletop's features are those of a recorded dataset at `root`
/// too (its cameras `observation.images.{top,wrist}`), so both sources map the same way.
fn pretrained(init: &Path, tabletop: bool, root: &Path, rename: &RenameMap) -> Result<ModelSetup> {
    let name = init.display().to_string();
    let files = resolve_policy(&name, None).map_err(|e| cfg_err(format!("model.init: {e}")))?;
    let tokenizer = TokenizerFiles::read(&files.tokenizer_json)?;
    let (max_length, padding) = files.tokenizer_settings()?;
    let mut config = files.config.clone();
    config.tokenizer_max_length = max_length;
    config.pad_language_to = Some(
        match padding {
            PadTo::Longest => "longest",
            PadTo::MaxLength => "max_length",
        }
        .into(),
    );
    // Weights are stored under the checkpoint's keys whatever the policy was fine-tuned from:
    // an adapter checkpoint's config would make covla build adapters LeRobot never saved.
    config.use_peft = false;
    config.pretrained_path = None;
    let info = match covla_data::meta::Info::read(root) {
        Ok(i) => i,
        Err(e) if tabletop => {
            return Err(cfg_err(format!(
                "the tabletop demonstrations at {} have no readable meta/info.json: {e}",
                root.display()
            )));
        }
        Err(e) => return Err(e.into()),
    };
    let config = fit_to_dataset(&config, &info, rename, &root.display().to_string())?;
    Ok(ModelSetup {
        config,
        vlm: files.vlm_config.clone(),
        tokenizer,
        init_weights: Some(files.weights()),
        rename: rename.clone(),
    })
}
