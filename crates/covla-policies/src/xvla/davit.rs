//! Florence-2's DaViT vision tower (`model.vlm.vision_tower`) as transformers 5.5.4 implements
//! it: per stage a conv stem, then blocks of a spatial (window attention) and a channel
//! (grouped channel attention) sub-block, each with depth-wise conv position encoding.

use super::config::{Activation, DavitConfig, activation};
use crate::nn::{Conv2d, Init, Kind, LayerNorm, Linear, ParamStore, Tensor};
use crate::{PolicyError, Result};

const LN_EPS: f64 = 1e-5;
const STD: f64 = 0.02;

fn linear(store: &mut ParamStore, path: &str, inp: i64, out: i64, bias: bool) -> Result<Linear> {
    Linear::with_init(store, path, inp, out, bias, Init::Normal(STD), Init::Zeros)
}

/// Stochastic depth: in training, zero whole samples with probability `p`, scale the rest.
pub(crate) fn drop_path(x: &Tensor, p: f64, train: bool) -> Result<Tensor> {
    if p == 0.0 || !train {
        return Ok(x.shallow_clone());
    }
    let keep = 1.0 - p;
    let mut shape = vec![x.size()[0]];
    shape.extend(std::iter::repeat_n(1, x.dim() - 1));
    let mask = Tensor::f_rand(&shape, (x.kind(), x.device()))?.f_add_scalar(keep)?.f_floor()?;
    Ok(x.f_div_scalar(keep)?.f_mul(&mask)?)
}

/// `Florence2VisionConvEmbed`: LayerNorm before or after a strided conv.
#[derive(Debug)]
pub struct ConvEmbed {
    /// The conv.
    pub conv: Conv2d,
    /// The norm (over input channels when `pre_norm`).
    pub norm: LayerNorm,
    pre_norm: bool,
}

fn channels_last_norm(norm: &LayerNorm, x: &Tensor) -> Result<Tensor> {
    Ok(norm.forward(&x.f_permute([0, 2, 3, 1])?)?.f_permute([0, 3, 1, 2])?)
}

impl ConvEmbed {
    fn new(store: &mut ParamStore, path: &str, c: &DavitConfig, s: usize) -> Result<Self> {
        let inp = if s == 0 { c.in_channels } else { c.embed_dim[s - 1] };
        let out = c.embed_dim[s];
        let conv = Conv2d::new(
            store,
            &format!("{path}.conv"),
            inp,
            out,
            c.patch_size[s],
            c.patch_stride[s],
            c.patch_padding[s],
            1,
        )?;
        let pre_norm = c.patch_prenorm[s];
        let norm = LayerNorm::new(
            store,
            &format!("{path}.norm"),
            if pre_norm { inp } else { out },
            LN_EPS,
        )?;
        Ok(Self { conv, norm, pre_norm })
    }

    /// x (B, in, H, W) -> (B, out, H', W').
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = if self.pre_norm { channels_last_norm(&self.norm, x)? } else { x.shallow_clone() };
        let x = self.conv.forward(&x)?;
        if self.pre_norm { Ok(x) } else { channels_last_norm(&self.norm, &x) }
    }
}

/// `Florence2VisionMLP`.
#[derive(Debug)]
pub struct Mlp {
    /// dim -> dim·ratio.
    pub fc1: Linear,
    /// dim·ratio -> dim.
    pub fc2: Linear,
    act: Activation,
}

impl Mlp {
    fn new(store: &mut ParamStore, path: &str, c: &DavitConfig, dim: i64) -> Result<Self> {
        let hidden = (dim as f64 * c.mlp_ratio) as i64;
        let act = activation(&c.activation_function).map_err(PolicyError::Config)?;
        Ok(Self {
            fc1: linear(store, &format!("{path}.fc1"), dim, hidden, true)?,
            fc2: linear(store, &format!("{path}.fc2"), hidden, dim, true)?,
            act,
        })
    }

    /// x (..., dim) -> (..., dim).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.act.apply(&self.fc1.forward(x)?)?)
    }
}

/// `Florence2VisionWindowAttention`: multi-head attention inside non-overlapping windows of
/// the (right/bottom zero-padded) feature map.
#[derive(Debug)]
pub struct WindowAttention {
    /// dim -> 3·dim.
    pub qkv: Linear,
    /// dim -> dim.
    pub proj: Linear,
    window: i64,
    heads: i64,
}

