//! Client-level differential privacy in front of any averaging server strategy (DP-FedAvg,
//! McMahan et al. 2018, and its Co-VLA counterpart), with a Rényi-DP accountant.
//!
//! Each round, every upload x_i (Co-VLA: s_i = x̂_i + u_i; FedAvg family: the client's model)
//! becomes z + clip(x_i − z) + e_i around the current global model z, where
//! clip(d) = d·min(1, C/‖d‖), every upload gets the same weight (the sample counts would
//! otherwise let one client's weight exceed its clipped norm), and e_i ~ N(0, σ²C²/n) per
//! coordinate for the round's n uploads. The e_i sum to one N(0, σ²C²) draw, the noise of the
//! Gaussian mechanism on the sum of clipped differences whose sensitivity, adding or removing
//! one client, is C: central DP, with the noise split so that the wrapped strategy's own mean
//! runs unchanged. The noise is seeded by (seed, round, client), so runs are reproducible and
//! resume bit-exactly.
//!
//! The accountant composes the sampled Gaussian mechanism's RDP (Mironov, Talwar and Zhang
//! 2019, integer orders) over rounds, with sampling rate q = the fraction of clients taking
//! part, and converts to (ε, δ) with Balle et al. 2020's bound (Opacus's conversion).
//!
//! What clipping does to Co-VLA: s_i − z = (x̂_i − z) + u_i, and at the consensus fixed point
//! x̂_i = z, so the clipped quantity is the scaled dual u_i = −w_i∇f_i(z*)/ρ. While every
//! ‖u_i‖ ≤ C the fixed point is untouched; a client whose dual is larger is pulled in with
//! weight C/‖u_i‖, which biases z towards the clients with small gradients, as clipping
//! biases DP-FedAvg. A small ρ makes the duals large (‖u_i‖ ∝ 1/ρ), so ρ and C must be chosen
//! together. `tests/privacy.rs` measures both on the convex problems.

use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::robust::sq_dist;
use crate::{FedError, RuledServer, ServerStrategy, Upload, UploadRule, align_to_global};

/// Differential-privacy settings of a run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DpConfig {
    /// Clipping norm C of each upload's difference from the global model.
    pub clip_norm: f64,
    /// Noise multiplier σ: the sum's noise has standard deviation σ·C.
    pub noise_multiplier: f64,
    /// δ of the reported (ε, δ).
    #[serde(default = "default_delta")]
    pub delta: f64,
    /// Stop before a round would take ε above this (`None`: report only).
    #[serde(default)]
    pub max_epsilon: Option<f64>,
    /// Seed of the noise.
    #[serde(default)]
    pub seed: u64,
}

fn default_delta() -> f64 {
    1e-5
}

impl DpConfig {
    /// Checks every setting's range; the error names it.
    pub fn validate(&self) -> Result<(), FedError> {
        let bad = |m: String| Err(FedError::Config(format!("privacy: {m}")));
        if !(self.clip_norm.is_finite() && self.clip_norm > 0.0) {
            return bad(format!("clip_norm {} must be positive and finite", self.clip_norm));
        }
        if !(self.noise_multiplier.is_finite() && self.noise_multiplier >= 0.0) {
            return bad(format!(
                "noise_multiplier {} must be finite and >= 0",
                self.noise_multiplier
            ));
        }
        if !(self.delta > 0.0 && self.delta < 1.0) {
            return bad(format!("delta {} must be in (0, 1)", self.delta));
        }
        if let Some(e) = self.max_epsilon {
            if !(e.is_finite() && e > 0.0) {
                return bad(format!("max_epsilon {e} must be positive and finite"));
            }
            if self.noise_multiplier == 0.0 {
                return bad("max_epsilon needs noise: noise_multiplier is 0".into());
            }
        }
        Ok(())
    }
}

/// RDP orders the accountant minimises over.
const ORDERS: std::ops::RangeInclusive<u32> = 2..=256;

fn log_add(a: f64, b: f64) -> f64 {
    let (hi, lo) = if a > b { (a, b) } else { (b, a) };
    if lo == f64::NEG_INFINITY { hi } else { hi + (lo - hi).exp().ln_1p() }
}

