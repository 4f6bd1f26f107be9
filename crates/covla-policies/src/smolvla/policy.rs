//! `SmolVLAPolicy`: batch preparation, the padding-aware loss, action-chunk queueing, and the
//! LeRobot policy folder (`config.json` + `model.safetensors`).

use std::collections::BTreeMap;
use std::path::Path;

use covla_params::ParamSet;

use super::config::{SmolVlaConfig, VlmConfig};
use super::model::{Observation, TrainOutputs, VlaFlowMatching};
use super::ops::resize_with_pad;
use crate::nn::{Device, Kind, ParamStore, Tensor};
use crate::{PolicyError, Result};

/// A batch of named tensors with LeRobot's keys (`observation.images.<cam>`,
/// `observation.state`, `observation.language.tokens`, `observation.language.attention_mask`,
/// `action`, `action_is_pad`, optional `<cam>_padding_mask`).
pub type Batch = BTreeMap<String, Tensor>;

/// Key of the state.
pub const OBS_STATE: &str = "observation.state";
/// Key of the token ids.
pub const OBS_TOKENS: &str = "observation.language.tokens";
/// Key of the token mask.
pub const OBS_TOKEN_MASK: &str = "observation.language.attention_mask";
/// Key of the action chunk.
pub const ACTION: &str = "action";
/// Key of the action padding flags.
pub const ACTION_IS_PAD: &str = "action_is_pad";

/// Which variables train (LeRobot's switches, plus adapter-only modes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrainMode {
    /// As the config says: `train_expert_only`, `freeze_vision_encoder`, `train_state_proj`.
    Config,
    /// The expert and the five projections (LeRobot's default).
    ExpertOnly,
    /// Everything LeRobot trains with `train_expert_only=False`.
    FullModel,
    /// Only LoRA factors and SoRA gates.
    AdapterOnly,
}

/// The training loss and what it was computed from.
#[derive(Debug)]
pub struct LossOutput {
    /// Scalar loss: sum over valid (step, real action dim) / max(1, count).
    pub loss: Tensor,
    /// Per-sample loss, (B,).
    pub per_sample: Tensor,
    /// Every intermediate of the forward pass.
    pub outputs: TrainOutputs,
}

/// SmolVLA with its configuration, variables and action queue.
#[derive(Debug)]
pub struct SmolVlaPolicy {
    /// The policy config.
    pub config: SmolVlaConfig,
    /// The VLM config it was built from.
    pub vlm_config: VlmConfig,
    /// Every variable, named by its checkpoint key.
    pub store: ParamStore,
    /// The network.
    pub model: VlaFlowMatching,
    config_json: Option<String>,
    queue: crate::queue::ActionQueue,
}

impl SmolVlaPolicy {
    /// A randomly initialised policy on `device` (f32).
    pub fn new(config: SmolVlaConfig, vlm_config: VlmConfig, device: Device) -> Result<Self> {
        // The initial values come from libtorch's global generator.
        let _g = crate::nn::global_generator_lock();
        let mut store = ParamStore::new(device, Kind::Float);
        let model = VlaFlowMatching::new(&mut store, &config, &vlm_config)?;
        let mut p =
            Self { config, vlm_config, store, model, config_json: None, queue: Default::default() };
        p.set_train_mode(TrainMode::Config);
        Ok(p)
    }

    /// Loads a LeRobot policy folder (`config.json`, `model.safetensors`, f32 or bf16; each
    /// tensor keeps its stored dtype). Any unknown, missing or misshapen key is an error.
    pub fn load(dir: &Path, vlm_config: VlmConfig, device: Device) -> Result<Self> {
        let cfg_path = dir.join("config.json");
        let text = std::fs::read_to_string(&cfg_path).map_err(|e| PolicyError::io(&cfg_path, e))?;
        let config = SmolVlaConfig::from_json(&text, &cfg_path.display().to_string())?;
        let mut p = Self::new(config, vlm_config, device)?;
        p.config_json = Some(text);
        p.load_weights(&dir.join("model.safetensors"))?;
        Ok(p)
    }

    /// Loads `model.safetensors` into the variables (strict).
    pub fn load_weights(&mut self, path: &Path) -> Result<()> {
        let tensors = read_safetensors(path)?;
        self.store.load_tensors(&tensors, &path.display().to_string(), true)
    }

