//! `VLAFlowMatching`: prefix/suffix embedding, the flow-matching loss and Euler sampling.

use super::config::{SmolVlaConfig, VlmConfig};
use super::ops::{make_att_2d_masks, sinusoidal_time_embedding};
use super::vlm_with_expert::{PrefixCache, SmolVlmWithExpert};
use crate::nn::{Kind, Linear, ParamStore, Tensor};
use crate::{PolicyError, Result};

/// Prepared model inputs (after `prepare_images`, `prepare_state`, tokenisation).
#[derive(Debug)]
pub struct Observation {
    /// Camera images, each (B, 3, H, W) in [-1, 1] at the model's resolution.
    pub images: Vec<Tensor>,
    /// Per camera, (B,) bool: whether the image is real.
    pub image_masks: Vec<Tensor>,
    /// Token ids (B, T) int64.
    pub lang_tokens: Tensor,
    /// (B, T) bool: real tokens.
    pub lang_masks: Tensor,
    /// State zero-padded to max_state_dim, (B, max_state_dim).
    pub state: Tensor,
}

/// The prefix: embeddings (B, Lp, H), pad mask (B, Lp) bool, att flags (B, Lp) int64.
#[derive(Debug)]
pub struct Prefix {
    /// Embeddings, (B, Lp, H).
    pub embs: Tensor,
    /// Real-token mask, (B, Lp) bool.
    pub pad_masks: Tensor,
    /// Block-causal flags, (B, Lp) int64 (1 opens a new block).
    pub att_masks: Tensor,
    /// Leading tokens of the first block (images and language), which see only each other.
    pub shared: i64,
}

/// Everything the training forward computes (for parity checks and losses).
#[derive(Debug)]
pub struct TrainOutputs {
    /// Prefix embeddings, (B, Lp, H).
    pub prefix: Prefix,
    /// x_t = t·ε + (1 − t)·a, (B, chunk, max_action_dim).
    pub x_t: Tensor,
    /// u_t = ε − a, (B, chunk, max_action_dim).
    pub u_t: Tensor,
    /// Suffix embeddings, (B, chunk, E).
    pub suffix_embs: Tensor,
    /// Joint mask, (B, L, L) bool.
    pub att_2d_masks: Tensor,
    /// Positions, (B, L) int64.
    pub position_ids: Tensor,
    /// Expert stream output, (B, chunk, E).
    pub suffix_out: Tensor,
    /// Predicted velocity, (B, chunk, max_action_dim) f32.
    pub v_t: Tensor,
    /// (u_t − v_t)², (B, chunk, max_action_dim).
    pub losses: Tensor,
}

/// The SmolVLA network.
#[derive(Debug)]
pub struct VlaFlowMatching {
    /// VLM + expert.
    pub vlm_with_expert: SmolVlmWithExpert,
    /// (max_state_dim -> H).
    pub state_proj: Linear,
    /// (max_action_dim -> E).
    pub action_in_proj: Linear,
    /// (E -> max_action_dim).
    pub action_out_proj: Linear,
    /// (2E -> E).
    pub action_time_mlp_in: Linear,
    /// (E -> E).
    pub action_time_mlp_out: Linear,
    chunk_size: i64,
    min_period: f64,
    max_period: f64,
    prefix_length: i64,
    num_steps: usize,
}

