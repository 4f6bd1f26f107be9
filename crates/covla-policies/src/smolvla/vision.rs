//! The SigLIP-style vision tower (`vlm.model.vision_model`) and the pixel-shuffle connector
//! (`vlm.model.connector`), as transformers' SmolVLM implements them.

use super::config::VlmConfig;
use crate::nn::{Embedding, Kind, LayerNorm, Linear, ParamStore, PatchConv, Tensor};
use crate::{PolicyError, Result};

/// Multi-head self-attention with biased projections.
#[derive(Debug)]
pub struct VisionAttention {
    /// Query projection.
    pub q_proj: Linear,
    /// Key projection.
    pub k_proj: Linear,
    /// Value projection.
    pub v_proj: Linear,
    /// Output projection.
    pub out_proj: Linear,
    heads: i64,
    head_dim: i64,
}

impl VisionAttention {
    fn new(store: &mut ParamStore, path: &str, dim: i64, heads: i64) -> Result<Self> {
        let l =
            |s: &mut ParamStore, n: &str| Linear::new(s, &format!("{path}.{n}"), dim, dim, true);
        Ok(Self {
            q_proj: l(store, "q_proj")?,
            k_proj: l(store, "k_proj")?,
            v_proj: l(store, "v_proj")?,
            out_proj: l(store, "out_proj")?,
            heads,
            head_dim: dim / heads,
        })
    }

    /// x (B, N, dim) -> (B, N, dim). transformers runs SDPA here (its default attention
    /// implementation), without a mask since every patch is real.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let s = x.size();
        let (b, n) = (s[0], s[1]);
        let split = |t: Tensor| t.f_view([b, n, -1, self.head_dim])?.f_transpose(1, 2);
        let q = split(self.q_proj.forward(x)?)?;
        let k = split(self.k_proj.forward(x)?)?;
        let v = split(self.v_proj.forward(x)?)?;
        let scale = (self.head_dim as f64).powf(-0.5);
        let o = Tensor::f_scaled_dot_product_attention::<Tensor>(
            &q, &k, &v, None, 0.0, false, scale, false,
        )?;
        let o =
            o.f_transpose(1, 2)?.f_contiguous()?.f_reshape([b, n, self.heads * self.head_dim])?;
        self.out_proj.forward(&o)
    }
}

/// fc1 -> gelu (tanh approximation) -> fc2.
#[derive(Debug)]
pub struct VisionMlp {
    /// First projection.
    pub fc1: Linear,
    /// Second projection.
    pub fc2: Linear,
}

/// Pre-norm transformer block.
#[derive(Debug)]
pub struct EncoderLayer {
    /// Norm before attention.
    pub layer_norm1: LayerNorm,
    /// Attention.
    pub self_attn: VisionAttention,
    /// Norm before the MLP.
    pub layer_norm2: LayerNorm,
    /// MLP.
    pub mlp: VisionMlp,
}

impl EncoderLayer {
    /// x (B, N, dim) -> (B, N, dim).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let h = self.self_attn.forward(&self.layer_norm1.forward(x)?)?;
        let x = x.f_add(&h)?;
        let h = self.layer_norm2.forward(&x)?;
        let h = self.mlp.fc2.forward(&self.mlp.fc1.forward(&h)?.f_gelu("tanh")?)?;
        Ok(x.f_add(&h)?)
    }
}

/// `vision_model`: patch embedding + learned positions, encoder, post-LayerNorm.
#[derive(Debug)]
pub struct VisionTransformer {
    /// Conv patch embedding.
    pub patch_embedding: PatchConv,
    /// Learned position embedding, one per patch.
    pub position_embedding: Embedding,
    /// Encoder blocks.
    pub layers: Vec<EncoderLayer>,
    /// Final norm.
    pub post_layernorm: LayerNorm,
    patch: i64,
    per_side: i64,
}

