//! Byzantine-robust aggregation in front of any server strategy: each round's uploads are
//! clipped around the current global model or replaced by a robust estimate before the
//! strategy's own aggregation sees them.
//!
//! Rules (Flower's names where it ships one):
//! - `clip` (norm clipping around z, as DP-FedAvg and "FedAvg with clipping"): an upload x_i
//!   becomes z + (x_i − z)·min(1, C/‖x_i − z‖); in one round a client moves the mean by at
//!   most C/N from where an upload at z would have left it (that is all clipping bounds).
//! - `trimmed_mean` (FedTrimmedAvg): per coordinate, the mean after dropping the ⌊β·n⌋ largest
//!   and smallest values.
//! - `median` (FedMedian): per coordinate, the median (mean of the two middle values for even n).
//! - `krum` (Krum, Blanchard et al. 2017): the upload whose summed squared distance to its
//!   n − f − 2 nearest others is smallest.
//!
//! The estimate rules (`trimmed_mean`, `median`, `krum`) give every upload of the round the
//! estimate, so the strategy's (sample-weighted) mean of them is the estimate itself: weights
//! stop mattering, as in Flower's implementations.
//!
//! What each does to Co-VLA (uploads s_i = x̂_i + u_i, scaled duals; at a plain-mean fixed
//! point x̂_i = z, u_i = −w_i∇f_i(z)/ρ and Σ_i u_i = 0, the minimiser of Σ_i w_i f_i):
//! - `clip` keeps that fixed point whenever every honest ‖u_i‖ = ‖w_i∇f_i(z*)‖/ρ ≤ C. A
//!   Byzantine client shifts z by at most C/N per round, but the bound on where the run ends
//!   is not C/N: at a fixed point with its clipped upload s_b, honest x̂_i = z and
//!   z = (Σ_honest (z + u_i) + s_b)/N give Σ_honest u_i = z − s_b, a vector of norm at most C
//!   (s_b was clipped around z), whatever N. So ‖Σ_honest w_i∇f_i(z)‖ ≤ ρC: for honest losses whose sum
//!   is μ-strongly convex, z ends within ρC/μ of the honest optimum, independent of N (more
//!   clients do not dilute a persistent attacker's pull on the fixed point, only on one
//!   round). Over-relaxation (α ≠ 1) does not change this: x̂_i = αx_i + (1 − α)z equals z at
//!   any fixed point, so the fixed points and the bound are α's for every α; α changes how
//!   the iterates get there (and the per-round shift, through x̂). Derived for convex
//!   clients, not measured beyond `tests/robust.rs`'s one attacker of ten.
//! - `median` / `trimmed_mean` replace Σ u_i = 0 by "the coordinate-wise median (trimmed mean)
//!   of u_i is 0": the fixed point is the z where the median (trimmed mean) of the client
//!   gradients w_i∇f_i(z) vanishes per coordinate, a robust stationary point that differs from
//!   the pooled optimum when clients are heterogeneous, and stays bounded with fewer than half
//!   (β·n) Byzantine clients.
//! - `krum` makes z one client's s_i each round: the iterates follow the most central client.
//!   `tests/robust.rs` measures each on ten convex clients with one Byzantine.

use covla_params::ParamSpec;
use serde::{Deserialize, Serialize};

use crate::{FedError, RuledServer, ServerStrategy, Upload, UploadRule};

/// A robust aggregation rule.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "rule", rename_all = "snake_case", deny_unknown_fields)]
pub enum RobustRule {
    /// The strategy's own mean.
    #[default]
    None,
    /// Norm clipping of each upload around the global model.
    Clip {
        /// Radius C.
        radius: f64,
    },
    /// Coordinate-wise trimmed mean.
    TrimmedMean {
        /// Fraction β trimmed at each end, in [0, 0.5).
        beta: f64,
    },
    /// Coordinate-wise median.
    Median,
    /// Krum.
    Krum {
        /// Byzantine clients tolerated, f (needs n > f + 2 uploads).
        byzantine: usize,
    },
}

impl RobustRule {
    /// Checks the rule's parameters.
    pub fn validate(&self) -> Result<(), FedError> {
        let bad = |m: String| Err(FedError::Config(format!("robust aggregation: {m}")));
        match *self {
            Self::Clip { radius } if !(radius.is_finite() && radius > 0.0) => {
                bad(format!("clip radius {radius} must be positive and finite"))
            }
            Self::TrimmedMean { beta } if !(0.0..0.5).contains(&beta) => {
                bad(format!("trimmed_mean beta {beta} must be in [0, 0.5)"))
            }
            _ => Ok(()),
        }
    }

    /// Short name for reports.
    pub fn name(&self) -> &'static str {
        match self {
            Self::None => "none",
            Self::Clip { .. } => "clip",
            Self::TrimmedMean { .. } => "trimmed_mean",
            Self::Median => "median",
            Self::Krum { .. } => "krum",
        }
    }
}

/// A server strategy with a robust rule applied to every round's uploads.
pub type RobustServer = RuledServer<RobustRule>;

