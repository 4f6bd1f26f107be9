//! LeRobot 0.6.1's normaliser and unnormaliser processor steps, loaded from a saved pipeline
//! (`policy_preprocessor.json` + `..._normalizer_processor.safetensors`,
//! `policy_postprocessor.json` + `..._unnormalizer_processor.safetensors`).
//!
//! Modes and their maps (eps from the step config, 1e-8 by default):
//! MEAN_STD (x − mean)/(std + eps), inverse x·std + mean; MIN_MAX 2(x − min)/d − 1 with
//! d = max − min (eps where zero), inverse (x + 1)/2·d + min; QUANTILES / QUANTILE10 the same
//! with q01/q99 or q10/q90, inverse (x + 1)·d/2 + q; IDENTITY unchanged. A feature without
//! stats is left unchanged, as in LeRobot. The op order is LeRobot's, so results agree bit for bit.

use std::collections::BTreeMap;
use std::path::Path;

use crate::nn::{Kind, Tensor};
use crate::smolvla::config::{Feature, Ordered};
use crate::smolvla::policy::{ACTION, Batch, read_safetensors};
use crate::tokenizer::PadTo;
use crate::{PolicyError, Result};

/// A normalisation mode (LeRobot's `NormalizationMode`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NormMode {
    /// Unchanged.
    Identity,
    /// (x − mean) / (std + eps).
    MeanStd,
    /// Affine map of [min, max] to [−1, 1].
    MinMax,
    /// Affine map of [q01, q99] to [−1, 1].
    Quantiles,
    /// Affine map of [q10, q90] to [−1, 1].
    Quantile10,
}

impl NormMode {
    /// Parses `IDENTITY`, `MEAN_STD`, `MIN_MAX`, `QUANTILES`, `QUANTILE10`.
    pub fn parse(s: &str) -> Result<Self> {
        Ok(match s {
            "IDENTITY" => Self::Identity,
            "MEAN_STD" => Self::MeanStd,
            "MIN_MAX" => Self::MinMax,
            "QUANTILES" => Self::Quantiles,
            "QUANTILE10" => Self::Quantile10,
            o => return Err(PolicyError::Config(format!("unknown normalization mode `{o}`"))),
        })
    }
}

/// Per-feature statistics: feature key -> stat name (`mean`, `std`, `min`, `max`, `q01`, ...) -> f32 tensor.
pub type Stats = BTreeMap<String, BTreeMap<String, Tensor>>;

/// One normaliser (or unnormaliser) step: features, mode per feature type, stats.
#[derive(Debug)]
pub struct Normalizer {
    /// Features the step knows, in config order.
    pub features: Vec<(String, Feature)>,
    /// Mode per feature type (`VISUAL`, `STATE`, `ACTION`, ...); absent types are IDENTITY.
    pub norm_map: Vec<(String, NormMode)>,
    /// Division guard.
    pub eps: f64,
    /// When set, only these observation keys are transformed.
    pub normalize_observation_keys: Option<Vec<String>>,
    stats: Stats,
}

fn json_err(path: &Path, m: impl Into<String>) -> PolicyError {
    PolicyError::Json { path: path.display().to_string(), message: m.into() }
}

impl Normalizer {
    /// A step from features, a mode map and stats (f32; 1-D visual stats become (C, 1, 1)).
    pub fn new(
        features: Vec<(String, Feature)>,
        norm_map: Vec<(String, NormMode)>,
        eps: f64,
        stats: Stats,
    ) -> Result<Self> {
        let mut n = Self { features, norm_map, eps, normalize_observation_keys: None, stats };
        for (key, f) in &n.features {
            let Some(s) = n.stats.get_mut(key) else { continue };
            for t in s.values_mut() {
                let mut v = t.f_to_kind(Kind::Float)?;
                if f.kind == "VISUAL" && v.dim() == 1 {
                    v = v.f_reshape([-1, 1, 1])?;
                }
                *t = v;
            }
        }
        Ok(n)
    }

    /// Stats from a flat safetensors state (`"{feature}.{stat}"` keys, split at the last dot).
    pub fn stats_from_flat(tensors: Vec<(String, Tensor)>) -> Stats {
        let mut stats = Stats::new();
        for (k, t) in tensors {
            let (key, stat) = match k.rsplit_once('.') {
                Some((a, b)) => (a.to_owned(), b.to_owned()),
                None => (k.clone(), String::new()),
            };
            stats.entry(key).or_default().insert(stat, t);
        }
        stats
    }

