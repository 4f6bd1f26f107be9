//! BART's encoder (`model.vlm.language_model`), the only half of Florence-2's language model
//! X-VLA keeps: learned positions with BART's offset of 2, post-LN layers.

use super::config::{Activation, BartConfig, activation};
use crate::nn::{Init, LayerNorm, Linear, ParamStore, Tensor};
use crate::{PolicyError, Result};

const LN_EPS: f64 = 1e-5;
const STD: f64 = 0.02;
/// BART's learned positions start at row 2.
const POS_OFFSET: i64 = 2;

fn linear(store: &mut ParamStore, path: &str, inp: i64, out: i64) -> Result<Linear> {
    Linear::with_init(store, path, inp, out, true, Init::Normal(STD), Init::Zeros)
}

/// `BartAttention` (encoder self-attention, no mask).
#[derive(Debug)]
pub struct SelfAttention {
    /// Query.
    pub q_proj: Linear,
    /// Key.
    pub k_proj: Linear,
    /// Value.
    pub v_proj: Linear,
    /// Output.
    pub out_proj: Linear,
    heads: i64,
    dropout: f64,
}

impl SelfAttention {
    /// x (B, L, D) -> (B, L, D).
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let [b, l, d] = x.size()[..] else {
            return Err(PolicyError::Input(format!("BART attention input {:?}", x.size())));
        };
        let hd = d / self.heads;
        let split = |t: Tensor| -> Result<Tensor> {
            Ok(t.f_view([b, l, self.heads, hd])?.f_transpose(1, 2)?)
        };
        let q = split(self.q_proj.forward(x)?)?;
        let k = split(self.k_proj.forward(x)?)?;
        let v = split(self.v_proj.forward(x)?)?;
        let p = if train { self.dropout } else { 0.0 };
        let o = Tensor::f_scaled_dot_product_attention::<&Tensor>(
            &q,
            &k,
            &v,
            None,
            p,
            false,
            (hd as f64).powf(-0.5),
            false,
        )?;
        let o = o.f_transpose(1, 2)?.f_reshape([b, l, d])?;
        self.out_proj.forward(&o)
    }
}

/// `BartEncoderLayer` (post-LN).
#[derive(Debug)]
pub struct EncoderLayer {
    /// Self-attention.
    pub self_attn: SelfAttention,
    /// Norm after the attention residual.
    pub self_attn_layer_norm: LayerNorm,
    /// FFN in.
    pub fc1: Linear,
    /// FFN out.
    pub fc2: Linear,
    /// Norm after the FFN residual.
    pub final_layer_norm: LayerNorm,
}

/// `BartEncoder` with its token table (tied with `shared`).
#[derive(Debug)]
pub struct BartEncoder {
    /// Token embeddings, (vocab, D): `encoder.embed_tokens.weight`, the same tensor as `shared`.
    pub embed_tokens: Tensor,
    /// Learned positions, (max_positions + 2, D).
    pub embed_positions: Tensor,
    /// Norm of the embedded input.
    pub layernorm_embedding: LayerNorm,
    /// Layers.
    pub layers: Vec<EncoderLayer>,
    config: BartConfig,
    act: Activation,
}

/// Key of the tied token table in the store (the name LeRobot's `model.safetensors` keeps).
pub const EMBED_TOKENS: &str = "model.vlm.language_model.encoder.embed_tokens.weight";
/// The alias `save_model` drops and `from_pretrained` restores.
pub const SHARED: &str = "model.vlm.language_model.shared.weight";

