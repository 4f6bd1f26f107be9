//! `XVLAConfig` (the policy's `config.json`) and the Florence-2 configs inside it: DaViT
//! (`vision_config`, native transformers or Microsoft remote-code form) and BART (`text_config`).

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::smolvla::config::{Feature, Ordered};
use crate::{PolicyError, Result};

macro_rules! defaults {
    ($($name:ident: $t:ty = $v:expr;)*) => { $(fn $name() -> $t { $v })* };
}

defaults! {
    d_one: usize = 1;
    d_chunk: i64 = 32;
    d_n_action_steps: usize = 32;
    d_float32: String = "float32".into();
    d_tokenizer: String = "facebook/bart-large".into();
    d_tok_len: usize = 64;
    d_right: String = "right".into();
    d_max_length: String = "max_length".into();
    d_hidden: i64 = 1024;
    d_depth: i64 = 24;
    d_heads: i64 = 16;
    d_mlp_ratio: f64 = 4.0;
    d_domains: i64 = 30;
    d_soft_prompts: i64 = 32;
    d_dim_time: i64 = 32;
    d_max_len_seq: i64 = 512;
    d_ee6d: String = "ee6d".into();
    d_denoise: usize = 10;
    d_true: bool = true;
    d_state: i64 = 32;
    d_action: i64 = 20;
    d_lr: f64 = 1e-4;
    d_betas: (f64, f64) = (0.9, 0.99);
    d_eps: f64 = 1e-8;
    d_clip: f64 = 10.0;
    d_one_f: f64 = 1.0;
    d_warmup: usize = 1000;
    d_decay: usize = 30_000;
    d_decay_lr: f64 = 2.5e-6;
}

fn d_identity() -> Ordered<String> {
    let s = |k: &str| (k.to_owned(), "IDENTITY".to_owned());
    Ordered(vec![s("VISUAL"), s("STATE"), s("ACTION")])
}