    /// Writes a LeRobot policy folder: `config.json` (the original text when loaded from one)
    /// and `model.safetensors` with every base variable (adapters excluded).
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| PolicyError::io(dir, e))?;
        let cfg_path = dir.join("config.json");
        // The text read is written back (fields covla does not model survive) while the config
        // is unchanged; LeRobot's `from_pretrained` dispatches on `type`, so a file without one
        // (an older covla's) is written in full from the config.
        let typed = self.config_json.as_ref().filter(|t| {
            serde_json::from_str::<serde_json::Value>(t)
                .is_ok_and(|v| v.get("type").and_then(|t| t.as_str()) == Some("smolvla"))
                && SmolVlaConfig::from_json(t, "").is_ok_and(|c| c == self.config)
        });
        let text = match typed {
            Some(t) => t.clone(),
            None => self.config.to_json()?,
        };
        std::fs::write(&cfg_path, text).map_err(|e| PolicyError::io(&cfg_path, e))?;
        self.save_weights(dir)
    }

    /// Writes `model.safetensors` into `dir`: every base variable (adapters excluded).
    pub fn save_weights(&self, dir: &Path) -> Result<()> {
        let set = self.state_dict()?;
        crate::st_torch::save(&set, &Default::default(), &dir.join("model.safetensors"))
    }

    /// Every base variable (no adapters) in the order PyTorch's safetensors writes them:
    /// by dtype (widest first), then by name.
    pub fn state_dict(&self) -> Result<ParamSet> {
        lerobot_state_dict(&self.store)
    }

    /// Sets which variables train.
    pub fn set_train_mode(&mut self, mode: TrainMode) {
        let c = &self.config;
        let (expert_only, freeze_vision, state_proj) = match mode {
            TrainMode::Config => (c.train_expert_only, c.freeze_vision_encoder, c.train_state_proj),
            TrainMode::ExpertOnly => (true, true, true),
            TrainMode::FullModel => (false, c.freeze_vision_encoder, c.train_state_proj),
            TrainMode::AdapterOnly => {
                self.store.set_trainable_where(|n, _| is_adapter_key(n));
                return;
            }
        };
        let num_vlm = self.model.vlm_with_expert.text_model.layers.len() as i64;
        let num_expert = self.model.vlm_with_expert.lm_expert.layers.len() as i64;
        let mut frozen_text: Vec<String> = vec![format!("text_model.layers.{}.", num_vlm - 1)];
        if num_vlm != num_expert && num_expert > 0 && num_vlm % num_expert == 0 {
            frozen_text.push(format!("text_model.layers.{}.", num_vlm - 2));
        }
        self.store.set_trainable_where(|n, _| {
            if is_adapter_key(n) {
                return false;
            }
            if n.starts_with("model.state_proj.") {
                return state_proj;
            }
            if !n.starts_with("model.vlm_with_expert.vlm.") {
                return !n.contains("lm_head");
            }
            if expert_only {
                return false;
            }
            if freeze_vision && n.contains(".vision_model.") {
                return false;
            }
            !(n.contains("lm_head")
                || n.contains("text_model.norm.weight")
                || frozen_text.iter().any(|f| n.contains(f.as_str())))
        });
    }

    /// Clears the action queue (call at episode start).
    pub fn reset(&mut self) {
        self.queue.clear();
    }

    /// `prepare_images`: each configured camera present in the batch resized with padding and
    /// mapped to [-1, 1], then up to `empty_cameras` dummy (−1, masked) images.
    pub fn prepare_images(&self, batch: &Batch) -> Result<(Vec<Tensor>, Vec<Tensor>)> {
        let keys = self.config.image_features();
        let present: Vec<&String> = keys.iter().filter(|k| batch.contains_key(*k)).collect();
        let missing = keys.len() - present.len();
        if present.is_empty() {
            return Err(PolicyError::Input(format!(
                "no image feature in the batch (expected one of {keys:?})"
            )));
        }
        let mut images = Vec::new();
        let mut masks = Vec::new();
        for key in present {
            let img = &batch[key];
            let img = if img.dim() == 5 {
                img.f_select(1, img.size()[1] - 1)?
            } else {
                img.shallow_clone()
            };
            let img = match self.config.resize_imgs_with_padding {
                Some((w, h)) => resize_with_pad(&img, h, w, 0.0)?,
                None => img,
            };
            let img = img.f_mul_scalar(2.0)?.f_sub_scalar(1.0)?;
            let b = img.size()[0];
            let mask = match batch.get(&format!("{key}_padding_mask")) {
                Some(m) => m.f_to_kind(Kind::Bool)?,
                None => Tensor::f_ones([b], (Kind::Bool, img.device()))?,
            };
            images.push(img);
            masks.push(mask);
        }
        for _ in 0..missing.min(self.config.empty_cameras) {
            let (Some(img), Some(mask)) = (images.last(), masks.last()) else { break };
            let dummy = img.f_ones_like()?.f_mul_scalar(-1.0)?;
            let m = mask.f_zeros_like()?;
            images.push(dummy);
            masks.push(m);
        }
        Ok((images, masks))
    }

    fn get<'a>(&self, batch: &'a Batch, key: &str) -> Result<&'a Tensor> {
        batch.get(key).ok_or_else(|| PolicyError::Input(format!("the batch has no `{key}`")))
    }

    /// `prepare_state`: the last step's state zero-padded to max_state_dim, (B, max_state_dim).
    pub fn prepare_state(&self, batch: &Batch) -> Result<Tensor> {
        let s = self.get(batch, OBS_STATE)?;
        let s = if s.dim() > 2 { s.f_select(1, s.size()[1] - 1)? } else { s.shallow_clone() };
        pad_last(&s, self.config.max_state_dim)
    }

    /// `prepare_action`: actions zero-padded to max_action_dim, (B, chunk, max_action_dim).
    pub fn prepare_action(&self, batch: &Batch) -> Result<Tensor> {
        pad_last(self.get(batch, ACTION)?, self.config.max_action_dim)
    }

    /// The model inputs of a batch.
    pub fn observation(&self, batch: &Batch) -> Result<Observation> {
        let (images, image_masks) = self.prepare_images(batch)?;
        Ok(Observation {
            images,
            image_masks,
            lang_tokens: self.get(batch, OBS_TOKENS)?.f_to_kind(Kind::Int64)?,
            lang_masks: self.get(batch, OBS_TOKEN_MASK)?.f_to_kind(Kind::Bool)?,
            state: self.prepare_state(batch)?,
        })
    }

    /// Flow-matching noise (B, chunk, max_action_dim) ~ N(0, 1) in f32.
    pub fn sample_noise(&self, b: i64) -> Result<Tensor> {
        let c = &self.config;
        Ok(Tensor::f_randn(
            [b, c.chunk_size, c.max_action_dim],
            (Kind::Float, self.store.device().tch()),
        )?)
    }

    /// Flow-matching time (B,) ~ Beta(1.5, 1)·0.999 + 0.001 (inverse CDF: Beta(1.5, 1) = U^(2/3)).
    pub fn sample_time(&self, b: i64) -> Result<Tensor> {
        let u = Tensor::f_rand([b], (Kind::Float, self.store.device().tch()))?;
        Ok(u.f_pow_tensor_scalar(1.0 / 1.5)?.f_mul_scalar(0.999)?.f_add_scalar(0.001)?)
    }

    /// `SmolVLAPolicy.forward`: the loss over valid (step, real action dim) entries, with
    /// explicit or sampled noise and time.
    pub fn forward(
        &self,
        batch: &Batch,
        noise: Option<&Tensor>,
        time: Option<&Tensor>,
    ) -> Result<LossOutput> {
        let obs = self.observation(batch)?;
        let actions = self.prepare_action(batch)?;
        let b = actions.size()[0];
        let noise = match noise {
            Some(n) => n.shallow_clone(),
            None => self.sample_noise(b)?,
        };
        let time = match time {
            Some(t) => t.shallow_clone(),
            None => self.sample_time(b)?,
        };
        let frozen_vlm = !self
            .store
            .iter()
            .any(|(n, p)| p.trainable && n.starts_with("model.vlm_with_expert.vlm."));
        let outputs = self.model.forward_train(&obs, &actions, &noise, &time, frozen_vlm)?;
        let action_dim = self.config.action_dim()? as i64;
        let mut losses = outputs.losses.f_narrow(2, 0, action_dim)?;
        let (loss, per_sample) = match batch.get(ACTION_IS_PAD) {
            Some(pad) => {
                let valid = pad.f_to_kind(Kind::Bool)?.f_logical_not()?;
                losses = losses.f_mul(&valid.f_unsqueeze(-1)?)?;
                let n = valid.f_sum(Kind::Int64)?.f_mul_scalar(action_dim)?.f_clamp_min(1)?;
                let loss = losses.f_sum(None::<Kind>)?.f_div(&n)?;
                let ns = valid
                    .f_sum_dim_intlist(1, false, Kind::Int64)?
                    .f_mul_scalar(action_dim)?
                    .f_clamp_min(1)?;
                let per = losses
                    .f_sum_dim_intlist([1i64, 2].as_slice(), false, None::<Kind>)?
                    .f_div(&ns)?;
                (loss, per)
            }
            None => (
                losses.f_mean(None::<Kind>)?,
                losses.f_mean_dim([1i64, 2].as_slice(), false, None::<Kind>)?,
            ),
        };
        Ok(LossOutput { loss, per_sample, outputs })
    }

    /// Euler-sampled padded actions (B, chunk, max_action_dim) from `noise` (or fresh noise).
    pub fn sample_actions(
        &self,
        batch: &Batch,
        noise: Option<&Tensor>,
        use_cache: bool,
    ) -> Result<Tensor> {
        let obs = self.observation(batch)?;
        let noise = match noise {
            Some(n) => n.shallow_clone(),
            None => self.sample_noise(obs.state.size()[0])?,
        };
        self.model.sample_actions(&obs, &noise, use_cache, |_, _| {})
    }

    /// `predict_action_chunk`: (B, chunk, action_dim), with the config's cache setting.
    pub fn predict_action_chunk(&self, batch: &Batch, noise: Option<&Tensor>) -> Result<Tensor> {
        let a = self.sample_actions(batch, noise, self.config.use_cache)?;
        Ok(a.f_narrow(2, 0, self.config.action_dim()? as i64)?)
    }

    /// `select_action`: the next action (B, action_dim), re-planning a chunk when the queue of
    /// n_action_steps actions is empty.
    pub fn select_action(&mut self, batch: &Batch, noise: Option<&Tensor>) -> Result<Tensor> {
        let n = self.config.n_action_steps;
        let mut queue = std::mem::take(&mut self.queue);
        let a = queue.next(n, || self.predict_action_chunk(batch, noise));
        self.queue = queue;
        a
    }

    /// Actions left in the queue.
    pub fn queued_actions(&self) -> usize {
        self.queue.len()
    }
}