/// RDP ε at integer order `alpha` of one round of the sampled Gaussian mechanism with
/// sampling rate `q` and noise multiplier `sigma` (Mironov, Talwar and Zhang 2019, Sec. 3.3).
pub fn rdp_sampled_gaussian(q: f64, sigma: f64, alpha: u32) -> f64 {
    if sigma == 0.0 {
        return f64::INFINITY;
    }
    if q <= 0.0 {
        return 0.0;
    }
    let a = f64::from(alpha);
    if q >= 1.0 {
        return a / (2.0 * sigma * sigma);
    }
    // log A_α = log Σ_k C(α, k) q^k (1 − q)^(α − k) exp((k² − k) / (2σ²)).
    let mut log_a = f64::NEG_INFINITY;
    let mut log_binom = 0.0;
    for k in 0..=alpha {
        let kf = f64::from(k);
        if k > 0 {
            log_binom += (a - kf + 1.0).ln() - kf.ln();
        }
        let term = log_binom
            + kf * q.ln()
            + (a - kf) * (-q).ln_1p()
            + (kf * kf - kf) / (2.0 * sigma * sigma);
        log_a = log_add(log_a, term);
    }
    log_a / (a - 1.0)
}

/// The (ε, δ) accountant of a run: `q` the fraction of clients per round, `sigma` the noise
/// multiplier.
#[derive(Debug, Clone)]
pub struct Accountant {
    /// RDP of one round at each order of `ORDERS`.
    per_round: Vec<(f64, f64)>,
}

impl Accountant {
    /// An accountant for sampling rate `q` and noise multiplier `sigma`.
    pub fn new(q: f64, sigma: f64) -> Self {
        let per_round = ORDERS.map(|a| (f64::from(a), rdp_sampled_gaussian(q, sigma, a))).collect();
        Self { per_round }
    }

    /// ε after `rounds` rounds at `delta` (0 before any round, infinite without noise).
    pub fn epsilon(&self, rounds: u64, delta: f64) -> f64 {
        if rounds == 0 {
            return 0.0;
        }
        let t = rounds as f64;
        self.per_round
            .iter()
            .map(|&(a, r)| {
                // Balle et al. 2020, Prop. 12 (as Opacus converts).
                t * r + ((a - 1.0) / a).ln() - (delta.ln() + a.ln()) / (a - 1.0)
            })
            .fold(f64::INFINITY, f64::min)
            .max(0.0)
    }

    /// The most rounds whose ε at `delta` stays within `max_epsilon` (at most `limit`).
    pub fn max_rounds(&self, max_epsilon: f64, delta: f64, limit: u64) -> u64 {
        // ε grows with the rounds, so bisect.
        let (mut lo, mut hi) = (0u64, limit);
        while lo < hi {
            let mid = lo + (hi - lo).div_ceil(2);
            if self.epsilon(mid, delta) <= max_epsilon { lo = mid } else { hi = mid - 1 }
        }
        lo
    }
}

/// Where the Gaussian noise of a DP rule comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum NoiseSource {
    /// A stream seeded by the config's `seed`, the round and the client ([`noise_rng`]), so a
    /// simulation repeats and resumes bit for bit. Whoever knows the config can regenerate
    /// the noise and subtract it, so this is for `covla simulate` only.
    #[default]
    Seeded,
    /// Fresh draws from the operating system's CSPRNG ([`os_rng`]): what a deployment uses,
    /// since every site reads the same config and must not be able to rebuild the noise.
    Os,
}

/// A CSPRNG (ChaCha12) keyed with 256 bits from the operating system, for noise and keys that
/// no one else may reproduce.
pub fn os_rng() -> Result<StdRng, FedError> {
    let mut seed = [0u8; 32];
    getrandom::fill(&mut seed)
        .map_err(|e| FedError::Config(format!("the OS random source failed: {e}")))?;
    Ok(StdRng::from_seed(seed))
}

/// The rule of [`DpServer`]: its settings, accountant and noise source.
pub struct DpRule {
    config: DpConfig,
    accountant: Accountant,
    noise: NoiseSource,
}

/// A server strategy whose uploads are clipped and noised for client-level DP.
pub type DpServer = RuledServer<DpRule>;

