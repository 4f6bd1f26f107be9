//! SmolVLA and X-VLA on covla's tabletop benchmark: a [`covla_tabletop::Policy`] driving a
//! [`VlaPolicy`], the tiny from-scratch SmolVLA config the benchmark trains, and its word-level
//! tokenizer over the benchmark's instructions.
//!
//! Per query: top and wrist u8 HWC images -> float [0, 1] CHW (`observation.images.top`,
//! `observation.images.wrist`), state (`observation.state`, [`covla_tabletop::STATE_DIM`]
//! values), instruction -> newline rule + tokenizer; then the normaliser, `predict_action_chunk`
//! with per-episode seeded noise, the unnormaliser, and the first `n_action_steps` actions.

use covla_tabletop::{ACTION_DIM, Action, Policy, PolicyInput, STATE_DIM, Suite, TaskInfo};

use crate::nn::Device;
use crate::processor::PolicyProcessors;
pub use crate::runner::{PolicyRunner, RawImage, RawQuery};
use crate::smolvla::config::{Feature, TextConfig, VisionConfig};
use crate::smolvla::policy::OBS_STATE;
use crate::smolvla::{Batch, SmolVlaConfig, SmolVlaPolicy, VlmConfig};
use crate::tokenizer::{LanguageTokenizer, PadTo, word_level_json};
use crate::vla::VlaPolicy;
use crate::{PolicyError, Result};

/// The policy input key of the top camera.
pub const TOP_IMAGE: &str = "observation.images.top";
/// The policy input key of the wrist camera.
pub const WRIST_IMAGE: &str = "observation.images.wrist";
/// Token budget of the tabletop tokenizer (the longest instruction takes 17 with `<s>` and `"\n"`).
pub const TABLETOP_TOKENIZER_MAX_LENGTH: usize = 24;

/// Every distinct instruction of [`Suite::ALL`], in suite and task order.
pub fn tabletop_instructions() -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for s in Suite::ALL {
        for t in s.tasks() {
            if !out.iter().any(|o| o == t.instruction()) {
                out.push(t.instruction().to_owned());
            }
        }
    }
    out
}

/// The tabletop's word-level `tokenizer.json` (see [`word_level_json`]).
pub fn tabletop_tokenizer_json() -> Result<String> {
    let inst = tabletop_instructions();
    word_level_json(inst.iter().map(String::as_str))
}

/// The tabletop tokenizer with `max_length` and longest-in-batch padding.
pub fn tabletop_tokenizer(max_length: usize) -> Result<LanguageTokenizer> {
    LanguageTokenizer::from_json(
        &tabletop_tokenizer_json()?,
        None,
        max_length,
        PadTo::Longest,
        "tabletop word-level tokenizer",
    )
}

fn feature(kind: &str, shape: &[usize]) -> Feature {
    Feature { kind: kind.into(), shape: shape.to_vec() }
}

/// A tiny SmolVLA for the tabletop (cameras `resolution`², vocabulary `vocab_size`): VLM text
/// hidden 64 × 4 layers (4 heads, 2 KV heads), vision 64×64 input, patch 16, hidden 32 × 2
/// layers, expert hidden 48, chunk 10, 5 executed steps, images resized to 64, everything
/// trainable (it starts from scratch, so the VLM is not frozen).
pub fn tiny_tabletop_config(resolution: usize, vocab_size: usize) -> (SmolVlaConfig, VlmConfig) {
    let mut config = SmolVlaConfig::lerobot_defaults(
        vec![
            (TOP_IMAGE.into(), feature("VISUAL", &[3, resolution, resolution])),
            (WRIST_IMAGE.into(), feature("VISUAL", &[3, resolution, resolution])),
            (OBS_STATE.into(), feature("STATE", &[STATE_DIM])),
        ],
        vec![("action".into(), feature("ACTION", &[ACTION_DIM]))],
    );
    config.chunk_size = 10;
    config.n_action_steps = 5;
    config.resize_imgs_with_padding = Some((64, 64));
    config.tokenizer_max_length = TABLETOP_TOKENIZER_MAX_LENGTH;
    // Trained from scratch: nothing is frozen.
    config.freeze_vision_encoder = false;
    config.train_expert_only = false;
    config.vlm_model_name = "covla/tabletop-tiny-vlm".into();
    config.num_vlm_layers = 4;
    let vlm = VlmConfig {
        text_config: TextConfig {
            vocab_size: vocab_size as i64,
            hidden_size: 64,
            intermediate_size: 128,
            num_hidden_layers: 4,
            num_attention_heads: 4,
            num_key_value_heads: Some(2),
            head_dim: Some(16),
            rms_norm_eps: 1e-5,
            attention_bias: false,
            mlp_bias: false,
            hidden_act: "silu".into(),
        },
        vision_config: VisionConfig {
            hidden_size: 32,
            intermediate_size: 64,
            num_hidden_layers: 2,
            num_attention_heads: 2,
            image_size: 64,
            patch_size: 16,
            num_channels: 3,
            layer_norm_eps: 1e-6,
            hidden_act: "gelu_pytorch_tanh".into(),
        },
        scale_factor: 2,
        tie_word_embeddings: false,
    };
    (config, vlm)
}