/// LeRobot 0.6.1's `XVLAConfig`, every field with its default (reference/xvla.md §1).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
pub struct XVlaConfig {
    /// Model inputs in config order.
    #[serde(default)]
    pub input_features: Ordered<Feature>,
    /// Model outputs (`action`).
    #[serde(default)]
    pub output_features: Ordered<Feature>,
    /// Observation steps (X-VLA has no time axis).
    #[serde(default = "d_one")]
    pub n_obs_steps: usize,
    /// Actions per predicted chunk.
    #[serde(default = "d_chunk")]
    pub chunk_size: i64,
    /// Actions executed from each chunk before re-planning.
    #[serde(default = "d_n_action_steps")]
    pub n_action_steps: usize,
    /// `float32` or `bfloat16` (the whole model is cast).
    #[serde(default = "d_float32")]
    pub dtype: String,
    /// Normalisation per feature type (all IDENTITY: images get ImageNet statistics instead).
    #[serde(default = "d_identity")]
    pub normalization_mapping: Ordered<String>,
    /// Florence-2's `vision_config` and `text_config` (required).
    #[serde(default)]
    pub florence_config: serde_json::Value,
    /// Tokenizer hub id.
    #[serde(default = "d_tokenizer")]
    pub tokenizer_name: String,
    /// Tokens per prompt.
    #[serde(default = "d_tok_len")]
    pub tokenizer_max_length: usize,
    /// `right` or `left`.
    #[serde(default = "d_right")]
    pub tokenizer_padding_side: String,
    /// `max_length` or `longest`.
    #[serde(default = "d_max_length")]
    pub pad_language_to: String,
    /// Policy transformer width.
    #[serde(default = "d_hidden")]
    pub hidden_size: i64,
    /// Policy transformer blocks.
    #[serde(default = "d_depth")]
    pub depth: i64,
    /// Attention heads.
    #[serde(default = "d_heads")]
    pub num_heads: i64,
    /// MLP width / hidden size.
    #[serde(default = "d_mlp_ratio")]
    pub mlp_ratio: f64,
    /// Embodiments with their own action encoder/decoder rows and soft prompts.
    #[serde(default = "d_domains")]
    pub num_domains: i64,
    /// Soft-prompt tokens per domain (0: none).
    #[serde(default = "d_soft_prompts")]
    pub len_soft_prompts: i64,
    /// Time-embedding width.
    #[serde(default = "d_dim_time")]
    pub dim_time: i64,
    /// Learned positions (the sequence before soft prompts may not be longer).
    #[serde(default = "d_max_len_seq")]
    pub max_len_seq: i64,
    /// Domain-specific `vlm_proj` / `aux_visual_proj`.
    #[serde(default)]
    pub use_hetero_proj: bool,
    /// Action space (`ee6d`, `joint`, `agibot_ee6d`, `franka_joint7`, `auto`, `so101_bimanual`).
    #[serde(default = "d_ee6d")]
    pub action_mode: String,
    /// Sampling steps.
    #[serde(default = "d_denoise")]
    pub num_denoising_steps: usize,
    /// Feed the state to the action encoder.
    #[serde(default = "d_true")]
    pub use_proprio: bool,
    /// State width after padding or truncation.
    #[serde(default = "d_state")]
    pub max_state_dim: i64,
    /// Model action width of the `auto` space.
    #[serde(default = "d_action")]
    pub max_action_dim: i64,
    /// Batch key of the domain id (else `domain_id`, else 0).
    #[serde(default)]
    pub domain_feature_key: Option<String>,
    /// Resize with left/top padding to (height, width).
    #[serde(default)]
    pub resize_imgs_with_padding: Option<(i64, i64)>,
    /// Views the model sees (missing ones are zero images, masked).
    #[serde(default)]
    pub num_image_views: Option<usize>,
    /// Extra always-missing cameras.
    #[serde(default)]
    pub empty_cameras: usize,
    /// Freeze the DaViT tower.
    #[serde(default)]
    pub freeze_vision_encoder: bool,
    /// Freeze the BART encoder and the shared embeddings.
    #[serde(default)]
    pub freeze_language_encoder: bool,
    /// Train the policy transformer (soft prompts aside).
    #[serde(default = "d_true")]
    pub train_policy_transformer: bool,
    /// Train the soft prompts.
    #[serde(default = "d_true")]
    pub train_soft_prompts: bool,
    /// AdamW learning rate.
    #[serde(default = "d_lr")]
    pub optimizer_lr: f64,
    /// AdamW betas.
    #[serde(default = "d_betas")]
    pub optimizer_betas: (f64, f64),
    /// AdamW eps.
    #[serde(default = "d_eps")]
    pub optimizer_eps: f64,
    /// AdamW weight decay.
    #[serde(default)]
    pub optimizer_weight_decay: f64,
    /// Gradient clipping max norm.
    #[serde(default = "d_clip")]
    pub optimizer_grad_clip_norm: f64,
    /// Soft-prompt learning-rate factor.
    #[serde(default = "d_one_f")]
    pub optimizer_soft_prompt_lr_scale: f64,
    /// Soft-prompt starting factor (replaces the scale when set).
    #[serde(default)]
    pub optimizer_soft_prompt_warmup_lr_scale: Option<f64>,
    /// Scheduler warmup steps.
    #[serde(default = "d_warmup")]
    pub scheduler_warmup_steps: usize,
    /// Scheduler decay steps.
    #[serde(default = "d_decay")]
    pub scheduler_decay_steps: usize,
    /// Final learning rate of the cosine decay.
    #[serde(default = "d_decay_lr")]
    pub scheduler_decay_lr: f64,
    /// Every other field of the file (`type`, `device`, `use_amp`, ...), written back as read.
    #[serde(flatten)]
    pub extra: serde_json::Map<String, serde_json::Value>,
}

/// The action spaces LeRobot registers (`action_hub.py`).
pub const ACTION_MODES: &[&str] =
    &["ee6d", "joint", "agibot_ee6d", "franka_joint7", "auto", "so101_bimanual"];

impl XVlaConfig {
    /// Parses a `config.json`, runs LeRobot's `__post_init__` checks and `validate_features`
    /// (num_image_views, empty cameras added to the inputs).
    pub fn from_json(text: &str, origin: &str) -> Result<Self> {
        let json = |message: String| PolicyError::Json { path: origin.into(), message };
        let v: serde_json::Value = serde_json::from_str(text).map_err(|e| json(e.to_string()))?;
        match v.get("type").and_then(|t| t.as_str()) {
            Some("xvla") | None => {}
            Some(t) => {
                return Err(PolicyError::Config(format!("{origin}: policy type `{t}`, not xvla")));
            }
        }
        let mut c: Self = serde_json::from_value(v).map_err(|e| json(e.to_string()))?;
        c.validate(origin)?;
        Ok(c)
    }

