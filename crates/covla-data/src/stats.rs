//! Statistics as lerobot's `compute_stats.py` computes them: per episode, then aggregated
//! (count-weighted means, parallel variance, count-weighted quantile averages, elementwise min/max).

use std::collections::BTreeMap;

use crate::meta::{StatValue, Stats};

/// Quantile statistics written by lerobot, with their levels.
pub const QUANTILES: [(&str, f64); 5] =
    [("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)];

/// Frames of an episode used for image stats: `round(linspace(0, len-1, n))` with
/// `n = max(min(len, 100), min(int(len^0.75), 10000))`, capped at `len`.
pub fn image_sample_indices(len: usize) -> Vec<usize> {
    if len == 0 {
        return Vec::new();
    }
    let n = len.min(100).max(((len as f64).powf(0.75) as usize).min(10_000)).min(len);
    if n == 1 {
        return vec![0];
    }
    (0..n)
        .map(|i| {
            crate::video::round_half_even(i as f64 * (len - 1) as f64 / (n - 1) as f64) as usize
        })
        .collect()
}

/// Stride lerobot uses to downsample large images before stats (1 below 300 px).
pub fn image_stride(h: usize, w: usize) -> usize {
    let m = h.max(w);
    if m >= 300 { (m / 150).max(1) } else { 1 }
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    // numpy's default (linear) interpolation.
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64)
}

/// Stats of `rows` samples with `dims` channels each (`data[r * dims + d]`); `count` is what the
/// `count` stat reports; `shape` is the stat shape (e.g. `[dims]` or `[3, 1, 1]`).
pub fn feature_stats(
    data: &[f64],
    dims: usize,
    count: usize,
    shape: &[usize],
) -> BTreeMap<String, StatValue> {
    let rows = data.len().checked_div(dims).unwrap_or(0);
    let mut out: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for d in 0..dims {
        let mut col: Vec<f64> = (0..rows).map(|r| data[r * dims + d]).collect();
        let n = col.len().max(1) as f64;
        let mean = col.iter().sum::<f64>() / n;
        let var = (col.iter().map(|x| x * x).sum::<f64>() / n - mean * mean).max(0.0);
        col.sort_by(f64::total_cmp);
        let (min, max) = (col.first().copied().unwrap_or(0.0), col.last().copied().unwrap_or(0.0));
        out.entry("min".into()).or_default().push(min);
        out.entry("max".into()).or_default().push(max);
        out.entry("mean".into()).or_default().push(mean);
        out.entry("std".into()).or_default().push(var.sqrt());
        for (name, q) in QUANTILES {
            out.entry(name.into()).or_default().push(if col.is_empty() {
                0.0
            } else {
                quantile(&col, q)
            });
        }
    }
    let mut stats: BTreeMap<String, StatValue> =
        out.into_iter().map(|(k, v)| (k, StatValue { shape: shape.to_vec(), values: v })).collect();
    stats.insert("count".into(), StatValue { shape: vec![1], values: vec![count as f64] });
    stats
}

/// Aggregates per-episode stats as lerobot's `aggregate_stats`.
pub fn aggregate(episodes: &[Stats]) -> Stats {
    let mut out = Stats::new();
    let keys: std::collections::BTreeSet<&String> =
        episodes.iter().flat_map(|s| s.keys()).collect();
    for key in keys {
        let parts: Vec<&BTreeMap<String, StatValue>> =
            episodes.iter().filter_map(|s| s.get(key)).collect();
        let Some(first) = parts.first() else { continue };
        let Some(mean0) = first.get("mean") else { continue };
        let dims = mean0.values.len();
        let counts: Vec<f64> =
            parts.iter().map(|p| p.get("count").map_or(0.0, |c| c.values[0])).collect();
        let total: f64 = counts.iter().sum();
        let weighted = |name: &str| -> Vec<f64> {
            (0..dims)
                .map(|d| {
                    parts
                        .iter()
                        .zip(&counts)
                        .map(|(p, c)| p.get(name).map_or(0.0, |s| s.values[d]) * c)
                        .sum::<f64>()
                        / total.max(f64::MIN_POSITIVE)
                })
                .collect()
        };
        let mean = weighted("mean");
        let var: Vec<f64> = (0..dims)
            .map(|d| {
                parts
                    .iter()
                    .zip(&counts)
                    .map(|(p, c)| {
                        let m = p.get("mean").map_or(0.0, |s| s.values[d]);
                        let s = p.get("std").map_or(0.0, |s| s.values[d]);
                        c * (s * s + (m - mean[d]).powi(2))
                    })
                    .sum::<f64>()
                    / total.max(f64::MIN_POSITIVE)
            })
            .collect();
        let fold = |name: &str, f: fn(f64, f64) -> f64| -> Vec<f64> {
            (0..dims)
                .map(|d| {
                    parts
                        .iter()
                        .filter_map(|p| p.get(name))
                        .map(|s| s.values[d])
                        .reduce(f)
                        .unwrap_or(0.0)
                })
                .collect()
        };
        let shape = mean0.shape.clone();
        let mut m = BTreeMap::new();
        let sv = |v: Vec<f64>| StatValue { shape: shape.clone(), values: v };
        m.insert("min".to_string(), sv(fold("min", f64::min)));
        m.insert("max".to_string(), sv(fold("max", f64::max)));
        m.insert("std".to_string(), sv(var.iter().map(|v| v.sqrt()).collect()));
        m.insert("mean".to_string(), sv(mean));
        for (name, _) in QUANTILES {
            if parts.iter().all(|p| p.contains_key(name)) {
                m.insert(name.to_string(), sv(weighted(name)));
            }
        }
        m.insert("count".to_string(), StatValue { shape: vec![1], values: vec![total] });
        out.insert(key.clone(), m);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aggregate_pools_mean_and_std_exactly() {
        let a = [1.0, 2.0, 3.0];
        let b = [10.0, 20.0];
        let ea = Stats::from([("x".to_string(), feature_stats(&a, 1, 3, &[1]))]);
        let eb = Stats::from([("x".to_string(), feature_stats(&b, 1, 2, &[1]))]);
        let all = feature_stats(&[1.0, 2.0, 3.0, 10.0, 20.0], 1, 5, &[1]);
        let agg = aggregate(&[ea, eb]);
        for k in ["mean", "std", "min", "max", "count"] {
            assert!((agg["x"][k].values[0] - all[k].values[0]).abs() < 1e-12, "{k}");
        }
        // Quantiles are count-weighted averages of the per-episode ones, as lerobot does.
        assert!((agg["x"]["q50"].values[0] - (3.0 * 2.0 + 2.0 * 15.0) / 5.0).abs() < 1e-12);
        assert_eq!(image_sample_indices(5), vec![0, 1, 2, 3, 4]);
        assert_eq!(image_sample_indices(1000).len(), 177);
        assert_eq!(image_stride(480, 640), 4);
    }
}