/// The tiny tabletop SmolVLA with seeded random weights drawn from PyTorch's default init
/// distributions (Linear/Conv U(±1/√fan_in), embeddings N(0, 1), norms 1/0; see
/// [`crate::nn::ParamStore::reinit_seeded`]) and its tokenizer.
pub fn tiny_tabletop_policy(
    resolution: usize,
    seed: u64,
    device: Device,
) -> Result<(SmolVlaPolicy, LanguageTokenizer)> {
    let tokenizer = tabletop_tokenizer(TABLETOP_TOKENIZER_MAX_LENGTH)?;
    let (config, vlm) = tiny_tabletop_config(resolution, tokenizer.vocab_size());
    let mut policy = SmolVlaPolicy::new(config, vlm, device)?;
    policy.store.reinit_seeded(seed)?;
    Ok((policy, tokenizer))
}

/// A SmolVLA or X-VLA as a tabletop [`Policy`]: one `predict_action_chunk` per `act_batch`
/// call, through the same [`PolicyRunner`] that serves a remote simulator.
#[derive(Debug)]
pub struct TabletopVla {
    /// The model with its tokenizer, processors and per-slot noise.
    pub runner: PolicyRunner,
    /// Policy camera keys of the tabletop's top and wrist cameras.
    cameras: [String; 2],
}

impl TabletopVla {
    /// Wraps a policy whose features are the tabletop's (two cameras under [`TOP_IMAGE`] and
    /// [`WRIST_IMAGE`], a [`STATE_DIM`] state, an [`ACTION_DIM`] action).
    pub fn new(policy: impl Into<VlaPolicy>, tokenizer: LanguageTokenizer) -> Result<Self> {
        Self::renamed(policy, tokenizer, &Default::default())
    }

    /// [`Self::new`] for a policy whose cameras have other names: `rename` maps the tabletop's
    /// keys ([`TOP_IMAGE`], [`WRIST_IMAGE`]) onto the policy's, as in training.
    pub fn renamed(
        policy: impl Into<VlaPolicy>,
        tokenizer: LanguageTokenizer,
        rename: &crate::features::RenameMap,
    ) -> Result<Self> {
        let policy = policy.into();
        let cams = policy.image_features();
        let key = |k: &str| rename.get(k).cloned().unwrap_or_else(|| k.to_owned());
        let cameras = [key(TOP_IMAGE), key(WRIST_IMAGE)];
        if !cams.iter().any(|k| cameras.contains(k)) {
            return Err(PolicyError::Config(format!(
                "the policy's cameras {cams:?} include neither {} nor {}",
                cameras[0], cameras[1]
            )));
        }
        let state = policy.input_features().get(OBS_STATE).and_then(|f| f.shape.first().copied());
        if state.is_some_and(|d| d != STATE_DIM) {
            return Err(PolicyError::Config(format!(
                "the policy's state has {state:?} values, the tabletop {STATE_DIM}"
            )));
        }
        let action_dim = policy.action_dim()?;
        if action_dim != ACTION_DIM {
            return Err(PolicyError::Config(format!(
                "the policy's action has {action_dim} values, the tabletop {ACTION_DIM}"
            )));
        }
        Ok(Self { runner: PolicyRunner::new(policy, tokenizer)?, cameras })
    }

    /// Uses a policy folder's saved normaliser and unnormaliser.
    pub fn with_processors(mut self, p: PolicyProcessors) -> Self {
        self.runner = self.runner.with_processors(p);
        self
    }

