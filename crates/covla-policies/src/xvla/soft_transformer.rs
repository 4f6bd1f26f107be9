//! `SoftPromptedTransformer` (`model.transformer`): domain-aware action encoder and decoder,
//! projected VLM streams, learned positions, per-domain soft prompts, pre-LN blocks.

use super::config::XVlaConfig;
use crate::nn::{Init, LayerNorm, Linear, ParamStore, Tensor};
use crate::{PolicyError, Result};

const LN_EPS: f64 = 1e-5;
/// Attention and MLP dropout of the blocks (hard-coded in LeRobot).
const DROPOUT: f64 = 0.1;

fn xavier(fan_in: i64, fan_out: i64) -> Init {
    Init::Uniform((6.0 / (fan_in + fan_out).max(1) as f64).sqrt())
}

fn linear(store: &mut ParamStore, path: &str, inp: i64, out: i64) -> Result<Linear> {
    Linear::with_init(store, path, inp, out, true, xavier(inp, out), Init::Zeros)
}

/// `timestep_embedding`: t (B,) -> (B, dim) as [cos(t·f), sin(t·f)], f_j = exp(−ln(max)·j/half),
/// a zero column appended for odd `dim`.
pub fn timestep_embedding(t: &Tensor, dim: i64, max_period: f64) -> Result<Tensor> {
    let half = dim / 2;
    let freqs = Tensor::f_arange(half, (t.kind(), t.device()))?
        .f_mul_scalar(-max_period.ln())?
        .f_div_scalar(half.max(1) as f64)?
        .f_exp()?;
    let args = t.f_unsqueeze(1)?.f_mul(&freqs.f_unsqueeze(0)?)?;
    let e = Tensor::f_cat(&[args.f_cos()?, args.f_sin()?], -1)?;
    if dim % 2 == 1 {
        let z = e.f_narrow(1, 0, 1)?.f_zeros_like()?;
        Ok(Tensor::f_cat(&[e, z], -1)?)
    } else {
        Ok(e)
    }
}

/// `DomainAwareLinear`: per-sample weights `fc[d]` viewed as (in, out) and bias `bias[d]`.
#[derive(Debug)]
pub struct DomainAwareLinear {
    /// Weight table, (num_domains, in·out).
    pub fc: Tensor,
    /// Bias table, (num_domains, out).
    pub bias: Tensor,
    inp: i64,
    out: i64,
}

impl DomainAwareLinear {
    fn new(store: &mut ParamStore, path: &str, inp: i64, out: i64, domains: i64) -> Result<Self> {
        let fc = store.var(
            &format!("{path}.fc.weight"),
            &[domains, inp * out],
            xavier(inp * out, domains),
        )?;
        let bias = store.var(&format!("{path}.bias.weight"), &[domains, out], Init::Zeros)?;
        Ok(Self { fc, bias, inp, out })
    }

    /// x (B, T, in) or (B, in), domain (B,) -> (B, T, out) or (B, out).
    pub fn forward(&self, x: &Tensor, domain: &Tensor) -> Result<Tensor> {
        let b = domain.size()[0];
        let squeeze = x.dim() == 2;
        let x = if squeeze { x.f_unsqueeze(1)? } else { x.shallow_clone() };
        let w = Tensor::f_embedding(&self.fc, domain, -1, false, false)?
            .f_view([b, self.inp, self.out])?;
        let bias =
            Tensor::f_embedding(&self.bias, domain, -1, false, false)?.f_view([b, 1, self.out])?;
        let y = x.f_matmul(&w)?.f_add(&bias)?;
        if squeeze { Ok(y.f_squeeze_dim(1)?) } else { Ok(y) }
    }
}

/// A projection of the VLM streams: shared or per domain (`use_hetero_proj`).
#[derive(Debug)]
pub enum Proj {
    /// nn.Linear.
    Shared(Linear),
    /// DomainAwareLinear.
    Hetero(DomainAwareLinear),
}

impl Proj {
    fn forward(&self, x: &Tensor, domain: &Tensor) -> Result<Tensor> {
        match self {
            Self::Shared(l) => l.forward(x),
            Self::Hetero(l) => l.forward(x, domain),
        }
    }
}

/// timm-style `Attention` with fused qkv (bias) and SDPA.
#[derive(Debug)]
pub struct Attention {
    /// H -> 3H.
    pub qkv: Linear,
    /// H -> H.
    pub proj: Linear,
    heads: i64,
}

