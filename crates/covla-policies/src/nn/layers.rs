//! Layers: each registers its variables under a path and runs one PyTorch kernel per step, so
//! results match PyTorch's modules bit for bit on the same device.

use covla_params::Role;

use super::{Init, Kind, ParamStore, Tensor};
use crate::Result;

fn join(path: &str, leaf: &str) -> String {
    if path.is_empty() { leaf.to_string() } else { format!("{path}.{leaf}") }
}

/// A low-rank adapter on a [`Linear`]: `y += s·B·diag(g)·A·x`, computed as two thin matmuls.
#[derive(Debug)]
pub struct LoraAdapter {
    /// `A`, (r, in).
    pub a: Tensor,
    /// `B`, (out, r).
    pub b: Tensor,
    /// SoRA gate `g`, (r,), kept in f32.
    pub gate: Option<Tensor>,
    /// Scale `s` (lora_alpha / r).
    pub scale: f64,
    /// Whether `s·B·diag(g)·A` is currently folded into the base weight.
    pub merged: bool,
}

/// `y = x·Wᵀ + b` (PyTorch's `nn.Linear`), optionally with a LoRA adapter.
#[derive(Debug)]
pub struct Linear {
    path: String,
    /// Weight, (out, in).
    pub weight: Tensor,
    /// Bias, (out,).
    pub bias: Option<Tensor>,
    /// Adapter, if one is attached.
    pub lora: Option<LoraAdapter>,
}

impl Linear {
    /// Registers `path.weight` (out, in) and, with `bias`, `path.bias` (out,).
    pub fn new(store: &mut ParamStore, path: &str, inp: i64, out: i64, bias: bool) -> Result<Self> {
        let bound = 1.0 / (inp.max(1) as f64).sqrt();
        let weight = store.var(&join(path, "weight"), &[out, inp], Init::Uniform(bound))?;
        let bias = if bias {
            Some(store.var(&join(path, "bias"), &[out], Init::Uniform(bound))?)
        } else {
            None
        };
        Ok(Self { path: path.to_string(), weight, bias, lora: None })
    }

    /// Registers the variables with explicit initialisations (X-VLA's xavier-uniform with zero
    /// bias, Florence-2's N(0, 0.02)).
    pub fn with_init(
        store: &mut ParamStore,
        path: &str,
        inp: i64,
        out: i64,
        bias: bool,
        weight_init: Init,
        bias_init: Init,
    ) -> Result<Self> {
        let weight = store.var(&join(path, "weight"), &[out, inp], weight_init)?;
        let bias =
            if bias { Some(store.var(&join(path, "bias"), &[out], bias_init)?) } else { None };
        Ok(Self { path: path.to_string(), weight, bias, lora: None })
    }

    /// The module path (checkpoint key without `.weight`).
    pub fn path(&self) -> &str {
        &self.path
    }

    /// Input features.
    pub fn in_features(&self) -> i64 {
        self.weight.size()[1]
    }

    /// Output features.
    pub fn out_features(&self) -> i64 {
        self.weight.size()[0]
    }

