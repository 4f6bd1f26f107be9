//! Secure aggregation in front of a server strategy, run in one process: what `covla
//! simulate` uses to measure the protocol's numerical effect and its cost on a real run.
//!
//! Each round the uploads' differences from the global model z are clipped to
//! `[-range, range]` per value, encoded, masked, summed and unmasked exactly as the protocol
//! does between machines, and every upload is replaced by z + the decoded mean, which is all
//! the server of a deployment would learn (FlexLoRA's uploads are summed as their dense
//! products s·B·A, [`covla_fed::SecureSum`], which is what its SVD needs). Uploads are weighed as the strategy weighs them:
//! equally for Co-VLA's z-update, by sample count for FedAvg's mean (each client encodes
//! w_i·d_i with w_i = n_i·m/Σn and the server divides the sum by Σ w_i), equally under DP. In
//! one process the
//! simulation of course holds the plaintexts; a deployment runs the same phases between
//! machines ([`crate::session`], carried by covla's gRPC protocol) and gets the same sum.

use std::collections::BTreeMap;
use std::time::Instant;

use covla_fed::privacy::{Accountant, DpConfig, noise_rng, privatize};
use covla_fed::{FedError, RuledServer, ServerStrategy, Upload, UploadRule};
use rand::rngs::StdRng;
use serde::{Deserialize, Serialize};

use crate::{FixedPoint, Graph, kdf, local_round};

/// Secure-aggregation settings of a run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SecAggConfig {
    /// Each value of an upload's difference from the global model is clipped to
    /// `[-range, range]` before encoding.
    pub range: f32,
    /// Shamir threshold t (`None`: a majority of a neighbourhood, ⌊m/2⌋ + 1 of its m).
    #[serde(default)]
    pub threshold: Option<usize>,
    /// SecAgg+'s neighbourhood degree (`None`: every pair, SecAgg).
    #[serde(default)]
    pub degree: Option<usize>,
    /// Seed of the clients' key material (a deployment draws it from the OS).
    #[serde(default)]
    pub seed: u64,
    /// How the neighbourhoods of `degree` are drawn.
    #[serde(default)]
    pub graph: GraphKind,
}

/// How a sparse round's neighbourhoods are drawn ([`crate::Graph`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GraphKind {
    /// SecAgg+'s: the Harary graph with its labels permuted afresh each round.
    #[default]
    Random,
    /// The Harary graph on the clients' own order, the same every round.
    Ring,
}

impl SecAggConfig {
    /// Values clipped to `[-range, range]`, every pair masked, a majority threshold, key
    /// material from seed 0 (the simulation's; a deployment draws its own), SecAgg+'s graph
    /// rule.
    pub fn with_range(range: f32) -> Self {
        Self { range, threshold: None, degree: None, seed: 0, graph: GraphKind::default() }
    }

    /// Checks the settings; the error names the field.
    pub fn validate(&self) -> Result<(), FedError> {
        if !(self.range.is_finite() && self.range > 0.0) {
            return Err(FedError::Config(format!("secagg: range {} must be positive", self.range)));
        }
        if self.threshold.is_some_and(|t| t < 2) {
            return Err(FedError::Config("secagg: threshold must be at least 2".into()));
        }
        Ok(())
    }

    /// The graph degree, threshold and encoding of a round of `n` clients: every pair unless
    /// `degree` is set, the threshold as set (or a majority of a neighbourhood) within
    /// `2..=m`, and the finest encoding whose sum of `n` values cannot wrap.
    pub fn plan(&self, n: usize) -> Result<Plan, crate::SecAggError> {
        if n < 2 {
            return Err(crate::SecAggError::Invalid(format!(
                "secure aggregation needs two clients, got {n}"
            )));
        }
        let degree = self.degree.unwrap_or(n - 1).min(n - 1);
        let m = Graph::ring(n, degree).neighbourhood();
        let threshold = self.threshold.unwrap_or(m / 2 + 1).min(m).max(2);
        Ok(Plan {
            degree,
            threshold,
            fp: FixedPoint::for_clients(n, self.range)?,
            graph: self.graph,
        })
    }
}

/// What [`SecAggConfig::plan`] decides for a round.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Plan {
    /// Neighbourhood degree.
    pub degree: usize,
    /// Shamir threshold.
    pub threshold: usize,
    /// Encoding.
    pub fp: FixedPoint,
    /// How the neighbourhoods are drawn.
    pub graph: GraphKind,
}

impl GraphKind {
    /// The graph of `degree` on `n` clients; a random one is drawn from `seed` (the round, or
    /// a deployment's session id), which both sides know.
    pub fn graph(self, n: usize, degree: usize, seed: u64) -> Graph {
        match self {
            GraphKind::Random => Graph::random(n, degree, seed),
            GraphKind::Ring => Graph::ring(n, degree),
        }
    }
}

