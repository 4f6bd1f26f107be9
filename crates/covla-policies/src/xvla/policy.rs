//! `XVLAPolicy`: batch preparation (views, masks, proprio, domain ids, targets), the x0
//! training loss, the re-noising sampler, the action queue, and the LeRobot policy folder
//! (`config.json` + `model.safetensors`, the old vendored Florence-2 layout remapped on load).

use std::path::Path;

use covla_params::ParamSet;
use regex::Regex;

use super::action_hub::ActionSpace;
use super::bart::{EMBED_TOKENS, SHARED};
use super::config::{FlorenceConfig, XVlaConfig};
use super::florence::{Florence, TEMPORAL_TABLE, VlmOutputs};
use super::soft_transformer::{ActionInputs, SoftPromptedTransformer};
use crate::nn::{Device, Kind, Linear, ParamStore, Tensor};
use crate::smolvla::ops::resize_with_pad;
use crate::smolvla::policy::{
    ACTION, Batch, OBS_STATE, OBS_TOKENS, is_adapter_key, read_safetensors,
};
use crate::{PolicyError, Result};

/// ImageNet mean of the X-VLA image processor step.
pub const IMAGENET_MEAN: [f64; 3] = [0.485, 0.456, 0.406];
/// ImageNet std of the X-VLA image processor step.
pub const IMAGENET_STD: [f64; 3] = [0.229, 0.224, 0.225];

/// Which variables train.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum XVlaTrainMode {
    /// As the config's switches say (LeRobot: everything by default).
    Config,
    /// Every parameter (buffers aside).
    FullModel,
    /// Only LoRA factors and SoRA gates.
    AdapterOnly,
    /// The Co-VLA paper's X-VLA setup: adapters plus the soft prompts and the domain-aware
    /// action encoder and decoder.
    AdapterAndHeads,
}

/// Names of the parameters the paper trains besides the adapters.
pub fn is_head_key(name: &str) -> bool {
    name.starts_with("model.transformer.soft_prompt_hub.")
        || name.starts_with("model.transformer.action_encoder.")
        || name.starts_with("model.transformer.action_decoder.")
}

/// The inputs `XVLAModel` takes, prepared from a batch.
#[derive(Debug)]
pub struct ModelInputs {
    /// Token ids, (B, L).
    pub input_ids: Tensor,
    /// Views, (B, V, 3, H, W).
    pub image_input: Tensor,
    /// View validity, (B, V) bool.
    pub image_mask: Tensor,
    /// Domain ids, (B,) int64.
    pub domain_id: Tensor,
    /// Padded or truncated state, (B, dim_proprio).
    pub proprio: Tensor,
}

/// The training loss and its intermediates.
#[derive(Debug)]
pub struct XVlaLoss {
    /// Sum of the terms, scalar.
    pub loss: Tensor,
    /// The action space's terms in LeRobot's order.
    pub terms: Vec<(String, Tensor)>,
    /// Predicted clean action, (B, chunk, dim_action).
    pub pred_action: Tensor,
    /// Targets, (B, chunk, dim_action).
    pub targets: Tensor,
    /// Noisy action after preprocess (the transformer's input).
    pub action_noisy_m: Tensor,
    /// Proprio after preprocess.
    pub proprio_m: Tensor,
    /// The prepared inputs.
    pub inputs: ModelInputs,
    /// VLM outputs.
    pub vlm: VlmOutputs,
}

/// X-VLA with its configuration, variables and action queue.
#[derive(Debug)]
pub struct XVlaPolicy {
    /// The policy config.
    pub config: XVlaConfig,
    /// The Florence-2 configs inside it.
    pub florence_config: FlorenceConfig,
    /// Every variable (the temporal table is a frozen buffer), named by checkpoint key.
    pub store: ParamStore,
    /// `model.vlm`.
    pub vlm: Florence,
    /// `model.transformer`.
    pub transformer: SoftPromptedTransformer,
    /// The action space.
    pub action_space: ActionSpace,
    queue: crate::queue::ActionQueue,
}

