//! Published SmolVLA architectures, for random-weight folders that need no download:
//! `lerobot/smolvla_base` is LeRobot 0.6.1's `SmolVLAConfig` defaults on SmolVLM2-500M
//! (`HuggingFaceTB/SmolVLM2-500M-Video-Instruct`) cut to 16 text layers, 450,046,176
//! parameters, 99,880,992 of them trainable by default (../shared/reference/smolvla.md §3).

use super::config::{Feature, SmolVlaConfig, TextConfig, VisionConfig, VlmConfig};
use crate::{PolicyError, Result};

/// The VLM `lerobot/smolvla_base` is built on.
pub const SMOLVLM2_500M: &str = "HuggingFaceTB/SmolVLM2-500M-Video-Instruct";

/// Text layers `lerobot/smolvla_base` keeps of the VLM's 32.
pub const SMOLVLA_BASE_LAYERS: i64 = 16;

/// A policy input or output: camera (C, H, W), state or action width.
#[derive(Debug, Clone, PartialEq)]
pub struct PresetFeatures {
    /// Camera keys with their (height, width), in model order.
    pub cameras: Vec<(String, usize, usize)>,
    /// `observation.state` width.
    pub state_dim: usize,
    /// `action` width.
    pub action_dim: usize,
}

impl PresetFeatures {
    /// `lerobot/smolvla_base`'s features: three 256×256 cameras `observation.images.camera{1,2,3}`,
    /// state and action of 6 (SO-100 arms, the community data it was pretrained on).
    pub fn smolvla_base() -> Self {
        Self {
            cameras: (1..=3).map(|i| (format!("observation.images.camera{i}"), 256, 256)).collect(),
            state_dim: 6,
            action_dim: 6,
        }
    }

    /// LeRobot's LIBERO features: `observation.images.image` and
    /// `observation.images.image2` at 256×256, state 8, action 7.
    pub fn libero() -> Self {
        Self {
            cameras: vec![
                ("observation.images.image".into(), 256, 256),
                ("observation.images.image2".into(), 256, 256),
            ],
            state_dim: 8,
            action_dim: 7,
        }
    }
}

/// SmolVLM2-500M's config with the vision tower cut to `vision_layers` (12 in the published
/// model). Values as in the hub's `config.json`.
pub fn smolvlm2_500m(vision_layers: i64) -> VlmConfig {
    VlmConfig {
        text_config: TextConfig {
            vocab_size: 49280,
            hidden_size: 960,
            intermediate_size: 2560,
            num_hidden_layers: 32,
            num_attention_heads: 15,
            num_key_value_heads: Some(5),
            head_dim: Some(64),
            rms_norm_eps: 1e-5,
            attention_bias: false,
            mlp_bias: false,
            hidden_act: "silu".into(),
        },
        vision_config: VisionConfig {
            hidden_size: 768,
            intermediate_size: 3072,
            num_hidden_layers: vision_layers,
            num_attention_heads: 12,
            image_size: 512,
            patch_size: 16,
            num_channels: 3,
            layer_norm_eps: 1e-6,
            hidden_act: "gelu_pytorch_tanh".into(),
        },
        scale_factor: 4,
        tie_word_embeddings: false,
    }
}

/// `lerobot/smolvla_base`'s policy config (LeRobot's defaults) with `features`; `layers`
/// cuts the VLM text model, the expert and the vision tower to that many layers each (every
/// width stays), `None` keeps the published 16 text/expert and 12 vision layers.
pub fn smolvla_base(
    features: &PresetFeatures,
    layers: Option<i64>,
) -> Result<(SmolVlaConfig, VlmConfig)> {
    if let Some(n) = layers
        && !(1..=SMOLVLA_BASE_LAYERS).contains(&n)
    {
        return Err(PolicyError::Config(format!(
            "layers must be in 1..={SMOLVLA_BASE_LAYERS}, got {n}"
        )));
    }
    if features.cameras.is_empty() {
        return Err(PolicyError::Config("a SmolVLA policy needs at least one camera".into()));
    }
    // LeRobot's default max_state_dim / max_action_dim.
    let (max_state, max_action) = (32usize, 32usize);
    if features.state_dim > max_state || features.action_dim > max_action {
        return Err(PolicyError::Config(format!(
            "state {} / action {} exceed max_state_dim {max_state} / max_action_dim {max_action}",
            features.state_dim, features.action_dim
        )));
    }
    let f = |kind: &str, shape: Vec<usize>| Feature { kind: kind.into(), shape };
    let mut inputs: Vec<(String, Feature)> = features
        .cameras
        .iter()
        .map(|(k, h, w)| (k.clone(), f("VISUAL", vec![3, *h, *w])))
        .collect();
    inputs.push(("observation.state".into(), f("STATE", vec![features.state_dim])));
    let mut config = SmolVlaConfig::lerobot_defaults(
        inputs,
        vec![("action".into(), f("ACTION", vec![features.action_dim]))],
    );
    config.num_vlm_layers = layers.unwrap_or(SMOLVLA_BASE_LAYERS);
    Ok((config, smolvlm2_500m(layers.unwrap_or(12))))
}

