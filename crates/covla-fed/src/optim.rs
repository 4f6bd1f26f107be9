//! Optimisers on parameter sets, with PyTorch's update rules, for trainers that have no engine of
//! their own (the convex objectives). Policies use libtorch's optimisers instead.

use covla_params::ops::{Block, Float, Kernel, fused};
use covla_params::{DType, ParamSet};
use serde::{Deserialize, Serialize};

use crate::FedError;

/// Optimiser settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "name", rename_all = "snake_case", deny_unknown_fields)]
pub enum OptimizerConfig {
    /// `torch.optim.SGD`: b ← μb + g; x ← x − lr·(nesterov ? g + μb : b).
    Sgd {
        /// Learning rate.
        lr: f64,
        /// Momentum μ (0: plain gradient descent).
        #[serde(default)]
        momentum: f64,
        /// Nesterov momentum.
        #[serde(default)]
        nesterov: bool,
        /// L2 penalty added to the gradient.
        #[serde(default)]
        weight_decay: f64,
    },
    /// `torch.optim.AdamW` (decoupled weight decay, bias-corrected moments).
    AdamW {
        /// Learning rate.
        lr: f64,
        /// First-moment decay.
        #[serde(default = "beta1")]
        beta1: f64,
        /// Second-moment decay.
        #[serde(default = "beta2")]
        beta2: f64,
        /// Denominator epsilon.
        #[serde(default = "eps")]
        eps: f64,
        /// Decoupled weight decay.
        #[serde(default)]
        weight_decay: f64,
    },
}

fn beta1() -> f64 {
    0.9
}
fn beta2() -> f64 {
    0.999
}
fn eps() -> f64 {
    1e-8
}

impl OptimizerConfig {
    /// Plain gradient descent with step `lr`.
    pub fn gd(lr: f64) -> Self {
        Self::Sgd { lr, momentum: 0.0, nesterov: false, weight_decay: 0.0 }
    }
}

/// An optimiser with its state (moments in f32, or f64 for f64 parameters).
#[derive(Debug, Clone)]
pub struct Optimizer {
    config: OptimizerConfig,
    m: Option<ParamSet>,
    v: Option<ParamSet>,
    t: u64,
}

impl Optimizer {
    /// A fresh optimiser.
    pub fn new(config: OptimizerConfig) -> Self {
        Self { config, m: None, v: None, t: 0 }
    }

    /// Settings.
    pub fn config(&self) -> OptimizerConfig {
        self.config
    }

    /// Steps taken since the last reset.
    pub fn steps(&self) -> u64 {
        self.t
    }

    /// Forgets the moments.
    pub fn reset(&mut self) {
        self.m = None;
        self.v = None;
        self.t = 0;
    }

    fn moment(like: &ParamSet) -> ParamSet {
        let wide = like.iter().any(|(_, t)| t.dtype() == DType::F64);
        like.zeros_like(Some(if wide { DType::F64 } else { DType::F32 }))
    }

    /// One update of `params` with gradient `grad` (same layout).
    pub fn step(&mut self, params: &mut ParamSet, grad: &ParamSet) -> Result<(), FedError> {
        self.t += 1;
        match self.config {
            OptimizerConfig::Sgd { lr, momentum, nesterov, weight_decay } => {
                if momentum == 0.0 {
                    fused("sgd", &[grad], &mut [params], &mut [], &Sgd { lr, weight_decay })?;
                } else {
                    let m = self.m.get_or_insert_with(|| Self::moment(params));
                    fused(
                        "sgd_momentum",
                        &[grad],
                        &mut [params, m],
                        &mut [],
                        &SgdMomentum { lr, momentum, nesterov, weight_decay },
                    )?;
                }
            }
            OptimizerConfig::AdamW { lr, beta1, beta2, eps, weight_decay } => {
                let m = self.m.get_or_insert_with(|| Self::moment(params));
                let v = self.v.get_or_insert_with(|| Self::moment(params));
                let t = self.t as i32;
                let bc1 = 1.0 - beta1.powi(t);
                let bc2_sqrt = (1.0 - beta2.powi(t)).sqrt();
                fused(
                    "adamw",
                    &[grad],
                    &mut [params, m, v],
                    &mut [],
                    &AdamW { lr, beta1, beta2, eps, weight_decay, bc1, bc2_sqrt },
                )?;
            }
        }
        Ok(())
    }
}

