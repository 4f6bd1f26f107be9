//! The one model boundary of every command that trains (`simulate`, `train`, `server`,
//! `client`): which SmolVLA or X-VLA an experiment federates, resolved once into its
//! architecture ([`VlaArch`]), its tokenizer, the weights it starts from and how the dataset's
//! features reach it. Everything after this is the same code for both policies.
//!
//! - No `model.init`: the `tiny` (SmolVLA) or `xvla-tiny` preset, trained from scratch,
//!   fitted to the data (the tabletop's, or a LeRobot dataset's cameras, state and action
//!   with a word-level tokenizer over its tasks).
//! - `model.init` = a SmolVLA or X-VLA policy folder (covla's or LeRobot's) or a hub id in the
//!   Hugging Face cache (`lerobot/smolvla_base`): its architecture and tokenizer, its weights
//!   as the start, and the dataset's features mapped onto its own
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
use covla_policies::processor::{ModelSteps, PolicyProcessors};
use covla_policies::smolvla::config::{Feature, Ordered};
use covla_policies::tabletop::{
    TOP_IMAGE, WRIST_IMAGE, tabletop_tokenizer_json, tiny_tabletop_config,
};
use covla_policies::tokenizer::{LanguageTokenizer, PadTo, TokenizerFiles};
use covla_policies::vla::{VlaArch, VlaPolicy, XVlaFiles, policy_type};
use covla_policies::xvla::XVlaConfig;
use covla_policies::xvla::presets::{XVlaFeatures, xvla_tiny};

use crate::config::{ExperimentConfig, RunConfig};
use crate::{Result, RuntimeError};

/// The model an experiment trains, resolved.
#[derive(Debug, Clone)]
pub struct ModelSetup {
    /// Policy architecture, features fitted to the data, training switches applied.
    pub arch: VlaArch,
    /// Tokenizer files (written into every saved policy folder).
    pub tokenizer: TokenizerFiles,
    /// `model.safetensors` of `model.init`, loaded as the initial weights.
    pub init_weights: Option<PathBuf>,
    /// Dataset feature key -> policy feature key.
    pub rename: RenameMap,
    /// X-VLA's domain id of the data (0 for SmolVLA, which has none).
    pub domain_id: i64,
    /// X-VLA: each client's domain id (`model.client_domain_ids`; empty: `domain_id`).
    pub client_domain_ids: Vec<i64>,
}

fn cfg_err(m: String) -> RuntimeError {
    RuntimeError::Config(m)
}

/// Side the tiny presets resize every camera to (with padding), as LeRobot's
/// `resize_imgs_with_padding`.
const TINY_SIDE: usize = 64;

impl ModelSetup {
    /// Resolves `cfg.model` for the data at `root` (`tabletop`: the built-in benchmark's).
    /// Only the dataset's metadata is read, so a deployment's server needs no episodes.
    pub fn resolve(cfg: &ExperimentConfig, tabletop: bool, root: &Path) -> Result<Self> {
        let m = &cfg.model;
        let xvla = m.preset == "xvla-tiny";
        let mut setup = match &m.init {
            None => {
                if !m.rename_map.is_empty() {
                    return Err(cfg_err(
                        "model.rename_map maps onto a pretrained policy's cameras: set model.init"
                            .into(),
                    ));
                }
                if tabletop { tiny_tabletop(cfg, xvla)? } else { tiny_for_dataset(root, xvla)? }
            }
            Some(init) => pretrained(init, tabletop, root, &m.rename_map)?,
        };
        if let Some(d) = m.domain_id {
            setup.domain_id = d;
        }
        setup.client_domain_ids.clone_from(&m.client_domain_ids);
        setup.arch.set_warmup_steps(cfg.train.warmup_steps);
        match &mut setup.arch {
            VlaArch::SmolVla { config: c, .. } => {
                if !setup.client_domain_ids.is_empty() {
                    return Err(cfg_err(
                        "model.client_domain_ids is X-VLA's (SmolVLA has no domains)".into(),
                    ));
                }
                if let Some(v) = m.train_expert_only {
                    c.train_expert_only = v;
                }
                if let Some(v) = m.freeze_vision_encoder {
                    c.freeze_vision_encoder = v;
                }
            }
            VlaArch::XVla(c) => {
                if m.train_expert_only.is_some() {
                    return Err(cfg_err(
                        "model.train_expert_only is SmolVLA's switch; X-VLA has \
                         freeze_vision_encoder and LoRA"
                            .into(),
                    ));
                }
                if let Some(v) = m.freeze_vision_encoder {
                    c.freeze_vision_encoder = v;
                }
                check_xvla(c, std::iter::once(&setup.domain_id).chain(&setup.client_domain_ids))?;
            }
        }
        Ok(setup)
    }

