//! Normalisation from dataset stats: MEAN_STD, MIN_MAX, QUANTILES, QUANTILE10, IDENTITY
//! (lerobot `processor/normalize_processor.py`, eps = 1e-8).

use std::collections::BTreeMap;

use crate::error::{DataError, Result};
use crate::meta::{StatValue, Stats};

/// lerobot's `eps`.
pub const EPS: f32 = 1e-8;

/// A normalisation mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum NormMode {
    /// `(x - mean) / (std + eps)`.
    MeanStd,
    /// `2 (x - min) / (max - min) - 1`, a zero range replaced by eps.
    MinMax,
    /// As MIN_MAX with q01 / q99.
    Quantiles,
    /// As MIN_MAX with q10 / q90.
    Quantile10,
    /// Unchanged.
    Identity,
}

impl std::str::FromStr for NormMode {
    type Err = DataError;
    fn from_str(s: &str) -> Result<Self> {
        Ok(match s.to_ascii_uppercase().as_str() {
            "MEAN_STD" => Self::MeanStd,
            "MIN_MAX" => Self::MinMax,
            "QUANTILES" => Self::Quantiles,
            "QUANTILE10" => Self::Quantile10,
            "IDENTITY" => Self::Identity,
            other => {
                return Err(DataError::InvalidArgument(format!(
                    "unknown normalisation mode `{other}`"
                )));
            }
        })
    }
}

#[derive(Debug, Clone)]
enum Affine {
    Identity,
    /// (x - shift) / scale + offset, with `offset` -1 for the min/max family.
    Map {
        shape: Vec<usize>,
        shift: Vec<f32>,
        scale: Vec<f32>,
        minmax: bool,
    },
}

/// Normalises and unnormalises features with fixed per-feature modes and stats.
#[derive(Debug, Clone, Default)]
pub struct Normalizer {
    maps: BTreeMap<String, (NormMode, Affine)>,
}

fn stat<'a>(stats: &'a Stats, key: &str, name: &str) -> Result<&'a StatValue> {
    stats.get(key).and_then(|s| s.get(name)).ok_or_else(|| {
        DataError::InvalidArgument(format!(
            "stats have no `{key}.{name}`, needed to normalise `{key}`"
        ))
    })
}

impl Normalizer {
    /// Builds a normaliser for `modes` (feature key -> mode) from `stats`.
    pub fn new(stats: &Stats, modes: &BTreeMap<String, NormMode>) -> Result<Self> {
        let mut maps = BTreeMap::new();
        for (key, &mode) in modes {
            let aff = match mode {
                NormMode::Identity => Affine::Identity,
                NormMode::MeanStd => {
                    let m = stat(stats, key, "mean")?;
                    let s = stat(stats, key, "std")?;
                    Affine::Map {
                        shape: m.shape.clone(),
                        shift: m.values.iter().map(|&v| v as f32).collect(),
                        scale: s.values.iter().map(|&v| v as f32).collect(),
                        minmax: false,
                    }
                }
                NormMode::MinMax | NormMode::Quantiles | NormMode::Quantile10 => {
                    let (lo, hi) = match mode {
                        NormMode::MinMax => ("min", "max"),
                        NormMode::Quantiles => ("q01", "q99"),
                        _ => ("q10", "q90"),
                    };
                    let a = stat(stats, key, lo)?;
                    let b = stat(stats, key, hi)?;
                    Affine::Map {
                        shape: a.shape.clone(),
                        shift: a.values.iter().map(|&v| v as f32).collect(),
                        scale: a
                            .values
                            .iter()
                            .zip(&b.values)
                            .map(|(&l, &h)| {
                                let d = (h - l) as f32;
                                if d == 0.0 { EPS } else { d }
                            })
                            .collect(),
                        minmax: true,
                    }
                }
            };
            if let Affine::Map { shift, scale, .. } = &aff
                && shift.len() != scale.len()
            {
                return Err(DataError::InvalidArgument(format!("stats of `{key}` differ in size")));
            }
            maps.insert(key.clone(), (mode, aff));
        }
        Ok(Self { maps })
    }

    /// The mode of `key`, if it is normalised.
    pub fn mode(&self, key: &str) -> Option<NormMode> {
        self.maps.get(key).map(|(m, _)| *m)
    }

    /// Normalises `values` (shape `shape`) of feature `key` in place; unknown keys are left alone.
    pub fn normalize(&self, key: &str, shape: &[usize], values: &mut [f32]) -> Result<()> {
        self.apply(key, shape, values, false)
    }

    /// Inverse of [`Normalizer::normalize`].
    pub fn unnormalize(&self, key: &str, shape: &[usize], values: &mut [f32]) -> Result<()> {
        self.apply(key, shape, values, true)
    }