impl WindowAttention {
    /// x (B, H, W, C) -> (B, H·W, C).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let [b, h, w, c] = x.size()[..] else {
            return Err(PolicyError::Input(format!("window attention input {:?}", x.size())));
        };
        let ws = self.window;
        let pad_r = (ws - w % ws) % ws;
        let pad_b = (ws - h % ws) % ws;
        let x = x.f_constant_pad_nd([0, 0, 0, pad_r, 0, pad_b])?;
        let (hp, wp) = (h + pad_b, w + pad_r);
        let win = x
            .f_view([b, hp / ws, ws, wp / ws, ws, c])?
            .f_permute([0, 1, 3, 2, 4, 5])?
            .f_contiguous()?
            .f_view([-1, ws * ws, c])?;
        let nw = win.size()[0];
        let t = ws * ws;
        let hd = c / self.heads;
        let qkv = self
            .qkv
            .forward(&win)?
            .f_reshape([nw, t, 3, self.heads, hd])?
            .f_permute([2, 0, 3, 1, 4])?;
        let (q, k, v) = (qkv.f_select(0, 0)?, qkv.f_select(0, 1)?, qkv.f_select(0, 2)?);
        let scale = (hd as f64).powf(-0.5);
        let o = Tensor::f_scaled_dot_product_attention::<&Tensor>(
            &q, &k, &v, None, 0.0, false, scale, false,
        )?;
        let o = o.f_transpose(1, 2)?.f_contiguous()?.f_view([nw, t, c])?;
        let o = self.proj.forward(&o)?;
        let o = o
            .f_view([-1, hp / ws, wp / ws, ws, ws, c])?
            .f_permute([0, 1, 3, 2, 4, 5])?
            .f_contiguous()?
            .f_view([-1, hp, wp, c])?;
        let o = o.f_narrow(1, 0, h)?.f_narrow(2, 0, w)?.f_contiguous()?;
        Ok(o.f_view([b, h * w, c])?)
    }
}

/// `Florence2VisionChannelAttention`: attention between channels within groups, the tokens
/// acting as features (scale N^-1/2).
#[derive(Debug)]
pub struct ChannelAttention {
    /// dim -> 3·dim.
    pub qkv: Linear,
    /// dim -> dim.
    pub proj: Linear,
    groups: i64,
}

impl ChannelAttention {
    /// x (B, N, C) -> (B, N, C).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let [b, n, c] = x.size()[..] else {
            return Err(PolicyError::Input(format!("channel attention input {:?}", x.size())));
        };
        let g = self.groups;
        let qkv =
            self.qkv.forward(x)?.f_reshape([b, n, 3, g, c / g])?.f_permute([2, 0, 3, 4, 1])?;
        let (q, k, v) = (qkv.f_select(0, 0)?, qkv.f_select(0, 1)?, qkv.f_select(0, 2)?);
        let scale = (n as f64).powf(-0.5);
        let o = Tensor::f_scaled_dot_product_attention::<&Tensor>(
            &q, &k, &v, None, 0.0, false, scale, false,
        )?;
        // (B, g, C/g, N) -> transformers' (B, C/g, g, N) -> (B, N, g, C/g).
        let o = o.f_transpose(1, 2)?.f_permute([0, 3, 2, 1])?.f_reshape([b, n, c])?;
        self.proj.forward(&o)
    }
}

/// Which attention a sub-block mixes with.
#[derive(Debug)]
pub enum Mixer {
    /// Spatial block.
    Window(WindowAttention),
    /// Channel block.
    Channel(ChannelAttention),
}

/// `Florence2VisionSpatialBlock` / `Florence2VisionChannelBlock`: conv position encoding,
/// pre-norm attention, conv position encoding, pre-norm FFN.
#[derive(Debug)]
pub struct SubBlock {
    /// Depth-wise 3x3 before the attention.
    pub conv1: Conv2d,
    /// Norm before the attention.
    pub norm1: LayerNorm,
    /// The attention.
    pub mixer: Mixer,
    /// Depth-wise 3x3 before the FFN.
    pub conv2: Conv2d,
    /// Norm before the FFN.
    pub norm2: LayerNorm,
    /// FFN.
    pub ffn: Mlp,
    drop_path: f64,
}

impl SubBlock {
    fn new(
        store: &mut ParamStore,
        path: &str,
        c: &DavitConfig,
        s: usize,
        spatial: bool,
        drop_path: f64,
    ) -> Result<Self> {
        let dim = c.embed_dim[s];
        let conv1 = Conv2d::new(store, &format!("{path}.conv1"), dim, dim, 3, 1, 1, dim)?;
        let norm1 = LayerNorm::new(store, &format!("{path}.norm1"), dim, LN_EPS)?;
        let mixer = if spatial {
            let p = format!("{path}.window_attn");
            Mixer::Window(WindowAttention {
                qkv: linear(store, &format!("{p}.qkv"), dim, 3 * dim, c.qkv_bias)?,
                proj: linear(store, &format!("{p}.proj"), dim, dim, true)?,
                window: c.window_size,
                heads: c.num_heads[s],
            })
        } else {
            let p = format!("{path}.channel_attn");
            Mixer::Channel(ChannelAttention {
                qkv: linear(store, &format!("{p}.qkv"), dim, 3 * dim, c.qkv_bias)?,
                proj: linear(store, &format!("{p}.proj"), dim, dim, true)?,
                groups: c.num_groups[s],
            })
        };
        let conv2 = Conv2d::new(store, &format!("{path}.conv2"), dim, dim, 3, 1, 1, dim)?;
        let norm2 = LayerNorm::new(store, &format!("{path}.norm2"), dim, LN_EPS)?;
        let ffn = Mlp::new(store, &format!("{path}.ffn"), c, dim)?;
        Ok(Self { conv1, norm1, mixer, conv2, norm2, ffn, drop_path })
    }