    /// Uses a policy folder's own pipeline steps (X-VLA's domain id).
    pub fn with_steps(mut self, steps: crate::processor::ModelSteps) -> Self {
        self.runner = self.runner.with_steps(steps);
        self
    }

    /// The model batch for some tabletop inputs (see [`PolicyRunner::batch_raw`]).
    pub fn batch(&self, inputs: &[PolicyInput<'_>]) -> Result<Batch> {
        let images = tabletop_images(&self.cameras, inputs);
        self.runner.batch_raw(&raw_queries(inputs, &images))
    }

    /// Starts a new episode on `slot` (see [`PolicyRunner::reset_slot`]).
    pub fn reset_slot(&mut self, slot: usize, episode_seed: u64) {
        self.runner.reset_slot(slot, episode_seed);
    }

    /// One action chunk (first `n_action_steps` of the predicted chunk) per input.
    pub fn act_chunks(&mut self, inputs: &[PolicyInput<'_>]) -> Result<Vec<Vec<Action>>> {
        if inputs.is_empty() {
            return Ok(Vec::new());
        }
        let cameras = self.cameras.clone();
        let images = tabletop_images(&cameras, inputs);
        let chunks = self.runner.infer_batch(&raw_queries(inputs, &images))?;
        Ok(chunks
            .into_iter()
            .map(|c| c.iter().map(|a| Action::new(a[0], a[1], a[2])).collect())
            .collect())
    }
}

/// The two tabletop cameras of each input, as raw images under the policy's keys `cameras`.
fn tabletop_images<'a>(
    cameras: &'a [String; 2],
    inputs: &[PolicyInput<'a>],
) -> Vec<[RawImage<'a>; 2]> {
    let raw = |key: &'a str, img: &'a covla_tabletop::render::Image| RawImage {
        key,
        height: img.height(),
        width: img.width(),
        data: img.data(),
    };
    inputs
        .iter()
        .map(|i| [raw(&cameras[0], &i.observation.top), raw(&cameras[1], &i.observation.wrist)])
        .collect()
}

/// Tabletop inputs as raw queries over `images` (one top and one wrist image per input).
fn raw_queries<'a>(
    inputs: &[PolicyInput<'a>],
    images: &'a [[RawImage<'a>; 2]],
) -> Vec<RawQuery<'a>> {
    inputs
        .iter()
        .zip(images)
        .map(|(i, img)| RawQuery {
            slot: i.slot,
            images: img,
            state: &i.observation.state,
            instruction: i.instruction,
        })
        .collect()
}

fn boxed(e: PolicyError) -> covla_tabletop::PolicyError {
    covla_tabletop::PolicyError::Source(Box::new(e))
}

impl Policy for TabletopVla {
    fn name(&self) -> String {
        self.runner.policy.name().into()
    }

    fn reset(
        &mut self,
        slot: usize,
        _task: &TaskInfo,
        episode_seed: u64,
    ) -> Result<(), covla_tabletop::PolicyError> {
        self.reset_slot(slot, episode_seed);
        Ok(())
    }

    fn act(&mut self, input: &PolicyInput<'_>) -> Result<Vec<Action>, covla_tabletop::PolicyError> {
        let mut out = self.act_chunks(std::slice::from_ref(input)).map_err(boxed)?;
        out.pop().ok_or_else(|| covla_tabletop::PolicyError::Message("no chunk".into()))
    }

    fn act_batch(
        &mut self,
        inputs: &[PolicyInput<'_>],
    ) -> Result<Vec<Vec<Action>>, covla_tabletop::PolicyError> {
        self.act_chunks(inputs).map_err(boxed)
    }
}

pub use crate::pretrained::{VLM_SUBDIR, save_policy_dir};

/// Loads a policy folder of either kind as a tabletop [`Policy`] (see
/// [`crate::vla::load_policy_dir`]), with its processors and steps when saved.
pub fn load_policy_dir(dir: &std::path::Path, device: Device) -> Result<TabletopVla> {
    let p = crate::vla::load_policy_dir(dir, device)?;
    let t = TabletopVla::new(p.policy, p.tokenizer)?.with_steps(p.steps);
    Ok(match p.processors {
        Some(pr) => t.with_processors(pr),
        None => t,
    })
}
