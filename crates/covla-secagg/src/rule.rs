//! Secure aggregation in front of a server strategy, run in one process: what `covla
//! simulate` uses to measure the protocol's numerical effect and its cost on a real run.
//!
//! Each round the uploads' differences from the global model z are clipped to
//! `[-range, range]` per value, encoded, masked, summed and unmasked exactly as the protocol
//! does between machines, and every upload is replaced by z + the decoded mean, which is all
//! the server of a deployment would learn. Uploads are weighed equally (the sum hides the
//! sample counts' product with each update), as Co-VLA's plain mean does. In one process the
//! simulation of course holds the plaintexts; a deployment runs the same phases between
//! machines ([`crate::session`], carried by covla's gRPC protocol) and gets the same sum.

use std::collections::BTreeMap;
use std::time::Instant;

use covla_fed::{FedError, RuledServer, ServerStrategy, Upload, UploadRule, align_to_global};
use serde::{Deserialize, Serialize};

use crate::{FixedPoint, kdf, local_round};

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
}

impl SecAggConfig {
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
        let m = crate::neighbours(0, n, degree).len();
        let threshold = self.threshold.unwrap_or(m / 2 + 1).min(m).max(2);
        Ok(Plan { degree, threshold, fp: FixedPoint::for_clients(n, self.range)? })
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
}

/// An upload's differences from the global model `z` as the protocol encodes them, and how
/// many of them lie beyond `range` (the encoding clips those).
pub fn differences(x: &[f64], z: &[f64], range: f32) -> (Vec<f32>, usize) {
    let mut clipped = 0usize;
    let d = x
        .iter()
        .zip(z)
        .map(|(x, zi)| {
            let d = (x - zi) as f32;
            if d.abs() > range {
                clipped += 1;
            }
            d
        })
        .collect();
    (d, clipped)
}

/// The global model moved by the mean of `n` decoded differences (`sum`), which every
/// upload of the round becomes.
pub fn mean_around(z: &[f64], sum: &[f64], n: usize) -> Vec<f64> {
    z.iter().zip(sum).map(|(zi, s)| zi + s / n as f64).collect()
}

/// The rule of [`SecAggServer`].
pub struct SecAggRule {
    config: SecAggConfig,
}

/// A server strategy whose round mean goes through secure aggregation.
pub type SecAggServer = RuledServer<SecAggRule>;

/// `inner` behind secure aggregation.
pub fn wrap(
    inner: Box<dyn ServerStrategy>,
    config: SecAggConfig,
) -> Result<SecAggServer, FedError> {
    config.validate()?;
    Ok(RuledServer::with_rule(inner, SecAggRule { config }))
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
        let z = align_to_global(
            inner,
            uploads,
            "secure aggregation sums uploads of the global model's layout",
        )?;
        let n = uploads.len();
        let Plan { degree, threshold: t, fp } = self.config.plan(n)?;
        let round = inner.round();
        let mut clipped = 0usize;
        let xs: Vec<Vec<f32>> = uploads
            .iter()
            .map(|(_, u)| {
                let (d, c) = differences(&u.params.to_flat_f64(), &z, self.config.range);
                clipped += c;
                d
            })
            .collect();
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
        let sum = local_round(&xs, &entropy, t, degree, round, &fp, &[])?.sum;
        let mean = mean_around(&z, &sum, n);
        for (_, u) in uploads.iter_mut() {
            u.params = u.params.with_flat_f64(&mean)?;
            u.num_samples = 1;
        }
        Ok(BTreeMap::from([
            ("secagg_bits".to_owned(), f64::from(fp.bits)),
            ("secagg_clipped_values".to_owned(), clipped as f64),
            ("time_secagg_s".to_owned(), start.elapsed().as_secs_f64()),
        ]))
    }
}