    /// x (B, C, H, W) -> (B, C, H, W).
    pub fn forward(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        let [b, c, h, w] = x.size()[..] else {
            return Err(PolicyError::Input(format!("DaViT block input {:?}", x.size())));
        };
        let x = self.conv1.forward(x)?.f_add(x)?;
        let tokens = x.f_flatten(2, 3)?.f_transpose(1, 2)?;
        let normed = self.norm1.forward(&tokens)?;
        let mixed = match &self.mixer {
            Mixer::Window(a) => a.forward(&normed.f_view([b, h, w, c])?)?,
            Mixer::Channel(a) => a.forward(&normed)?,
        };
        let tokens = tokens.f_add(&drop_path(&mixed, self.drop_path, train)?)?;
        let x = tokens.f_transpose(1, 2)?.f_view([b, c, h, w])?;
        let x = self.conv2.forward(&x)?.f_add(&x)?;
        let tokens = x.f_flatten(2, 3)?.f_transpose(1, 2)?;
        let ffn = self.ffn.forward(&self.norm2.forward(&tokens)?)?;
        let tokens = tokens.f_add(&drop_path(&ffn, self.drop_path, train)?)?;
        Ok(tokens.f_transpose(1, 2)?.f_view([b, c, h, w])?)
    }
}

/// `Florence2VisionBlock`: a spatial then a channel sub-block.
#[derive(Debug)]
pub struct Block {
    /// Window attention sub-block.
    pub spatial_block: SubBlock,
    /// Channel attention sub-block.
    pub channel_block: SubBlock,
}

/// `Florence2VisionBackbone` (`model.vlm.vision_tower`).
#[derive(Debug)]
pub struct VisionTower {
    /// Stems, one per stage.
    pub convs: Vec<ConvEmbed>,
    /// Blocks per stage.
    pub blocks: Vec<Vec<Block>>,
}

impl VisionTower {
    /// Registers every variable under `path` (`model.vlm.vision_tower`).
    pub fn new(store: &mut ParamStore, path: &str, c: &DavitConfig) -> Result<Self> {
        let stages = c.embed_dim.len();
        let total: i64 = c.depths[..stages].iter().sum::<i64>() * 2;
        // torch.linspace(0, rate, total) as f32, like transformers' `dpr`.
        let dpr = |i: i64| -> f64 {
            if total <= 1 {
                0.0
            } else {
                f64::from((c.drop_path_rate * i as f64 / (total - 1) as f64) as f32)
            }
        };
        let mut convs = Vec::new();
        let mut blocks = Vec::new();
        let mut offset = 0;
        for s in 0..stages {
            convs.push(ConvEmbed::new(store, &format!("{path}.convs.{s}"), c, s)?);
            let mut stage = Vec::new();
            for j in 0..c.depths[s] {
                let p = format!("{path}.blocks.{s}.{j}");
                stage.push(Block {
                    spatial_block: SubBlock::new(
                        store,
                        &format!("{p}.spatial_block"),
                        c,
                        s,
                        true,
                        dpr(offset + 2 * j),
                    )?,
                    channel_block: SubBlock::new(
                        store,
                        &format!("{p}.channel_block"),
                        c,
                        s,
                        false,
                        dpr(offset + 2 * j + 1),
                    )?,
                });
            }
            offset += c.depths[s] * 2;
            blocks.push(stage);
        }
        Ok(Self { convs, blocks })
    }

    /// pixels (N, 3, H, W) -> last hidden state (N, C_last, h, w).
    pub fn forward(&self, pixels: &Tensor, train: bool) -> Result<Tensor> {
        let kind = self.convs.first().map_or(Kind::Float, |c| c.conv.weight.kind());
        let mut x = pixels.f_to_kind(kind)?;
        for (conv, stage) in self.convs.iter().zip(&self.blocks) {
            x = conv.forward(&x)?;
            for block in stage {
                x = block.spatial_block.forward(&x, train)?;
                x = block.channel_block.forward(&x, train)?;
            }
        }
        Ok(x)
    }

    /// Every Linear of the tower (LoRA targets).
    pub fn linears_mut(&mut self) -> Vec<&mut Linear> {
        let mut out = Vec::new();
        for stage in &mut self.blocks {
            for b in stage {
                for sb in [&mut b.spatial_block, &mut b.channel_block] {
                    let (qkv, proj) = match &mut sb.mixer {
                        Mixer::Window(a) => (&mut a.qkv, &mut a.proj),
                        Mixer::Channel(a) => (&mut a.qkv, &mut a.proj),
                    };
                    out.push(qkv);
                    out.push(proj);
                    out.push(&mut sb.ffn.fc1);
                    out.push(&mut sb.ffn.fc2);
                }
            }
        }
        out
    }
}
