//! Inference on raw observations, every size from the policy's config: what `covla serve`
//! answers a remote simulator or robot with, and what the tabletop benchmark drives.
//!
//! Per query: each of the policy's cameras as u8 HWC -> float [0, 1] CHW (LeRobot's env
//! preprocessing), the state (`observation.state`, the config's width), the instruction ->
//! newline rule (SmolVLA) + tokenizer; then the normaliser, the policy's own steps (X-VLA:
//! ImageNet normalisation, domain id), `predict_action_chunk` with per-slot seeded noise, the
//! unnormaliser, and the first `n_action_steps` actions of the real action width. SmolVLA and
//! X-VLA run through the same code ([`VlaPolicy`]).

use crate::nn::{Kind, Tensor};
use crate::processor::{ModelSteps, Normalizer, PolicyProcessors};
use crate::smolvla::Batch;
use crate::smolvla::policy::{OBS_STATE, OBS_TOKEN_MASK, OBS_TOKENS};
use crate::tokenizer::LanguageTokenizer;
use crate::vla::VlaPolicy;
use crate::{PolicyError, Result};
use covla_tabletop::rng::SplitMix64;

/// A camera image of a [`RawQuery`]: u8 RGB, row-major HWC.
#[derive(Clone, Copy, Debug)]
pub struct RawImage<'a> {
    /// Policy input key, e.g. `observation.images.top`.
    pub key: &'a str,
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// `height * width * 3` bytes.
    pub data: &'a [u8],
}

/// One observation: what a remote simulator or robot sends.
#[derive(Clone, Copy, Debug)]
pub struct RawQuery<'a> {
    /// The episode slot whose noise is drawn (see [`PolicyRunner::reset_slot`]).
    pub slot: usize,
    /// Camera images; the policy's cameras are looked up by key, others are ignored.
    pub images: &'a [RawImage<'a>],
    /// Raw state, the policy's `observation.state` width.
    pub state: &'a [f32],
    /// Task instruction.
    pub instruction: &'a str,
}

/// A policy with its tokenizer, processors and one noise stream per episode slot.
#[derive(Debug)]
pub struct PolicyRunner {
    /// The model.
    pub policy: VlaPolicy,
    /// The language tokenizer.
    pub tokenizer: LanguageTokenizer,
    /// Input normaliser (state); `None` leaves inputs as they are.
    pub normalizer: Option<Normalizer>,
    /// Output unnormaliser (actions); `None` leaves actions as predicted.
    pub unnormalizer: Option<Normalizer>,
    /// The pipeline's own steps (X-VLA's ImageNet normalisation and domain id).
    pub steps: ModelSteps,
    noise: Vec<SplitMix64>,
    state_dim: usize,
    action_dim: usize,
}

impl PolicyRunner {
    /// Wraps `policy`; its config gives the state and action widths. X-VLA starts with
    /// domain 0 (see [`Self::with_steps`]).
    pub fn new(policy: impl Into<VlaPolicy>, tokenizer: LanguageTokenizer) -> Result<Self> {
        let policy = policy.into();
        let steps = policy.arch().steps(0);
        let state_dim = match policy.input_features().get(OBS_STATE) {
            Some(f) => match f.shape.as_slice() {
                [d] => *d,
                s => {
                    return Err(PolicyError::Config(format!(
                        "`{OBS_STATE}` has shape {s:?}, not one width"
                    )));
                }
            },
            None => 0,
        };
        let action_dim = policy.action_dim()?;
        if policy.n_action_steps() == 0 {
            return Err(PolicyError::Config("n_action_steps is 0".into()));
        }
        if policy.image_features().is_empty() {
            return Err(PolicyError::Config("the policy has no camera".into()));
        }
        Ok(Self {
            policy,
            tokenizer,
            normalizer: None,
            unnormalizer: None,
            steps,
            noise: Vec::new(),
            state_dim,
            action_dim,
        })
    }

    /// Uses a policy folder's saved normaliser and unnormaliser.
    pub fn with_processors(mut self, p: PolicyProcessors) -> Self {
        self.normalizer = Some(p.normalizer);
        self.unnormalizer = Some(p.unnormalizer);
        self
    }

    /// Uses a policy folder's own pipeline steps (X-VLA: its saved domain id).
    pub fn with_steps(mut self, steps: ModelSteps) -> Self {
        self.steps = steps;
        self
    }

    /// `observation.state` width (0 without a state feature).
    pub fn state_dim(&self) -> usize {
        self.state_dim
    }

