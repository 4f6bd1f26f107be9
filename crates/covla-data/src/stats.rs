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

/// Bins of the per-episode histograms that quantiles are read from (lerobot: 5,000).
pub const QUANTILE_BINS: usize = 5000;

/// Margin added below the minimum and above the maximum of the histogram range. Inferred from
/// lerobot's output: a q01 that falls in the first bin comes out as `min - 1e-10` (the fixtures'
/// `timestamp` q01 is exactly -1e-10, and image q01 is -1e-10 / 255).
pub const HISTOGRAM_MARGIN: f64 = 1e-10;

/// Quantiles of `values` estimated as lerobot does (reference notes, §6): a histogram of
/// [`QUANTILE_BINS`] equal bins over `[min - margin, max + margin]`; for level `q` the target
/// count is `q * n`; the answer lies in the first bin whose cumulative count reaches it, placed
/// by linear interpolation inside that bin (the lower range end if it is the first bin).
pub fn histogram_quantiles(values: &[f64], levels: &[f64]) -> Vec<f64> {
    if values.is_empty() {
        return vec![0.0; levels.len()];
    }
    let (min, max) =
        values.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
    let (lo, hi) = (min - HISTOGRAM_MARGIN, max + HISTOGRAM_MARGIN);
    let bins = QUANTILE_BINS;
    let step = (hi - lo) / bins as f64;
    // Edges as numpy's linspace gives them: lo + i * step, the last one exactly hi.
    let edge = |i: usize| if i == bins { hi } else { lo + i as f64 * step };
    let mut hist = vec![0f64; bins];
    for &x in values {
        // Bins are [edge(b), edge(b + 1)), the last one closed; the estimate from the
        // arithmetic is corrected against the edges themselves.
        let mut b = (((x - lo) / step) as usize).min(bins - 1);
        if b > 0 && x < edge(b) {
            b -= 1;
        } else if b + 1 < bins && x >= edge(b + 1) {
            b += 1;
        }
        hist[b] += 1.0;
    }
    let mut cumsum = hist.clone();
    for i in 1..bins {
        cumsum[i] += cumsum[i - 1];
    }
    let n = values.len() as f64;
    levels
        .iter()
        .map(|&q| {
            let target = q * n;
            // First bin whose cumulative count reaches the target (numpy's searchsorted, left).
            let idx = cumsum.partition_point(|&c| c < target);
            if idx == 0 {
                edge(0)
            } else if idx >= bins {
                edge(bins)
            } else {
                let before = cumsum[idx - 1];
                let inside = cumsum[idx] - before;
                let frac = if inside > 0.0 { (target - before) / inside } else { 0.0 };
                edge(idx) + frac * (edge(idx + 1) - edge(idx))
            }
        })
        .collect()
}

/// The arithmetic of the per-episode mean and std.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reduction {
    /// float64 sums (lerobot's arrays of Python floats and integers: `timestamp`, indices).
    F64,
    /// float32 sums accumulated sample by sample, as numpy reduces a float32 `(n, channels)`
    /// array over its first axis (no pairwise summation across rows): float32 features and
    /// images (lerobot reduces their 0..=255 values as float32). Over tens of thousands of
    /// pixels the rounding of the sum of squares moves the std by up to about 3e-4.
    F32,
}

/// Stats of `rows` samples with `dims` channels each (`data[r * dims + d]`); `count` is what the
/// `count` stat reports; `shape` is the stat shape (e.g. `[dims]` or `[3, 1, 1]`).
pub fn feature_stats(
    data: &[f64],
    dims: usize,
    count: usize,
    shape: &[usize],
) -> BTreeMap<String, StatValue> {
    feature_stats_with(data, dims, count, shape, 1.0, Reduction::F64)
}