impl RuledServer<DpRule> {
    /// Wraps `inner`; `sampling_rate` is the fraction of clients taking part in a round.
    pub fn new(
        inner: Box<dyn ServerStrategy>,
        config: DpConfig,
        sampling_rate: f64,
    ) -> Result<Self, FedError> {
        config.validate()?;
        if !(sampling_rate > 0.0 && sampling_rate <= 1.0) {
            return Err(FedError::Config(format!(
                "privacy: sampling rate {sampling_rate} must be in (0, 1]"
            )));
        }
        let accountant = Accountant::new(sampling_rate, config.noise_multiplier);
        Ok(Self { inner, rule: DpRule { config, accountant, noise: NoiseSource::Seeded } })
    }

    /// The same server drawing its noise from `noise` (seeded by default).
    pub fn with_noise(mut self, noise: NoiseSource) -> Self {
        self.rule.noise = noise;
        self
    }

    /// ε spent after `rounds` aggregated rounds.
    pub fn epsilon(&self, rounds: u64) -> f64 {
        self.rule.epsilon(rounds)
    }
}

impl DpRule {
    fn epsilon(&self, rounds: u64) -> f64 {
        self.accountant.epsilon(rounds, self.config.delta)
    }
}

impl Accountant {
    /// ε after round `round + 1`, or an error when `config.max_epsilon` forbids that round.
    pub fn check_budget(&self, config: &DpConfig, round: u64) -> Result<f64, FedError> {
        let after = self.epsilon(round + 1, config.delta);
        if let Some(max) = config.max_epsilon
            && after > max
        {
            return Err(FedError::Config(format!(
                "privacy budget: round {} would spend epsilon {after:.3} > max_epsilon {max} \
                 (delta {})",
                round + 1,
                config.delta
            )));
        }
        Ok(after)
    }
}

/// The noise stream of `client` in `round` under `seed` (a simulation's; a deployed client
/// draws its own from the OS, so that no one else can subtract it).
pub fn noise_rng(seed: u64, round: u64, client: usize) -> StdRng {
    StdRng::seed_from_u64(
        seed ^ round.wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ (client as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F),
    )
}

/// One upload made private around the global model `z`: z + clip(x − z) + `std`·N(0, 1) per
/// coordinate, with clip(d) = d·min(1, C/‖d‖); returns the values, ‖x − z‖ and whether it
/// was clipped.
pub fn privatize(
    x: &[f64],
    z: &[f64],
    clip_norm: f64,
    std: f64,
    rng: &mut impl rand::Rng,
) -> (Vec<f64>, f64, bool) {
    let norm = sq_dist(x, z).sqrt();
    let clipped = norm > clip_norm;
    let s = if clipped { clip_norm / norm } else { 1.0 };
    let out = x
        .iter()
        .zip(z)
        .map(|(xi, zi)| {
            let e: f64 = if std > 0.0 { StandardNormal.sample(rng) } else { 0.0 };
            zi + (xi - zi) * s + std * e
        })
        .collect();
    (out, norm, clipped)
}