/// `Mlp`: fc1, tanh-GELU, dropout, fc2, dropout.
#[derive(Debug)]
pub struct Mlp {
    /// H -> H·ratio.
    pub fc1: Linear,
    /// H·ratio -> H.
    pub fc2: Linear,
}

/// Pre-LN `TransformerBlock`.
#[derive(Debug)]
pub struct Block {
    /// Norm before attention.
    pub norm1: LayerNorm,
    /// Norm before the MLP.
    pub norm2: LayerNorm,
    /// Self-attention (unmasked).
    pub attn: Attention,
    /// MLP.
    pub mlp: Mlp,
}

impl Block {
    /// x (B, L, H) -> (B, L, H).
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let [b, l, h] = x.size()[..] else {
            return Err(PolicyError::Input(format!("block input {:?}", x.size())));
        };
        let heads = self.attn.heads;
        let hd = h / heads;
        let qkv = self
            .attn
            .qkv
            .forward(&self.norm1.forward(x)?)?
            .f_reshape([b, l, 3, heads, hd])?
            .f_permute([2, 0, 3, 1, 4])?;
        let (q, k, v) = (qkv.f_select(0, 0)?, qkv.f_select(0, 1)?, qkv.f_select(0, 2)?);
        let p = if train { DROPOUT } else { 0.0 };
        let a = Tensor::f_scaled_dot_product_attention::<&Tensor>(
            &q, &k, &v, None, p, false, None, false,
        )?;
        let a = self.attn.proj.forward(&a.f_transpose(1, 2)?.f_reshape([b, l, h])?)?;
        let x = x.f_add(&a)?;
        let m = self
            .mlp
            .fc1
            .forward(&self.norm2.forward(&x)?)?
            .f_gelu("tanh")?
            .f_dropout(DROPOUT, train)?;
        let m = self.mlp.fc2.forward(&m)?.f_dropout(DROPOUT, train)?;
        Ok(x.f_add(&m)?)
    }
}

/// `SoftPromptedTransformer`.
#[derive(Debug)]
pub struct SoftPromptedTransformer {
    /// Blocks.
    pub blocks: Vec<Block>,
    /// VLM features -> H.
    pub vlm_proj: Proj,
    /// Auxiliary views -> H.
    pub aux_visual_proj: Proj,
    /// Learned positions, (1, max_len_seq, H).
    pub pos_emb: Tensor,
    /// Final norm of the action tokens.
    pub norm: LayerNorm,
    /// [action, proprio, time] -> H.
    pub action_encoder: DomainAwareLinear,
    /// H -> action.
    pub action_decoder: DomainAwareLinear,
    /// Soft prompts, (num_domains, len·H), when len > 0.
    pub soft_prompt_hub: Option<Tensor>,
    hidden: i64,
    len_soft_prompts: i64,
    dim_time: i64,
}

/// The transformer's inputs beyond the VLM outputs.
#[derive(Debug)]
pub struct ActionInputs<'a> {
    /// Domain ids, (B,) int64.
    pub domain_id: &'a Tensor,
    /// Noisy action after the space's preprocess, (B, chunk, dim_action).
    pub action_with_noise: &'a Tensor,
    /// Proprio after preprocess, (B, dim_proprio).
    pub proprio: &'a Tensor,
    /// Time, (B,).
    pub t: &'a Tensor,
}