impl RuledServer<RobustRule> {
    /// Wraps `inner` (with [`RobustRule::None`] it behaves exactly as `inner`).
    pub fn new(inner: Box<dyn ServerStrategy>, rule: RobustRule) -> Result<Self, FedError> {
        rule.validate()?;
        Ok(Self { inner, rule })
    }

    /// Wraps `inner` unless the rule is `None`.
    pub fn wrap(
        inner: Box<dyn ServerStrategy>,
        rule: RobustRule,
    ) -> Result<Box<dyn ServerStrategy>, FedError> {
        if rule == RobustRule::None {
            return Ok(inner);
        }
        Ok(Box::new(Self::new(inner, rule)?))
    }
}

fn median_of(v: &mut [f64]) -> f64 {
    let n = v.len();
    v.sort_by(f64::total_cmp);
    if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) }
}

fn trimmed_mean_of(v: &mut [f64], beta: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    let k = (beta * v.len() as f64).floor() as usize;
    let kept = &v[k..v.len() - k];
    kept.iter().sum::<f64>() / kept.len().max(1) as f64
}

/// Squared Euclidean distance.
pub(crate) fn sq_dist(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum()
}

impl UploadRule for RobustRule {
    fn apply(
        &self,
        inner: &dyn ServerStrategy,
        uploads: &mut [(usize, Upload)],
    ) -> Result<std::collections::BTreeMap<String, f64>, FedError> {
        let fell_back = self.transform(inner, uploads)?;
        let mut m = std::collections::BTreeMap::from([(format!("robust_{}", self.name()), 1.0)]);
        // Logged with the round, so a run whose Krum could not choose says so.
        m.insert("robust_fallback_median".into(), f64::from(u8::from(fell_back)));
        Ok(m)
    }
}

impl RobustRule {
    /// Replaces every upload with the rule's estimate; true when Krum had too few uploads
    /// to choose among (fewer than f + 3) and the coordinate-wise median stood in for it.
    /// A round with few uploads (clients lost to the deadline) must not end a deployment.
    fn transform(
        &self,
        inner: &dyn ServerStrategy,
        uploads: &mut [(usize, Upload)],
    ) -> Result<bool, FedError> {
        let n = uploads.len();
        if n == 0 {
            return Ok(false);
        }
        let specs: Vec<ParamSpec> =
            uploads.iter().map(|(i, _)| inner.upload_spec(*i)).collect::<Result<_, _>>()?;
        if specs.windows(2).any(|w| w[0] != w[1]) {
            return Err(FedError::Config(format!(
                "robust rule `{}` needs every client to upload the same layout ({} does not: \
                 FLoRA's stacked ranks or per-client ranks)",
                self.name(),
                inner.name()
            )));
        }
        for (_, up) in uploads.iter_mut() {
            let p = std::mem::take(&mut up.params);
            up.params = p.into_order(&specs[0], "")?;
        }
        let xs: Vec<Vec<f64>> = uploads.iter().map(|(_, u)| u.params.to_flat_f64()).collect();
        let dim = xs[0].len();
        let krum_cannot_choose =
            matches!(*self, RobustRule::Krum { byzantine } if n < byzantine + 3);
        let rule = if krum_cannot_choose { RobustRule::Median } else { *self };
        let estimate: Vec<f64> = match rule {
            RobustRule::None => return Ok(false),
            RobustRule::Clip { radius } => {
                let z = inner.global().into_order(&specs[0], " (global model)")?;
                let z = z.to_flat_f64();
                for ((_, up), x) in uploads.iter_mut().zip(&xs) {
                    let norm = sq_dist(x, &z).sqrt();
                    if norm > radius {
                        let s = radius / norm;
                        let clipped: Vec<f64> =
                            x.iter().zip(&z).map(|(xi, zi)| zi + (xi - zi) * s).collect();
                        up.params = up.params.with_flat_f64(&clipped)?;
                        up.metrics.insert("robust_clip_scale".into(), s);
                    }
                }
                return Ok(false);
            }
            RobustRule::Median | RobustRule::TrimmedMean { .. } => {
                let mut col = vec![0.0; n];
                (0..dim)
                    .map(|j| {
                        for (c, x) in col.iter_mut().zip(&xs) {
                            *c = x[j];
                        }
                        match rule {
                            RobustRule::TrimmedMean { beta } => trimmed_mean_of(&mut col, beta),
                            _ => median_of(&mut col),
                        }
                    })
                    .collect()
            }
            RobustRule::Krum { byzantine } => {
                let k = n - byzantine - 2;
                let mut best = (f64::INFINITY, 0);
                for i in 0..n {
                    let mut d: Vec<f64> =
                        (0..n).filter(|&j| j != i).map(|j| sq_dist(&xs[i], &xs[j])).collect();
                    d.sort_by(f64::total_cmp);
                    let score: f64 = d[..k].iter().sum();
                    if score < best.0 {
                        best = (score, i);
                    }
                }
                xs[best.1].clone()
            }
        };
        for (_, up) in uploads.iter_mut() {
            up.params = up.params.with_flat_f64(&estimate)?;
        }
        Ok(krum_cannot_choose)
    }
}