    /// The step named `registry_name` (`normalizer_processor` or `unnormalizer_processor`) of a
    /// saved pipeline JSON, with its `state_file` read from the same folder.
    pub fn from_pipeline(path: &Path, registry_name: &str) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| PolicyError::io(path, e))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| json_err(path, e.to_string()))?;
        let steps = v
            .get("steps")
            .and_then(|s| s.as_array())
            .ok_or_else(|| json_err(path, "no `steps` list"))?;
        let step = steps
            .iter()
            .find(|s| s.get("registry_name").and_then(|r| r.as_str()) == Some(registry_name))
            .ok_or_else(|| json_err(path, format!("no `{registry_name}` step")))?;
        let cfg = step.get("config").ok_or_else(|| json_err(path, "step without config"))?;
        let features: Ordered<Feature> =
            serde_json::from_value(cfg.get("features").cloned().unwrap_or(serde_json::json!({})))
                .map_err(|e| json_err(path, format!("features: {e}")))?;
        let raw_map: Ordered<String> =
            serde_json::from_value(cfg.get("norm_map").cloned().unwrap_or(serde_json::json!({})))
                .map_err(|e| json_err(path, format!("norm_map: {e}")))?;
        let norm_map = raw_map
            .0
            .into_iter()
            .map(|(k, m)| Ok((k, NormMode::parse(&m)?)))
            .collect::<Result<Vec<_>>>()?;
        let eps = cfg.get("eps").and_then(|e| e.as_f64()).unwrap_or(1e-8);
        let stats = match step.get("state_file").and_then(|s| s.as_str()) {
            Some(f) => {
                let dir = path.parent().unwrap_or(Path::new("."));
                Self::stats_from_flat(read_safetensors(&dir.join(f))?)
            }
            None => Stats::new(),
        };
        let mut n = Self::new(features.0, norm_map, eps, stats)?;
        n.normalize_observation_keys = cfg
            .get("normalize_observation_keys")
            .and_then(|k| k.as_array())
            .map(|a| a.iter().filter_map(|x| x.as_str().map(str::to_owned)).collect());
        Ok(n)
    }

    /// The stats of one feature, if any.
    pub fn stats(&self, key: &str) -> Option<&BTreeMap<String, Tensor>> {
        self.stats.get(key)
    }

    /// The mode of a feature type (IDENTITY when unmapped).
    pub fn mode(&self, feature_type: &str) -> NormMode {
        self.norm_map
            .iter()
            .find(|(k, _)| k == feature_type)
            .map_or(NormMode::Identity, |(_, m)| *m)
    }

    /// `_apply_transform`: (un)normalises `t` (any shape broadcasting against the stats) as
    /// feature `key` of type `feature_type`; returns a tensor of `t`'s shape and kind.
    pub fn transform(
        &self,
        t: &Tensor,
        key: &str,
        feature_type: &str,
        inverse: bool,
    ) -> Result<Tensor> {
        let mode = self.mode(feature_type);
        let Some(stats) = self.stats.get(key) else { return Ok(t.shallow_clone()) };
        if mode == NormMode::Identity {
            return Ok(t.shallow_clone());
        }
        let stat = |name: &str| -> Result<Tensor> {
            let s = stats.get(name).ok_or_else(|| {
                PolicyError::Config(format!(
                    "{mode:?} normalisation of `{key}` needs stat `{name}`"
                ))
            })?;
            Ok(s.f_to_kind(t.kind())?.f_to_device(t.device())?)
        };
        let eps_where_zero = |d: Tensor| -> Result<Tensor> {
            let eps =
                Tensor::f_from_slice(&[self.eps])?.f_to_kind(t.kind())?.f_to_device(t.device())?;
            Ok(eps.f_where_self(&d.f_eq(0.0)?, &d)?)
        };
        let (lo, hi) = match mode {
            NormMode::MeanStd => {
                let (mean, std) = (stat("mean")?, stat("std")?);
                return Ok(if inverse {
                    t.f_mul(&std)?.f_add(&mean)?
                } else {
                    t.f_sub(&mean)?.f_div(&std.f_add_scalar(self.eps)?)?
                });
            }
            NormMode::MinMax => {
                let (lo, hi) = (stat("min")?, stat("max")?);
                let d = eps_where_zero(hi.f_sub(&lo)?)?;
                return Ok(if inverse {
                    t.f_add_scalar(1.0)?.f_div_scalar(2.0)?.f_mul(&d)?.f_add(&lo)?
                } else {
                    t.f_sub(&lo)?.f_mul_scalar(2.0)?.f_div(&d)?.f_sub_scalar(1.0)?
                });
            }
            NormMode::Quantiles => (stat("q01")?, stat("q99")?),
            NormMode::Quantile10 => (stat("q10")?, stat("q90")?),
            NormMode::Identity => return Ok(t.shallow_clone()),
        };
        let d = eps_where_zero(hi.f_sub(&lo)?)?;
        Ok(if inverse {
            t.f_add_scalar(1.0)?.f_mul(&d)?.f_div_scalar(2.0)?.f_add(&lo)?
        } else {
            t.f_sub(&lo)?.f_mul_scalar(2.0)?.f_div(&d)?.f_sub_scalar(1.0)?
        })
    }

    fn apply(&self, batch: &mut Batch, inverse: bool) -> Result<()> {
        for (key, f) in &self.features {
            if f.kind == "ACTION" {
                continue;
            }
            if let Some(keys) = &self.normalize_observation_keys
                && !keys.contains(key)
            {
                continue;
            }
            if let Some(t) = batch.get(key) {
                let out = self.transform(t, key, &f.kind, inverse)?;
                batch.insert(key.clone(), out);
            }
        }
        if let Some(a) = batch.get(ACTION) {
            let out = self.transform(a, ACTION, "ACTION", inverse)?;
            batch.insert(ACTION.into(), out);
        }
        Ok(())
    }

    /// The normaliser step on a batch: observation features it knows, and `action`.
    pub fn normalize(&self, batch: &mut Batch) -> Result<()> {
        self.apply(batch, false)
    }

    /// The unnormaliser step on a batch.
    pub fn unnormalize(&self, batch: &mut Batch) -> Result<()> {
        self.apply(batch, true)
    }

    /// Unnormalises an action tensor (…, action_dim).
    pub fn unnormalize_action(&self, action: &Tensor) -> Result<Tensor> {
        self.transform(action, ACTION, "ACTION", true)
    }
}

