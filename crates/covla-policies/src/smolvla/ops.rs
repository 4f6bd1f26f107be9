//! SmolVLA's own functional pieces: RoPE, eager attention, masks, time embedding. Each follows
//! LeRobot 0.6.1's op sequence so that results (and gradients) agree to rounding.

use crate::Result;
use crate::nn::{Kind, Tensor};

/// SmolVLA's `apply_rope`: x (B, L, H, D), positions (B, L) int -> (B, L, H, D).
///
/// Base 10000 (not the config's rope_theta), half-split rotation, computed in f32.
pub fn apply_rope(x: &Tensor, positions: &Tensor) -> Result<Tensor> {
    let d = x.size()[3];
    let d_half = d / 2;
    let kind = x.kind();
    let x = x.f_to_kind(Kind::Float)?;
    let dev = x.device();
    let freq_exponents =
        Tensor::f_arange(d_half, (Kind::Float, dev))?.f_mul_scalar(2.0 / d as f64)?;
    let timescale = Tensor::f_pow_scalar(10_000.0, &freq_exponents)?;
    // (B, L, 1) / (1, 1, D/2) -> (B, L, D/2), then a head axis.
    let radians = positions
        .f_unsqueeze(-1)?
        .f_to_kind(Kind::Float)?
        .f_div(&timescale.f_view([1, 1, d_half])?)?
        .f_unsqueeze(-2)?;
    let sin = radians.f_sin()?;
    let cos = radians.f_cos()?;
    let x1 = x.f_narrow(-1, 0, d_half)?;
    let x2 = x.f_narrow(-1, d_half, d_half)?;
    let r1 = x1.f_mul(&cos)?.f_sub(&x2.f_mul(&sin)?)?;
    let r2 = x2.f_mul(&cos)?.f_add(&x1.f_mul(&sin)?)?;
    Ok(Tensor::f_cat(&[r1, r2], -1)?.f_to_kind(kind)?)
}

/// LeRobot's `eager_attention_forward`.
///
/// mask (B, Lq, Lk) bool, q (B, Lq, H, D), k and v (B, Lk, KV, D) -> (B, Lq, H·D). GQA repeats
/// each KV head for H/KV consecutive query heads; scores and softmax run in f32, masked scores
/// are f32::MIN (fully masked rows become uniform, not NaN).
pub fn eager_attention(
    mask: &Tensor,
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    num_heads: i64,
    num_kv_heads: i64,
) -> Result<Tensor> {
    let [b, _, _, d] = q.size()[..] else {
        return Err(crate::PolicyError::Input(format!("query shape {:?}", q.size())));
    };
    let lk = k.size()[1];
    let groups = num_heads / num_kv_heads;
    let expand = |t: &Tensor| -> Result<Tensor> {
        Ok(t.f_unsqueeze(3)?.f_expand([b, lk, num_kv_heads, groups, d], false)?.f_reshape([
            b,
            lk,
            num_kv_heads * groups,
            d,
        ])?)
    };
    let k = expand(k)?;
    let v = expand(v)?;
    let q = q.f_to_kind(Kind::Float)?.f_transpose(1, 2)?;
    let k = k.f_to_kind(Kind::Float)?.f_transpose(1, 2)?;
    let w = q.f_matmul(&k.f_transpose(2, 3)?)?.f_mul_scalar((d as f64).powf(-0.5))?;
    let masked = w.f_where_scalarother(&mask.f_unsqueeze(1)?, f64::from(f32::MIN))?;
    let probs = masked.f_softmax(-1, None::<Kind>)?.f_to_kind(v.kind())?;
    let out = probs.f_matmul(&v.f_permute([0, 2, 1, 3])?)?;
    Ok(out.f_permute([0, 2, 1, 3])?.f_reshape([b, -1, num_heads * d])?)
}

/// big_vision's `make_att_2d_masks`: pad (B, N) bool, att (B, N) int -> (B, N, N) bool.
/// Query i sees key j iff cumsum(att)[j] ≤ cumsum(att)[i] and both are real tokens.
pub fn make_att_2d_masks(pad: &Tensor, att: &Tensor) -> Result<Tensor> {
    let cumsum = att.f_cumsum(1, Kind::Int64)?;
    let att_2d = cumsum.f_unsqueeze(1)?.f_le_tensor(&cumsum.f_unsqueeze(2)?)?;
    let pad_2d = pad.f_unsqueeze(1)?.f_logical_and(&pad.f_unsqueeze(2)?)?;
    Ok(att_2d.f_logical_and(&pad_2d)?)
}

/// `create_sinusoidal_pos_embedding`: time (B,) -> (B, dim) as [sin, cos], computed in f64.
pub fn sinusoidal_time_embedding(
    time: &Tensor,
    dim: i64,
    min_period: f64,
    max_period: f64,
) -> Result<Tensor> {
    if dim % 2 != 0 {
        return Err(crate::PolicyError::Config(format!("time embedding width {dim} is odd")));
    }
    let dev = time.device();
    let fraction = Tensor::f_linspace(0.0, 1.0, dim / 2, (Kind::Double, dev))?;
    let period =
        Tensor::f_pow_scalar(max_period / min_period, &fraction)?.f_mul_scalar(min_period)?;
    let scaling = period
        .f_reciprocal()?
        .f_mul_scalar(1.0)?
        .f_mul_scalar(2.0)?
        .f_mul_scalar(std::f64::consts::PI)?;
    let sin_input = scaling.f_unsqueeze(0)?.f_mul(&time.f_unsqueeze(1)?)?;
    Ok(Tensor::f_cat(&[sin_input.f_sin()?, sin_input.f_cos()?], 1)?)
}

/// `resize_with_pad`: (B, C, H, W) -> (B, C, height, width), bilinear (align_corners=False,
/// no antialias) to fit, zero-padded on the left and top. Unchanged if already that size.
pub fn resize_with_pad(img: &Tensor, height: i64, width: i64, pad_value: f64) -> Result<Tensor> {
    let s = img.size();
    let [_, _, h, w] = s[..] else {
        return Err(crate::PolicyError::Input(format!("(b,c,h,w) expected, got {s:?}")));
    };
    if h == height && w == width {
        return Ok(img.shallow_clone());
    }
    let ratio = f64::max(w as f64 / width as f64, h as f64 / height as f64);
    let rh = (h as f64 / ratio) as i64;
    let rw = (w as f64 / ratio) as i64;
    let resized = img.f_upsample_bilinear2d([rh, rw], false, None, None)?;
    let ph = (height - rh).max(0);
    let pw = (width - rw).max(0);
    if pad_value == 0.0 {
        Ok(resized.f_constant_pad_nd([pw, 0, ph, 0])?)
    } else {
        Ok(resized.f_pad([pw, 0, ph, 0], "constant", pad_value)?)
    }
}