impl Plan {
    /// The round's graph on `n` clients (see [`GraphKind::graph`]).
    pub fn graph(&self, n: usize, seed: u64) -> Graph {
        self.graph.graph(n, self.degree, seed)
    }
}

/// One upload prepared for masking: its differences from the global model as the protocol
/// encodes them, and what distributed DP did to it.
#[derive(Debug, Clone)]
pub struct Prepared {
    /// x − z (after DP's clipping and noise share), as f32.
    pub values: Vec<f32>,
    /// Values beyond the encoding's range (the encoding clips them).
    pub clipped_values: usize,
    /// ‖x − z‖ before DP's clipping (0 without DP).
    pub norm: f64,
    /// Whether DP's clipping scaled the upload.
    pub norm_clipped: bool,
}

/// Client-level DP inside the protocol (distributed DP): each client clips its difference
/// from the global model to `config.clip_norm` and adds its own share of the noise,
/// N(0, σ²C²/t) per coordinate for the session's threshold t. Any t or more survivors' shares
/// sum to at least the Gaussian mechanism's noise σC, so the accountant's ε holds whoever
/// drops; with all n present the noise is √(n/t) times that. The server never sees an
/// unnoised upload, nor the noise of any one client.
#[derive(Debug, Clone, Copy)]
pub struct NoiseShare<'a> {
    /// The run's privacy settings.
    pub config: &'a DpConfig,
    /// The session's threshold.
    pub threshold: usize,
}

impl NoiseShare<'_> {
    /// Standard deviation of one client's share: σC/√t.
    pub fn std(&self) -> f64 {
        self.config.noise_multiplier * self.config.clip_norm / (self.threshold.max(1) as f64).sqrt()
    }
}

/// An upload's weight in the round's mean when the strategy weighs by samples: its count
/// `num_samples` times the `members` of the round over their `total` count, so that equal
/// counts weigh exactly 1 (the unweighted mean, bit for bit).
pub fn sample_weight(num_samples: u64, members: usize, total: u64) -> f64 {
    (num_samples as f64 * members as f64) / total as f64
}

