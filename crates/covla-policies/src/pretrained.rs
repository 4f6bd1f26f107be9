//! A SmolVLA policy with everything it needs to run, from a folder or a hub id: the policy
//! (`config.json`, `model.safetensors`), the VLM's config and `tokenizer.json`, and the saved
//! normaliser, tokenizer settings and unnormaliser when the folder has them.
//!
//! The VLM's files are found, in order: the folder's own [`VLM_SUBDIR`] (what covla writes,
//! so a moved folder still opens), then `vlm_model_name` (or the saved tokenizer step's
//! `tokenizer_name` for the tokenizer) as a folder or a hub id in the Hugging Face cache.
//! Nothing is downloaded unless covla was built with `hub-download`.

use std::path::{Path, PathBuf};

use crate::hub::{HubCache, resolve_dir, resolve_file};
use crate::nn::Device;
use crate::processor::PolicyProcessors;
use crate::smolvla::{SmolVlaConfig, SmolVlaPolicy, VlmConfig};
use crate::tokenizer::{LanguageTokenizer, PadTo, TokenizerFiles};
use crate::{PolicyError, Result};

/// Sub-folder of a covla policy folder holding the VLM's `config.json`, `tokenizer.json` and
/// `tokenizer_config.json` (a random or tiny VLM exists nowhere on the hub, so the folder
/// carries them).
pub const VLM_SUBDIR: &str = "vlm";

/// Where every file of a policy is, without loading any weights.
#[derive(Debug)]
pub struct PolicyFiles {
    /// The policy folder (a cache snapshot for a hub id).
    pub dir: PathBuf,
    /// Its `config.json`.
    pub config: SmolVlaConfig,
    /// The VLM config.
    pub vlm_config: VlmConfig,
    /// The VLM's `tokenizer.json`.
    pub tokenizer_json: PathBuf,
    /// The saved processors (`None` without `policy_preprocessor.json`).
    pub processors: Option<PolicyProcessors>,
}

impl PolicyFiles {
    /// `model.safetensors`.
    pub fn weights(&self) -> PathBuf {
        self.dir.join("model.safetensors")
    }

    /// Tokenizer length and padding: the saved tokenizer step's, else the config's.
    pub fn tokenizer_settings(&self) -> Result<(usize, PadTo)> {
        match self.processors.as_ref().and_then(|p| p.tokenizer.as_ref()) {
            Some(s) => Ok((s.max_length, s.padding)),
            None => Ok((
                self.config.tokenizer_max_length,
                PadTo::parse(self.config.pad_language_to.as_deref())?,
            )),
        }
    }

    /// The tokenizer with the policy's settings.
    pub fn tokenizer(&self) -> Result<LanguageTokenizer> {
        let (len, pad) = self.tokenizer_settings()?;
        LanguageTokenizer::from_file(&self.tokenizer_json, len, pad)
    }
}