/// [`feature_stats`] of `data` computed on its own scale with the given arithmetic, then every
/// stat but `count` multiplied by `scale` (lerobot computes image stats on 0..=255 values, then
/// divides by 255; with [`Reduction::F32`] that division is in float32 too).
pub fn feature_stats_with(
    data: &[f64],
    dims: usize,
    count: usize,
    shape: &[usize],
    scale: f64,
    reduction: Reduction,
) -> BTreeMap<String, StatValue> {
    let rows = data.len().checked_div(dims).unwrap_or(0);
    let levels: Vec<f64> = QUANTILES.iter().map(|(_, q)| *q).collect();
    let mut out: BTreeMap<String, Vec<f64>> = BTreeMap::new();
    for d in 0..dims {
        let col: Vec<f64> = (0..rows).map(|r| data[r * dims + d]).collect();
        // Population std as sqrt(E[x^2] - E[x]^2), clamped at 0.
        let (mean, std) = match reduction {
            Reduction::F64 => {
                let n = col.len().max(1) as f64;
                let mean = col.iter().sum::<f64>() / n;
                let var = (col.iter().map(|x| x * x).sum::<f64>() / n - mean * mean).max(0.0);
                (mean * scale, var.sqrt() * scale)
            }
            Reduction::F32 => {
                let n = col.len().max(1) as f32;
                let (mut sum, mut sq) = (0f32, 0f32);
                for &x in &col {
                    let x = x as f32;
                    sum += x;
                    sq += x * x;
                }
                let mean = sum / n;
                let var = (sq / n - mean * mean).max(0.0);
                let s = scale as f32;
                (f64::from(mean * s), f64::from(var.sqrt() * s))
            }
        };
        let (min, max) = if col.is_empty() {
            (0.0, 0.0)
        } else {
            col.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)))
        };
        out.entry("min".into()).or_default().push(min * scale);
        out.entry("max".into()).or_default().push(max * scale);
        out.entry("mean".into()).or_default().push(mean);
        out.entry("std".into()).or_default().push(std);
        for ((name, _), v) in QUANTILES.iter().zip(histogram_quantiles(&col, &levels)) {
            out.entry((*name).into()).or_default().push(v * scale);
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
    fn histogram_quantiles_sit_in_the_bin_of_the_order_statistic() {
        // 0..100: the estimate for level q lies in the bin of the ceil(q n)-th smallest value,
        // at most one bin width above it; numpy's linear rule would give 49.5 for q = 0.5.
        let values: Vec<f64> = (0..100).map(f64::from).collect();
        let levels = [0.1, 0.5, 0.9, 0.99];
        let step = 99.0 / QUANTILE_BINS as f64;
        for (q, r) in levels.iter().zip(histogram_quantiles(&values, &levels)) {
            let k = (q * 100.0f64).ceil() - 1.0;
            assert!(r >= k && r <= k + step + 1e-9, "q {q}: {r} not in [{k}, {}]", k + step);
        }
        // A level reached inside the first bin gives the lower end of the range.
        assert_eq!(histogram_quantiles(&values, &[0.005]), vec![-HISTOGRAM_MARGIN]);
        // Constant data: every level within the margin of the value.
        assert!((histogram_quantiles(&[3.0; 7], &[0.5])[0] - 3.0).abs() <= HISTOGRAM_MARGIN);
        // The maximum lands in the last (closed) bin: q = 1 gives the upper range end.
        assert!((histogram_quantiles(&values, &[1.0])[0] - 99.0).abs() < 1e-6);
    }

    #[test]
    fn aggregate_pools_mean_and_std_exactly() {
        let a = [1.0, 2.0, 3.0];
        let b = [10.0, 20.0];
        let ea = Stats::from([("x".to_string(), feature_stats(&a, 1, 3, &[1]))]);
        let eb = Stats::from([("x".to_string(), feature_stats(&b, 1, 2, &[1]))]);
        let all = feature_stats(&[1.0, 2.0, 3.0, 10.0, 20.0], 1, 5, &[1]);
        let agg = aggregate(&[ea.clone(), eb.clone()]);
        for k in ["mean", "std", "min", "max", "count"] {
            assert!((agg["x"][k].values[0] - all[k].values[0]).abs() < 1e-12, "{k}");
        }
        // Quantiles are count-weighted averages of the per-episode ones, as lerobot does.
        let q50 = |s: &Stats| s["x"]["q50"].values[0];
        assert!(
            (agg["x"]["q50"].values[0] - (3.0 * q50(&ea) + 2.0 * q50(&eb)) / 5.0).abs() < 1e-12
        );
        assert_eq!(image_sample_indices(5), vec![0, 1, 2, 3, 4]);
        assert_eq!(image_sample_indices(1000).len(), 177);
        assert_eq!(image_stride(480, 640), 4);
    }
}