impl SoftPromptedTransformer {
    /// Registers `model.transformer.*`.
    pub fn new(
        store: &mut ParamStore,
        c: &XVlaConfig,
        multi_modal: i64,
        dim_action: i64,
        dim_proprio: i64,
    ) -> Result<Self> {
        let p = "model.transformer";
        let h = c.hidden_size;
        let hidden_mlp = (h as f64 * c.mlp_ratio) as i64;
        let mut blocks = Vec::new();
        for i in 0..c.depth {
            let b = format!("{p}.blocks.{i}");
            blocks.push(Block {
                norm1: LayerNorm::new(store, &format!("{b}.norm1"), h, LN_EPS)?,
                norm2: LayerNorm::new(store, &format!("{b}.norm2"), h, LN_EPS)?,
                attn: Attention {
                    qkv: linear(store, &format!("{b}.attn.qkv"), h, 3 * h)?,
                    proj: linear(store, &format!("{b}.attn.proj"), h, h)?,
                    heads: c.num_heads,
                },
                mlp: Mlp {
                    fc1: linear(store, &format!("{b}.mlp.fc1"), h, hidden_mlp)?,
                    fc2: linear(store, &format!("{b}.mlp.fc2"), hidden_mlp, h)?,
                },
            });
        }
        let d = c.num_domains;
        let (vlm_proj, aux_visual_proj) = if c.use_hetero_proj {
            (
                Proj::Hetero(DomainAwareLinear::new(
                    store,
                    &format!("{p}.vlm_proj"),
                    multi_modal,
                    h,
                    d,
                )?),
                Proj::Hetero(DomainAwareLinear::new(
                    store,
                    &format!("{p}.aux_visual_proj"),
                    multi_modal,
                    h,
                    d,
                )?),
            )
        } else {
            (
                Proj::Shared(linear(store, &format!("{p}.vlm_proj"), multi_modal, h)?),
                Proj::Shared(linear(store, &format!("{p}.aux_visual_proj"), multi_modal, h)?),
            )
        };
        let pos_emb =
            store.var(&format!("{p}.pos_emb"), &[1, c.max_len_seq, h], Init::Normal(0.02))?;
        let norm = LayerNorm::new(store, &format!("{p}.norm"), h, LN_EPS)?;
        let action_encoder = DomainAwareLinear::new(
            store,
            &format!("{p}.action_encoder"),
            dim_action + c.dim_time + dim_proprio,
            h,
            d,
        )?;
        let action_decoder =
            DomainAwareLinear::new(store, &format!("{p}.action_decoder"), h, dim_action, d)?;
        let soft_prompt_hub = if c.len_soft_prompts > 0 {
            Some(store.var(
                &format!("{p}.soft_prompt_hub.weight"),
                &[d, c.len_soft_prompts * h],
                Init::Normal(0.02),
            )?)
        } else {
            None
        };
        Ok(Self {
            blocks,
            vlm_proj,
            aux_visual_proj,
            pos_emb,
            norm,
            action_encoder,
            action_decoder,
            soft_prompt_hub,
            hidden: h,
            len_soft_prompts: c.len_soft_prompts,
            dim_time: c.dim_time,
        })
    }

    /// The predicted clean action, (B, chunk, dim_action).
    pub fn forward(
        &self,
        inputs: &ActionInputs<'_>,
        vlm_features: &Tensor,
        aux_visual_inputs: &Tensor,
        train: bool,
    ) -> Result<Tensor> {
        let a = inputs.action_with_noise;
        let [b, n, _] = a.size()[..] else {
            return Err(PolicyError::Input(format!("noisy action {:?}", a.size())));
        };
        let dom = inputs.domain_id;
        let time = timestep_embedding(inputs.t, self.dim_time, 100.0)?;
        let time_tokens = time.f_unsqueeze(1)?.f_expand([b, n, self.dim_time], false)?;
        let p = inputs.proprio;
        let proprio_tokens = p.f_unsqueeze(1)?.f_expand([b, n, p.size()[1]], false)?;
        let tokens = Tensor::f_cat(&[a.shallow_clone(), proprio_tokens, time_tokens], -1)?;
        let x = self.action_encoder.forward(&tokens, dom)?;
        let x = Tensor::f_cat(
            &[
                x,
                self.vlm_proj.forward(vlm_features, dom)?,
                self.aux_visual_proj.forward(aux_visual_inputs, dom)?,
            ],
            1,
        )?;
        let l = x.size()[1];
        let max = self.pos_emb.size()[1];
        if l > max {
            return Err(PolicyError::Input(format!(
                "sequence length {l} exceeds max_len_seq={max}"
            )));
        }
        let mut x = x.f_add(&self.pos_emb.f_narrow(1, 0, l)?)?;
        if let Some(hub) = &self.soft_prompt_hub {
            let sp = Tensor::f_embedding(hub, dom, -1, false, false)?.f_view([
                b,
                self.len_soft_prompts,
                self.hidden,
            ])?;
            x = Tensor::f_cat(&[x, sp], 1)?;
        }
        for block in &self.blocks {
            x = block.forward(&x, train)?;
        }
        self.action_decoder.forward(&self.norm.forward(&x.f_narrow(1, 0, n)?)?, dom)
    }

    /// Every nn.Linear of the transformer (LoRA targets; DomainAwareLinear tables are not).
    pub fn linears_mut(&mut self) -> Vec<&mut Linear> {
        let mut out = Vec::new();
        for b in &mut self.blocks {
            out.extend([&mut b.attn.qkv, &mut b.attn.proj, &mut b.mlp.fc1, &mut b.mlp.fc2]);
        }
        for p in [&mut self.vlm_proj, &mut self.aux_visual_proj] {
            if let Proj::Shared(l) = p {
                out.push(l);
            }
        }
        out
    }
}