impl UploadRule for DpRule {
    /// Refuses a round past the ε budget, then clips and noises every upload.
    fn apply(
        &self,
        inner: &dyn ServerStrategy,
        uploads: &mut [(usize, Upload)],
    ) -> Result<std::collections::BTreeMap<String, f64>, FedError> {
        let round = inner.round();
        let after = self.accountant.check_budget(&self.config, round)?;
        let n = uploads.len();
        let z = align_to_global(inner, uploads, "privacy clips uploads around the global model")?;
        let c = self.config.clip_norm;
        let std = self.config.noise_multiplier * c / (n.max(1) as f64).sqrt();
        let (mut clipped, mut norms) = (0usize, 0.0);
        for (i, up) in uploads.iter_mut() {
            let mut rng = match self.noise {
                NoiseSource::Seeded => noise_rng(self.config.seed, round, *i),
                NoiseSource::Os => os_rng()?,
            };
            let (out, norm, was_clipped) =
                privatize(&up.params.to_flat_f64(), &z, c, std, &mut rng);
            norms += norm;
            clipped += usize::from(was_clipped);
            up.params = up.params.with_flat_f64(&out)?;
            up.num_samples = 1;
        }
        let k = n.max(1) as f64;
        Ok(std::collections::BTreeMap::from([
            ("dp_epsilon".to_owned(), after),
            ("dp_clipped_fraction".to_owned(), clipped as f64 / k),
            ("dp_mean_update_norm".to_owned(), norms / k),
        ]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Standard normal CDF by Simpson's rule on the density (accurate to ~1e-12 here).
    fn phi(x: f64) -> f64 {
        let (a, n) = (-12.0f64, 20_000);
        if x <= a {
            return 0.0;
        }
        let h = (x - a) / f64::from(n);
        let f = |t: f64| (-0.5 * t * t).exp() / (2.0 * std::f64::consts::PI).sqrt();
        let mut s = f(a) + f(x);
        for k in 1..n {
            s += f(a + h * f64::from(k)) * if k % 2 == 1 { 4.0 } else { 2.0 };
        }
        s * h / 3.0
    }

    /// The exact ε of the Gaussian mechanism (sensitivity 1, noise `sigma`) at `delta`
    /// (Balle and Wang 2018), by bisection.
    fn exact_gaussian_epsilon(sigma: f64, delta: f64) -> f64 {
        let d = |e: f64| phi(-e * sigma + 0.5 / sigma) - e.exp() * phi(-e * sigma - 0.5 / sigma);
        let (mut lo, mut hi) = (0.0, 100.0);
        for _ in 0..100 {
            let mid = 0.5 * (lo + hi);
            if d(mid) > delta { lo = mid } else { hi = mid }
        }
        hi
    }

    #[test]
    fn full_participation_is_the_gaussian_mechanism_and_rdp_bounds_it_closely() {
        // T rounds of noise σ compose to one Gaussian mechanism of noise σ/√T.
        for (sigma, rounds) in [(1.0, 1u64), (2.0, 10), (4.0, 50)] {
            let acc = Accountant::new(1.0, sigma);
            let rdp = acc.epsilon(rounds, 1e-5);
            let exact = exact_gaussian_epsilon(sigma / (rounds as f64).sqrt(), 1e-5);
            assert!(rdp >= exact, "σ {sigma}, T {rounds}: RDP {rdp} below exact {exact}");
            assert!(rdp < 1.3 * exact, "σ {sigma}, T {rounds}: RDP {rdp} vs exact {exact}");
        }
        assert_eq!(rdp_sampled_gaussian(1.0, 2.0, 8), 1.0);
    }

    #[test]
    fn sampling_and_noise_lower_epsilon_and_rounds_raise_it() {
        let full = Accountant::new(1.0, 1.0);
        let half = Accountant::new(0.5, 1.0);
        let tenth = Accountant::new(0.1, 1.0);
        assert!(tenth.epsilon(10, 1e-5) < half.epsilon(10, 1e-5));
        assert!(half.epsilon(10, 1e-5) < full.epsilon(10, 1e-5));
        assert!(full.epsilon(20, 1e-5) > full.epsilon(10, 1e-5));
        assert!(Accountant::new(1.0, 2.0).epsilon(10, 1e-5) < full.epsilon(10, 1e-5));
        // q → 1 of the sampled formula meets the closed form.
        let near = rdp_sampled_gaussian(1.0 - 1e-9, 1.5, 16);
        assert!((near - 16.0 / (2.0 * 1.5 * 1.5)).abs() < 1e-5, "{near}");
        assert_eq!(full.epsilon(0, 1e-5), 0.0);
        assert_eq!(Accountant::new(1.0, 0.0).epsilon(1, 1e-5), f64::INFINITY);
        let r = full.max_rounds(8.0, 1e-5, 1000);
        assert!(full.epsilon(r, 1e-5) <= 8.0 && full.epsilon(r + 1, 1e-5) > 8.0, "{r}");
    }

    #[test]
    fn settings_out_of_range_are_named() {
        let ok = DpConfig {
            clip_norm: 1.0,
            noise_multiplier: 1.0,
            delta: 1e-5,
            max_epsilon: Some(4.0),
            seed: 0,
        };
        ok.validate().unwrap();
        let e = DpConfig { clip_norm: 0.0, ..ok }.validate().unwrap_err().to_string();
        assert!(e.contains("clip_norm"), "{e}");
        let e = DpConfig { delta: 1.0, ..ok }.validate().unwrap_err().to_string();
        assert!(e.contains("delta"), "{e}");
        let e = DpConfig { noise_multiplier: 0.0, ..ok }.validate().unwrap_err().to_string();
        assert!(e.contains("needs noise"), "{e}");
    }
}