    /// Actions per chunk (the dataset's action deltas).
    pub fn chunk_size(&self) -> usize {
        self.arch.chunk_size()
    }

    /// The language tokenizer with the policy's length, padding and newline rule.
    pub fn language_tokenizer(&self) -> Result<LanguageTokenizer> {
        Ok(self.arch.language_tokenizer(&self.tokenizer)?)
    }

    /// The pipeline's own steps every batch goes through (X-VLA: ImageNet, domain id).
    pub fn steps(&self) -> ModelSteps {
        self.arch.steps(self.domain_id)
    }

    /// [`Self::steps`] with client `client`'s domain id.
    pub fn steps_for(&self, client: usize) -> Result<ModelSteps> {
        if self.client_domain_ids.is_empty() {
            return Ok(self.steps());
        }
        let d = self.client_domain_ids.get(client).ok_or_else(|| {
            cfg_err(format!(
                "model.client_domain_ids names {} clients, not client {client}",
                self.client_domain_ids.len()
            ))
        })?;
        Ok(self.arch.steps(*d))
    }

    /// The host-side normalisation mode of every feature, keyed by the dataset's keys.
    pub fn host_modes(&self) -> Result<BTreeMap<String, HostNorm>> {
        let back: BTreeMap<&str, &str> =
            self.rename.iter().map(|(d, p)| (p.as_str(), d.as_str())).collect();
        let a = &self.arch;
        let mut out = BTreeMap::new();
        for (key, f) in a.input_features().0.iter().chain(&a.output_features().0) {
            let mode = a
                .normalization_mapping()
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
        policy: &VlaPolicy,
        stats: &covla_data::meta::Stats,
        tokenizer: bool,
    ) -> Result<PolicyProcessors> {
        Ok(policy.processors(&rename_stats(stats, &self.rename), tokenizer)?)
    }

    /// Writes `policy` as a complete LeRobot folder with processors over `stats`.
    pub fn save_policy(
        &self,
        dir: &Path,
        policy: &VlaPolicy,
        stats: &covla_data::meta::Stats,
    ) -> Result<()> {
        let procs = self.processors(policy, stats, true)?;
        Ok(policy.save_dir(dir, &self.tokenizer, &procs, self.domain_id)?)
    }

    /// The initial model of `run` on `device`, the same weights for every client of the run
    /// (and, without LoRA, for every run): `model.init`'s weights, or drawn from the seed;
    /// then `model.lora`'s adapters attached with host-seeded A.
    pub fn initial_policy(
        &self,
        cfg: &ExperimentConfig,
        run: &RunConfig,
        device: Device,
    ) -> Result<VlaPolicy> {
        let seed = cfg.seed;
        // Construction draws from libtorch's global generator; a client training on another
        // thread must not draw (or reseed it) in between, nor this between its seed and draws.
        let _g = nn::global_generator_lock();
        nn::manual_seed(seed);
        let mut p = self.arch.build(device)?;
        match &self.init_weights {
            Some(w) => p.load_weights(w).map_err(|e| {
                cfg_err(format!("model.init: its weights do not fit its own config: {e}"))
            })?,
            None => p.reinit_seeded(seed)?,
        }
        if let Some(l) = run.lora(&cfg.model) {
            nn::manual_seed(seed);
            p.add_federated_lora(&l.to_lora_config())?;
            crate::experiment::seed_adapters(&mut p, seed)?;
        }
        Ok(p)
    }
}

/// X-VLA's images get ImageNet statistics in their own step, so a normaliser on them would
/// apply twice; the domain ids index per-domain tables.
fn check_xvla<'a>(c: &XVlaConfig, domain_ids: impl IntoIterator<Item = &'a i64>) -> Result<()> {
    if let Some((_, m)) = c.normalization_mapping.0.iter().find(|(k, _)| k == "VISUAL")
        && m != "IDENTITY"
    {
        return Err(cfg_err(format!(
            "X-VLA normalises images with ImageNet statistics; its VISUAL normalization mode \
             must be IDENTITY, not {m}"
        )));
    }
    if let Some(d) = domain_ids.into_iter().find(|d| **d >= c.num_domains) {
        return Err(cfg_err(format!(
            "domain id {d} (model.domain_id / model.client_domain_ids) is not below the X-VLA's num_domains {}",
            c.num_domains
        )));
    }
    Ok(())
}