/// Finds the files of `id_or_path` (see the module docs). `cache` is only consulted for hub
/// ids; `None` takes the environment's cache when one is needed.
pub fn resolve_policy(id_or_path: &str, cache: Option<&HubCache>) -> Result<PolicyFiles> {
    let local = Path::new(id_or_path);
    let env_cache;
    let cache = match cache {
        Some(c) => c,
        None if local.is_dir() => {
            // Only needed when the folder names its VLM by hub id.
            env_cache = HubCache::from_env().unwrap_or_else(|_| HubCache::new(""));
            &env_cache
        }
        None => {
            env_cache = HubCache::from_env()?;
            &env_cache
        }
    };
    let dir = if local.is_dir() {
        for f in ["config.json", "model.safetensors"] {
            if !local.join(f).is_file() {
                return Err(PolicyError::Config(format!(
                    "{}: not a policy folder (no {f})",
                    local.display()
                )));
            }
        }
        local.to_path_buf()
    } else {
        resolve_dir(id_or_path, cache, &["config.json", "model.safetensors"]).map_err(|e| {
            PolicyError::Config(format!(
                "`{id_or_path}` is not a policy folder nor a hub id in the cache: {e}"
            ))
        })?
    };
    let config = SmolVlaConfig::from_file(&dir.join("config.json"))?;
    let processors = if dir.join("policy_preprocessor.json").is_file() {
        Some(PolicyProcessors::load(&dir)?)
    } else {
        None
    };
    let own = dir.join(VLM_SUBDIR);
    let vlm_name = config.vlm_model_name.clone();
    let vlm_config_path = if own.join("config.json").is_file() {
        own.join("config.json")
    } else {
        resolve_file(&vlm_name, cache, "config.json")?
    };
    let vlm_config = VlmConfig::from_file(&vlm_config_path)?;
    let tokenizer_json = if own.join("tokenizer.json").is_file() {
        own.join("tokenizer.json")
    } else {
        // The saved tokenizer step wins over the config, as when LeRobot loads its processors.
        let step = processors.as_ref().and_then(|p| p.tokenizer.as_ref());
        let name = step.and_then(|s| s.tokenizer_name.clone()).unwrap_or(vlm_name);
        let path = resolve_file(&name, cache, "tokenizer.json")?;
        // Only fetched so that its pad token is beside tokenizer.json; optional on the hub too.
        let _ = resolve_file(&name, cache, "tokenizer_config.json");
        path
    };
    Ok(PolicyFiles { dir, config, vlm_config, tokenizer_json, processors })
}

/// A loaded policy folder with its tokenizer and processors.
#[derive(Debug)]
pub struct Pretrained {
    /// The policy.
    pub policy: SmolVlaPolicy,
    /// The VLM tokenizer with the policy's max length and padding rule.
    pub tokenizer: LanguageTokenizer,
    /// Normaliser and unnormaliser (`None` when the folder has no `policy_preprocessor.json`).
    pub processors: Option<PolicyProcessors>,
    /// The folder the policy was read from.
    pub dir: PathBuf,
}

/// Loads `id_or_path` (a folder, or a hub id such as `lerobot/smolvla_base` resolved through
/// `cache`) with its VLM config, tokenizer and processors.
pub fn load_pretrained(id_or_path: &str, cache: &HubCache, device: Device) -> Result<Pretrained> {
    load_files(resolve_policy(id_or_path, Some(cache))?, device)
}

/// Loads a policy folder (covla's or LeRobot's), finding its VLM as the module docs say.
pub fn load_policy_dir(dir: &Path, device: Device) -> Result<Pretrained> {
    load_files(resolve_policy(&dir.display().to_string(), None)?, device)
}

fn load_files(files: PolicyFiles, device: Device) -> Result<Pretrained> {
    let tokenizer = files.tokenizer()?;
    let policy = SmolVlaPolicy::load(&files.dir, files.vlm_config, device)?;
    Ok(Pretrained { policy, tokenizer, processors: files.processors, dir: files.dir })
}

/// Writes a complete policy folder: LeRobot's `config.json`, `model.safetensors`,
/// `policy_preprocessor.json` / `policy_postprocessor.json` with their stats, and
/// [`VLM_SUBDIR`]`/{config.json, tokenizer.json, tokenizer_config.json}`. Everything is
/// written into a temporary sibling folder that replaces `dir` only when complete.
pub fn save_policy_dir(
    dir: &Path,
    policy: &SmolVlaPolicy,
    tokenizer: &TokenizerFiles,
    processors: &PolicyProcessors,
) -> Result<()> {
    crate::write_dir_atomic(dir, |tmp| {
        policy.save_weights(tmp)?;
        // The folder is self-contained: its VLM_SUBDIR holds the VLM's config, tokenizer and
        // processor files, and model.safetensors every weight. LeRobot resolves `vlm_model_name`
        // and a relative `tokenizer_name` against its working directory, so both name VLM_SUBDIR
        // by the absolute path the folder will have, and `load_vlm_weights` is off (LeRobot would
        // otherwise look for VLM weights there before loading model.safetensors over them). covla
        // prefers the folder's own VLM_SUBDIR, so a moved folder still opens in covla.
        let final_vlm =
            std::path::absolute(dir).map_err(|e| PolicyError::io(dir, e))?.join(VLM_SUBDIR);
        let final_vlm = final_vlm.display().to_string();
        let mut config = policy.config.clone();
        config.vlm_model_name = final_vlm.clone();
        config.load_vlm_weights = false;
        let cfg_json = tmp.join("config.json");
        std::fs::write(&cfg_json, config.to_json()?).map_err(|e| PolicyError::io(&cfg_json, e))?;
        processors.save_naming_tokenizer(tmp, Some(&final_vlm))?;
        let vlm = tmp.join(VLM_SUBDIR);
        tokenizer.write(&vlm)?;
        let cfg_path = vlm.join("config.json");
        std::fs::write(&cfg_path, policy.vlm_config.to_hf_json()?)
            .map_err(|e| PolicyError::io(&cfg_path, e))?;
        write_processor_configs(&vlm, &policy.vlm_config)
    })
}