/// True for LoRA / SoRA variable names.
pub fn is_adapter_key(name: &str) -> bool {
    name.contains(".lora_A.") || name.contains(".lora_B.") || name.ends_with(".lora_gate")
}

fn pad_last(t: &Tensor, to: i64) -> Result<Tensor> {
    let d = t.size().last().copied().unwrap_or(0);
    if d >= to { Ok(t.shallow_clone()) } else { Ok(t.f_constant_pad_nd([0, to - d])?) }
}

/// Reads every tensor of a safetensors file (any dtype) on the CPU.
pub fn read_safetensors(path: &Path) -> Result<Vec<(String, Tensor)>> {
    if !path.exists() {
        return Err(PolicyError::io(path, std::io::Error::from(std::io::ErrorKind::NotFound)));
    }
    Ok(Tensor::read_safetensors(path)?)
}

fn dtype_rank(d: covla_params::DType) -> u8 {
    // safetensors' Dtype enum order (BF16 < F32 < F64); larger first.
    match d {
        covla_params::DType::BF16 => 0,
        covla_params::DType::F32 => 1,
        covla_params::DType::F64 => 2,
    }
}

/// Every base variable of `store` (no adapters) as LeRobot's `model.safetensors` holds it: roles
/// implied by the names (so no covla metadata enters the file), in safetensors' order.
pub fn lerobot_state_dict(store: &ParamStore) -> Result<ParamSet> {
    let set = store.to_paramset(|n, _| !is_adapter_key(n))?;
    let mut plain = ParamSet::new();
    for (n, t) in set.iter() {
        let role = covla_params::Role::infer(n);
        plain.push(n, covla_params::Tensor::new(n, t.shape().to_vec(), role, t.data().clone())?)?;
    }
    Ok(sort_like_safetensors(&plain))
}

/// Reorders a set as the safetensors writer lays tensors out: dtype descending, then name.
pub fn sort_like_safetensors(set: &ParamSet) -> ParamSet {
    let mut v: Vec<(String, covla_params::Tensor)> =
        set.iter().map(|(n, t)| (n.to_string(), t.clone())).collect();
    v.sort_by(|(a, ta), (b, tb)| {
        dtype_rank(tb.dtype()).cmp(&dtype_rank(ta.dtype())).then(a.cmp(b))
    });
    let mut out = ParamSet::new();
    for (n, t) in v {
        // Names are unique in the source set, so push cannot fail.
        let _ = out.push(n, t);
    }
    out
}