    /// Reads a `config.json`.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| PolicyError::io(path, e))?;
        Self::from_json(&text, &path.display().to_string())
    }

    /// The `config.json` text (`"type": "xvla"` and every field).
    pub fn to_json(&self) -> Result<String> {
        let mut v = serde_json::to_value(self).map_err(|e| PolicyError::Config(e.to_string()))?;
        if let Some(m) = v.as_object_mut() {
            m.insert("type".into(), "xvla".into());
        }
        serde_json::to_string_pretty(&v).map_err(|e| PolicyError::Config(e.to_string()))
    }

    fn validate(&mut self, origin: &str) -> Result<()> {
        let bad = |m: String| Err(PolicyError::Config(format!("{origin}: {m}")));
        if self.chunk_size <= 0 {
            return bad("`chunk_size` must be strictly positive".into());
        }
        if self.n_action_steps as i64 > self.chunk_size {
            return bad(format!(
                "`n_action_steps` ({}) must be <= `chunk_size` ({})",
                self.n_action_steps, self.chunk_size
            ));
        }
        if self.num_image_views == Some(0) {
            return bad("`num_image_views` must be > 0 when specified".into());
        }
        if self.dtype != "float32" && self.dtype != "bfloat16" {
            return bad(format!("invalid dtype `{}`", self.dtype));
        }
        if !ACTION_MODES.contains(&self.action_mode.to_lowercase().as_str()) {
            return bad(format!(
                "unknown action space `{}` (available: {ACTION_MODES:?})",
                self.action_mode
            ));
        }
        let bounded = [
            ("hidden_size", self.hidden_size, 1, 1 << 16),
            ("depth", self.depth, 0, 1024),
            ("num_heads", self.num_heads, 1, 1024),
            ("num_domains", self.num_domains, 1, 1 << 16),
            ("len_soft_prompts", self.len_soft_prompts, 0, 1 << 16),
            ("dim_time", self.dim_time, 0, 1 << 16),
            ("max_len_seq", self.max_len_seq, 1, 1 << 20),
            ("max_state_dim", self.max_state_dim, 0, 1 << 16),
            ("max_action_dim", self.max_action_dim, 1, 1 << 16),
            ("chunk_size", self.chunk_size, 1, 1 << 16),
        ];
        for (name, v, lo, hi) in bounded {
            if !(lo..=hi).contains(&v) {
                return bad(format!("`{name}` = {v} is outside [{lo}, {hi}]"));
            }
        }
        if self.hidden_size % self.num_heads != 0 {
            return bad("hidden_size must be divisible by num_heads".into());
        }
        if !(self.mlp_ratio > 0.0 && self.mlp_ratio <= 64.0) {
            return bad(format!("mlp_ratio {} is outside (0, 64]", self.mlp_ratio));
        }
        if self.image_features().is_empty() {
            return bad("XVLA requires at least one visual feature in the inputs".into());
        }
        if self.use_proprio && self.input_features.get("observation.state").is_none() {
            return bad("`use_proprio=True` requires a proprioceptive state feature".into());
        }
        let views = self.image_features().len() + self.empty_cameras;
        self.num_image_views = Some(self.num_image_views.map_or(views, |n| n.max(views)));
        if self.empty_cameras > 0 {
            let (h, w) = self.resize_imgs_with_padding.unwrap_or((480, 640));
            for i in 0..self.empty_cameras {
                let key = format!("observation.images.empty_camera_{i}");
                if self.input_features.get(&key).is_none() {
                    let shape = vec![3, h.max(0) as usize, w.max(0) as usize];
                    self.input_features.0.push((key, Feature { kind: "VISUAL".into(), shape }));
                }
            }
        }
        self.florence()?;
        Ok(())
    }

    /// Camera keys in config order (empty cameras included once validated).
    pub fn image_features(&self) -> Vec<String> {
        self.input_features.keys_of_type("VISUAL")
    }

    /// Width of the `action` output feature, if declared.
    pub fn action_feature_dim(&self) -> Option<i64> {
        self.output_features.get("action").and_then(|f| f.shape.last()).map(|&d| d as i64)
    }

    /// Views the model sees.
    pub fn views(&self) -> usize {
        self.num_image_views.unwrap_or(self.image_features().len() + self.empty_cameras)
    }

    /// State width the action encoder takes (max_state_dim, or 0 without proprio).
    pub fn dim_proprio(&self) -> i64 {
        if self.use_proprio { self.max_state_dim } else { 0 }
    }

    /// The Florence-2 configs, translated from the remote-code form when needed.
    pub fn florence(&self) -> Result<FlorenceConfig> {
        FlorenceConfig::from_value(&self.florence_config)
    }
}