/// The saved `tokenizer_processor` step's settings (full SmolVLA pipelines have one).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TokenizerStep {
    /// Hub id or folder of the tokenizer (`vlm_model_name`), when saved.
    pub tokenizer_name: Option<String>,
    /// Truncation length.
    pub max_length: usize,
    /// `longest` or `max_length`.
    pub padding: PadTo,
}

impl TokenizerStep {
    /// The `tokenizer_processor` step of a pipeline JSON, if it has one. Settings covla does
    /// not implement (left padding, no truncation) are an error rather than silently changed.
    pub fn from_pipeline(path: &Path) -> Result<Option<Self>> {
        let text = std::fs::read_to_string(path).map_err(|e| PolicyError::io(path, e))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| json_err(path, e.to_string()))?;
        let Some(step) = v.get("steps").and_then(|s| s.as_array()).and_then(|s| {
            s.iter().find(|s| {
                s.get("registry_name").and_then(|r| r.as_str()) == Some("tokenizer_processor")
            })
        }) else {
            return Ok(None);
        };
        let cfg =
            step.get("config").ok_or_else(|| json_err(path, "tokenizer step without config"))?;
        let get_str = |k: &str| cfg.get(k).and_then(|x| x.as_str());
        if get_str("padding_side").is_some_and(|s| s != "right") {
            return Err(json_err(path, "tokenizer padding_side other than \"right\""));
        }
        if cfg.get("truncation").and_then(|t| t.as_bool()) == Some(false) {
            return Err(json_err(path, "tokenizer without truncation"));
        }
        // LeRobot's `TokenizerProcessorStep` defaults: max_length 512, padding "max_length".
        let max_length = cfg.get("max_length").and_then(|m| m.as_u64()).unwrap_or(512) as usize;
        let padding = PadTo::parse(Some(get_str("padding").unwrap_or("max_length")))?;
        Ok(Some(Self {
            tokenizer_name: get_str("tokenizer_name").map(str::to_owned),
            max_length,
            padding,
        }))
    }
}