/// The tiny X-VLA on `cameras` (resized to [`TINY_SIDE`]), with a vocabulary of `vocab`
/// tokens, mean/std-normalised state and action (LeRobot's X-VLA default is IDENTITY, which
/// suits data already in [−1, 1]) and room in BART and the transformer for 64 tokens plus
/// every view's features.
fn xvla_tiny_arch(
    cameras: Vec<(String, usize, usize)>,
    state_dim: usize,
    action_dim: usize,
    vocab: usize,
) -> Result<VlaArch> {
    let c = xvla_tiny(&XVlaFeatures { cameras, state_dim, action_dim: Some(action_dim) })?;
    let mut v: serde_json::Value =
        serde_json::from_str(&c.to_json()?).map_err(|e| cfg_err(e.to_string()))?;
    v["florence_config"]["text_config"]["vocab_size"] = vocab.into();
    v["florence_config"]["text_config"]["max_position_embeddings"] = 256.into();
    v["max_len_seq"] = 512.into();
    v["resize_imgs_with_padding"] = serde_json::json!([TINY_SIDE, TINY_SIDE]);
    v["normalization_mapping"] =
        serde_json::json!({"VISUAL": "IDENTITY", "STATE": "MEAN_STD", "ACTION": "MEAN_STD"});
    Ok(VlaArch::XVla(XVlaConfig::from_json(&v.to_string(), "preset xvla-tiny")?))
}

fn tiny_tabletop(cfg: &ExperimentConfig, xvla: bool) -> Result<ModelSetup> {
    let json = tabletop_tokenizer_json()?;
    let tok = LanguageTokenizer::from_json(&json, None, 24, PadTo::Longest, "tabletop")?;
    let r = cfg.data.resolution;
    let arch = if xvla {
        xvla_tiny_arch(
            vec![(TOP_IMAGE.into(), r, r), (WRIST_IMAGE.into(), r, r)],
            covla_tabletop::STATE_DIM,
            covla_tabletop::ACTION_DIM,
            tok.vocab_size(),
        )?
    } else {
        let (config, vlm) = tiny_tabletop_config(r, tok.vocab_size());
        VlaArch::SmolVla { config, vlm }
    };
    Ok(ModelSetup {
        arch,
        tokenizer: TokenizerFiles::from_json(json),
        init_weights: None,
        rename: RenameMap::new(),
        domain_id: 0,
        client_domain_ids: Vec::new(),
    })
}

/// The tiny config with a LeRobot dataset's cameras, state and action, and a word-level
/// tokenizer over its tasks.
fn tiny_for_dataset(root: &Path, xvla: bool) -> Result<ModelSetup> {
    let meta = covla_data::DatasetMeta::read(root)?;
    let tasks: Vec<&str> = meta.tasks.values().map(String::as_str).collect();
    let json = covla_policies::tokenizer::word_level_json(tasks.iter().copied())?;
    let longest = tasks.iter().map(|t| t.split_whitespace().count()).max().unwrap_or(0) + 4;
    let tok = LanguageTokenizer::from_json(&json, None, longest, PadTo::Longest, "dataset")?;
    let mut cameras = Vec::new();
    for key in meta.info.camera_keys() {
        let f = &meta.info.features[&key];
        let (ch, h, w) = f.chw().ok_or_else(|| {
            cfg_err(format!("{}: camera `{key}` has no CHW shape", root.display()))
        })?;
        if ch != 3 {
            return Err(cfg_err(format!(
                "{}: camera `{key}` has {ch} channels, not 3",
                root.display()
            )));
        }
        cameras.push((key.clone(), h, w));
    }
    let dim = |k: &str| -> Result<usize> {
        meta.info
            .features
            .get(k)
            .and_then(|f| f.shape.first().copied())
            .ok_or_else(|| cfg_err(format!("{}: no `{k}` feature", root.display())))
    };
    let (state, action) = (dim("observation.state")?, dim("action")?);
    let arch = if xvla {
        xvla_tiny_arch(cameras, state, action, tok.vocab_size())?
    } else {
        let (mut c, vlm) = tiny_tabletop_config(TINY_SIDE, tok.vocab_size());
        let mut inputs: Vec<(String, Feature)> = cameras
            .into_iter()
            .map(|(k, h, w)| (k, Feature { kind: "VISUAL".into(), shape: vec![3, h, w] }))
            .collect();
        inputs.push((
            "observation.state".into(),
            Feature { kind: "STATE".into(), shape: vec![state] },
        ));
        c.input_features = Ordered(inputs);
        c.output_features = Ordered(vec![(
            "action".into(),
            Feature { kind: "ACTION".into(), shape: vec![action] },
        )]);
        c.tokenizer_max_length = longest;
        VlaArch::SmolVla { config: c, vlm }
    };
    Ok(ModelSetup {
        arch,
        tokenizer: TokenizerFiles::from_json(json),
        init_weights: None,
        rename: RenameMap::new(),
        domain_id: 0,
        client_domain_ids: Vec::new(),
    })
}

