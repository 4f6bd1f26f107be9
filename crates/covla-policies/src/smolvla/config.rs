//! `SmolVLAConfig` (the policy's `config.json`) and the VLM's `SmolVLMConfig`.

use std::fmt;
use std::path::Path;

use serde::de::{Deserializer, MapAccess, Visitor};
use serde::{Deserialize, Serialize};

use crate::{PolicyError, Result};

/// A JSON object read in file order (LeRobot iterates `input_features` in that order).
#[derive(Debug, Clone, PartialEq)]
pub struct Ordered<V>(pub Vec<(String, V)>);

impl<V> Default for Ordered<V> {
    fn default() -> Self {
        Self(Vec::new())
    }
}

// Written back as the JSON object it was read from (in the same order), so that a saved
// `config.json` loads again, in covla and in LeRobot.
impl<V: Serialize> Serialize for Ordered<V> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_map(self.0.iter().map(|(k, v)| (k, v)))
    }
}

impl<'de, V: Deserialize<'de>> Deserialize<'de> for Ordered<V> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V2<V>(std::marker::PhantomData<V>);
        impl<'de, V: Deserialize<'de>> Visitor<'de> for V2<V> {
            type Value = Ordered<V>;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<A: MapAccess<'de>>(
                self,
                mut m: A,
            ) -> std::result::Result<Self::Value, A::Error> {
                let mut out = Vec::new();
                while let Some((k, v)) = m.next_entry::<String, V>()? {
                    out.push((k, v));
                }
                Ok(Ordered(out))
            }
        }
        d.deserialize_map(V2(std::marker::PhantomData))
    }
}

impl<V> Ordered<V> {
    /// The value under `key`.
    pub fn get(&self, key: &str) -> Option<&V> {
        self.0.iter().find(|(k, _)| k == key).map(|(_, v)| v)
    }
}

impl Ordered<Feature> {
    /// Keys of the features of type `kind` (`VISUAL`, `STATE`, ...), in order.
    pub fn keys_of_type(&self, kind: &str) -> Vec<String> {
        self.0.iter().filter(|(_, f)| f.kind == kind).map(|(k, _)| k.clone()).collect()
    }
}

/// One input or output feature of a LeRobot policy.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct Feature {
    /// `VISUAL`, `STATE`, `ACTION`, `ENV`, ...
    #[serde(rename = "type")]
    pub kind: String,
    /// Shape without the batch axis.
    pub shape: Vec<usize>,
}

fn d_true() -> bool {
    true
}
fn d_neg1() -> i64 {
    -1
}
fn d_two() -> i64 {
    2
}

