//! Llama decoder layers: the VLM text model (`vlm.model.text_model`) and the action expert
//! (`lm_expert`). SmolVLA drives their attention itself (see `vlm_with_expert.rs`); these
//! structs hold the weights and run norms, projections and MLPs.

use super::config::TextConfig;
use crate::Result;
use crate::nn::{Embedding, Linear, ParamStore, RmsNorm, Tensor};

/// `self_attn`: q/k/v/o projections (attention itself is SmolVLA's).
#[derive(Debug)]
pub struct Attention {
    /// (hidden -> heads·head_dim).
    pub q_proj: Linear,
    /// (hidden or VLM kv width -> kv_heads·head_dim).
    pub k_proj: Linear,
    /// (hidden or VLM kv width -> kv_heads·head_dim).
    pub v_proj: Linear,
    /// (heads·head_dim -> hidden).
    pub o_proj: Linear,
}

/// `mlp`: down(silu(gate(x)) ⊙ up(x)).
#[derive(Debug)]
pub struct Mlp {
    /// Gate projection.
    pub gate_proj: Linear,
    /// Up projection.
    pub up_proj: Linear,
    /// Down projection.
    pub down_proj: Linear,
}

impl Mlp {
    /// x (..., hidden) -> (..., hidden).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let g = self.gate_proj.forward(x)?.f_silu()?;
        self.down_proj.forward(&g.f_mul(&self.up_proj.forward(x)?)?)
    }
}

/// One decoder layer.
#[derive(Debug)]
pub struct DecoderLayer {
    /// Norm before attention.
    pub input_layernorm: RmsNorm,
    /// Projections.
    pub self_attn: Attention,
    /// Norm before the MLP.
    pub post_attention_layernorm: RmsNorm,
    /// MLP.
    pub mlp: Mlp,
    /// Head width.
    pub head_dim: i64,
}

/// Shapes of one decoder layer.
#[derive(Debug, Clone, Copy)]
pub struct LayerDims {
    /// Residual width.
    pub hidden: i64,
    /// MLP width.
    pub intermediate: i64,
    /// Query heads.
    pub heads: i64,
    /// Key/value heads.
    pub kv_heads: i64,
    /// Head width.
    pub head_dim: i64,
    /// Input width of k_proj/v_proj (hidden, or the VLM's kv width in cross-attention layers).
    pub kv_in: i64,
    /// Biased attention projections.
    pub attention_bias: bool,
    /// Biased MLP projections.
    pub mlp_bias: bool,
    /// RMSNorm epsilon.
    pub eps: f64,
}

impl DecoderLayer {
    /// Registers a layer under `path` (`...layers.{i}`).
    pub fn new(store: &mut ParamStore, path: &str, d: LayerDims) -> Result<Self> {
        let p = |n: &str| format!("{path}.{n}");
        let ab = d.attention_bias;
        let qd = d.heads * d.head_dim;
        let kvd = d.kv_heads * d.head_dim;
        Ok(Self {
            input_layernorm: RmsNorm::new(store, &p("input_layernorm"), d.hidden, d.eps)?,
            self_attn: Attention {
                q_proj: Linear::new(store, &p("self_attn.q_proj"), d.hidden, qd, ab)?,
                k_proj: Linear::new(store, &p("self_attn.k_proj"), d.kv_in, kvd, ab)?,
                v_proj: Linear::new(store, &p("self_attn.v_proj"), d.kv_in, kvd, ab)?,
                o_proj: Linear::new(store, &p("self_attn.o_proj"), qd, d.hidden, ab)?,
            },
            post_attention_layernorm: RmsNorm::new(
                store,
                &p("post_attention_layernorm"),
                d.hidden,
                d.eps,
            )?,
            mlp: Mlp {
                gate_proj: Linear::new(
                    store,
                    &p("mlp.gate_proj"),
                    d.hidden,
                    d.intermediate,
                    d.mlp_bias,
                )?,
                up_proj: Linear::new(
                    store,
                    &p("mlp.up_proj"),
                    d.hidden,
                    d.intermediate,
                    d.mlp_bias,
                )?,
                down_proj: Linear::new(
                    store,
                    &p("mlp.down_proj"),
                    d.intermediate,
                    d.hidden,
                    d.mlp_bias,
                )?,
            },
            head_dim: d.head_dim,
        })
    }

    /// The part after attention: o_proj, residual, post-norm, MLP, residual.
    /// att (B, L, heads·head_dim), residual (B, L, hidden) -> (B, L, hidden).
    pub fn finish(&self, att: &Tensor, residual: &Tensor) -> Result<Tensor> {
        let att = att.f_to_kind(self.self_attn.o_proj.weight.kind())?;
        let h = self.self_attn.o_proj.forward(&att)?.f_add(residual)?;
        let m = self.mlp.forward(&self.post_attention_layernorm.forward(&h)?)?;
        Ok(m.f_add(&h)?)
    }

    /// Normed input projected to (q, k, v), each (B, L, heads or kv_heads, head_dim).
    pub fn qkv(&self, x: &Tensor) -> Result<(Tensor, Tensor, Tensor)> {
        let h = self.input_layernorm.forward(x)?;
        let s = h.size();
        let shape = [s[0], s[1], -1, self.head_dim];
        let a = &self.self_attn;
        Ok((
            a.q_proj.forward(&h)?.f_view(shape)?,
            a.k_proj.forward(&h)?.f_view(shape)?,
            a.v_proj.forward(&h)?.f_view(shape)?,
        ))
    }
}

/// `text_model`: token embeddings, the kept layers, final norm.
#[derive(Debug)]
pub struct TextModel {
    /// Token embeddings.
    pub embed_tokens: Embedding,
    /// The first num_vlm_layers layers.
    pub layers: Vec<DecoderLayer>,
    /// Final norm.
    pub norm: RmsNorm,
}

impl TextModel {
    /// Registers the text model under `path`, keeping `num_layers` layers.
    pub fn new(
        store: &mut ParamStore,
        path: &str,
        c: &TextConfig,
        num_layers: i64,
    ) -> Result<Self> {
        let embed_tokens =
            Embedding::new(store, &format!("{path}.embed_tokens"), c.vocab_size, c.hidden_size)?;
        let d = LayerDims {
            hidden: c.hidden_size,
            intermediate: c.intermediate_size,
            heads: c.num_attention_heads,
            kv_heads: c.kv_heads(),
            head_dim: c.head_dim(),
            kv_in: c.hidden_size,
            attention_bias: c.attention_bias,
            mlp_bias: c.mlp_bias,
            eps: c.rms_norm_eps,
        };
        let layers = (0..num_layers)
            .map(|i| DecoderLayer::new(store, &format!("{path}.layers.{i}"), d))
            .collect::<Result<Vec<_>>>()?;
        let norm = RmsNorm::new(store, &format!("{path}.norm"), c.hidden_size, c.rms_norm_eps)?;
        Ok(Self { embed_tokens, layers, norm })
    }
}