impl VlaFlowMatching {
    /// Registers every variable (names are LeRobot's state-dict keys).
    pub fn new(store: &mut ParamStore, cfg: &SmolVlaConfig, vlm: &VlmConfig) -> Result<Self> {
        let vlm_with_expert = SmolVlmWithExpert::new(store, cfg, vlm)?;
        let h = vlm.text_config.hidden_size;
        let e = vlm_with_expert.expert_hidden;
        Ok(Self {
            state_proj: Linear::new(store, "model.state_proj", cfg.max_state_dim, h, true)?,
            action_in_proj: Linear::new(
                store,
                "model.action_in_proj",
                cfg.max_action_dim,
                e,
                true,
            )?,
            action_out_proj: Linear::new(
                store,
                "model.action_out_proj",
                e,
                cfg.max_action_dim,
                true,
            )?,
            action_time_mlp_in: Linear::new(store, "model.action_time_mlp_in", 2 * e, e, true)?,
            action_time_mlp_out: Linear::new(store, "model.action_time_mlp_out", e, e, true)?,
            vlm_with_expert,
            chunk_size: cfg.chunk_size,
            min_period: cfg.min_period,
            max_period: cfg.max_period,
            prefix_length: cfg.prefix_length,
            num_steps: cfg.num_steps,
        })
    }

    /// Every linear layer with its path, for adapters.
    pub fn linears_mut(&mut self) -> Vec<&mut Linear> {
        let mut out: Vec<&mut Linear> = Vec::new();
        let v = &mut self.vlm_with_expert;
        for l in &mut v.vision_model.layers {
            let a = &mut l.self_attn;
            out.extend([&mut a.q_proj, &mut a.k_proj, &mut a.v_proj, &mut a.out_proj]);
            out.extend([&mut l.mlp.fc1, &mut l.mlp.fc2]);
        }
        out.push(&mut v.connector.proj);
        for l in v.text_model.layers.iter_mut().chain(v.lm_expert.layers.iter_mut()) {
            let a = &mut l.self_attn;
            out.extend([&mut a.q_proj, &mut a.k_proj, &mut a.v_proj, &mut a.o_proj]);
            let m = &mut l.mlp;
            out.extend([&mut m.gate_proj, &mut m.up_proj, &mut m.down_proj]);
        }
        if let Some(h) = &mut v.lm_head {
            out.push(h);
        }
        out.extend([
            &mut self.state_proj,
            &mut self.action_in_proj,
            &mut self.action_out_proj,
            &mut self.action_time_mlp_in,
            &mut self.action_time_mlp_out,
        ]);
        out
    }

    /// Images, language and state -> the prefix.
    pub fn embed_prefix(&self, obs: &Observation) -> Result<Prefix> {
        let v = &self.vlm_with_expert;
        let mut embs = Vec::new();
        let mut pads = Vec::new();
        let mut atts: Vec<i64> = Vec::new();
        for (img, m) in obs.images.iter().zip(&obs.image_masks) {
            let e = v.embed_image(img)?;
            let dim = e.size()[2];
            let scale = Tensor::f_from_slice(&[(dim as f64).sqrt()])?
                .f_to_kind(e.kind())?
                .f_to_device(e.device())?;
            let e = e.f_mul(&scale)?;
            let (b, n) = (e.size()[0], e.size()[1]);
            pads.push(m.f_unsqueeze(1)?.f_expand([b, n], false)?);
            atts.extend(std::iter::repeat_n(0, n as usize));
            embs.push(e);
        }
        let lang = v.embed_language_tokens(&obs.lang_tokens)?;
        let dim = lang.size()[2];
        let lang = lang.f_mul_scalar((dim as f64).sqrt())?;
        atts.extend(std::iter::repeat_n(0, lang.size()[1] as usize));
        embs.push(lang);
        pads.push(obs.lang_masks.f_to_kind(Kind::Bool)?);
        let shared = atts.len() as i64;
        let st = self.state_proj.forward(&obs.state)?;
        let st = if st.dim() == 2 { st.f_unsqueeze(1)? } else { st };
        let (b, ls) = (st.size()[0], st.size()[1]);
        pads.push(Tensor::f_ones([b, ls], (Kind::Bool, st.device()))?);
        atts.extend(std::iter::repeat_n(1, ls as usize));
        embs.push(st);
        let mut embs = Tensor::f_cat(&embs, 1)?;
        let mut pad_masks = Tensor::f_cat(&pads, 1)?;
        let mut att_masks =
            Tensor::f_from_slice(&atts)?.f_to_device(embs.device())?.f_unsqueeze(0)?;
        let seq = pad_masks.size()[1];
        if seq < self.prefix_length {
            let extra = self.prefix_length - seq;
            embs = embs.f_constant_pad_nd([0, 0, 0, extra])?;
            pad_masks = pad_masks.f_constant_pad_nd([0, extra])?;
            att_masks = att_masks.f_constant_pad_nd([0, extra])?;
        }
        let att_masks = att_masks.f_expand([b, -1], false)?;
        Ok(Prefix { embs, pad_masks, att_masks, shared })
    }