impl BartEncoder {
    /// Registers `{path}.encoder.*` (`path` = `model.vlm.language_model`).
    pub fn new(store: &mut ParamStore, path: &str, c: &BartConfig) -> Result<Self> {
        let d = c.d_model;
        let p = format!("{path}.encoder");
        let embed_tokens = store.var(EMBED_TOKENS, &[c.vocab_size, d], Init::Normal(STD))?;
        let embed_positions = store.var(
            &format!("{p}.embed_positions.weight"),
            &[c.max_position_embeddings + POS_OFFSET, d],
            Init::Normal(STD),
        )?;
        let layernorm_embedding =
            LayerNorm::new(store, &format!("{p}.layernorm_embedding"), d, LN_EPS)?;
        let mut layers = Vec::new();
        for i in 0..c.encoder_layers {
            let l = format!("{p}.layers.{i}");
            let a = format!("{l}.self_attn");
            layers.push(EncoderLayer {
                self_attn: SelfAttention {
                    k_proj: linear(store, &format!("{a}.k_proj"), d, d)?,
                    v_proj: linear(store, &format!("{a}.v_proj"), d, d)?,
                    q_proj: linear(store, &format!("{a}.q_proj"), d, d)?,
                    out_proj: linear(store, &format!("{a}.out_proj"), d, d)?,
                    heads: c.encoder_attention_heads,
                    dropout: c.attention_dropout,
                },
                self_attn_layer_norm: LayerNorm::new(
                    store,
                    &format!("{l}.self_attn_layer_norm"),
                    d,
                    LN_EPS,
                )?,
                fc1: linear(store, &format!("{l}.fc1"), d, c.encoder_ffn_dim)?,
                fc2: linear(store, &format!("{l}.fc2"), c.encoder_ffn_dim, d)?,
                final_layer_norm: LayerNorm::new(
                    store,
                    &format!("{l}.final_layer_norm"),
                    d,
                    LN_EPS,
                )?,
            });
        }
        let act = activation(&c.activation_function).map_err(PolicyError::Config)?;
        Ok(Self {
            embed_tokens,
            embed_positions,
            layernorm_embedding,
            layers,
            config: c.clone(),
            act,
        })
    }

    /// `shared(ids)`: ids (B, L) int64 -> (B, L, D), scaled by sqrt(D) with `scale_embedding`.
    pub fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        let vocab = self.config.vocab_size;
        if ids.numel() > 0 {
            let (lo, hi) = (ids.f_min()?.f_int64_value(&[])?, ids.f_max()?.f_int64_value(&[])?);
            if lo < 0 || hi >= vocab {
                return Err(PolicyError::Input(format!(
                    "token ids span [{lo}, {hi}], outside the vocabulary of {vocab}"
                )));
            }
        }
        let e =
            Tensor::f_embedding(&self.embed_tokens, ids, self.config.pad_token_id, false, false)?;
        if self.config.scale_embedding {
            Ok(e.f_mul_scalar((self.config.d_model as f64).sqrt())?)
        } else {
            Ok(e)
        }
    }

    /// The encoder on embeddings with an all-ones mask: (B, L, D) -> (B, L, D).
    pub fn forward(&self, embeds: &Tensor, train: bool) -> Result<Tensor> {
        let l = embeds.size()[1];
        let max = self.config.max_position_embeddings;
        if l > max {
            return Err(PolicyError::Input(format!(
                "{l} encoder tokens (image tokens of view 0 and the prompt) exceed BART's \
                 max_position_embeddings {max}"
            )));
        }
        let pos = self.embed_positions.f_narrow(0, POS_OFFSET, l)?;
        let h = embeds.f_add(&pos.f_to_kind(embeds.kind())?)?;
        let mut h = self.layernorm_embedding.forward(&h)?.f_dropout(self.config.dropout, train)?;
        // LayerDrop draws one number per layer; 0 (the default) keeps every layer.
        for layer in &self.layers {
            if train
                && self.config.encoder_layerdrop > 0.0
                && Tensor::f_rand([], (tch::Kind::Float, tch::Device::Cpu))?.f_double_value(&[])?
                    < self.config.encoder_layerdrop
            {
                continue;
            }
            let a = layer.self_attn.forward(&h, train)?.f_dropout(self.config.dropout, train)?;
            h = layer.self_attn_layer_norm.forward(&h.f_add(&a)?)?;
            let f = self
                .act
                .apply(&layer.fc1.forward(&h)?)?
                .f_dropout(self.config.activation_dropout, train)?;
            let f = layer.fc2.forward(&f)?.f_dropout(self.config.dropout, train)?;
            h = layer.final_layer_norm.forward(&h.f_add(&f)?)?;
        }
        Ok(h)
    }

    /// Every Linear of the encoder (LoRA targets).
    pub fn linears_mut(&mut self) -> Vec<&mut Linear> {
        let mut out = Vec::new();
        for l in &mut self.layers {
            let a = &mut l.self_attn;
            out.extend([&mut a.k_proj, &mut a.v_proj, &mut a.q_proj, &mut a.out_proj]);
            out.push(&mut l.fc1);
            out.push(&mut l.fc2);
        }
        out
    }
}