impl XVlaPolicy {
    /// A randomly initialised policy on `device` (cast to bf16 when the config says so).
    pub fn new(config: XVlaConfig, device: Device) -> Result<Self> {
        // The initial values come from libtorch's global generator.
        let _g = crate::nn::global_generator_lock();
        let florence_config = config.florence()?;
        let action_space = ActionSpace::build(
            &config.action_mode,
            config.action_feature_dim(),
            config.max_action_dim,
        )?;
        let mut store = ParamStore::new(device, Kind::Float);
        let vlm = Florence::new(&mut store, &florence_config)?;
        let transformer = SoftPromptedTransformer::new(
            &mut store,
            &config,
            florence_config.vision.projection_dim,
            action_space.dim_action(),
            config.dim_proprio(),
        )?;
        let mut p = Self {
            config,
            florence_config,
            store,
            vlm,
            transformer,
            action_space,
            queue: Default::default(),
        };
        p.apply_dtype()?;
        p.set_train_mode(XVlaTrainMode::Config);
        Ok(p)
    }

    /// Redraws every weight from its initialisation with per-variable streams of `seed`
    /// ([`ParamStore::reinit_seeded`]), the fixed cosine table restored.
    pub fn reinit_seeded(&mut self, seed: u64) -> Result<()> {
        self.store.reinit_seeded(seed)?;
        let v = &self.florence_config.vision;
        let last = v.embed_dim.last().copied().unwrap_or(0);
        let table =
            super::florence::cosine_table(v.max_temporal_embeddings, last, self.store.device())?;
        let t = &self.vlm.multi_modal_projector.temporal;
        tch::no_grad(|| t.shallow_clone().f_copy_(&table.f_to_kind(t.kind())?))?;
        Ok(())
    }

    fn apply_dtype(&mut self) -> Result<()> {
        if self.config.dtype == "bfloat16" {
            self.store.cast(Kind::BFloat16, |n| !n.ends_with(".lora_gate"))?;
        }
        Ok(())
    }

    /// The compute kind (`dtype`).
    pub fn kind(&self) -> Kind {
        if self.config.dtype == "bfloat16" { Kind::BFloat16 } else { Kind::Float }
    }

    /// Loads a LeRobot X-VLA folder (`config.json`, `model.safetensors`). Older checkpoints in
    /// the vendored Florence-2 layout are remapped; the tied `shared` / `embed_tokens` pair may
    /// hold either name. Loading is strict: unknown, missing or misshapen keys are listed.
    pub fn load(dir: &Path, device: Device) -> Result<Self> {
        let config = XVlaConfig::from_file(&dir.join("config.json"))?;
        let mut p = Self::new(config, device)?;
        p.load_weights(&dir.join("model.safetensors"))?;
        Ok(p)
    }

    /// Loads `model.safetensors` into the variables (strict, remapped as [`Self::load`] says).
    pub fn load_weights(&mut self, path: &Path) -> Result<()> {
        let src = path.display().to_string();
        let mut tensors = read_safetensors(path)?;
        if is_vendored(&tensors) {
            tensors = remap_vendored(tensors)?;
        }
        let has = |k: &str, t: &[(String, Tensor)]| t.iter().any(|(n, _)| n == k);
        if has(SHARED, &tensors) {
            if has(EMBED_TOKENS, &tensors) {
                // Both aliases stored: LeRobot loads both into one tensor, the later wins; a
                // file whose two copies differ is refused instead of guessed at.
                let get = |k: &str| tensors.iter().find(|(n, _)| n == k).map(|(_, t)| t);
                if let (Some(a), Some(b)) = (get(SHARED), get(EMBED_TOKENS))
                    && (a.size() != b.size() || !a.equal(b))
                {
                    return Err(PolicyError::Checkpoint {
                        source_name: src,
                        problems: vec![format!(
                            "`{SHARED}` and `{EMBED_TOKENS}` are tied but differ"
                        )],
                    });
                }
                tensors.retain(|(n, _)| n != SHARED);
            } else {
                for (n, _) in &mut tensors {
                    if n == SHARED {
                        *n = EMBED_TOKENS.to_string();
                    }
                }
            }
        }
        self.store.load_tensors(&tensors, &src, true)?;
        self.apply_dtype()
    }