/// A policy folder's saved normaliser (input side), tokenizer settings and unnormaliser
/// (output side).
#[derive(Debug)]
pub struct PolicyProcessors {
    /// `normalizer_processor` of `policy_preprocessor.json`.
    pub normalizer: Normalizer,
    /// `tokenizer_processor` of `policy_preprocessor.json`, when present.
    pub tokenizer: Option<TokenizerStep>,
    /// `unnormalizer_processor` of `policy_postprocessor.json`.
    pub unnormalizer: Normalizer,
}

impl PolicyProcessors {
    /// Reads `policy_preprocessor.json` and `policy_postprocessor.json` in `dir`.
    pub fn load(dir: &Path) -> Result<Self> {
        let pre = dir.join("policy_preprocessor.json");
        Ok(Self {
            normalizer: Normalizer::from_pipeline(&pre, "normalizer_processor")?,
            tokenizer: TokenizerStep::from_pipeline(&pre)?,
            unnormalizer: Normalizer::from_pipeline(
                &dir.join("policy_postprocessor.json"),
                "unnormalizer_processor",
            )?,
        })
    }
}

impl Normalizer {
    /// A step over `features` with a dataset's `meta/stats.json` statistics (as LeRobot builds
    /// its processors from `dataset.meta.stats`); stats of other features are dropped.
    pub fn from_dataset_stats(
        features: Vec<(String, Feature)>,
        norm_map: Vec<(String, NormMode)>,
        stats: &covla_data::meta::Stats,
    ) -> Result<Self> {
        let mut out = Stats::new();
        for (key, _) in &features {
            let Some(s) = stats.get(key) else { continue };
            let mut m = BTreeMap::new();
            for (name, v) in s {
                let vals: Vec<f32> = v.values.iter().map(|&x| x as f32).collect();
                let shape: Vec<i64> = v.shape.iter().map(|&d| d as i64).collect();
                m.insert(name.clone(), Tensor::f_from_slice(&vals)?.f_reshape(&shape)?);
            }
            out.insert(key.clone(), m);
        }
        Self::new(features, norm_map, 1e-8, out)
    }

    /// The step's JSON config (LeRobot's `NormalizerProcessorStep` fields).
    fn config_json(&self) -> serde_json::Value {
        let features: serde_json::Map<String, serde_json::Value> = self
            .features
            .iter()
            .map(|(k, f)| (k.clone(), serde_json::json!({"type": f.kind, "shape": f.shape})))
            .collect();
        let norm_map: serde_json::Map<String, serde_json::Value> = self
            .norm_map
            .iter()
            .map(|(k, m)| (k.clone(), serde_json::Value::from(m.name())))
            .collect();
        serde_json::json!({"eps": self.eps, "features": features, "norm_map": norm_map})
    }

    /// The stats as LeRobot's flat state file (`"{feature}.{stat}"`, f32).
    fn state_set(&self) -> Result<covla_params::ParamSet> {
        let mut set = covla_params::ParamSet::new();
        for (key, stats) in &self.stats {
            for (name, t) in stats {
                let full = format!("{key}.{name}");
                set.push(
                    full.clone(),
                    crate::nn::paramset_tensor(&full, t, covla_params::Role::Frozen)?,
                )?;
            }
        }
        Ok(crate::smolvla::policy::sort_like_safetensors(&set))
    }
}

impl NormMode {
    /// LeRobot's spelling.
    pub fn name(self) -> &'static str {
        match self {
            Self::Identity => "IDENTITY",
            Self::MeanStd => "MEAN_STD",
            Self::MinMax => "MIN_MAX",
            Self::Quantiles => "QUANTILES",
            Self::Quantile10 => "QUANTILE10",
        }
    }
}

impl PolicyProcessors {
    /// SmolVLA's processors for `config` with a dataset's stats: the normaliser over every
    /// input and output feature, the unnormaliser over the outputs.
    pub fn from_dataset_stats(
        config: &crate::smolvla::SmolVlaConfig,
        stats: &covla_data::meta::Stats,
        tokenizer: Option<TokenizerStep>,
    ) -> Result<Self> {
        Self::from_features(
            &config.input_features,
            &config.output_features,
            &config.normalization_mapping,
            stats,
            tokenizer,
        )
    }