struct Sgd {
    lr: f64,
    weight_decay: f64,
}

impl Kernel for Sgd {
    fn apply<T: Float>(&self, b: &mut Block<'_, T>) -> f64 {
        let (lr, wd) = (T::of(self.lr), T::of(self.weight_decay));
        for k in 0..b.len {
            let x = b.updates[0][k];
            b.updates[0][k] = x - lr * (b.reads[0][k] + wd * x);
        }
        0.0
    }
}

struct SgdMomentum {
    lr: f64,
    momentum: f64,
    nesterov: bool,
    weight_decay: f64,
}

impl Kernel for SgdMomentum {
    fn apply<T: Float>(&self, b: &mut Block<'_, T>) -> f64 {
        let (lr, mu, wd) = (T::of(self.lr), T::of(self.momentum), T::of(self.weight_decay));
        let (x, buf) = b.updates.split_at_mut(1);
        for k in 0..b.len {
            let g = b.reads[0][k] + wd * x[0][k];
            buf[0][k] = mu * buf[0][k] + g;
            let d = if self.nesterov { g + mu * buf[0][k] } else { buf[0][k] };
            x[0][k] -= lr * d;
        }
        0.0
    }
}

struct AdamW {
    lr: f64,
    beta1: f64,
    beta2: f64,
    eps: f64,
    weight_decay: f64,
    bc1: f64,
    bc2_sqrt: f64,
}

impl Kernel for AdamW {
    fn apply<T: Float>(&self, b: &mut Block<'_, T>) -> f64 {
        let decay = T::of(1.0 - self.lr * self.weight_decay);
        let (b1, b2) = (T::of(self.beta1), T::of(self.beta2));
        let (c1, c2) = (T::of(1.0 - self.beta1), T::of(1.0 - self.beta2));
        let (step, bc2, eps) = (T::of(self.lr / self.bc1), T::of(self.bc2_sqrt), T::of(self.eps));
        let (x, rest) = b.updates.split_at_mut(1);
        let (m, v) = rest.split_at_mut(1);
        for k in 0..b.len {
            let g = b.reads[0][k];
            x[0][k] *= decay;
            m[0][k] = b1 * m[0][k] + c1 * g;
            v[0][k] = b2 * v[0][k] + c2 * g * g;
            let denom = v[0][k].sqrt() / bc2 + eps;
            x[0][k] -= step * m[0][k] / denom;
        }
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use covla_params::{Data, Role};

    fn one(x: f64) -> ParamSet {
        let mut p = ParamSet::new();
        p.insert("x", vec![1], Role::Full, Data::F64(vec![x])).unwrap();
        p
    }

    #[test]
    fn nesterov_matches_pytorch_rule_by_hand() {
        // f(x) = x²/2, g = x. PyTorch: b1 = g1; x1 = x0 − lr(g1 + μ b1).
        let mut opt = Optimizer::new(OptimizerConfig::Sgd {
            lr: 0.1,
            momentum: 0.9,
            nesterov: true,
            weight_decay: 0.0,
        });
        let mut x = one(1.0);
        let g = x.clone();
        opt.step(&mut x, &g).unwrap();
        let x1 = 1.0 - 0.1 * (1.0 + 0.9 * 1.0);
        assert!((x.get("x").unwrap().data().get(0).unwrap() - x1).abs() < 1e-15);
        let g = x.clone();
        opt.step(&mut x, &g).unwrap();
        let b2 = 0.9 * 1.0 + x1;
        let x2 = x1 - 0.1 * (x1 + 0.9 * b2);
        assert!((x.get("x").unwrap().data().get(0).unwrap() - x2).abs() < 1e-15);
    }

    #[test]
    fn adamw_first_step_is_lr_times_sign() {
        let mut opt = Optimizer::new(OptimizerConfig::AdamW {
            lr: 0.01,
            beta1: 0.9,
            beta2: 0.999,
            eps: 0.0,
            weight_decay: 0.1,
        });
        let mut x = one(2.0);
        opt.step(&mut x, &one(-3.0)).unwrap();
        let want = 2.0 * (1.0 - 0.01 * 0.1) + 0.01;
        assert!((x.get("x").unwrap().data().get(0).unwrap() - want).abs() < 1e-12);
        opt.reset();
        assert_eq!(opt.steps(), 0);
    }
}