    /// Real action width.
    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// The model batch: every camera of the policy that the queries carry, HWC u8 -> CHW f32
    /// / 255 (cameras no query carries are left out: the model pads them as `empty_cameras`
    /// says), state (B, state_dim), tokens (B, T) int64 and mask (B, T) bool, normalised when a
    /// normaliser is set; on the policy's device.
    pub fn batch_raw(&self, queries: &[RawQuery<'_>]) -> Result<Batch> {
        let dev = self.policy.store().device().tch();
        let mut batch = Batch::new();
        for key in self.policy.image_features() {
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
        if self.state_dim > 0 {
            let mut state = Vec::with_capacity(queries.len() * self.state_dim);
            for q in queries {
                if q.state.len() != self.state_dim {
                    return Err(PolicyError::Input(format!(
                        "slot {}: state has {} values, expected {}",
                        q.slot,
                        q.state.len(),
                        self.state_dim
                    )));
                }
                if let Some(i) = q.state.iter().position(|v| !v.is_finite()) {
                    return Err(PolicyError::Input(format!(
                        "slot {}: state value {i} is {}",
                        q.slot, q.state[i]
                    )));
                }
                state.extend_from_slice(q.state);
            }
            let state = Tensor::f_from_slice(&state)?
                .f_reshape([queries.len() as i64, self.state_dim as i64])?;
            batch.insert(OBS_STATE.into(), state.f_to_device(dev)?);
        }
        let tasks: Vec<&str> = queries.iter().map(|q| q.instruction).collect();
        let (ids, mask) = self.tokenizer.tokenize(&tasks)?;
        batch.insert(OBS_TOKENS.into(), ids.f_to_device(dev)?);
        batch.insert(OBS_TOKEN_MASK.into(), mask.f_to_device(dev)?);
        if let Some(n) = &self.normalizer {
            n.normalize(&mut batch)?;
        }
        self.steps.apply(&mut batch)?;
        Ok(batch)
    }

    /// Noise ([`VlaPolicy::noise_shape`]) ~ N(0, 1) from each slot's episode generator, so a
    /// slot's rollout depends on its episode seed only.
    fn noise(&mut self, queries: &[RawQuery<'_>]) -> Result<Tensor> {
        let shape = self.policy.noise_shape(queries.len() as i64);
        let per = (shape[1] * shape[2]) as usize;
        let mut v = Vec::with_capacity(per * queries.len());
        for q in queries {
            let rng = self
                .noise
                .get_mut(q.slot)
                .ok_or_else(|| PolicyError::Input(format!("slot {} was never reset", q.slot)))?;
            v.extend((0..per).map(|_| rng.normal()));
        }
        let t = Tensor::f_from_slice(&v)?.f_reshape(shape)?;
        Ok(t.f_to_device(self.policy.store().device().tch())?)
    }

    /// Starts a new episode on `slot`: its sampling noise restarts from `episode_seed`.
    pub fn reset_slot(&mut self, slot: usize, episode_seed: u64) {
        if self.noise.len() <= slot {
            self.noise.resize(slot + 1, SplitMix64::new(0));
        }
        self.noise[slot] = SplitMix64::new(episode_seed);
    }

    /// Per query, the first `n_action_steps` actions of its predicted chunk, each of
    /// [`Self::action_dim`] unnormalised values.
    pub fn infer_batch(&mut self, queries: &[RawQuery<'_>]) -> Result<Vec<Vec<Vec<f32>>>> {
        if queries.is_empty() {
            return Ok(Vec::new());
        }
        let batch = self.batch_raw(queries)?;
        let noise = self.noise(queries)?;
        let chunk = self.policy.predict_action_chunk(&batch, Some(&noise))?;
        let chunk = match &self.unnormalizer {
            Some(u) => u.unnormalize_action(&chunk)?,
            None => chunk,
        };
        let steps = (self.policy.n_action_steps() as i64).min(chunk.size()[1]);
        let chunk = chunk
            .f_narrow(1, 0, steps)?
            .f_to_kind(Kind::Float)?
            .f_to_device(tch::Device::Cpu)?
            .f_contiguous()?;
        let flat: Vec<f32> = Vec::<f32>::try_from(chunk.f_flatten(0, -1)?)?;
        let per = steps as usize * self.action_dim;
        Ok(flat
            .chunks(per)
            .map(|c| c.chunks(self.action_dim).map(<[f32]>::to_vec).collect())
            .collect())
    }

    /// [`Self::infer_batch`] for one query.
    pub fn infer_raw(&mut self, query: &RawQuery<'_>) -> Result<Vec<Vec<f32>>> {
        let mut out = self.infer_batch(std::slice::from_ref(query))?;
        out.pop().ok_or_else(|| PolicyError::Input("no chunk".into()))
    }
}