    /// Any policy's processors: the normaliser over every input and output feature with the
    /// modes of `norm_map` (feature type -> mode), the unnormaliser over the outputs.
    pub fn from_features(
        inputs: &Ordered<Feature>,
        outputs: &Ordered<Feature>,
        norm_map: &Ordered<String>,
        stats: &covla_data::meta::Stats,
        tokenizer: Option<TokenizerStep>,
    ) -> Result<Self> {
        let norm_map = norm_map
            .0
            .iter()
            .map(|(k, m)| Ok((k.clone(), NormMode::parse(m)?)))
            .collect::<Result<Vec<_>>>()?;
        let mut all = inputs.0.clone();
        all.extend(outputs.0.iter().cloned());
        Ok(Self {
            normalizer: Normalizer::from_dataset_stats(all, norm_map.clone(), stats)?,
            tokenizer,
            unnormalizer: Normalizer::from_dataset_stats(outputs.0.clone(), norm_map, stats)?,
        })
    }

    /// Writes `policy_preprocessor.json` and `policy_postprocessor.json` with their state files
    /// into `dir`, in LeRobot 0.6.1's step order for SmolVLA (so LeRobot loads them too).
    pub fn save(&self, dir: &Path) -> Result<()> {
        self.save_naming_tokenizer(dir, None)
    }

    /// [`Self::save`] with the tokenizer step's `tokenizer_name` replaced by `tokenizer_name`
    /// (a policy folder names its own tokenizer by absolute path, which LeRobot resolves from
    /// any working directory).
    pub fn save_naming_tokenizer(&self, dir: &Path, tokenizer_name: Option<&str>) -> Result<()> {
        self.save_pipelines(dir, tokenizer_name, ModelSteps::SmolVla)
    }

    /// [`Self::save_naming_tokenizer`] with `steps`' own steps in LeRobot's pipeline order for
    /// that policy (SmolVLA: newline before the tokenizer; X-VLA: image to float, ImageNet
    /// normalisation and domain id after it).
    pub fn save_pipelines(
        &self,
        dir: &Path,
        tokenizer_name: Option<&str>,
        steps: ModelSteps,
    ) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| PolicyError::io(dir, e))?;
        let device = serde_json::json!({"registry_name": "device_processor",
            "config": {"device": "cpu", "float_dtype": null}});
        let mut pre = vec![
            serde_json::json!({"registry_name": "rename_observations_processor",
                "config": {"rename_map": {}}}),
            serde_json::json!({"registry_name": "to_batch_processor", "config": {}}),
        ];
        if steps == ModelSteps::SmolVla {
            pre.push(
                serde_json::json!({"registry_name": "smolvla_new_line_processor", "config": {}}),
            );
        }
        if let Some(t) = &self.tokenizer {
            let mut cfg = serde_json::json!({
                "max_length": t.max_length,
                "task_key": "task",
                "padding_side": "right",
                "padding": t.padding.name(),
                "truncation": true,
            });
            if let Some(n) = tokenizer_name.or(t.tokenizer_name.as_deref()) {
                cfg["tokenizer_name"] = serde_json::Value::from(n);
            }
            pre.push(serde_json::json!({"registry_name": "tokenizer_processor", "config": cfg}));
        }
        if let ModelSteps::XVla { domain_id } = steps {
            pre.push(serde_json::json!({"registry_name": "xvla_image_to_float",
                "config": {"image_keys": null, "validate_range": true}}));
            pre.push(serde_json::json!({"registry_name": "xvla_imagenet_normalize",
                "config": {"image_keys": null}}));
            pre.push(serde_json::json!({"registry_name": "xvla_add_domain_id",
                "config": {"domain_id": domain_id}}));
        }
        pre.push(device.clone());
        let norm_file =
            format!("policy_preprocessor_step_{}_normalizer_processor.safetensors", pre.len());
        pre.push(serde_json::json!({"registry_name": "normalizer_processor",
            "config": self.normalizer.config_json(), "state_file": norm_file}));
        let unnorm_file = "policy_postprocessor_step_0_unnormalizer_processor.safetensors";
        let post = vec![
            serde_json::json!({"registry_name": "unnormalizer_processor",
                "config": self.unnormalizer.config_json(), "state_file": unnorm_file}),
            device,
        ];
        crate::st_torch::save(
            &self.normalizer.state_set()?,
            &BTreeMap::new(),
            &dir.join(&norm_file),
        )?;
        crate::st_torch::save(
            &self.unnormalizer.state_set()?,
            &BTreeMap::new(),
            &dir.join(unnorm_file),
        )?;
        for (name, steps) in [("policy_preprocessor", pre), ("policy_postprocessor", post)] {
            let doc = serde_json::json!({"name": name, "steps": steps});
            let text = serde_json::to_string_pretty(&doc)
                .map_err(|e| PolicyError::Config(e.to_string()))?;
            crate::util::write_atomic(&dir.join(format!("{name}.json")), text.as_bytes())?;
        }
        Ok(())
    }
}