    /// Noisy actions (B, chunk, A) and time (B,) -> suffix embeddings (B, chunk, E).
    pub fn embed_suffix(&self, x_t: &Tensor, time: &Tensor) -> Result<Tensor> {
        let action_emb = self.action_in_proj.forward(x_t)?;
        let e = self.vlm_with_expert.expert_hidden;
        let time_emb = sinusoidal_time_embedding(time, e, self.min_period, self.max_period)?
            .f_to_kind(action_emb.kind())?;
        let time_emb = time_emb.f_unsqueeze(1)?.f_expand_as(&action_emb)?;
        let h = Tensor::f_cat(&[&action_emb, &time_emb], 2)?;
        let h = self.action_time_mlp_in.forward(&h)?.f_silu()?;
        self.action_time_mlp_out.forward(&h)
    }

    fn suffix_masks(&self, b: i64, dev: tch::Device) -> Result<(Tensor, Tensor)> {
        let pad = Tensor::f_ones([b, self.chunk_size], (Kind::Bool, dev))?;
        let att = Tensor::f_ones([b, self.chunk_size], (Kind::Int64, dev))?;
        Ok((pad, att))
    }

    /// The training forward with explicit noise (B, chunk, A) and time (B,), everything kept.
    /// `frozen_vlm`: no VLM variable trains, so images and language run outside autograd.
    pub fn forward_train(
        &self,
        obs: &Observation,
        actions: &Tensor,
        noise: &Tensor,
        time: &Tensor,
        frozen_vlm: bool,
    ) -> Result<TrainOutputs> {
        let te = time.f_unsqueeze(1)?.f_unsqueeze(2)?;
        let x_t = te.f_mul(noise)?.f_add(&te.f_rsub_scalar(1.0)?.f_mul(actions)?)?;
        let u_t = noise.f_sub(actions)?;
        let prefix = self.embed_prefix(obs)?;
        let suffix_embs = self.embed_suffix(&x_t, time)?;
        let (att_2d_masks, position_ids) = self.joint_masks(&prefix, &suffix_embs)?;
        let suffix_out = self.vlm_with_expert.forward_train(
            &att_2d_masks,
            &position_ids,
            &prefix.embs,
            &suffix_embs,
            prefix.shared,
            frozen_vlm,
        )?;
        let v_t = self.velocity_head(&suffix_out)?;
        let losses = u_t.f_sub(&v_t)?.f_square()?;
        Ok(TrainOutputs {
            prefix,
            x_t,
            u_t,
            suffix_embs,
            att_2d_masks,
            position_ids,
            suffix_out,
            v_t,
            losses,
        })
    }

    /// The joint block mask (B, L, L) bool and positions (B, L) of prefix + suffix.
    pub fn joint_masks(&self, prefix: &Prefix, suffix_embs: &Tensor) -> Result<(Tensor, Tensor)> {
        let b = suffix_embs.size()[0];
        let (spad, satt) = self.suffix_masks(b, suffix_embs.device())?;
        let pad = Tensor::f_cat(&[&prefix.pad_masks, &spad], 1)?;
        let att = Tensor::f_cat(&[&prefix.att_masks, &satt], 1)?;
        let mask = make_att_2d_masks(&pad, &att)?;
        let pos = pad.f_cumsum(1, Kind::Int64)?.f_sub_scalar(1)?;
        Ok((mask, pos))
    }