impl VisionTransformer {
    /// Registers the tower under `path` (`...vlm.model.vision_model`).
    pub fn new(store: &mut ParamStore, path: &str, cfg: &VlmConfig) -> Result<Self> {
        let v = &cfg.vision_config;
        let per_side = v.image_size / v.patch_size;
        let patch_embedding = PatchConv::new(
            store,
            &format!("{path}.embeddings.patch_embedding"),
            v.num_channels,
            v.hidden_size,
            v.patch_size,
        )?;
        let position_embedding = Embedding::new(
            store,
            &format!("{path}.embeddings.position_embedding"),
            per_side * per_side,
            v.hidden_size,
        )?;
        let mut layers = Vec::new();
        for i in 0..v.num_hidden_layers {
            let p = format!("{path}.encoder.layers.{i}");
            let eps = v.layer_norm_eps;
            layers.push(EncoderLayer {
                layer_norm1: LayerNorm::new(
                    store,
                    &format!("{p}.layer_norm1"),
                    v.hidden_size,
                    eps,
                )?,
                self_attn: VisionAttention::new(
                    store,
                    &format!("{p}.self_attn"),
                    v.hidden_size,
                    v.num_attention_heads,
                )?,
                layer_norm2: LayerNorm::new(
                    store,
                    &format!("{p}.layer_norm2"),
                    v.hidden_size,
                    eps,
                )?,
                mlp: VisionMlp {
                    fc1: Linear::new(
                        store,
                        &format!("{p}.mlp.fc1"),
                        v.hidden_size,
                        v.intermediate_size,
                        true,
                    )?,
                    fc2: Linear::new(
                        store,
                        &format!("{p}.mlp.fc2"),
                        v.intermediate_size,
                        v.hidden_size,
                        true,
                    )?,
                },
            });
        }
        let post_layernorm = LayerNorm::new(
            store,
            &format!("{path}.post_layernorm"),
            v.hidden_size,
            v.layer_norm_eps,
        )?;
        Ok(Self {
            patch_embedding,
            position_embedding,
            layers,
            post_layernorm,
            patch: v.patch_size,
            per_side,
        })
    }

    /// pixels (B, C, H, W) in [-1, 1] -> (B, N, vision_hidden) with N = (H/patch)·(W/patch).
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        let s = pixels.size();
        let (b, h, w) = (s[0], s[2], s[3]);
        let (nh, nw) = (h / self.patch, w / self.patch);
        if nh > self.per_side || nw > self.per_side {
            return Err(PolicyError::Input(format!(
                "image {h}x{w} has more patches than the {0}x{0} position table",
                self.per_side
            )));
        }
        let x = pixels.f_to_kind(self.patch_embedding.weight.kind())?;
        let x = self.patch_embedding.forward(&x)?.f_flatten(2, -1)?.f_transpose(1, 2)?;
        let ids = position_ids(nh, nw, self.per_side, x.device())?.f_expand([b, nh * nw], false)?;
        let mut x = x.f_add(&self.position_embedding.forward(&ids)?)?;
        for l in &self.layers {
            x = l.forward(&x)?;
        }
        self.post_layernorm.forward(&x)
    }
}

/// transformers' bucketised position ids for an nh x nw patch grid on a per_side² table
/// (the identity when the image fills the table).
fn position_ids(nh: i64, nw: i64, per_side: i64, dev: tch::Device) -> Result<Tensor> {
    let step = 1.0 / per_side as f64;
    let boundaries = Tensor::f_arange_start_step(step, 1.0, step, (Kind::Float, dev))?;
    let coords = |n: i64| -> Result<Tensor> {
        let idx = Tensor::f_arange(n, (Kind::Float, dev))?;
        let steps = Tensor::f_from_slice(&[1.0f32 / n as f32])?.f_to_device(dev)?;
        let c = idx.f_mul(&steps)?.f_clamp_max(1.0 - 1e-6)?;
        Ok(c.f_bucketize(&boundaries, false, true)?)
    };
    let bh = coords(nh)?;
    let bw = coords(nw)?;
    let ids = bh.f_unsqueeze(1)?.f_mul_scalar(per_side)?.f_add(&bw.f_unsqueeze(0)?)?;
    Ok(ids.f_reshape([1, -1])?)
}

/// `connector`: pixel shuffle by `scale`, then a bias-free projection to the text width.
#[derive(Debug)]
pub struct Connector {
    /// `modality_projection.proj`.
    pub proj: Linear,
    scale: i64,
}

impl Connector {
    /// Registers `path.modality_projection.proj`.
    pub fn new(store: &mut ParamStore, path: &str, cfg: &VlmConfig) -> Result<Self> {
        let s = cfg.scale_factor;
        let proj = Linear::new(
            store,
            &format!("{path}.modality_projection.proj"),
            cfg.vision_config.hidden_size * s * s,
            cfg.text_config.hidden_size,
            false,
        )?;
        Ok(Self { proj, scale: s })
    }

    /// x (B, N, C) -> (B, N/scale², text_hidden).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let sz = x.size();
        let (b, seq, c) = (sz[0], sz[1], sz[2]);
        let side = (seq as f64).sqrt() as i64;
        let s = self.scale;
        let x = x.f_view([b, side, side, c])?;
        let x = x.f_view([b, side, side / s, c * s])?;
        let x = x.f_permute([0, 2, 1, 3])?;
        let x = x.f_reshape([b, side / s, side / s, c * s * s])?;
        let x = x.f_permute([0, 2, 1, 3])?;
        let x = x.f_reshape([b, seq / (s * s), c * s * s])?;
        self.proj.forward(&x)
    }
}