    /// Writes a LeRobot policy folder: `config.json` and `model.safetensors` (every base
    /// variable and the temporal buffer; the tied embedding once, as `save_model` stores it).
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).map_err(|e| PolicyError::io(dir, e))?;
        let cfg = dir.join("config.json");
        crate::write_atomic(&cfg, self.config.to_json()?.as_bytes())?;
        self.save_weights(dir)
    }

    /// Writes `model.safetensors` into `dir`.
    pub fn save_weights(&self, dir: &Path) -> Result<()> {
        crate::st_torch::save(
            &self.state_dict()?,
            &Default::default(),
            &dir.join("model.safetensors"),
        )
    }

    /// Every base variable (no adapters) in safetensors' order.
    pub fn state_dict(&self) -> Result<ParamSet> {
        crate::smolvla::policy::lerobot_state_dict(&self.store)
    }

    /// Parameters as LeRobot counts them (`named_parameters`: the buffer aside, the tied
    /// embedding once).
    pub fn num_parameters(&self) -> usize {
        self.store.iter().filter(|(n, _)| *n != TEMPORAL_TABLE).map(|(_, p)| p.tensor.numel()).sum()
    }

    /// Sets which variables train.
    pub fn set_train_mode(&mut self, mode: XVlaTrainMode) {
        let c = self.config.clone();
        self.store.set_trainable_where(|n, _| {
            if n == TEMPORAL_TABLE {
                return false;
            }
            let adapter = is_adapter_key(n);
            match mode {
                XVlaTrainMode::FullModel => !adapter,
                XVlaTrainMode::AdapterOnly => adapter,
                XVlaTrainMode::AdapterAndHeads => adapter || is_head_key(n),
                XVlaTrainMode::Config => {
                    if adapter {
                        return false;
                    }
                    if c.freeze_vision_encoder && n.starts_with("model.vlm.vision_tower.") {
                        return false;
                    }
                    if c.freeze_language_encoder && n.starts_with("model.vlm.language_model.") {
                        return false;
                    }
                    if n.starts_with("model.transformer.") {
                        let soft = n.contains("soft_prompt");
                        if !c.train_policy_transformer && !soft {
                            return false;
                        }
                        if !c.train_soft_prompts
                            && n.starts_with("model.transformer.soft_prompt_hub.")
                        {
                            return false;
                        }
                    }
                    true
                }
            }
        });
    }

    /// Every nn.Linear (the VLM's and the transformer's): PEFT's "all-linear".
    pub fn linears_mut(&mut self) -> (&mut ParamStore, Vec<&mut Linear>) {
        let mut v = self.vlm.linears_mut();
        v.extend(self.transformer.linears_mut());
        (&mut self.store, v)
    }

    /// Clears the action queue (call at episode start).
    pub fn reset(&mut self) {
        self.queue.clear();
    }

    fn get<'a>(&self, batch: &'a Batch, key: &str) -> Result<&'a Tensor> {
        batch.get(key).ok_or_else(|| PolicyError::Input(format!("the batch has no `{key}`")))
    }

    /// `_prepare_images`: present cameras (last step if 5-D), resized with left/top padding
    /// when configured, stacked; zero images with mask false up to num_image_views.
    pub fn prepare_images(&self, batch: &Batch) -> Result<(Tensor, Tensor)> {
        let keys = self.config.image_features();
        let present: Vec<&String> = keys.iter().filter(|k| batch.contains_key(*k)).collect();
        if present.is_empty() {
            return Err(PolicyError::Input(format!(
                "all image features are missing from the batch (expected one of {keys:?})"
            )));
        }
        let mut imgs = Vec::new();
        for key in present {
            let img = &batch[key];
            let img = if img.dim() == 5 {
                img.f_select(1, img.size()[1] - 1)?
            } else {
                img.shallow_clone()
            };
            if img.dim() != 4 || img.size()[1] != 3 {
                return Err(PolicyError::Input(format!(
                    "`{key}` is {:?}, not (B, 3, H, W)",
                    img.size()
                )));
            }
            let img = match self.config.resize_imgs_with_padding {
                Some((h, w)) => resize_with_pad(&img, h, w, 0.0)?,
                None => img,
            };
            if let Some(first) = imgs.first().map(|t: &Tensor| t.size())
                && first != img.size()
            {
                return Err(PolicyError::Input(format!(
                    "`{key}` is {:?} but the first camera is {first:?}: set \
                     resize_imgs_with_padding to stack views of different sizes",
                    img.size()
                )));
            }
            imgs.push(img);
        }
        let b = imgs[0].size()[0];
        let n = imgs.len() as i64;
        let stacked = Tensor::f_stack(&imgs, 1)?;
        let mask = Tensor::f_ones([b, n], (Kind::Bool, stacked.device()))?;
        let missing = (self.config.views() as i64).max(n) - n;
        if missing == 0 {
            return Ok((stacked, mask));
        }
        let mut shape = stacked.size();
        shape[1] = missing;
        let pad = Tensor::f_zeros(&shape, (stacked.kind(), stacked.device()))?;
        let no = Tensor::f_zeros([b, missing], (Kind::Bool, stacked.device()))?;
        Ok((Tensor::f_cat(&[stacked, pad], 1)?, Tensor::f_cat(&[mask, no], 1)?))
    }

    /// `_prepare_state`: the last step's state padded or truncated to dim_proprio ((B, 0)
    /// without proprio or without a state in the batch).
    pub fn prepare_state(&self, batch: &Batch, b: i64, device: tch::Device) -> Result<Tensor> {
        match batch.get(OBS_STATE) {
            Some(s) if self.config.use_proprio => {
                let s =
                    if s.dim() > 2 { s.f_select(1, s.size()[1] - 1)? } else { s.shallow_clone() };
                pad_vector(&s, self.config.dim_proprio())
            }
            _ => Ok(Tensor::f_zeros([b, 0], (Kind::Float, device))?),
        }
    }

    /// `_get_domain_id`: `domain_feature_key`, else `domain_id`, else zeros; (B,) int64, each
    /// checked against num_domains (PyTorch would index out of the tables).
    pub fn domain_id(&self, batch: &Batch, b: i64, device: tch::Device) -> Result<Tensor> {
        let cand = self
            .config
            .domain_feature_key
            .as_ref()
            .and_then(|k| batch.get(k))
            .or_else(|| batch.get("domain_id"));
        let d = match cand {
            None => return Ok(Tensor::f_zeros([b], (Kind::Int64, device))?),
            Some(c) => {
                let c = c.f_to_device(device)?;
                let c = match c.dim() {
                    0 => c.f_expand([b], false)?,
                    1 => c,
                    _ => c.f_view([c.size()[0], -1])?.f_select(1, 0)?,
                };
                let c = if c.size()[0] != b { c.f_expand([b], false)? } else { c };
                c.f_to_kind(Kind::Int64)?
            }
        };
        let n = self.config.num_domains;
        let (lo, hi) = (d.f_min()?.f_int64_value(&[])?, d.f_max()?.f_int64_value(&[])?);
        if lo < 0 || hi >= n {
            return Err(PolicyError::Input(format!(
                "domain ids span [{lo}, {hi}]; the policy has {n} domains"
            )));
        }
        Ok(d)
    }

    /// `_prepare_action_targets`: (B, chunk, dim_action), padded/truncated along time to
    /// chunk_size and on the last axis to the model's width.
    pub fn prepare_action_targets(&self, batch: &Batch) -> Result<Tensor> {
        let a = self.get(batch, ACTION)?;
        let a = if a.dim() == 2 { a.f_unsqueeze(1)? } else { a.shallow_clone() };
        let (len, chunk) = (a.size()[1], self.config.chunk_size);
        let a = if len > chunk {
            a.f_narrow(1, 0, chunk)?
        } else if len < chunk {
            a.f_constant_pad_nd([0, 0, 0, chunk - len])?
        } else {
            a
        };
        let dim = self.action_space.dim_action();
        if a.size()[2] != dim { pad_vector(&a, dim) } else { Ok(a) }
    }

    /// `_build_model_inputs`.
    pub fn model_inputs(&self, batch: &Batch) -> Result<ModelInputs> {
        let input_ids = self.get(batch, OBS_TOKENS)?.f_to_kind(Kind::Int64)?;
        let b = input_ids.size()[0];
        let (image_input, image_mask) = self.prepare_images(batch)?;
        if image_input.size()[0] != b {
            return Err(PolicyError::Input(format!(
                "{} images for {b} prompts",
                image_input.size()[0]
            )));
        }
        let device = image_input.device();
        let domain_id = self.domain_id(batch, b, device)?;
        let proprio = self.prepare_state(batch, b, device)?;
        Ok(ModelInputs { input_ids, image_input, image_mask, domain_id, proprio })
    }

    fn run_transformer(
        &self,
        inputs: &ModelInputs,
        vlm: &VlmOutputs,
        proprio_m: &Tensor,
        action_m: &Tensor,
        t: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        self.transformer.forward(
            &ActionInputs {
                domain_id: &inputs.domain_id,
                action_with_noise: action_m,
                proprio: proprio_m,
                t,
            },
            &vlm.vlm_features,
            &vlm.aux_visual_inputs,
            train,
        )
    }

    /// Stratified training times t_b = (u + b/B) mod (1 − 1e-5) from one uniform u.
    pub fn stratified_time(u: &Tensor, b: i64) -> Result<Tensor> {
        let ar = Tensor::f_arange(b, (u.kind(), u.device()))?.f_div_scalar(b as f64)?;
        Ok(u.f_add(&ar)?.f_remainder(1.0 - 1e-5)?)
    }

    /// `XVLAPolicy.forward`: the loss with explicit `t` (B,) and `noise` (B, chunk, dim_action),
    /// or drawn from libtorch's generator in LeRobot's order (`rand(1)`, then `randn_like`).
    /// `train` switches dropout (and DaViT's stochastic depth) on, as `policy.train()` does.
    pub fn forward(
        &self,
        batch: &Batch,
        t: Option<&Tensor>,
        noise: Option<&Tensor>,
        train: bool,
    ) -> Result<XVlaLoss> {
        let inputs = self.model_inputs(batch)?;
        let targets = self.prepare_action_targets(batch)?;
        let kind = self.kind();
        let image = inputs.image_input.f_to_kind(kind)?;
        let proprio = inputs.proprio.f_to_kind(kind)?;
        let action = targets.f_to_kind(kind)?;
        let vlm = self.vlm.forward_vlm(&inputs.input_ids, &image, &inputs.image_mask, train)?;
        let b = inputs.input_ids.size()[0];
        let dev = action.device();
        let t = match t {
            Some(t) => t.f_to_device(dev)?.f_to_kind(kind)?,
            None => Self::stratified_time(&Tensor::f_rand([1], (kind, dev))?, b)?,
        };
        let noise = match noise {
            Some(n) => n.f_to_device(dev)?.f_to_kind(kind)?,
            None => action.f_randn_like()?,
        };
        let tv = t.f_view([-1, 1, 1])?;
        let noisy = noise.f_mul(&tv)?.f_add(&action.f_mul(&tv.f_neg()?.f_add_scalar(1.0)?)?)?;
        let (proprio_m, action_noisy_m) = self.action_space.preprocess(&proprio, &noisy)?;
        let pred = self.run_transformer(&inputs, &vlm, &proprio_m, &action_noisy_m, &t, train)?;
        let terms = self.action_space.compute_loss(&pred, &action)?;
        let mut loss: Option<Tensor> = None;
        for (_, v) in &terms {
            loss = Some(match loss {
                Some(l) => l.f_add(v)?,
                None => v.shallow_clone(),
            });
        }
        let loss =
            loss.ok_or_else(|| PolicyError::Config("the action space has no loss term".into()))?;
        Ok(XVlaLoss {
            loss,
            terms,
            pred_action: pred,
            targets,
            action_noisy_m,
            proprio_m,
            inputs,
            vlm,
        })
    }

    /// `generate_actions`: x0 re-noised with the same x1 at every step, then postprocessed;
    /// (B, chunk, real action width). `x1` (B, chunk, dim_action) or drawn from libtorch.
    /// `on_step(i, t, x_t, pred)` sees every step.
    pub fn generate_actions_with(
        &self,
        batch: &Batch,
        x1: Option<&Tensor>,
        mut on_step: impl FnMut(usize, &Tensor, &Tensor, &Tensor),
    ) -> Result<Tensor> {
        let _g = tch::no_grad_guard();
        let inputs = self.model_inputs(batch)?;
        let kind = self.kind();
        let image = inputs.image_input.f_to_kind(kind)?;
        let proprio = inputs.proprio.f_to_kind(kind)?;
        let vlm = self.vlm.forward_vlm(&inputs.input_ids, &image, &inputs.image_mask, false)?;
        let b = inputs.input_ids.size()[0];
        let dev = image.device();
        let shape = [b, self.config.chunk_size, self.action_space.dim_action()];
        let x1 = match x1 {
            Some(x) => {
                if x.size() != shape {
                    return Err(PolicyError::Input(format!(
                        "x1 is {:?}, expected {shape:?}",
                        x.size()
                    )));
                }
                x.f_to_device(dev)?.f_to_kind(kind)?
            }
            None => Tensor::f_randn(shape, (kind, dev))?,
        };
        let mut action = x1.f_zeros_like()?;
        let steps = self.config.num_denoising_steps.max(1);
        for (k, i) in (1..=steps).rev().enumerate() {
            let tf = i as f64 / steps as f64;
            let t = Tensor::f_full([b], tf, (kind, dev))?;
            let tv = t.f_view([-1, 1, 1])?;
            let x_t = x1.f_mul(&tv)?.f_add(&action.f_mul(&tv.f_neg()?.f_add_scalar(1.0)?)?)?;
            let (proprio_m, x_t_m) = self.action_space.preprocess(&proprio, &x_t)?;
            action = self.run_transformer(&inputs, &vlm, &proprio_m, &x_t_m, &t, false)?;
            on_step(k, &t, &x_t, &action);
        }
        self.action_space.postprocess(&action)
    }

    /// [`Self::generate_actions_with`] without a step callback.
    pub fn predict_action_chunk(&self, batch: &Batch, x1: Option<&Tensor>) -> Result<Tensor> {
        self.generate_actions_with(batch, x1, |_, _, _, _| {})
    }

    /// `select_action`: the next action (B, real width), re-planning when the queue of
    /// n_action_steps actions is empty.
    pub fn select_action(&mut self, batch: &Batch, x1: Option<&Tensor>) -> Result<Tensor> {
        let n = self.config.n_action_steps;
        let mut queue = std::mem::take(&mut self.queue);
        let a = queue.next(n, || self.predict_action_chunk(batch, x1));
        self.queue = queue;
        a
    }

    /// Actions left in the queue.
    pub fn queued_actions(&self) -> usize {
        self.queue.len()
    }

    /// The image processor step: [0, 1] (or 0..255) images -> ImageNet-normalised, for every
    /// camera of the config present in `batch`.
    pub fn normalize_images(&self, batch: &mut Batch) -> Result<()> {
        for key in self.config.image_features() {
            if let Some(img) = batch.get(&key) {
                batch.insert(key, imagenet_normalize(img)?);
            }
        }
        Ok(())
    }
}