    /// x (..., in) -> (..., out). The input is cast to the weight's kind first, as LeRobot does
    /// before every projection.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = if x.kind() != self.weight.kind() {
            x.f_to_kind(self.weight.kind())?
        } else {
            x.shallow_clone()
        };
        let y = x.f_linear(&self.weight, self.bias.as_ref())?;
        match &self.lora {
            Some(l) if !l.merged => {
                let xa = if x.kind() != l.a.kind() { x.f_to_kind(l.a.kind())? } else { x };
                let mut h = xa.f_linear::<&Tensor>(&l.a, None)?;
                if let Some(g) = &l.gate {
                    h = h.f_mul(&g.f_to_kind(h.kind())?)?;
                }
                let d = h.f_linear::<&Tensor>(&l.b, None)?.f_mul_scalar(l.scale)?;
                Ok(y.f_add(&d.f_to_kind(y.kind())?)?)
            }
            _ => Ok(y),
        }
    }

    /// Attaches a fresh adapter of rank `r` (A Kaiming-uniform as PEFT, B zero, gate ones).
    pub fn add_lora(
        &mut self,
        store: &mut ParamStore,
        r: i64,
        scale: f64,
        gated: bool,
    ) -> Result<()> {
        if self.lora.is_some() {
            return Err(crate::PolicyError::Config(format!("`{}` already has LoRA", self.path)));
        }
        let (out, inp) = (self.out_features(), self.in_features());
        let kind = self.weight.kind();
        // PEFT: kaiming_uniform_(a=sqrt(5)) on (r, in), i.e. bound 1/sqrt(in).
        let bound = 1.0 / (inp.max(1) as f64).sqrt();
        let a = store.var_with(
            &join(&self.path, "lora_A.weight"),
            &[r, inp],
            Init::Uniform(bound),
            kind,
            Role::LoraA,
        )?;
        let b = store.var_with(
            &join(&self.path, "lora_B.weight"),
            &[out, r],
            Init::Zeros,
            kind,
            Role::LoraB,
        )?;
        let gate = if gated {
            Some(store.var_with(
                &join(&self.path, "lora_gate"),
                &[r],
                Init::Ones,
                Kind::Float,
                Role::SoraGate,
            )?)
        } else {
            None
        };
        self.lora = Some(LoraAdapter { a, b, gate, scale, merged: false });
        Ok(())
    }

    /// Detaches the adapter, unregistering its variables (unmerging it first if merged).
    pub fn remove_lora(&mut self, store: &mut ParamStore) -> Result<Option<LoraAdapter>> {
        if self.lora.as_ref().is_some_and(|l| l.merged) {
            self.unmerge()?;
        }
        for leaf in ["lora_A.weight", "lora_B.weight", "lora_gate"] {
            store.remove(&join(&self.path, leaf));
        }
        Ok(self.lora.take())
    }

    /// `s·B·diag(g)·A`, (out, in), in f32.
    pub fn lora_delta(&self) -> Result<Option<Tensor>> {
        let Some(l) = &self.lora else { return Ok(None) };
        let mut b = l.b.f_to_kind(Kind::Float)?;
        if let Some(g) = &l.gate {
            b = b.f_mul(&g.f_to_kind(Kind::Float)?.f_unsqueeze(0)?)?;
        }
        Ok(Some(b.f_matmul(&l.a.f_to_kind(Kind::Float)?)?.f_mul_scalar(l.scale)?))
    }

    /// Folds the adapter into the base weight (inference without the extra matmuls).
    pub fn merge(&mut self) -> Result<()> {
        self.fold(1.0, true)
    }

    /// Takes a merged adapter back out of the base weight.
    pub fn unmerge(&mut self) -> Result<()> {
        self.fold(-1.0, false)
    }

    fn fold(&mut self, sign: f64, merged: bool) -> Result<()> {
        let Some(delta) = self.lora_delta()? else { return Ok(()) };
        let Some(l) = &mut self.lora else { return Ok(()) };
        if l.merged == merged {
            return Ok(());
        }
        tch::no_grad(|| -> Result<()> {
            let w = self.weight.f_to_kind(Kind::Float)?.f_add(&delta.f_mul_scalar(sign)?)?;
            self.weight.f_copy_(&w.f_to_kind(self.weight.kind())?)?;
            Ok(())
        })?;
        l.merged = merged;
        Ok(())
    }
}

/// Llama's RMSNorm: computed in f32, `weight * (x / sqrt(mean(x²) + eps)).to(input kind)`.
#[derive(Debug)]
pub struct RmsNorm {
    /// Scale, (dim,).
    pub weight: Tensor,
    eps: f64,
}

impl RmsNorm {
    /// Registers `path.weight`.
    pub fn new(store: &mut ParamStore, path: &str, dim: i64, eps: f64) -> Result<Self> {
        Ok(Self { weight: store.var(&join(path, "weight"), &[dim], Init::Ones)?, eps })
    }

    /// x (..., dim) -> (..., dim).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let kind = x.kind();
        let h = x.f_to_kind(Kind::Float)?;
        let var = h.f_pow_tensor_scalar(2)?.f_mean_dim(-1, true, None::<Kind>)?;
        let h = h.f_mul(&var.f_add_scalar(self.eps)?.f_rsqrt()?)?;
        Ok(self.weight.f_mul(&h.f_to_kind(kind)?)?)
    }
}