/// LeRobot 0.6.1's `SmolVLAConfig`, as saved in a policy folder's `config.json`.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct SmolVlaConfig {
    /// Model inputs in config order.
    pub input_features: Ordered<Feature>,
    /// Model outputs (`action`).
    pub output_features: Ordered<Feature>,
    /// Normalisation mode per feature type (`MEAN_STD`, `IDENTITY`, ...).
    #[serde(default)]
    pub normalization_mapping: Ordered<String>,
    /// Actions per predicted chunk.
    pub chunk_size: i64,
    /// Actions executed from each chunk before re-planning.
    pub n_action_steps: usize,
    /// State width after zero padding.
    pub max_state_dim: i64,
    /// Action width after zero padding.
    pub max_action_dim: i64,
    /// Image target size as (width, height).
    pub resize_imgs_with_padding: Option<(i64, i64)>,
    /// Extra dummy cameras.
    #[serde(default)]
    pub empty_cameras: usize,
    /// Not implemented by LeRobot either; must be false.
    #[serde(default)]
    pub adapt_to_pi_aloha: bool,
    /// Raises in LeRobot when true.
    #[serde(default)]
    pub use_delta_joint_actions_aloha: bool,
    /// Tokenizer max length.
    pub tokenizer_max_length: usize,
    /// Euler steps at inference.
    pub num_steps: usize,
    /// Prefix KV cache at inference.
    #[serde(default = "d_true")]
    pub use_cache: bool,
    /// Freeze the vision tower.
    #[serde(default = "d_true")]
    pub freeze_vision_encoder: bool,
    /// Train only the expert and projections.
    #[serde(default = "d_true")]
    pub train_expert_only: bool,
    /// Train state_proj.
    #[serde(default = "d_true")]
    pub train_state_proj: bool,
    /// AdamW learning rate.
    pub optimizer_lr: f64,
    /// AdamW betas.
    pub optimizer_betas: (f64, f64),
    /// AdamW eps.
    pub optimizer_eps: f64,
    /// AdamW weight decay.
    pub optimizer_weight_decay: f64,
    /// Gradient clipping max norm.
    pub optimizer_grad_clip_norm: f64,
    /// Scheduler warmup steps.
    pub scheduler_warmup_steps: usize,
    /// Scheduler decay steps.
    pub scheduler_decay_steps: usize,
    /// Final learning rate of the cosine decay.
    pub scheduler_decay_lr: f64,
    /// Hub id of the VLM (config and tokenizer).
    pub vlm_model_name: String,
    /// Whether LeRobot loads pretrained VLM weights (bf16).
    #[serde(default)]
    pub load_vlm_weights: bool,
    /// Wrap image tokens in special-token embeddings.
    #[serde(default)]
    pub add_image_special_tokens: bool,
    /// `cross_attn` or `self_attn`.
    pub attention_mode: String,
    /// Pad the prefix to this length when > 0.
    #[serde(default = "d_neg1")]
    pub prefix_length: i64,
    /// `longest` or `max_length`.
    #[serde(default)]
    pub pad_language_to: Option<String>,
    /// Expert layers (≤ 0: as many as VLM layers).
    #[serde(default = "d_neg1")]
    pub num_expert_layers: i64,
    /// VLM text layers kept.
    pub num_vlm_layers: i64,
    /// Every n-th layer is joint self-attention.
    #[serde(default = "d_two")]
    pub self_attn_every_n_layers: i64,
    /// Expert width relative to the VLM.
    pub expert_width_multiplier: f64,
    /// Sinusoidal time embedding, smallest period.
    pub min_period: f64,
    /// Sinusoidal time embedding, largest period.
    pub max_period: f64,
    /// Whether the folder is a PEFT adapter checkpoint.
    #[serde(default)]
    pub use_peft: bool,
    /// Base policy of an adapter checkpoint.
    #[serde(default)]
    pub pretrained_path: Option<String>,
}

impl SmolVlaConfig {
    /// LeRobot 0.6.1's `SmolVLAConfig()` defaults (reference/smolvla.md §1) with these
    /// features: what `lerobot/smolvla_base` and covla's presets start from.
    pub fn lerobot_defaults(
        input_features: Vec<(String, Feature)>,
        output_features: Vec<(String, Feature)>,
    ) -> Self {
        let s = |k: &str, v: &str| (k.to_owned(), v.to_owned());
        Self {
            input_features: Ordered(input_features),
            output_features: Ordered(output_features),
            normalization_mapping: Ordered(vec![
                s("VISUAL", "IDENTITY"),
                s("STATE", "MEAN_STD"),
                s("ACTION", "MEAN_STD"),
            ]),
            chunk_size: 50,
            n_action_steps: 50,
            max_state_dim: 32,
            max_action_dim: 32,
            resize_imgs_with_padding: Some((512, 512)),
            empty_cameras: 0,
            adapt_to_pi_aloha: false,
            use_delta_joint_actions_aloha: false,
            tokenizer_max_length: 48,
            num_steps: 10,
            use_cache: true,
            freeze_vision_encoder: true,
            train_expert_only: true,
            train_state_proj: true,
            optimizer_lr: 1e-4,
            optimizer_betas: (0.9, 0.95),
            optimizer_eps: 1e-8,
            optimizer_weight_decay: 1e-10,
            optimizer_grad_clip_norm: 10.0,
            scheduler_warmup_steps: 1000,
            scheduler_decay_steps: 30000,
            scheduler_decay_lr: 2.5e-6,
            vlm_model_name: super::presets::SMOLVLM2_500M.into(),
            load_vlm_weights: false,
            add_image_special_tokens: false,
            attention_mode: "cross_attn".into(),
            prefix_length: -1,
            pad_language_to: Some("longest".into()),
            num_expert_layers: -1,
            num_vlm_layers: 16,
            self_attn_every_n_layers: 2,
            expert_width_multiplier: 0.75,
            min_period: 4e-3,
            max_period: 4.0,
            use_peft: false,
            pretrained_path: None,
        }
    }

