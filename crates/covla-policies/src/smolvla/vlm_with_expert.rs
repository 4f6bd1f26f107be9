//! `SmolVLMWithExpertModel`: the VLM (vision tower, connector, truncated Llama) and the action
//! expert, run layer by layer over two streams, [prefix, suffix].

use super::config::{SmolVlaConfig, VlmConfig, expert_intermediate_size};
use super::llama::{DecoderLayer, LayerDims, TextModel};
use super::ops::{apply_rope, eager_attention};
use super::vision::{Connector, VisionTransformer};
use crate::nn::{Linear, ParamStore, RmsNorm, Tensor};
use crate::{PolicyError, Result};

/// The action expert (`lm_expert`): Llama layers without token embeddings.
#[derive(Debug)]
pub struct Expert {
    /// Layers; cross-attention ones have k/v projections from the VLM's kv width.
    pub layers: Vec<DecoderLayer>,
    /// Final norm.
    pub norm: RmsNorm,
}

/// Post-RoPE keys and raw values of the prefix in every layer, each (B, Lp, kv_heads, head_dim).
#[derive(Debug)]
pub struct PrefixCache {
    layers: Vec<(Tensor, Tensor)>,
}

impl PrefixCache {
    /// Cached prefix length.
    pub fn prefix_len(&self) -> i64 {
        self.layers.first().map(|(k, _)| k.size()[1]).unwrap_or(0)
    }
}