/// Parses `KEY[:HxW]` camera specs (default 256×256).
pub fn parse_cameras(specs: &[String]) -> Result<Vec<(String, usize, usize)>> {
    specs
        .iter()
        .map(|s| {
            let (key, size) = match s.split_once(':') {
                Some((k, sz)) => (k, Some(sz)),
                None => (s.as_str(), None),
            };
            if key.is_empty() {
                return Err(PolicyError::Config(format!("camera spec `{s}` has no key")));
            }
            let (h, w) = match size {
                None => (256, 256),
                Some(sz) => {
                    let bad = || PolicyError::Config(format!("camera spec `{s}`: size is not HxW"));
                    let (h, w) = sz.split_once('x').ok_or_else(bad)?;
                    let h: usize = h.parse().map_err(|_| bad())?;
                    let w: usize = w.parse().map_err(|_| bad())?;
                    if !(1..=4096).contains(&h) || !(1..=4096).contains(&w) {
                        return Err(PolicyError::Config(format!(
                            "camera spec `{s}`: sides must be in 1..=4096"
                        )));
                    }
                    (h, w)
                }
            };
            Ok((key.to_owned(), h, w))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::Device;
    use crate::smolvla::SmolVlaPolicy;

    /// Parameters of `n` layers of each tower at smolvla_base's widths, counted by hand from
    /// the published shapes (reference §3), independently of the model code.
    fn expected_total(n: i64) -> (i64, i64) {
        let vis_layer = 4 * (768 * 768 + 768) + 4 * 768 + (768 * 3072 + 3072) + (3072 * 768 + 768);
        let vision = (768 * 3 * 16 * 16 + 768) + 1024 * 768 + n * vis_layer + 2 * 768;
        let connector = 768 * 16 * 960;
        let text_layer = 2 * 960 * 960 + 2 * 960 * 320 + 3 * 960 * 2560 + 2 * 960;
        let text = 49280 * 960 + n * text_layer + 960;
        let lm_head = 49280 * 960;
        let mlp = 3 * 720 * 2048 + 2 * 720;
        let self_l = 960 * 720 + 2 * 320 * 720 + 720 * 960 + mlp;
        let cross_l = 960 * 720 + 2 * 320 * 320 + 720 * 960 + mlp;
        let expert: i64 =
            (0..n).map(|i| if i % 2 == 0 { self_l } else { cross_l }).sum::<i64>() + 720;
        let heads = (32 * 960 + 960)
            + (32 * 720 + 720)
            + (720 * 32 + 32)
            + (1440 * 720 + 720)
            + (720 * 720 + 720);
        (vision + connector + text + lm_head + expert + heads, expert + heads)
    }

    #[test]
    fn hand_counts_match_the_reference_at_full_size() {
        // Vision has 12 layers at full size, text and expert 16.
        let (t16, tr16) = expected_total(16);
        let vis_layer: i64 =
            4 * (768 * 768 + 768) + 4 * 768 + (768 * 3072 + 3072) + (3072 * 768 + 768);
        assert_eq!(t16 - 4 * vis_layer, 450_046_176);
        assert_eq!(tr16, 99_880_992);
    }

    #[test]
    fn two_layer_model_has_the_counted_parameters() {
        let (c, v) = smolvla_base(&PresetFeatures::libero(), Some(2)).unwrap();
        let p = SmolVlaPolicy::new(c, v, Device::Cpu).unwrap();
        let total = p.store.numel() as i64;
        let trainable: i64 = p.store.trainable().iter().map(|(_, t)| t.numel() as i64).sum();
        assert_eq!((total, trainable), expected_total(2));
    }

    #[test]
    fn refuses_bad_layers_and_camera_specs() {
        assert!(smolvla_base(&PresetFeatures::libero(), Some(0)).is_err());
        assert!(smolvla_base(&PresetFeatures::libero(), Some(17)).is_err());
        let wide = PresetFeatures { state_dim: 33, ..PresetFeatures::libero() };
        assert!(smolvla_base(&wide, None).is_err());
        assert_eq!(
            parse_cameras(&["a:48x64".into(), "b".into()]).unwrap(),
            vec![("a".into(), 48, 64), ("b".into(), 256, 256)]
        );
        for bad in ["a:48", "a:0x4", ":1x1", "a:9999x1", "a:1xq"] {
            assert!(parse_cameras(&[bad.into()]).is_err(), "{bad}");
        }
    }
}