    /// Parses a `config.json`, checking the type and the options covla does not implement.
    pub fn from_json(text: &str, origin: &str) -> Result<Self> {
        let v: serde_json::Value = serde_json::from_str(text)
            .map_err(|e| PolicyError::Json { path: origin.into(), message: e.to_string() })?;
        if let Some(t) = v.get("type").and_then(|t| t.as_str())
            && t != "smolvla"
        {
            return Err(PolicyError::Config(format!("{origin}: policy type `{t}`, not smolvla")));
        }
        let c: Self = serde_json::from_value(v)
            .map_err(|e| PolicyError::Json { path: origin.into(), message: e.to_string() })?;
        c.validate()?;
        Ok(c)
    }

    /// The `config.json` text LeRobot's `PreTrainedConfig.from_pretrained` reads: `"type":
    /// "smolvla"` first, then every field in LeRobot's order.
    pub fn to_json(&self) -> Result<String> {
        #[derive(Serialize)]
        struct Typed<'a> {
            #[serde(rename = "type")]
            kind: &'static str,
            #[serde(flatten)]
            config: &'a SmolVlaConfig,
        }
        serde_json::to_string_pretty(&Typed { kind: "smolvla", config: self })
            .map_err(|e| PolicyError::Config(e.to_string()))
    }

    /// Reads a `config.json`.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| PolicyError::io(path, e))?;
        Self::from_json(&text, &path.display().to_string())
    }

    fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(PolicyError::Config(m));
        if self.use_delta_joint_actions_aloha {
            return bad(
                "use_delta_joint_actions_aloha is not implemented (LeRobot raises too)".into()
            );
        }
        if self.adapt_to_pi_aloha {
            return bad("adapt_to_pi_aloha is not supported".into());
        }
        if self.add_image_special_tokens {
            return bad("add_image_special_tokens is not supported yet".into());
        }
        if self.attention_mode != "cross_attn" && self.attention_mode != "self_attn" {
            return bad(format!("attention_mode `{}`", self.attention_mode));
        }
        if self.n_action_steps as i64 > self.chunk_size {
            return bad("n_action_steps exceeds chunk_size".into());
        }
        if self.action_dim()? as i64 > self.max_action_dim {
            return bad("the action feature is wider than max_action_dim".into());
        }
        Ok(())
    }

    /// Camera keys in config order.
    pub fn image_features(&self) -> Vec<String> {
        self.input_features.keys_of_type("VISUAL")
    }

    /// Real action width (the `action` output feature).
    pub fn action_dim(&self) -> Result<usize> {
        self.output_features
            .get("action")
            .and_then(|f| f.shape.first().copied())
            .ok_or_else(|| PolicyError::Config("no `action` output feature".into()))
    }

    /// Expert layer count after LeRobot's rule (≤ 0 means as many as VLM layers).
    pub fn expert_layers(&self) -> i64 {
        if self.num_expert_layers > 0 { self.num_expert_layers } else { self.num_vlm_layers }
    }
}

/// The VLM's text model (Llama) settings SmolVLA uses.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct TextConfig {
    /// Vocabulary size.
    pub vocab_size: i64,
    /// Hidden width.
    pub hidden_size: i64,
    /// MLP width.
    pub intermediate_size: i64,
    /// Layers in the full model (SmolVLA keeps the first num_vlm_layers).
    pub num_hidden_layers: i64,
    /// Query heads.
    pub num_attention_heads: i64,
    /// Key/value heads.
    #[serde(default)]
    pub num_key_value_heads: Option<i64>,
    /// Head width.
    #[serde(default)]
    pub head_dim: Option<i64>,
    /// RMSNorm epsilon.
    #[serde(default = "d_rms_eps")]
    pub rms_norm_eps: f64,
    /// Biased attention projections.
    #[serde(default)]
    pub attention_bias: bool,
    /// Biased MLP projections.
    #[serde(default)]
    pub mlp_bias: bool,
    /// `silu` for Llama.
    #[serde(default = "d_silu")]
    pub hidden_act: String,
}

