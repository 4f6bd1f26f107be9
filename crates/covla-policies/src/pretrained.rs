//! A SmolVLA policy with everything it needs to run, from a folder or a hub id: the policy
//! (`config.json`, `model.safetensors`), the VLM's config and `tokenizer.json` found from
//! `vlm_model_name` (or the saved tokenizer step's `tokenizer_name`), and the saved
//! normaliser, tokenizer settings and unnormaliser when the folder has them.

use std::path::PathBuf;

use crate::Result;
use crate::hub::{HubCache, resolve_dir, resolve_file};
use crate::nn::Device;
use crate::processor::PolicyProcessors;
use crate::smolvla::{SmolVlaConfig, SmolVlaPolicy, VlmConfig};
use crate::tokenizer::LanguageTokenizer;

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
/// `cache`), its VLM config and tokenizer from `vlm_model_name` (also a folder or a hub id).
pub fn load_pretrained(id_or_path: &str, cache: &HubCache, device: Device) -> Result<Pretrained> {
    let dir = resolve_dir(id_or_path, cache, &["config.json", "model.safetensors"])?;
    let config = SmolVlaConfig::from_file(&dir.join("config.json"))?;
    let processors = if dir.join("policy_preprocessor.json").is_file() {
        Some(PolicyProcessors::load(&dir)?)
    } else {
        None
    };
    let vlm_name = config.vlm_model_name.as_str();
    let vlm_config = VlmConfig::from_file(&resolve_file(vlm_name, cache, "config.json")?)?;
    // The saved tokenizer step wins over the config, as when LeRobot loads its processors.
    let step = processors.as_ref().and_then(|p| p.tokenizer.clone());
    let tok_name = step.as_ref().and_then(|s| s.tokenizer_name.as_deref()).unwrap_or(vlm_name);
    let tok_path = resolve_file(tok_name, cache, "tokenizer.json")?;
    // Only fetched so that its pad token is beside tokenizer.json; optional on the hub too.
    let _ = resolve_file(tok_name, cache, "tokenizer_config.json");
    let tokenizer = match &step {
        Some(s) => LanguageTokenizer::from_file(&tok_path, s.max_length, s.padding)?,
        None => LanguageTokenizer::for_config(&tok_path, &config)?,
    };
    let policy = SmolVlaPolicy::load(&dir, vlm_config, device)?;
    Ok(Pretrained { policy, tokenizer, processors, dir })
}