enum Cache<'a> {
    Off,
    Fill(&'a mut Vec<(Tensor, Tensor)>),
    Use(&'a PrefixCache),
}

/// The joint VLM + expert transformer.
#[derive(Debug)]
pub struct SmolVlmWithExpert {
    /// `vlm.model.vision_model`.
    pub vision_model: VisionTransformer,
    /// `vlm.model.connector`.
    pub connector: Connector,
    /// `vlm.model.text_model` (cut to num_vlm_layers).
    pub text_model: TextModel,
    /// `vlm.lm_head`: unused, kept so checkpoints round-trip (absent when tied).
    pub lm_head: Option<Linear>,
    /// `lm_expert`.
    pub lm_expert: Expert,
    /// For each VLM layer, the expert layer it pairs with (None: the suffix passes through).
    pub expert_for_layer: Vec<Option<usize>>,
    heads: i64,
    kv_heads: i64,
    cross: bool,
    self_attn_every_n: i64,
    /// Expert width.
    pub expert_hidden: i64,
}

const VLM: &str = "model.vlm_with_expert.vlm";

impl SmolVlmWithExpert {
    /// Registers every variable under `model.vlm_with_expert`.
    pub fn new(store: &mut ParamStore, cfg: &SmolVlaConfig, vlm: &VlmConfig) -> Result<Self> {
        let t = &vlm.text_config;
        let num_vlm = if cfg.num_vlm_layers > 0 {
            cfg.num_vlm_layers.min(t.num_hidden_layers)
        } else {
            t.num_hidden_layers
        };
        let vision_model =
            VisionTransformer::new(store, &format!("{VLM}.model.vision_model"), vlm)?;
        let connector = Connector::new(store, &format!("{VLM}.model.connector"), vlm)?;
        let text_model = TextModel::new(store, &format!("{VLM}.model.text_model"), t, num_vlm)?;
        let lm_head = if vlm.tie_word_embeddings {
            None
        } else {
            Some(Linear::new(store, &format!("{VLM}.lm_head"), t.hidden_size, t.vocab_size, false)?)
        };
        let expert_hidden = (t.hidden_size as f64 * cfg.expert_width_multiplier) as i64;
        let num_expert = if cfg.num_expert_layers > 0 {
            if num_vlm % cfg.num_expert_layers != 0 {
                return Err(PolicyError::Config(format!(
                    "num_vlm_layers {num_vlm} is not a multiple of num_expert_layers {}",
                    cfg.num_expert_layers
                )));
            }
            cfg.num_expert_layers
        } else {
            num_vlm
        };
        let cross = cfg.attention_mode.contains("cross");
        let n = cfg.self_attn_every_n_layers;
        let mut layers = Vec::new();
        for j in 0..num_expert {
            let is_cross = cross && !(n > 0 && j % n == 0);
            let d = LayerDims {
                hidden: expert_hidden,
                intermediate: expert_intermediate_size(expert_hidden),
                heads: t.num_attention_heads,
                kv_heads: t.kv_heads(),
                head_dim: t.head_dim(),
                kv_in: if is_cross { t.kv_heads() * t.head_dim() } else { expert_hidden },
                attention_bias: t.attention_bias,
                mlp_bias: t.mlp_bias,
                eps: t.rms_norm_eps,
            };
            layers.push(DecoderLayer::new(
                store,
                &format!("model.vlm_with_expert.lm_expert.layers.{j}"),
                d,
            )?);
        }
        let norm = RmsNorm::new(
            store,
            "model.vlm_with_expert.lm_expert.norm",
            expert_hidden,
            t.rms_norm_eps,
        )?;
        let multiple_of = num_vlm / num_expert;
        let expert_for_layer = (0..num_vlm)
            .map(|i| {
                if multiple_of > 0 && i > 0 && i % multiple_of != 0 {
                    None
                } else {
                    Some(if multiple_of > 0 { (i / multiple_of) as usize } else { i as usize })
                }
            })
            .collect();
        Ok(Self {
            vision_model,
            connector,
            text_model,
            lm_head,
            lm_expert: Expert { layers, norm },
            expert_for_layer,
            heads: t.num_attention_heads,
            kv_heads: t.kv_heads(),
            cross,
            self_attn_every_n: n,
            expert_hidden,
        })
    }

    /// pixels (B, 3, H, W) in [-1, 1] -> (B, tokens, text_hidden), before the √hidden scaling.
    pub fn embed_image(&self, pixels: &Tensor) -> Result<Tensor> {
        self.connector.forward(&self.vision_model.forward(pixels)?)
    }

    /// ids (B, L) -> (B, L, text_hidden), before the √hidden scaling.
    pub fn embed_language_tokens(&self, ids: &Tensor) -> Result<Tensor> {
        self.text_model.embed_tokens.forward(ids)
    }

    /// Training path (no cache): mask (B, L, L) bool, positions (B, L), prefix (B, Lp, H),
    /// suffix (B, Ls, E) -> (prefix_out (B, Lp, H), suffix_out (B, Ls, E)) after the final norms.
    pub fn forward(
        &self,
        mask: &Tensor,
        positions: &Tensor,
        prefix: &Tensor,
        suffix: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let [p, s] = self.run(
            mask,
            positions,
            [Some(prefix.shallow_clone()), Some(suffix.shallow_clone())],
            Cache::Off,
        )?;
        match (p, s) {
            (Some(p), Some(s)) => Ok((p, s)),
            _ => Err(PolicyError::Input("a stream vanished".into())),
        }
    }

    /// Training path: mask (B, L, L) bool, positions (B, L), prefix (B, Lp, H), suffix
    /// (B, Ls, E) -> suffix_out (B, Ls, E), the values of [`Self::forward`]'s suffix_out.
    ///
    /// SmolVLA's block mask lets the first `shared` prefix tokens (images and language) see
    /// only each other, so they depend on neither the state nor the suffix: they run once as
    /// a prefill, outside autograd when `detach` (nothing on their path trains), and the rest
    /// of the prefix (the state token) and the suffix run against that cache. LeRobot's joint
    /// pass back-propagates through every VLM layer for those tokens instead, and runs the
    /// last layer's MLP for a prefix output that nothing reads.
    pub fn forward_train(
        &self,
        mask: &Tensor,
        positions: &Tensor,
        prefix: &Tensor,
        suffix: &Tensor,
        shared: i64,
        detach: bool,
    ) -> Result<Tensor> {
        let lp = prefix.size()[1];
        if shared <= 0 || shared > lp {
            return Ok(self.forward(mask, positions, prefix, suffix)?.1);
        }
        let cache = {
            let _guard = detach.then(tch::no_grad_guard);
            let m = mask.f_narrow(1, 0, shared)?.f_narrow(2, 0, shared)?;
            let pos = positions.f_narrow(1, 0, shared)?;
            self.prefill(&m, &pos, &prefix.f_narrow(1, 0, shared)?)?
        };
        let l = positions.size()[1];
        let rest = lp - shared;
        let first = if rest > 0 { Some(prefix.f_narrow(1, shared, rest)?) } else { None };
        let m = mask.f_narrow(1, shared, l - shared)?;
        let pos = positions.f_narrow(1, shared, l - shared)?;
        let [_, s] =
            self.run(&m, &pos, [first, Some(suffix.shallow_clone())], Cache::Use(&cache))?;
        s.ok_or_else(|| PolicyError::Input("the suffix stream vanished".into()))
    }

    /// Prefix prefill: mask (B, Lp, Lp), positions (B, Lp), prefix (B, Lp, H) -> the cache.
    /// Every layer runs as self-attention over the prefix, as LeRobot does.
    pub fn prefill(
        &self,
        mask: &Tensor,
        positions: &Tensor,
        prefix: &Tensor,
    ) -> Result<PrefixCache> {
        let mut layers = Vec::new();
        self.run(mask, positions, [Some(prefix.shallow_clone()), None], Cache::Fill(&mut layers))?;
        Ok(PrefixCache { layers })
    }

    /// One denoising pass of the suffix against a cache: mask (B, Ls, Lp + Ls), positions
    /// (B, Ls), suffix (B, Ls, E) -> suffix_out (B, Ls, E).
    pub fn denoise(
        &self,
        mask: &Tensor,
        positions: &Tensor,
        suffix: &Tensor,
        cache: &PrefixCache,
    ) -> Result<Tensor> {
        let [_, s] =
            self.run(mask, positions, [None, Some(suffix.shallow_clone())], Cache::Use(cache))?;
        s.ok_or_else(|| PolicyError::Input("the suffix stream vanished".into()))
    }

    fn layer(&self, stream: usize, idx: usize) -> Option<&DecoderLayer> {
        if stream == 0 {
            self.text_model.layers.get(idx)
        } else {
            self.expert_for_layer[idx].and_then(|j| self.lm_expert.layers.get(j))
        }
    }

    fn run(
        &self,
        mask: &Tensor,
        positions: &Tensor,
        mut streams: [Option<Tensor>; 2],
        mut cache: Cache<'_>,
    ) -> Result<[Option<Tensor>; 2]> {
        let fill = matches!(cache, Cache::Fill(_));
        let n = self.text_model.layers.len();
        for idx in 0..n {
            let self_attn = fill
                || !self.cross
                || (self.self_attn_every_n > 0 && idx as i64 % self.self_attn_every_n == 0);
            if fill && idx + 1 == n {
                // A prefill needs the last layer's keys and values only, not its output.
                self.attn_layer(idx, &streams, mask, positions, &mut cache, false)?;
                return Ok([None, None]);
            }
            let outs = if self_attn {
                self.attn_layer(idx, &streams, mask, positions, &mut cache, true)?
            } else {
                self.cross_attn_layer(idx, &streams, mask, positions, &cache)?
            };
            let single = outs.len() == 1;
            let mut next: [Option<Tensor>; 2] = [None, None];
            let mut start = 0i64;
            for i in 0..2 {
                let Some(h) = &streams[i] else { continue };
                let Some(layer) = self.layer(i, idx) else {
                    next[i] = Some(h.shallow_clone());
                    continue;
                };
                let att = if i < outs.len() { &outs[i] } else { &outs[0] };
                let Some(att) = att else {
                    return Err(PolicyError::Input(format!("layer {idx}: no attention output")));
                };
                let len = h.size()[1];
                let a = att.f_narrow(1, start, len)?;
                next[i] = Some(layer.finish(&a, h)?);
                start = if single { start + len } else { 0 };
            }
            streams = next;
        }
        let [p, s] = streams;
        let p = match p {
            Some(p) if !fill => Some(self.text_model.norm.forward(&p)?),
            other => other,
        };
        let s = match s {
            Some(s) => Some(self.lm_expert.norm.forward(&s)?),
            None => None,
        };
        Ok([p, s])
    }

    fn attn_layer(
        &self,
        idx: usize,
        streams: &[Option<Tensor>; 2],
        mask: &Tensor,
        positions: &Tensor,
        cache: &mut Cache<'_>,
        need_output: bool,
    ) -> Result<Vec<Option<Tensor>>> {
        let (mut qs, mut ks, mut vs) = (Vec::new(), Vec::new(), Vec::new());
        for (i, h) in streams.iter().enumerate() {
            let (Some(h), Some(layer)) = (h, self.layer(i, idx)) else { continue };
            let (q, k, v) = layer.qkv(h)?;
            qs.push(q);
            ks.push(k);
            vs.push(v);
        }
        if qs.is_empty() {
            // Only a suffix whose expert layer is skipped: nothing attends here (LeRobot would
            // fail on an empty concatenation).
            return Ok(vec![None]);
        }
        let q = Tensor::f_cat(&qs, 1)?;
        let mut k = Tensor::f_cat(&ks, 1)?;
        let mut v = Tensor::f_cat(&vs, 1)?;
        let seq = q.size()[1];
        let cached = match cache {
            Cache::Use(c) => c.prefix_len(),
            _ => 0,
        };
        // A skipped expert layer leaves the prefix rows alone (and the cached columns).
        let (pos, m) = if seq < positions.size()[1] {
            (
                positions.f_narrow(1, 0, seq)?,
                mask.f_narrow(1, 0, seq)?.f_narrow(2, 0, cached + seq)?,
            )
        } else {
            (positions.shallow_clone(), mask.shallow_clone())
        };
        let q = apply_rope(&q, &pos)?;
        k = apply_rope(&k, &pos)?;
        match cache {
            Cache::Off => {}
            Cache::Fill(layers) => layers.push((k.shallow_clone(), v.shallow_clone())),
            Cache::Use(c) => {
                let (ck, cv) = c
                    .layers
                    .get(idx)
                    .ok_or_else(|| PolicyError::Input(format!("the cache has no layer {idx}")))?;
                k = Tensor::f_cat(&[ck, &k], 1)?;
                v = Tensor::f_cat(&[cv, &v], 1)?;
            }
        }
        if !need_output {
            return Ok(vec![None]);
        }
        Ok(vec![Some(eager_attention(&m, &q, &k, &v, self.heads, self.kv_heads)?)])
    }

    fn cross_attn_layer(
        &self,
        idx: usize,
        streams: &[Option<Tensor>; 2],
        mask: &Tensor,
        positions: &Tensor,
        cache: &Cache<'_>,
    ) -> Result<Vec<Option<Tensor>>> {
        let mut outs = Vec::new();
        let cached = match cache {
            Cache::Use(c) => Some(
                c.layers
                    .get(idx)
                    .ok_or_else(|| PolicyError::Input(format!("the cache has no layer {idx}")))?,
            ),
            Cache::Off => None,
            Cache::Fill(_) => {
                return Err(PolicyError::Input("a prefill runs no cross-attention".into()));
            }
        };
        let (k, v, expert_pos) = match (&streams[0], cached) {
            (Some(prefix), cached) => {
                // The prefix's own self-attention, over the cached tokens and itself.
                let lp = prefix.size()[1];
                let pos = positions.f_narrow(1, 0, lp)?;
                let expert_pos = positions.f_narrow(1, lp, positions.size()[1] - lp)?;
                let layer = &self.text_model.layers[idx];
                let (q, k, v) = layer.qkv(prefix)?;
                let q = apply_rope(&q, &pos)?;
                let mut k = apply_rope(&k, &pos)?;
                let mut v = v;
                if let Some((ck, cv)) = cached {
                    k = Tensor::f_cat(&[ck, &k], 1)?;
                    v = Tensor::f_cat(&[cv, &v], 1)?;
                }
                let pmask = mask.f_narrow(1, 0, lp)?.f_narrow(2, 0, k.size()[1])?;
                outs.push(Some(eager_attention(&pmask, &q, &k, &v, self.heads, self.kv_heads)?));
                (k, v, expert_pos)
            }
            (None, Some((k, v))) => {
                (k.shallow_clone(), v.shallow_clone(), positions.shallow_clone())
            }
            (None, None) => {
                return Err(PolicyError::Input(
                    "cross-attention needs a prefix stream or a filled cache".into(),
                ));
            }
        };
        let (Some(suffix), Some(layer)) = (&streams[1], self.layer(1, idx)) else {
            outs.push(None);
            return Ok(outs);
        };
        let h = layer.input_layernorm.forward(suffix)?;
        let s = h.size();
        let a = &layer.self_attn;
        let q = a.q_proj.forward(&h)?.f_view([s[0], s[1], -1, layer.head_dim])?;
        let ks = k.size();
        let lk = ks[1];
        let flat_k = k.f_to_kind(a.k_proj.weight.kind())?.f_reshape([ks[0], lk, -1])?;
        let ek = a.k_proj.forward(&flat_k)?.f_view([ks[0], lk, -1, layer.head_dim])?;
        let flat_v = v.f_to_kind(a.v_proj.weight.kind())?.f_reshape([ks[0], lk, -1])?;
        let ev = a.v_proj.forward(&flat_v)?.f_view([ks[0], lk, -1, layer.head_dim])?;
        let (min, _) = expert_pos.f_min_dim(1, true)?;
        let epos = expert_pos.f_sub(&min)?;
        let ls = s[1];
        let rows = mask.size()[1];
        let emask = mask.f_narrow(1, rows - ls, ls)?.f_narrow(2, 0, lk)?;
        let eq = apply_rope(&q, &epos)?;
        outs.push(Some(eager_attention(&emask, &eq, &ek, &ev, self.heads, self.kv_heads)?));
        Ok(outs)
    }
}