fn d_rms_eps() -> f64 {
    1e-6
}
fn d_silu() -> String {
    "silu".into()
}
fn d_ln_eps() -> f64 {
    1e-6
}
fn d_gelu() -> String {
    "gelu_pytorch_tanh".into()
}
fn d_channels() -> i64 {
    3
}

impl TextConfig {
    /// Key/value heads (defaults to the query heads).
    pub fn kv_heads(&self) -> i64 {
        self.num_key_value_heads.unwrap_or(self.num_attention_heads)
    }
    /// Head width (defaults to hidden / heads).
    pub fn head_dim(&self) -> i64 {
        self.head_dim.unwrap_or(self.hidden_size / self.num_attention_heads.max(1))
    }
}

/// The SigLIP-style vision tower settings.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct VisionConfig {
    /// Hidden width.
    pub hidden_size: i64,
    /// MLP width.
    pub intermediate_size: i64,
    /// Encoder layers.
    pub num_hidden_layers: i64,
    /// Attention heads.
    pub num_attention_heads: i64,
    /// Input side in pixels.
    pub image_size: i64,
    /// Patch side in pixels.
    pub patch_size: i64,
    /// Input channels.
    #[serde(default = "d_channels")]
    pub num_channels: i64,
    /// LayerNorm epsilon.
    #[serde(default = "d_ln_eps")]
    pub layer_norm_eps: f64,
    /// MLP activation.
    #[serde(default = "d_gelu")]
    pub hidden_act: String,
}

fn d_scale() -> i64 {
    2
}

/// `SmolVLMConfig`: the VLM that SmolVLA is built from (its hub `config.json`).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct VlmConfig {
    /// Llama text model.
    pub text_config: TextConfig,
    /// Vision tower.
    pub vision_config: VisionConfig,
    /// Pixel-shuffle factor of the connector.
    #[serde(default = "d_scale")]
    pub scale_factor: i64,
    /// Whether lm_head shares embed_tokens (then it is not saved).
    #[serde(default)]
    pub tie_word_embeddings: bool,
}

impl VlmConfig {
    /// Reads a VLM `config.json`.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| PolicyError::io(path, e))?;
        let c: Self = serde_json::from_str(&text).map_err(|e| PolicyError::Json {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        if c.vision_config.hidden_act != "gelu_pytorch_tanh" {
            return Err(PolicyError::Config(format!(
                "vision hidden_act `{}` (only gelu_pytorch_tanh)",
                c.vision_config.hidden_act
            )));
        }
        if c.text_config.hidden_act != "silu" {
            return Err(PolicyError::Config(format!(
                "text hidden_act `{}` (only silu)",
                c.text_config.hidden_act
            )));
        }
        Ok(c)
    }
}

impl VlmConfig {
    /// The config as `transformers` writes a `SmolVLMConfig` (`model_type` on the model and
    /// both towers), so `AutoConfig.from_pretrained` opens the folder; covla reads it back.
    pub fn to_hf_json(&self) -> Result<String> {
        let mut v = serde_json::to_value(self).map_err(|e| PolicyError::Config(e.to_string()))?;
        v["model_type"] = "smolvlm".into();
        v["architectures"] = serde_json::json!(["SmolVLMForConditionalGeneration"]);
        v["text_config"]["model_type"] = "llama".into();
        v["vision_config"]["model_type"] = "smolvlm_vision".into();
        serde_json::to_string_pretty(&v).map_err(|e| PolicyError::Config(e.to_string()))
    }
}

/// LeRobot's `get_intermediate_size`: int(2h/3), times 4, rounded up to a multiple of 256.
pub fn expert_intermediate_size(hidden: i64) -> i64 {
    let h = (2 * hidden) / 3;
    let h = 4 * h;
    256 * ((h + 255) / 256)
}

#[cfg(test)]
mod ordered_tests {
    use super::Ordered;

    #[test]
    fn ordered_objects_are_written_as_objects_in_file_order() {
        let text = r#"{"z":1,"a":2,"m":3}"#;
        let o: Ordered<i32> = serde_json::from_str(text).unwrap();
        assert_eq!(serde_json::to_string(&o).unwrap(), text);
    }
}