/// Writes a random-weight policy folder of `config` and `vlm` (weights drawn from `seed` as
/// [`crate::nn::ParamStore::reinit_seeded`] draws them) with processors that hold no stats
/// (LeRobot leaves such features unnormalised until a dataset's stats replace them) and a
/// byte-level stand-in tokenizer ([`crate::tokenizer::byte_level_json`]), written as
/// [`save_policy_dir`] writes every folder.
/// Returns (parameters, trainable parameters).
pub fn init_random_folder(
    dir: &Path,
    config: SmolVlaConfig,
    vlm: VlmConfig,
    seed: u64,
) -> Result<(usize, usize)> {
    let mut policy = SmolVlaPolicy::new(config, vlm, Device::Cpu)?;
    policy.store.reinit_seeded(seed)?;
    let max_length = policy.config.tokenizer_max_length;
    let padding = PadTo::parse(policy.config.pad_language_to.as_deref())?;
    let processors = PolicyProcessors::from_dataset_stats(
        &policy.config,
        &Default::default(),
        Some(crate::processor::TokenizerStep { tokenizer_name: None, max_length, padding }),
    )?;
    let tokenizer = TokenizerFiles::from_json(crate::tokenizer::byte_level_json()?);
    save_policy_dir(dir, &policy, &tokenizer, &processors)?;
    let trainable = policy.store.trainable_numel();
    Ok((policy.store.numel(), trainable))
}

/// `preprocessor_config.json` and `processor_config.json` of a SmolVLM processor, so that
/// `transformers`' `AutoProcessor` (which LeRobot's SmolVLA calls on `vlm_model_name`) opens
/// the folder offline. LeRobot only reads the tokenizer's image-token ids from it; covla never
/// reads these files.
fn write_processor_configs(dir: &Path, vlm: &VlmConfig) -> Result<()> {
    let v = &vlm.vision_config;
    let side = v.image_size;
    let seq = (side / v.patch_size.max(1)).pow(2) / (vlm.scale_factor * vlm.scale_factor).max(1);
    let pre = serde_json::json!({
        "image_processor_type": "SmolVLMImageProcessor",
        "processor_class": "SmolVLMProcessor",
        "do_convert_rgb": true,
        "do_resize": true,
        "size": {"longest_edge": side},
        "max_image_size": {"longest_edge": side},
        "do_image_splitting": false,
        "resample": 1,
        "do_rescale": true,
        "rescale_factor": 1.0 / 255.0,
        "do_normalize": true,
        "image_mean": [0.5, 0.5, 0.5],
        "image_std": [0.5, 0.5, 0.5],
        "do_pad": true,
    });
    let proc = serde_json::json!({"processor_class": "SmolVLMProcessor", "image_seq_len": seq});
    for (name, doc) in [("preprocessor_config.json", pre), ("processor_config.json", proc)] {
        let path = dir.join(name);
        let text =
            serde_json::to_string_pretty(&doc).map_err(|e| PolicyError::Config(e.to_string()))?;
        std::fs::write(&path, text).map_err(|e| PolicyError::io(&path, e))?;
    }
    Ok(())
}
