//! SmolVLA on covla's tabletop benchmark: a [`covla_tabletop::Policy`] driving a
//! [`SmolVlaPolicy`], the tiny from-scratch config the benchmark trains, and its word-level
//! tokenizer over the benchmark's instructions.
//!
//! Per query: top and wrist u8 HWC images -> float [0, 1] CHW (`observation.images.top`,
//! `observation.images.wrist`), state (`observation.state`, [`covla_tabletop::STATE_DIM`]
//! values), instruction -> newline rule + tokenizer; then the normaliser, `predict_action_chunk`
//! with per-episode seeded noise, the unnormaliser, and the first `n_action_steps` actions.

use covla_tabletop::rng::SplitMix64;
use covla_tabletop::{ACTION_DIM, Action, Policy, PolicyInput, STATE_DIM, Suite, TaskInfo};

use crate::nn::{Device, Kind, Tensor};
use crate::processor::{Normalizer, PolicyProcessors};
use crate::smolvla::config::{Feature, Ordered, TextConfig, VisionConfig};
use crate::smolvla::policy::{OBS_STATE, OBS_TOKEN_MASK, OBS_TOKENS};
use crate::smolvla::{Batch, SmolVlaConfig, SmolVlaPolicy, VlmConfig};
use crate::tokenizer::{LanguageTokenizer, PadTo, word_level_json};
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
    let s = |k: &str, v: &str| (k.to_owned(), v.to_owned());
    let config = SmolVlaConfig {
        input_features: Ordered(vec![
            (TOP_IMAGE.into(), feature("VISUAL", &[3, resolution, resolution])),
            (WRIST_IMAGE.into(), feature("VISUAL", &[3, resolution, resolution])),
            (OBS_STATE.into(), feature("STATE", &[STATE_DIM])),
        ]),
        output_features: Ordered(vec![("action".into(), feature("ACTION", &[ACTION_DIM]))]),
        normalization_mapping: Ordered(vec![
            s("VISUAL", "IDENTITY"),
            s("STATE", "MEAN_STD"),
            s("ACTION", "MEAN_STD"),
        ]),
        chunk_size: 10,
        n_action_steps: 5,
        max_state_dim: 32,
        max_action_dim: 32,
        resize_imgs_with_padding: Some((64, 64)),
        empty_cameras: 0,
        adapt_to_pi_aloha: false,
        use_delta_joint_actions_aloha: false,
        tokenizer_max_length: TABLETOP_TOKENIZER_MAX_LENGTH,
        num_steps: 10,
        use_cache: true,
        freeze_vision_encoder: false,
        train_expert_only: false,
        train_state_proj: true,
        optimizer_lr: 1e-4,
        optimizer_betas: (0.9, 0.95),
        optimizer_eps: 1e-8,
        optimizer_weight_decay: 1e-10,
        optimizer_grad_clip_norm: 10.0,
        scheduler_warmup_steps: 1000,
        scheduler_decay_steps: 30000,
        scheduler_decay_lr: 2.5e-6,
        vlm_model_name: "covla/tabletop-tiny-vlm".into(),
        load_vlm_weights: false,
        add_image_special_tokens: false,
        attention_mode: "cross_attn".into(),
        prefix_length: -1,
        pad_language_to: Some("longest".into()),
        num_expert_layers: -1,
        num_vlm_layers: 4,
        self_attn_every_n_layers: 2,
        expert_width_multiplier: 0.75,
        min_period: 4e-3,
        max_period: 4.0,
        use_peft: false,
        pretrained_path: None,
    };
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

/// SmolVLA as a tabletop [`Policy`]: one `predict_action_chunk` per `act_batch` call.
#[derive(Debug)]
pub struct TabletopSmolVla {
    /// The model.
    pub policy: SmolVlaPolicy,
    /// The language tokenizer.
    pub tokenizer: LanguageTokenizer,
    /// Input normaliser (state); `None` leaves inputs as they are.
    pub normalizer: Option<Normalizer>,
    /// Output unnormaliser (actions); `None` leaves actions as predicted.
    pub unnormalizer: Option<Normalizer>,
    noise: Vec<SplitMix64>,
}

