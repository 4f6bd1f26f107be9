//! X-VLA architectures covla can write as random-weight LeRobot folders: `xvla_tiny` (the
//! golden fixture's widths, a few CPU seconds per step) and `xvla_default` (LeRobot's
//! `XVLAConfig()` head on transformers' default `Florence2VisionConfig()` and `BartConfig()`,
//! 604,292,696 parameters by reference/xvla.md §10).

use std::path::Path;

use serde_json::{Value, json};

use super::config::XVlaConfig;
use super::policy::XVlaPolicy;
use crate::nn::Device;
use crate::smolvla::config::{Feature, Ordered};
use crate::{PolicyError, Result};

/// The features of a preset: cameras `(key, height, width)`, state and action widths.
#[derive(Debug, Clone, PartialEq)]
pub struct XVlaFeatures {
    /// Cameras in order (the first is the one fused with the prompt).
    pub cameras: Vec<(String, usize, usize)>,
    /// `observation.state` width.
    pub state_dim: usize,
    /// `action` width; `None` keeps the action space's own width (ee6d: 20).
    pub action_dim: Option<usize>,
}

impl XVlaFeatures {
    /// LIBERO-shaped: `observation.images.image` and `.image2`, state 8, a 7-D action
    /// (action mode `auto`).
    pub fn libero(side: usize) -> Self {
        Self {
            cameras: vec![
                ("observation.images.image".into(), side, side),
                ("observation.images.image2".into(), side, side),
            ],
            state_dim: 8,
            action_dim: Some(7),
        }
    }
}

/// Named features in config order.
type Features = Vec<(String, Feature)>;

fn features(f: &XVlaFeatures) -> (Features, Features) {
    let mut inp: Vec<(String, Feature)> = f
        .cameras
        .iter()
        .map(|(k, h, w)| (k.clone(), Feature { kind: "VISUAL".into(), shape: vec![3, *h, *w] }))
        .collect();
    inp.push((
        "observation.state".into(),
        Feature { kind: "STATE".into(), shape: vec![f.state_dim] },
    ));
    let out = vec![(
        "action".into(),
        Feature { kind: "ACTION".into(), shape: vec![f.action_dim.unwrap_or(20)] },
    )];
    (inp, out)
}

fn build(f: &XVlaFeatures, mut fields: serde_json::Map<String, Value>) -> Result<XVlaConfig> {
    let (inp, out) = features(f);
    fields.insert("type".into(), "xvla".into());
    if f.action_dim.is_some_and(|d| d != 20) {
        fields.entry("action_mode").or_insert("auto".into());
    }
    let mut v = Value::Object(fields);
    v["input_features"] = serde_json::to_value(Ordered(inp)).map_err(|e| cfg(&e))?;
    v["output_features"] = serde_json::to_value(Ordered(out)).map_err(|e| cfg(&e))?;
    XVlaConfig::from_json(&v.to_string(), "preset")
}

fn cfg(e: &serde_json::Error) -> PolicyError {
    PolicyError::Config(e.to_string())
}

fn obj(v: Value) -> serde_json::Map<String, Value> {
    match v {
        Value::Object(m) => m,
        _ => serde_json::Map::new(),
    }
}

/// The golden fixture's tiny X-VLA (Florence-2 with two DaViT stages of 16/32 channels and a
/// one-layer 32-wide BART; a 2-block, 32-wide transformer), on `f`.
pub fn xvla_tiny(f: &XVlaFeatures) -> Result<XVlaConfig> {
    build(
        f,
        obj(json!({
            "florence_config": {
                "vision_config": {
                    "depths": [1, 1], "patch_size": [7, 3], "patch_stride": [4, 2],
                    "patch_padding": [3, 1], "patch_prenorm": [false, true],
                    "embed_dim": [16, 32], "num_heads": [1, 2], "num_groups": [1, 2],
                    "window_size": 2, "projection_dim": 32
                },
                "text_config": {
                    "vocab_size": 1024, "d_model": 32, "encoder_layers": 1, "decoder_layers": 1,
                    "encoder_attention_heads": 2, "decoder_attention_heads": 2,
                    "encoder_ffn_dim": 64, "decoder_ffn_dim": 64, "max_position_embeddings": 128
                }
            },
            "hidden_size": 32, "depth": 2, "num_heads": 2, "num_domains": 3,
            "len_soft_prompts": 2, "dim_time": 8, "max_len_seq": 256,
            "chunk_size": 10, "n_action_steps": 10, "num_denoising_steps": 3
        })),
    )
}

/// LeRobot's `XVLAConfig()` defaults on transformers' default Florence-2 vision and BART
/// configs (what `XVLAPolicy(XVLAConfig(florence_config={vision_config: {}, text_config:
/// {}}))` builds), on `f`.
pub fn xvla_default(f: &XVlaFeatures) -> Result<XVlaConfig> {
    build(f, obj(json!({"florence_config": {"vision_config": {}, "text_config": {}}})))
}

/// Writes a random-weight X-VLA folder (`config.json`, `model.safetensors`) that covla and
/// LeRobot 0.6.1 open, replacing `dir` atomically; weights drawn from `seed`. Returns
/// (parameters, trainable).
pub fn init_random_folder(dir: &Path, config: XVlaConfig, seed: u64) -> Result<(usize, usize)> {
    let mut p = XVlaPolicy::new(config, Device::Cpu)?;
    p.reinit_seeded(seed)?;
    crate::write_dir_atomic(dir, |tmp| p.save(tmp))?;
    let trainable = p.store.trainable_numel();
    Ok((p.num_parameters(), trainable))
}