    fn velocity_head(&self, suffix_out: &Tensor) -> Result<Tensor> {
        let ls = suffix_out.size()[1];
        let s = suffix_out
            .f_narrow(1, ls - self.chunk_size, self.chunk_size)?
            .f_to_kind(Kind::Float)?;
        self.action_out_proj.forward(&s)
    }

    /// Velocity at (x_t, t) from a full prefix + suffix pass (no cache), (B, chunk, A).
    pub fn velocity_nocache(&self, prefix: &Prefix, x_t: &Tensor, time: &Tensor) -> Result<Tensor> {
        let suffix = self.embed_suffix(x_t, time)?;
        let (mask, pos) = self.joint_masks(prefix, &suffix)?;
        let (_, suffix_out) = self.vlm_with_expert.forward(&mask, &pos, &prefix.embs, &suffix)?;
        self.velocity_head(&suffix_out)
    }

    /// Fills the prefix KV cache.
    pub fn prefill(&self, prefix: &Prefix) -> Result<PrefixCache> {
        let mask = make_att_2d_masks(&prefix.pad_masks, &prefix.att_masks)?;
        let pos = prefix.pad_masks.f_cumsum(1, Kind::Int64)?.f_sub_scalar(1)?;
        self.vlm_with_expert.prefill(&mask, &pos, &prefix.embs)
    }

    /// `denoise_step`: velocity at (x_t, t) against the cache, (B, chunk, A).
    pub fn denoise_step(
        &self,
        prefix_pad_masks: &Tensor,
        cache: &PrefixCache,
        x_t: &Tensor,
        time: &Tensor,
    ) -> Result<Tensor> {
        let suffix = self.embed_suffix(x_t, time)?;
        let (b, ls) = (suffix.size()[0], suffix.size()[1]);
        let lp = prefix_pad_masks.size()[1];
        let (spad, satt) = self.suffix_masks(b, suffix.device())?;
        let prefix_2d = prefix_pad_masks.f_unsqueeze(1)?.f_expand([b, ls, lp], false)?;
        let suffix_2d = make_att_2d_masks(&spad, &satt)?;
        let mask = Tensor::f_cat(&[&prefix_2d, &suffix_2d], 2)?;
        let offsets = prefix_pad_masks.f_sum_dim_intlist(-1, false, Kind::Int64)?.f_unsqueeze(1)?;
        let pos = offsets.f_add(&spad.f_cumsum(1, Kind::Int64)?)?.f_sub_scalar(1)?;
        let out = self.vlm_with_expert.denoise(&mask, &pos, &suffix, cache)?;
        self.velocity_head(&out)
    }

    /// Euler integration from t = 1 (noise (B, chunk, A)) to 0, with or without the prefix
    /// cache; returns the padded actions (B, chunk, A). `on_step` sees each step's velocity.
    pub fn sample_actions(
        &self,
        obs: &Observation,
        noise: &Tensor,
        use_cache: bool,
        mut on_step: impl FnMut(usize, &Tensor),
    ) -> Result<Tensor> {
        let _guard = tch::no_grad_guard();
        let prefix = self.embed_prefix(obs)?;
        let cache = if use_cache { Some(self.prefill(&prefix)?) } else { None };
        let n = self.num_steps;
        if n == 0 {
            return Err(PolicyError::Config("num_steps is 0".into()));
        }
        let dt = -1.0 / n as f64;
        let b = noise.size()[0];
        let mut x = noise.shallow_clone();
        for step in 0..n {
            let t = 1.0 + step as f64 * dt;
            let time = Tensor::f_from_slice(&[t as f32])?
                .f_to_device(noise.device())?
                .f_expand([b], false)?;
            let v = match &cache {
                Some(c) => self.denoise_step(&prefix.pad_masks, c, &x, &time)?,
                None => self.velocity_nocache(&prefix, &x, &time)?,
            };
            on_step(step, &v);
            x = x.f_add(&v.f_mul_scalar(dt)?)?;
        }
        Ok(x)
    }
}