impl TabletopSmolVla {
    /// Wraps a policy whose features are the tabletop's (two cameras under [`TOP_IMAGE`] and
    /// [`WRIST_IMAGE`], a [`STATE_DIM`] state, an [`ACTION_DIM`] action).
    pub fn new(policy: SmolVlaPolicy, tokenizer: LanguageTokenizer) -> Result<Self> {
        let c = &policy.config;
        let cams = c.image_features();
        if !cams.iter().any(|k| k == TOP_IMAGE || k == WRIST_IMAGE) {
            return Err(PolicyError::Config(format!(
                "the policy's cameras {cams:?} include neither {TOP_IMAGE} nor {WRIST_IMAGE}"
            )));
        }
        let state = c.input_features.get(OBS_STATE).and_then(|f| f.shape.first().copied());
        if state.is_some_and(|d| d != STATE_DIM) {
            return Err(PolicyError::Config(format!(
                "the policy's state has {state:?} values, the tabletop {STATE_DIM}"
            )));
        }
        if c.action_dim()? != ACTION_DIM {
            return Err(PolicyError::Config(format!(
                "the policy's action has {} values, the tabletop {ACTION_DIM}",
                c.action_dim()?
            )));
        }
        if c.n_action_steps == 0 {
            return Err(PolicyError::Config("n_action_steps is 0".into()));
        }
        Ok(Self { policy, tokenizer, normalizer: None, unnormalizer: None, noise: Vec::new() })
    }

    /// Uses a policy folder's saved normaliser and unnormaliser.
    pub fn with_processors(mut self, p: PolicyProcessors) -> Self {
        self.normalizer = Some(p.normalizer);
        self.unnormalizer = Some(p.unnormalizer);
        self
    }