/// Prepares upload `x` around the global model `z` for an encoding of `range`, scaled by its
/// `weight` in the mean ([`sample_weight`], or 1), through distributed DP when `dp` is set
/// (its noise drawn from `rng`; DP weighs every upload equally).
pub fn prepare(
    x: &[f64],
    z: &[f64],
    range: f32,
    weight: f64,
    dp: Option<(NoiseShare<'_>, &mut StdRng)>,
) -> Prepared {
    let (private, norm, norm_clipped) = match dp {
        Some((share, rng)) => {
            let (v, norm, c) = privatize(x, z, share.config.clip_norm, share.std(), rng);
            (Some(v), norm, c)
        }
        None => (None, 0.0, false),
    };
    let x = private.as_deref().unwrap_or(x);
    let mut clipped_values = 0usize;
    let values = x
        .iter()
        .zip(z)
        .map(|(x, zi)| {
            let d = ((x - zi) * weight) as f32;
            if d.abs() > range {
                clipped_values += 1;
            }
            d
        })
        .collect();
    Prepared { values, clipped_values, norm, norm_clipped }
}

/// The global model moved by the weighted mean of the decoded differences (`sum`, their
/// weights adding up to `total_weight`), which every upload of the round becomes.
pub fn mean_around(z: &[f64], sum: &[f64], total_weight: f64) -> Vec<f64> {
    z.iter().zip(sum).map(|(zi, s)| zi + s / total_weight).collect()
}

/// The rule of [`SecAggServer`].
pub struct SecAggRule {
    config: SecAggConfig,
    dp: Option<(DpConfig, Accountant)>,
}

/// A server strategy whose round mean goes through secure aggregation.
pub type SecAggServer = RuledServer<SecAggRule>;

/// `inner` behind secure aggregation.
pub fn wrap(
    inner: Box<dyn ServerStrategy>,
    config: SecAggConfig,
) -> Result<SecAggServer, FedError> {
    wrap_private(inner, config, None)
}

/// `inner` behind secure aggregation with distributed DP ([`NoiseShare`]) when `dp` is set
/// (its settings, and the fraction of clients per round for the accountant).
pub fn wrap_private(
    inner: Box<dyn ServerStrategy>,
    config: SecAggConfig,
    dp: Option<(DpConfig, f64)>,
) -> Result<SecAggServer, FedError> {
    config.validate()?;
    let dp = match dp {
        Some((d, q)) => {
            d.validate()?;
            if !(q > 0.0 && q <= 1.0) {
                return Err(FedError::Config(format!(
                    "privacy: sampling rate {q} must be in (0, 1]"
                )));
            }
            Some((d, Accountant::new(q, d.noise_multiplier)))
        }
        None => None,
    };
    Ok(RuledServer::with_rule(inner, SecAggRule { config, dp }))
}

impl From<crate::SecAggError> for FedError {
    fn from(e: crate::SecAggError) -> Self {
        FedError::Protocol(e.to_string())
    }
}

impl UploadRule for SecAggRule {
    fn apply(
        &self,
        inner: &dyn ServerStrategy,
        uploads: &mut [(usize, Upload)],
    ) -> Result<BTreeMap<String, f64>, FedError> {
        let start = Instant::now();
        // The uploads' differences from the global model, or FlexLoRA's dense products.
        let form = inner.secure_sum();
        let reference = form.reference(&inner.global())?;
        let spec = reference.spec();
        let z = reference.to_flat_f64();
        let xs: Vec<Vec<f64>> = uploads
            .iter()
            .map(|(i, u)| form.flat_summand(&u.params, &spec, *i))
            .collect::<Result<_, _>>()?;
        let n = uploads.len();
        let plan = self.config.plan(n)?;
        let (t, fp) = (plan.threshold, plan.fp);
        let round = inner.round();
        let mut metrics = BTreeMap::new();
        if let Some((dp, acc)) = &self.dp {
            metrics.insert("dp_epsilon".to_owned(), acc.check_budget(dp, round)?);
        }
        // FedAvg's weighted mean goes through the protocol as Σ w_i d_i over Σ w_i; DP weighs
        // uploads equally (a weight above 1 would exceed the clipped sensitivity).
        let total: u64 = if self.dp.is_none() && inner.weights_by_samples() {
            let t = uploads.iter().map(|(_, u)| u.num_samples).try_fold(0u64, u64::checked_add);
            match t {
                Some(t) if t > 0 => t,
                _ => {
                    return Err(FedError::Protocol(
                        "secure aggregation of a sample-weighted mean: the uploads' sample \
                         counts are 0 or overflow"
                            .into(),
                    ));
                }
            }
        } else {
            0
        };
        let weight_of =
            |u: &Upload| if total == 0 { 1.0 } else { sample_weight(u.num_samples, n, total) };
        let total_weight: f64 = uploads.iter().map(|(_, u)| weight_of(u)).sum();
        let (mut clipped, mut norms, mut norm_clipped) = (0usize, 0.0, 0usize);
        let xs: Vec<Vec<f32>> = uploads
            .iter()
            .zip(&xs)
            .map(|((i, u), x)| {
                let mut rng = self.dp.as_ref().map(|(dp, _)| noise_rng(dp.seed, round, *i));
                let share = self.dp.as_ref().map(|(config, _)| NoiseShare { config, threshold: t });
                let p = prepare(x, &z, self.config.range, weight_of(u), share.zip(rng.as_mut()));
                clipped += p.clipped_values;
                norms += p.norm;
                norm_clipped += usize::from(p.norm_clipped);
                p.values
            })
            .collect();
        if self.dp.is_some() {
            metrics.insert("dp_clipped_fraction".to_owned(), norm_clipped as f64 / n as f64);
            metrics.insert("dp_mean_update_norm".to_owned(), norms / n as f64);
        }
        let entropy: Vec<[u8; 96]> = uploads
            .iter()
            .map(|(id, _)| {
                let mut e = [0u8; 96];
                let mut seed = self.config.seed.to_le_bytes().to_vec();
                seed.extend((*id as u64).to_le_bytes());
                for (c, chunk) in e.chunks_mut(32).enumerate() {
                    chunk.copy_from_slice(&kdf(&format!("covla-secagg entropy {c}"), &seed, round));
                }
                e
            })
            .collect();
        let sum = local_round(&xs, &entropy, t, &plan.graph(n, round), round, &fp, &[])?.sum;
        let mean = reference.with_flat_f64(&mean_around(&z, &sum, total_weight))?;
        for (_, u) in uploads.iter_mut() {
            u.params = mean.clone();
            u.num_samples = 1;
        }
        metrics.insert("secagg_bits".to_owned(), f64::from(fp.bits));
        metrics.insert("secagg_values".to_owned(), z.len() as f64);
        metrics.insert("secagg_clipped_values".to_owned(), clipped as f64);
        metrics.insert("time_secagg_s".to_owned(), start.elapsed().as_secs_f64());
        Ok(metrics)
    }

    fn yields_secure_mean(&self) -> bool {
        true
    }
}