/// `ImageNetNormalize`: /255 when the maximum exceeds 1, then (x − mean) / std per channel;
/// (..., 3, H, W).
pub fn imagenet_normalize(img: &Tensor) -> Result<Tensor> {
    let x = img.f_to_kind(Kind::Float)?;
    let x = if x.numel() > 0 && x.f_max()?.f_double_value(&[])? > 1.0 {
        x.f_div_scalar(255.0)?
    } else {
        x
    };
    let dev = x.device();
    let shape = [3i64, 1, 1];
    let mean = Tensor::f_from_slice(&IMAGENET_MEAN)?
        .f_to_kind(Kind::Float)?
        .f_view(shape)?
        .f_to_device(dev)?;
    let std = Tensor::f_from_slice(&IMAGENET_STD)?
        .f_to_kind(Kind::Float)?
        .f_view(shape)?
        .f_to_device(dev)?;
    Ok(x.f_sub(&mean)?.f_div(&std)?)
}

/// `pad_vector(..., truncate=True)`: the last axis zero-padded or truncated to `dim`.
pub fn pad_vector(t: &Tensor, dim: i64) -> Result<Tensor> {
    let w = t.size().last().copied().unwrap_or(0);
    Ok(if w == dim {
        t.shallow_clone()
    } else if w > dim {
        t.f_narrow(-1, 0, dim)?
    } else {
        t.f_constant_pad_nd([0, dim - w])?
    })
}