    /// The model batch for some queries: images (B, 3, H, W) f32 in [0, 1], state (B, 4),
    /// tokens (B, T) int64 and mask (B, T) bool, normalised when a normaliser is set; on the
    /// policy's device.
    pub fn batch(&self, inputs: &[PolicyInput<'_>]) -> Result<Batch> {
        let images = tabletop_images(inputs);
        self.batch_raw(&raw_queries(inputs, &images))
    }

    /// [`Self::batch`] for queries that come without a tabletop scene (a remote simulator):
    /// every camera of the policy that the queries carry, HWC u8 -> CHW f32 / 255; cameras no
    /// query carries are left out (the model pads them as `empty_cameras` says).
    pub fn batch_raw(&self, queries: &[RawQuery<'_>]) -> Result<Batch> {
        let dev = self.policy.store.device().tch();
        let mut batch = Batch::new();
        for key in self.policy.config.image_features() {
            let found: Vec<Option<&RawImage<'_>>> =
                queries.iter().map(|q| q.images.iter().find(|i| i.key == key)).collect();
            if found.iter().all(Option::is_none) {
                continue;
            }
            let mut planes = Vec::with_capacity(queries.len());
            for (q, img) in queries.iter().zip(found) {
                let img = img.ok_or_else(|| {
                    PolicyError::Input(format!("slot {}: image {key} is missing", q.slot))
                })?;
                if img.height.checked_mul(img.width).and_then(|n| n.checked_mul(3))
                    != Some(img.data.len())
                {
                    return Err(PolicyError::Input(format!(
                        "slot {}: image {key} has {} bytes, {}x{}x3 needs {}",
                        q.slot,
                        img.data.len(),
                        img.height,
                        img.width,
                        img.height.saturating_mul(img.width).saturating_mul(3)
                    )));
                }
                let (h, w) = (img.height as i64, img.width as i64);
                planes.push(Tensor::f_from_slice(img.data)?.f_reshape([h, w, 3])?);
            }
            // LeRobot's env preprocessing: HWC u8 -> CHW float32 / 255.
            let t = Tensor::f_stack(&planes, 0)?
                .f_permute([0, 3, 1, 2])?
                .f_contiguous()?
                .f_to_kind(Kind::Float)?
                .f_div_scalar(255.0)?;
            batch.insert(key, t.f_to_device(dev)?);
        }
        let mut state = Vec::with_capacity(queries.len() * STATE_DIM);
        for q in queries {
            if q.state.len() != STATE_DIM {
                return Err(PolicyError::Input(format!(
                    "slot {}: state has {} values, expected {STATE_DIM}",
                    q.slot,
                    q.state.len()
                )));
            }
            state.extend_from_slice(q.state);
        }
        let state =
            Tensor::f_from_slice(&state)?.f_reshape([queries.len() as i64, STATE_DIM as i64])?;
        batch.insert(OBS_STATE.into(), state.f_to_device(dev)?);
        let tasks: Vec<&str> = queries.iter().map(|q| q.instruction).collect();
        let (ids, mask) = self.tokenizer.tokenize(&tasks)?;
        batch.insert(OBS_TOKENS.into(), ids.f_to_device(dev)?);
        batch.insert(OBS_TOKEN_MASK.into(), mask.f_to_device(dev)?);
        if let Some(n) = &self.normalizer {
            n.normalize(&mut batch)?;
        }
        Ok(batch)
    }

    /// Noise (B, chunk, max_action_dim) ~ N(0, 1) from each slot's episode generator, so a
    /// slot's rollout depends on its episode seed only.
    fn noise(&mut self, queries: &[RawQuery<'_>]) -> Result<Tensor> {
        let c = &self.policy.config;
        let per = (c.chunk_size * c.max_action_dim) as usize;
        let mut v = Vec::with_capacity(per * queries.len());
        for q in queries {
            let rng = self
                .noise
                .get_mut(q.slot)
                .ok_or_else(|| PolicyError::Input(format!("slot {} was never reset", q.slot)))?;
            v.extend((0..per).map(|_| rng.normal()));
        }
        let t = Tensor::f_from_slice(&v)?.f_reshape([
            queries.len() as i64,
            c.chunk_size,
            c.max_action_dim,
        ])?;
        Ok(t.f_to_device(self.policy.store.device().tch())?)
    }

    /// Starts a new episode on `slot`: its sampling noise restarts from `episode_seed`.
    pub fn reset_slot(&mut self, slot: usize, episode_seed: u64) {
        if self.noise.len() <= slot {
            self.noise.resize(slot + 1, SplitMix64::new(0));
        }
        self.noise[slot] = SplitMix64::new(episode_seed);
    }

    /// The unnormalised actions, row-major (B, steps, [`ACTION_DIM`]), and `steps` (the first
    /// `n_action_steps` of each predicted chunk).
    fn chunks_raw(&mut self, queries: &[RawQuery<'_>]) -> Result<(Vec<f32>, usize)> {
        let batch = self.batch_raw(queries)?;
        let noise = self.noise(queries)?;
        let chunk = self.policy.predict_action_chunk(&batch, Some(&noise))?;
        let chunk = match &self.unnormalizer {
            Some(u) => u.unnormalize_action(&chunk)?,
            None => chunk,
        };
        let steps = (self.policy.config.n_action_steps as i64).min(chunk.size()[1]);
        let chunk = chunk
            .f_narrow(1, 0, steps)?
            .f_to_kind(Kind::Float)?
            .f_to_device(tch::Device::Cpu)?
            .f_contiguous()?;
        let flat: Vec<f32> = Vec::<f32>::try_from(chunk.f_flatten(0, -1)?)?;
        Ok((flat, steps as usize))
    }

    /// One action chunk (first `n_action_steps` of the predicted chunk) per input.
    pub fn act_chunks(&mut self, inputs: &[PolicyInput<'_>]) -> Result<Vec<Vec<Action>>> {
        if inputs.is_empty() {
            return Ok(Vec::new());
        }
        let images = tabletop_images(inputs);
        let (flat, steps) = self.chunks_raw(&raw_queries(inputs, &images))?;
        let per = steps * ACTION_DIM;
        Ok(flat
            .chunks(per)
            .map(|c| c.chunks(ACTION_DIM).map(|a| Action::new(a[0], a[1], a[2])).collect())
            .collect())
    }

    /// One action chunk for a query without a tabletop scene (`covla serve`): `steps` actions
    /// of [`ACTION_DIM`] unnormalised values, drawn with `query.slot`'s noise (see
    /// [`Self::reset_slot`]). Same preprocessing and numbers as [`Self::act_chunks`].
    pub fn infer_raw(&mut self, query: &RawQuery<'_>) -> Result<Vec<Vec<f32>>> {
        let (flat, _) = self.chunks_raw(std::slice::from_ref(query))?;
        Ok(flat.chunks(ACTION_DIM).map(<[f32]>::to_vec).collect())
    }
}

/// A camera image of a [`RawQuery`]: u8 RGB, row-major HWC.
#[derive(Clone, Copy, Debug)]
pub struct RawImage<'a> {
    /// Policy input key, e.g. [`TOP_IMAGE`].
    pub key: &'a str,
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// `height * width * 3` bytes.
    pub data: &'a [u8],
}

/// One observation without a tabletop scene: what a remote simulator or robot sends.
#[derive(Clone, Copy, Debug)]
pub struct RawQuery<'a> {
    /// The episode slot whose noise is drawn (see [`TabletopSmolVla::reset_slot`]).
    pub slot: usize,
    /// Camera images; the policy's cameras are looked up by key, others are ignored.
    pub images: &'a [RawImage<'a>],
    /// Raw state, [`STATE_DIM`] values.
    pub state: &'a [f32],
    /// Task instruction.
    pub instruction: &'a str,
}

/// The two tabletop cameras of each input, as raw images.
fn tabletop_images<'a>(inputs: &[PolicyInput<'a>]) -> Vec<[RawImage<'a>; 2]> {
    let raw = |key, img: &'a covla_tabletop::render::Image| RawImage {
        key,
        height: img.height(),
        width: img.width(),
        data: img.data(),
    };
    inputs
        .iter()
        .map(|i| [raw(TOP_IMAGE, &i.observation.top), raw(WRIST_IMAGE, &i.observation.wrist)])
        .collect()
}