/// Florence-2's vision (DaViT) and language (BART) configs.
#[derive(Debug, Clone, PartialEq)]
pub struct FlorenceConfig {
    /// DaViT and the multi-modal projector.
    pub vision: DavitConfig,
    /// The BART encoder.
    pub text: BartConfig,
}

defaults! {
    d_in_ch: i64 = 3;
    d_depths: Vec<i64> = vec![1, 1, 9, 1];
    d_patch_size: Vec<i64> = vec![7, 3, 3, 3];
    d_patch_stride: Vec<i64> = vec![4, 2, 2, 2];
    d_patch_padding: Vec<i64> = vec![3, 1, 1, 1];
    d_patch_prenorm: Vec<bool> = vec![false, true, true, true];
    d_embed_dim: Vec<i64> = vec![128, 256, 512, 1024];
    d_vis_heads: Vec<i64> = vec![4, 8, 16, 32];
    d_groups: Vec<i64> = vec![4, 8, 16, 32];
    d_window: i64 = 12;
    d_drop_path: f64 = 0.1;
    d_gelu: String = "gelu".into();
    d_projection: i64 = 1024;
    d_temporal: i64 = 100;
    d_pos: i64 = 50;
}

/// transformers' `Florence2VisionConfig` (defaults as in transformers 5.5.4).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct DavitConfig {
    /// Image channels.
    #[serde(default = "d_in_ch")]
    pub in_channels: i64,
    /// Blocks per stage.
    #[serde(default = "d_depths")]
    pub depths: Vec<i64>,
    /// Stem kernel per stage.
    #[serde(default = "d_patch_size")]
    pub patch_size: Vec<i64>,
    /// Stem stride per stage.
    #[serde(default = "d_patch_stride")]
    pub patch_stride: Vec<i64>,
    /// Stem padding per stage.
    #[serde(default = "d_patch_padding")]
    pub patch_padding: Vec<i64>,
    /// LayerNorm before (true) or after the stem conv.
    #[serde(default = "d_patch_prenorm")]
    pub patch_prenorm: Vec<bool>,
    /// Channels per stage.
    #[serde(default = "d_embed_dim")]
    pub embed_dim: Vec<i64>,
    /// Window-attention heads per stage.
    #[serde(default = "d_vis_heads")]
    pub num_heads: Vec<i64>,
    /// Channel-attention groups per stage.
    #[serde(default = "d_groups")]
    pub num_groups: Vec<i64>,
    /// Window side.
    #[serde(default = "d_window")]
    pub window_size: i64,
    /// Stochastic depth at the last block (linear from 0).
    #[serde(default = "d_drop_path")]
    pub drop_path_rate: f64,
    /// MLP width factor.
    #[serde(default = "d_mlp_ratio")]
    pub mlp_ratio: f64,
    /// Bias of the qkv projections.
    #[serde(default = "d_true")]
    pub qkv_bias: bool,
    /// MLP activation.
    #[serde(default = "d_gelu")]
    pub activation_function: String,
    /// Width of the projected image tokens.
    #[serde(default = "d_projection")]
    pub projection_dim: i64,
    /// Rows of the cosine temporal table.
    #[serde(default = "d_temporal")]
    pub max_temporal_embeddings: i64,
    /// Rows of the learned 2-D position tables.
    #[serde(default = "d_pos")]
    pub max_position_embeddings: i64,
}

defaults! {
    d_vocab: i64 = 50265;
    d_max_pos: i64 = 1024;
    d_layers: i64 = 12;
    d_ffn: i64 = 4096;
    d_d_model: i64 = 1024;
    d_dropout: f64 = 0.1;
    d_pad: i64 = 1;
}