/// PyTorch's `nn.LayerNorm` over the last dimension, with weight and bias.
#[derive(Debug)]
pub struct LayerNorm {
    /// Scale, (dim,).
    pub weight: Tensor,
    /// Shift, (dim,).
    pub bias: Tensor,
    dim: i64,
    eps: f64,
}

impl LayerNorm {
    /// Registers `path.weight` and `path.bias`.
    pub fn new(store: &mut ParamStore, path: &str, dim: i64, eps: f64) -> Result<Self> {
        let weight = store.var(&join(path, "weight"), &[dim], Init::Ones)?;
        let bias = store.var(&join(path, "bias"), &[dim], Init::Zeros)?;
        Ok(Self { weight, bias, dim, eps })
    }

    /// x (..., dim) -> (..., dim).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.f_layer_norm([self.dim], Some(&self.weight), Some(&self.bias), self.eps, true)?)
    }
}

/// PyTorch's `nn.Embedding`.
#[derive(Debug)]
pub struct Embedding {
    /// Table, (num, dim).
    pub weight: Tensor,
}

impl Embedding {
    /// Registers `path.weight` (num, dim).
    pub fn new(store: &mut ParamStore, path: &str, num: i64, dim: i64) -> Result<Self> {
        Ok(Self { weight: store.var(&join(path, "weight"), &[num, dim], Init::Normal(1.0))? })
    }

    /// ids (...) int64 -> (..., dim).
    pub fn forward(&self, ids: &Tensor) -> Result<Tensor> {
        Ok(Tensor::f_embedding(&self.weight, ids, -1, false, false)?)
    }
}

/// A patchifying `nn.Conv2d` (kernel = stride = patch, no padding) with bias.
#[derive(Debug)]
pub struct PatchConv {
    /// Kernel, (out, in, patch, patch).
    pub weight: Tensor,
    /// Bias, (out,).
    pub bias: Tensor,
    patch: i64,
}

impl PatchConv {
    /// Registers `path.weight` and `path.bias`.
    pub fn new(store: &mut ParamStore, path: &str, inp: i64, out: i64, patch: i64) -> Result<Self> {
        let bound = 1.0 / ((inp * patch * patch).max(1) as f64).sqrt();
        let weight =
            store.var(&join(path, "weight"), &[out, inp, patch, patch], Init::Uniform(bound))?;
        let bias = store.var(&join(path, "bias"), &[out], Init::Uniform(bound))?;
        Ok(Self { weight, bias, patch })
    }

    /// x (B, in, H, W) -> (B, out, H/patch, W/patch).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.f_conv2d(&self.weight, Some(&self.bias), [self.patch], [0], [1], 1)?)
    }
}

/// PyTorch's `nn.Conv2d` with bias: any kernel, stride, padding and channel groups.
#[derive(Debug)]
pub struct Conv2d {
    /// Kernel, (out, in / groups, k, k).
    pub weight: Tensor,
    /// Bias, (out,).
    pub bias: Tensor,
    stride: i64,
    padding: i64,
    groups: i64,
}

impl Conv2d {
    /// Registers `path.weight` (out, in / groups, k, k) and `path.bias` (out,).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        store: &mut ParamStore,
        path: &str,
        inp: i64,
        out: i64,
        kernel: i64,
        stride: i64,
        padding: i64,
        groups: i64,
    ) -> Result<Self> {
        let per_group = inp / groups.max(1);
        let bound = 1.0 / ((per_group * kernel * kernel).max(1) as f64).sqrt();
        let weight = store.var(
            &join(path, "weight"),
            &[out, per_group, kernel, kernel],
            Init::Uniform(bound),
        )?;
        let bias = store.var(&join(path, "bias"), &[out], Init::Uniform(bound))?;
        Ok(Self { weight, bias, stride, padding, groups })
    }

    /// x (B, in, H, W) -> (B, out, H', W').
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(x.f_conv2d(
            &self.weight,
            Some(&self.bias),
            [self.stride],
            [self.padding],
            [1],
            self.groups,
        )?)
    }
}