/// The dataset's `meta/info.json` (the tabletop's demonstrations are a recorded dataset too,
/// cameras `observation.images.{top,wrist}`, so both sources map the same way).
fn dataset_info(tabletop: bool, root: &Path) -> Result<covla_data::meta::Info> {
    match covla_data::meta::Info::read(root) {
        Ok(i) => Ok(i),
        Err(e) if tabletop => Err(cfg_err(format!(
            "the tabletop demonstrations at {} have no readable meta/info.json: {e}",
            root.display()
        ))),
        Err(e) => Err(e.into()),
    }
}

/// `model.init` resolved: a SmolVLA (folder or hub id) or an X-VLA folder.
fn pretrained(init: &Path, tabletop: bool, root: &Path, rename: &RenameMap) -> Result<ModelSetup> {
    if init.is_dir() && policy_type(init)? == "xvla" {
        return pretrained_xvla(init, tabletop, root, rename);
    }
    let name = init.display().to_string();
    let files = resolve_policy(&name, None).map_err(|e| cfg_err(format!("model.init: {e}")))?;
    let tokenizer = TokenizerFiles::read(&files.tokenizer_json)?;
    let (max_length, padding) = files.tokenizer_settings()?;
    let mut config = files.config.clone();
    config.tokenizer_max_length = max_length;
    config.pad_language_to = Some(padding.name().into());
    // Weights are stored under the checkpoint's keys whatever the policy was fine-tuned from:
    // an adapter checkpoint's config would make covla build adapters LeRobot never saved.
    config.use_peft = false;
    config.pretrained_path = None;
    let info = dataset_info(tabletop, root)?;
    let config = fit_to_dataset(&config, &info, rename, &root.display().to_string())?;
    Ok(ModelSetup {
        arch: VlaArch::SmolVla { config, vlm: files.vlm_config.clone() },
        tokenizer,
        init_weights: Some(files.weights()),
        rename: rename.clone(),
        domain_id: 0,
        client_domain_ids: Vec::new(),
    })
}

fn pretrained_xvla(
    init: &Path,
    tabletop: bool,
    root: &Path,
    rename: &RenameMap,
) -> Result<ModelSetup> {
    let files = XVlaFiles::resolve(init).map_err(|e| cfg_err(format!("model.init: {e}")))?;
    let tokenizer = TokenizerFiles::read(&files.tokenizer_json)?;
    let (max_length, padding) = files.tokenizer_settings()?;
    let mut config = files.config.clone();
    config.tokenizer_max_length = max_length;
    config.pad_language_to = padding.name().into();
    let info = dataset_info(tabletop, root)?;
    let config = fit_to_dataset(&config, &info, rename, &root.display().to_string())?;
    let domain_id = match files.steps {
        ModelSteps::XVla { domain_id } => domain_id,
        ModelSteps::SmolVla => 0,
    };
    Ok(ModelSetup {
        arch: VlaArch::XVla(config),
        tokenizer,
        init_weights: Some(init.join("model.safetensors")),
        rename: rename.clone(),
        domain_id,
        client_domain_ids: Vec::new(),
    })
}