/// The fields of transformers' `BartConfig` the encoder uses (defaults as in 5.5.4).
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct BartConfig {
    /// Vocabulary.
    #[serde(default = "d_vocab")]
    pub vocab_size: i64,
    /// Positions (the table has two more rows: BART's offset).
    #[serde(default = "d_max_pos")]
    pub max_position_embeddings: i64,
    /// Encoder layers.
    #[serde(default = "d_layers")]
    pub encoder_layers: i64,
    /// Encoder FFN width.
    #[serde(default = "d_ffn")]
    pub encoder_ffn_dim: i64,
    /// Encoder heads.
    #[serde(default = "d_heads")]
    pub encoder_attention_heads: i64,
    /// Width.
    #[serde(default = "d_d_model")]
    pub d_model: i64,
    /// Hidden dropout.
    #[serde(default = "d_dropout")]
    pub dropout: f64,
    /// Attention-probability dropout.
    #[serde(default)]
    pub attention_dropout: f64,
    /// Dropout after the FFN activation.
    #[serde(default)]
    pub activation_dropout: f64,
    /// Probability of skipping an encoder layer in training.
    #[serde(default)]
    pub encoder_layerdrop: f64,
    /// FFN activation.
    #[serde(default = "d_gelu")]
    pub activation_function: String,
    /// Scale token embeddings by sqrt(d_model).
    #[serde(default)]
    pub scale_embedding: bool,
    /// Padding token id.
    #[serde(default = "d_pad")]
    pub pad_token_id: i64,
}

impl FlorenceConfig {
    /// Parses `florence_config` as `XVLAConfig.get_florence_config` does: the Microsoft
    /// remote-code vision form is translated (`dim_embed`, `image_pos_embed`,
    /// `visual_temporal_embedding`), the language model type `florence2_language` is BART.
    pub fn from_value(v: &serde_json::Value) -> Result<Self> {
        let bad = |m: String| PolicyError::Config(format!("florence_config: {m}"));
        let vision = v
            .get("vision_config")
            .filter(|x| !x.is_null())
            .ok_or_else(|| bad("vision_config is required".into()))?;
        let text = v
            .get("text_config")
            .filter(|x| !x.is_null())
            .ok_or_else(|| bad("text_config is required".into()))?;
        let vision = translate_vision(vision).map_err(bad)?;
        let vision: DavitConfig =
            serde_json::from_value(vision).map_err(|e| bad(format!("vision_config: {e}")))?;
        match text.get("model_type").and_then(|t| t.as_str()) {
            None | Some("bart") | Some("florence2_language") => {}
            Some(t) => return Err(bad(format!("text model type `{t}` (only BART is supported)"))),
        }
        let text: BartConfig =
            serde_json::from_value(text.clone()).map_err(|e| bad(format!("text_config: {e}")))?;
        let c = Self { vision, text };
        c.check().map_err(bad)?;
        Ok(c)
    }

    fn check(&self) -> std::result::Result<(), String> {
        let v = &self.vision;
        let n = v.embed_dim.len();
        if n == 0 || n > 16 {
            return Err(format!("{n} DaViT stages"));
        }
        let lens = [
            ("depths", v.depths.len()),
            ("patch_size", v.patch_size.len()),
            ("patch_stride", v.patch_stride.len()),
            ("patch_padding", v.patch_padding.len()),
            ("patch_prenorm", v.patch_prenorm.len()),
            ("num_heads", v.num_heads.len()),
            ("num_groups", v.num_groups.len()),
        ];
        for (name, len) in lens {
            if len < n {
                return Err(format!("vision_config.{name} has {len} entries for {n} stages"));
            }
        }
        for s in 0..n {
            let dim = v.embed_dim[s];
            if !(1..=1 << 16).contains(&dim) {
                return Err(format!("embed_dim[{s}] = {dim}"));
            }
            for (what, k) in [("num_heads", v.num_heads[s]), ("num_groups", v.num_groups[s])] {
                if k < 1 || dim % k != 0 {
                    return Err(format!("embed_dim[{s}] = {dim} is not divisible by {what} {k}"));
                }
            }
            if !(0..=1024).contains(&v.depths[s]) {
                return Err(format!("depths[{s}] = {}", v.depths[s]));
            }
            if v.patch_size[s] < 1 || v.patch_stride[s] < 1 || v.patch_padding[s] < 0 {
                return Err(format!("stage {s}: bad patch size, stride or padding"));
            }
        }
        if !(1..=1024).contains(&v.window_size) {
            return Err(format!("window_size {}", v.window_size));
        }
        if !(1..=1 << 16).contains(&v.projection_dim)
            || !(1..=1 << 16).contains(&v.max_position_embeddings)
            || !(1..=1 << 16).contains(&v.max_temporal_embeddings)
        {
            return Err("projection_dim or the position tables are out of range".into());
        }
        activation(&v.activation_function)?;
        let t = &self.text;
        if !(1..=1 << 16).contains(&t.d_model) || t.encoder_attention_heads < 1 {
            return Err("text_config d_model / encoder_attention_heads out of range".into());
        }
        if t.d_model % t.encoder_attention_heads != 0 {
            return Err("d_model is not divisible by encoder_attention_heads".into());
        }
        if !(1..=1 << 20).contains(&t.vocab_size)
            || !(1..=1 << 20).contains(&t.max_position_embeddings)
            || !(0..=1024).contains(&t.encoder_layers)
            || !(1..=1 << 18).contains(&t.encoder_ffn_dim)
        {
            return Err("text_config sizes out of range".into());
        }
        activation(&t.activation_function)?;
        Ok(())
    }
}