fn is_vendored(tensors: &[(String, Tensor)]) -> bool {
    tensors.iter().any(|(k, _)| {
        k == "model.vlm.image_projection" || k.starts_with("model.vlm.language_model.model.")
    })
}

/// `_remap_vendored_florence_state_dict`: the Microsoft remote-code Florence-2 key layout in
/// transformers' native one (the raw `image_projection` transposed, `final_logits_bias`
/// dropped).
pub fn remap_vendored(tensors: Vec<(String, Tensor)>) -> Result<Vec<(String, Tensor)>> {
    let p = r"model\.vlm\.";
    let v = format!(r"{p}vision_tower\.");
    let block = format!(r"{v}blocks\.(\d+)\.(\d+)\.(spatial_block|channel_block)\.");
    let nb = "model.vlm.vision_tower.blocks.$1.$2.$3.";
    let rules: Vec<(String, String)> = vec![
        (format!(r"^{v}convs\.(\d+)\.proj\."), "model.vlm.vision_tower.convs.$1.conv.".into()),
        (format!(r"^{block}conv1\.fn\.dw\."), format!("{nb}conv1.")),
        (format!(r"^{block}conv2\.fn\.dw\."), format!("{nb}conv2.")),
        (format!(r"^{block}(window_attn|channel_attn)\.norm\."), format!("{nb}norm1.")),
        (format!(r"^{block}(window_attn|channel_attn)\.fn\."), format!("{nb}$4.")),
        (format!(r"^{block}ffn\.norm\."), format!("{nb}norm2.")),
        (format!(r"^{block}ffn\.fn\.net\."), format!("{nb}ffn.")),
        (
            format!(r"^{p}image_proj_norm\."),
            "model.vlm.multi_modal_projector.image_proj_norm.".into(),
        ),
        (
            format!(r"^{p}image_pos_embed\."),
            "model.vlm.multi_modal_projector.image_position_embed.".into(),
        ),
        (
            format!(r"^{p}visual_temporal_embed\."),
            "model.vlm.multi_modal_projector.visual_temporal_embed.".into(),
        ),
        (format!(r"^{p}language_model\.model\."), "model.vlm.language_model.".into()),
    ];
    let rules: Vec<(Regex, String)> = rules
        .into_iter()
        .map(|(r, s)| {
            Regex::new(&r).map(|r| (r, s)).map_err(|e| PolicyError::Config(e.to_string()))
        })
        .collect::<Result<_>>()?;
    let mut out = Vec::with_capacity(tensors.len());
    for (k, t) in tensors {
        if k == "model.vlm.language_model.final_logits_bias" {
            continue;
        }
        if k == "model.vlm.image_projection" {
            out.push((
                "model.vlm.multi_modal_projector.image_projection.weight".to_string(),
                t.f_transpose(0, 1)?.f_contiguous()?,
            ));
            continue;
        }
        let mut key = k.clone();
        for (re, rep) in &rules {
            if re.is_match(&key) {
                key = re.replacen(&key, 1, rep.as_str()).into_owned();
                break;
            }
        }
        out.push((key, t));
    }
    Ok(out)
}