/// Tabletop inputs as raw queries over `images` (from [`tabletop_images`]).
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

impl Policy for TabletopSmolVla {
    fn name(&self) -> String {
        "smolvla".into()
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

/// Sub-folder of a saved tabletop policy holding the VLM's `config.json` and `tokenizer.json`
/// (the tiny VLM exists nowhere on the hub, so the folder carries it).
pub const VLM_SUBDIR: &str = "vlm";

/// Writes a complete policy folder: LeRobot's `config.json`, `model.safetensors`,
/// `policy_preprocessor.json` / `policy_postprocessor.json` with their stats, and
/// [`VLM_SUBDIR`]`/{config.json, tokenizer.json}`. Everything is written into a temporary
/// sibling folder that replaces `dir` only when complete.
pub fn save_policy_dir(
    dir: &std::path::Path,
    policy: &SmolVlaPolicy,
    tokenizer_json: &str,
    processors: &PolicyProcessors,
) -> Result<()> {
    let parent =
        dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(std::path::Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| PolicyError::io(parent, e))?;
    let name = dir.file_name().map(|f| f.to_string_lossy().to_string()).unwrap_or_default();
    let tmp = parent.join(format!(".{name}.partial-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| PolicyError::io(&tmp, e))?;
    }
    policy.save(&tmp)?;
    processors.save(&tmp)?;
    let vlm = tmp.join(VLM_SUBDIR);
    std::fs::create_dir_all(&vlm).map_err(|e| PolicyError::io(&vlm, e))?;
    let cfg = serde_json::to_string_pretty(&policy.vlm_config)
        .map_err(|e| PolicyError::Config(e.to_string()))?;
    std::fs::write(vlm.join("config.json"), cfg).map_err(|e| PolicyError::io(&vlm, e))?;
    std::fs::write(vlm.join("tokenizer.json"), tokenizer_json)
        .map_err(|e| PolicyError::io(&vlm, e))?;
    if dir.exists() {
        let old = parent.join(format!(".{name}.old-{}", std::process::id()));
        std::fs::rename(dir, &old).map_err(|e| PolicyError::io(dir, e))?;
        std::fs::rename(&tmp, dir).map_err(|e| PolicyError::io(dir, e))?;
        std::fs::remove_dir_all(&old).map_err(|e| PolicyError::io(&old, e))?;
    } else {
        std::fs::rename(&tmp, dir).map_err(|e| PolicyError::io(dir, e))?;
    }
    Ok(())
}

/// Loads a policy folder as a tabletop [`Policy`]: the VLM config and tokenizer from
/// [`VLM_SUBDIR`] when present (covla's own folders), otherwise through `vlm_model_name` and the
/// hub cache as [`crate::pretrained::load_pretrained`] does; processors when saved.
pub fn load_policy_dir(dir: &std::path::Path, device: Device) -> Result<TabletopSmolVla> {
    let p = load_policy_parts(dir, device)?;
    let t = TabletopSmolVla::new(p.policy, p.tokenizer)?;
    Ok(match p.processors {
        Some(pr) => t.with_processors(pr),
        None => t,
    })
}

/// Loads any policy folder (covla's, with [`VLM_SUBDIR`], or LeRobot's through the hub cache)
/// into its parts, whatever its features.
pub fn load_policy_parts(
    dir: &std::path::Path,
    device: Device,
) -> Result<crate::pretrained::Pretrained> {
    let vlm = dir.join(VLM_SUBDIR);
    if !vlm.join("config.json").is_file() {
        let cache = crate::hub::HubCache::from_env()?;
        return crate::pretrained::load_pretrained(&dir.display().to_string(), &cache, device);
    }
    let vlm_config = VlmConfig::from_file(&vlm.join("config.json"))?;
    let policy = SmolVlaPolicy::load(dir, vlm_config, device)?;
    let processors = PolicyProcessors::load(dir)?;
    let (max_length, padding) = match &processors.tokenizer {
        Some(s) => (s.max_length, s.padding),
        None => (policy.config.tokenizer_max_length, PadTo::Longest),
    };
    let tokenizer = LanguageTokenizer::from_file(&vlm.join("tokenizer.json"), max_length, padding)?;
    Ok(crate::pretrained::Pretrained {
        policy,
        tokenizer,
        processors: Some(processors),
        dir: dir.to_path_buf(),
    })
}