/// `_translate_vision_config`: the remote-code DaViT config in transformers' form.
fn translate_vision(v: &serde_json::Value) -> std::result::Result<serde_json::Value, String> {
    let mut m = v.as_object().cloned().ok_or("vision_config is not an object")?;
    match m.remove("model_type").as_ref().and_then(|t| t.as_str().map(str::to_owned)) {
        None => {}
        Some(t) if t == "davit" || t == "florence_vision" => {}
        Some(t) => return Err(format!("unsupported Florence-2 vision backbone `{t}`")),
    }
    m.remove("enable_checkpoint");
    if let Some(p) = m.remove("image_pos_embed").filter(|p| !p.is_null()) {
        if p.get("type").and_then(|t| t.as_str()) != Some("learned_abs_2d") {
            return Err(format!("unsupported image_pos_embed type {:?}", p.get("type")));
        }
        let n = p.get("max_pos_embeddings").cloned().ok_or("image_pos_embed lacks its size")?;
        m.insert("max_position_embeddings".into(), n);
    }
    if let Some(p) = m.remove("visual_temporal_embedding").filter(|p| !p.is_null()) {
        if p.get("type").and_then(|t| t.as_str()) != Some("COSINE") {
            return Err(format!("unsupported visual_temporal_embedding type {:?}", p.get("type")));
        }
        let n = p.get("max_temporal_embeddings").cloned().ok_or("temporal embedding size")?;
        m.insert("max_temporal_embeddings".into(), n);
    }
    if let Some(src) = m.remove("image_feature_source").filter(|p| !p.is_null()) {
        let ok = src.as_array().is_some_and(|a| {
            a.len() == 2 && a[0] == "spatial_avg_pool" && a[1] == "temporal_avg_pool"
        });
        if !ok {
            return Err(format!("unsupported image_feature_source {src}"));
        }
    }
    if let Some(d) = m.remove("dim_embed") {
        m.insert("embed_dim".into(), d);
    }
    Ok(serde_json::Value::Object(m))
}

/// An activation of transformers' `ACT2FN` that covla implements.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Activation {
    /// Exact (erf) GELU.
    Gelu,
    /// Tanh-approximated GELU (`gelu_new`, `gelu_pytorch_tanh`, `gelu_fast`).
    GeluTanh,
    /// ReLU.
    Relu,
    /// SiLU (`silu`, `swish`).
    Silu,
    /// `x·sigmoid(1.702·x)`.
    QuickGelu,
}

/// Parses an `ACT2FN` name.
pub fn activation(name: &str) -> std::result::Result<Activation, String> {
    Ok(match name {
        "gelu" => Activation::Gelu,
        "gelu_new" | "gelu_pytorch_tanh" | "gelu_fast" => Activation::GeluTanh,
        "relu" => Activation::Relu,
        "silu" | "swish" => Activation::Silu,
        "quick_gelu" => Activation::QuickGelu,
        other => return Err(format!("unsupported activation `{other}`")),
    })
}

impl Activation {
    /// Applies the activation.
    pub fn apply(self, x: &crate::nn::Tensor) -> Result<crate::nn::Tensor> {
        Ok(match self {
            Self::Gelu => x.f_gelu("none")?,
            Self::GeluTanh => x.f_gelu("tanh")?,
            Self::Relu => x.f_relu()?,
            Self::Silu => x.f_silu()?,
            Self::QuickGelu => x.f_mul(&x.f_mul_scalar(1.702)?.f_sigmoid()?)?,
        })
    }
}