    fn apply(&self, key: &str, shape: &[usize], values: &mut [f32], inverse: bool) -> Result<()> {
        let Some((_, Affine::Map { shape: sshape, shift, scale, minmax })) = self.maps.get(key)
        else {
            return Ok(());
        };
        let idx = broadcast_index(sshape, shape).ok_or_else(|| {
            DataError::InvalidArgument(format!(
                "stats of `{key}` with shape {sshape:?} do not broadcast to {shape:?}"
            ))
        })?;
        for (i, v) in values.iter_mut().enumerate() {
            let j = idx(i);
            let (a, s) = (shift[j], scale[j]);
            *v = match (*minmax, inverse) {
                (false, false) => (*v - a) / (s + EPS),
                (false, true) => *v * s + a,
                (true, false) => 2.0 * (*v - a) / s - 1.0,
                (true, true) => (*v + 1.0) / 2.0 * s + a,
            };
        }
        Ok(())
    }
}

/// numpy broadcasting of a stat of shape `stat` over a tensor of shape `target` (trailing axes
/// aligned): returns the stat element for each flat tensor index.
fn broadcast_index(stat: &[usize], target: &[usize]) -> Option<impl Fn(usize) -> usize> {
    // A [1]-shaped stat (scalars) broadcasts to anything.
    let stat: Vec<usize> = stat.to_vec();
    if stat.len() > target.len() && stat.iter().product::<usize>() != 1 {
        return None;
    }
    let n = target.len();
    let mut strides = vec![0usize; n];
    let mut sstride = 1usize;
    for k in 0..stat.len().min(n) {
        let sd = stat[stat.len() - 1 - k];
        let td = target[n - 1 - k];
        if sd == td {
            strides[n - 1 - k] = sstride;
        } else if sd != 1 {
            return None;
        }
        sstride *= sd;
    }
    let dims = target.to_vec();
    Some(move |mut i: usize| {
        let mut j = 0;
        for a in (0..n).rev() {
            let c = i % dims[a];
            i /= dims[a];
            j += c * strides[a];
        }
        j
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats() -> Stats {
        let mut s = Stats::new();
        let mut f = BTreeMap::new();
        let sv = |v: Vec<f64>| StatValue { shape: vec![v.len()], values: v };
        f.insert("mean".into(), sv(vec![1.0, 2.0]));
        f.insert("std".into(), sv(vec![2.0, 4.0]));
        f.insert("min".into(), sv(vec![0.0, 5.0]));
        f.insert("max".into(), sv(vec![10.0, 5.0]));
        f.insert("q01".into(), sv(vec![1.0, 1.0]));
        f.insert("q99".into(), sv(vec![3.0, 5.0]));
        f.insert("q10".into(), sv(vec![0.0, 0.0]));
        f.insert("q90".into(), sv(vec![1.0, 1.0]));
        s.insert("action".into(), f);
        let mut img = BTreeMap::new();
        img.insert("mean".into(), StatValue { shape: vec![3, 1, 1], values: vec![0.5, 0.25, 0.0] });
        img.insert("std".into(), StatValue { shape: vec![3, 1, 1], values: vec![0.5, 0.5, 1.0] });
        s.insert("cam".into(), img);
        s
    }

    fn run(mode: NormMode, x: &[f32]) -> Vec<f32> {
        let modes = BTreeMap::from([("action".to_string(), mode)]);
        let n = Normalizer::new(&stats(), &modes).unwrap();
        let mut v = x.to_vec();
        n.normalize("action", &[x.len() / 2, 2], &mut v).unwrap();
        let mut back = v.clone();
        n.unnormalize("action", &[x.len() / 2, 2], &mut back).unwrap();
        if mode != NormMode::MinMax {
            for (a, b) in back.iter().zip(x) {
                assert!((a - b).abs() < 1e-4, "{mode:?} round trip {a} vs {b}");
            }
        }
        v
    }

    #[test]
    fn modes_follow_lerobot_formulas() {
        let x = [3.0f32, 6.0, 1.0, 2.0];
        let ms = run(NormMode::MeanStd, &x);
        assert!((ms[0] - 1.0).abs() < 1e-6 && (ms[1] - 1.0).abs() < 1e-6 && ms[2].abs() < 1e-6);
        let mm = run(NormMode::MinMax, &x);
        // Channel 1 has max == min: the denominator becomes eps.
        assert!((mm[0] - (-0.4)).abs() < 1e-6);
        assert_eq!(mm[1], 2.0 * (6.0 - 5.0) / EPS - 1.0);
        let q = run(NormMode::Quantiles, &x);
        assert!((q[0] - 1.0).abs() < 1e-6 && (q[1] - 1.5).abs() < 1e-6);
        let q10 = run(NormMode::Quantile10, &x);
        assert!((q10[0] - 5.0).abs() < 1e-6);
        assert_eq!(run(NormMode::Identity, &x), x.to_vec());
    }

    #[test]
    fn image_stats_broadcast_per_channel() {
        let modes = BTreeMap::from([("cam".to_string(), NormMode::MeanStd)]);
        let n = Normalizer::new(&stats(), &modes).unwrap();
        let mut v = vec![0.5f32; 3 * 2 * 2];
        n.normalize("cam", &[3, 2, 2], &mut v).unwrap();
        assert!(v[..4].iter().all(|x| x.abs() < 1e-6));
        assert!(v[4..8].iter().all(|x| (x - 0.5).abs() < 1e-6));
        assert!(v[8..].iter().all(|x| (x - 0.5).abs() < 1e-6));
        assert!(n.normalize("cam", &[4, 2, 2], &mut [0.0; 16]).is_err());
    }
}