/// Prefix of the camera keys LeRobot's X-VLA image steps act on.
const OBS_IMAGES_PREFIX: &str = "observation.images.";

/// Largest domain id a pipeline may name (X-VLA's tables have `num_domains` rows; the model
/// checks the id against them).
const MAX_DOMAIN_ID: i64 = 1 << 20;

/// The policy-specific steps of a preprocessor pipeline around the shared ones (rename, batch,
/// tokenizer, device, normaliser).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ModelSteps {
    /// SmolVLA: the newline rule before the tokenizer (applied by the tokenizer itself).
    #[default]
    SmolVla,
    /// X-VLA: images to [0, 1], ImageNet normalisation, and `domain_id` (B,) int64 added.
    XVla {
        /// The embodiment's domain (LeRobot's default 0).
        domain_id: i64,
    },
}

impl ModelSteps {
    /// Applies the steps to a batch (tokenised, on its device). The normaliser, which covla
    /// runs on the host before this, leaves X-VLA's images alone (their mode is IDENTITY), so
    /// the order matches LeRobot's.
    pub fn apply(&self, batch: &mut Batch) -> Result<()> {
        let ModelSteps::XVla { domain_id } = *self else { return Ok(()) };
        let keys: Vec<String> =
            batch.keys().filter(|k| k.starts_with(OBS_IMAGES_PREFIX)).cloned().collect();
        let mut rows = None;
        for k in keys {
            let img = &batch[&k];
            rows = Some((img.size()[0], img.device()));
            let n = crate::xvla::policy::imagenet_normalize(img)?;
            batch.insert(k, n);
        }
        let (b, dev) = match rows {
            Some(r) => r,
            None => match batch.values().next() {
                Some(t) => (t.size().first().copied().unwrap_or(1), t.device()),
                None => return Ok(()),
            },
        };
        batch.insert("domain_id".into(), Tensor::f_full([b], domain_id, (Kind::Int64, dev))?);
        Ok(())
    }

    /// The steps of a saved `policy_preprocessor.json`: X-VLA's when it has
    /// `xvla_add_domain_id` (its `domain_id`), SmolVLA's otherwise.
    pub fn from_pipeline(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| PolicyError::io(path, e))?;
        let v: serde_json::Value =
            serde_json::from_str(&text).map_err(|e| json_err(path, e.to_string()))?;
        let steps = v.get("steps").and_then(|s| s.as_array()).cloned().unwrap_or_default();
        let name = |s: &serde_json::Value| {
            s.get("registry_name").and_then(|r| r.as_str()).unwrap_or_default().to_owned()
        };
        let Some(step) = steps.iter().find(|s| name(s) == "xvla_add_domain_id") else {
            if steps.iter().any(|s| name(s).starts_with("xvla_")) {
                return Ok(Self::XVla { domain_id: 0 });
            }
            return Ok(Self::SmolVla);
        };
        let id = match step.pointer("/config/domain_id") {
            None => 0,
            Some(d) => d.as_i64().ok_or_else(|| json_err(path, "domain_id is not an integer"))?,
        };
        if !(0..=MAX_DOMAIN_ID).contains(&id) {
            return Err(json_err(path, format!("domain_id {id} is out of range")));
        }
        Ok(Self::XVla { domain_id: id })
    }
}
