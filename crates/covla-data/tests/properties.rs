//! Property tests: normalisation round trips, client splits partition the episodes, delta
//! windows stay inside their episode, histogram quantiles are ordered and bounded.
#![allow(clippy::unwrap_used)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use covla_data::chunks::delta_window;
use covla_data::meta::{DatasetMeta, DatasetVersion, Episode, Info, StatValue, Stats};
use covla_data::normalize::{NormMode, Normalizer};
use covla_data::split::{dirichlet, iid, with_heldout};
use covla_data::stats::{HISTOGRAM_MARGIN, QUANTILE_BINS, histogram_quantiles};
use proptest::prelude::*;

fn config() -> ProptestConfig {
    // Few cases: CI runs on 2 cores next to heavier crates.
    ProptestConfig { cases: 64, ..ProptestConfig::default() }
}

fn sv(values: Vec<f64>) -> StatValue {
    StatValue { shape: vec![values.len()], values }
}

/// Stats of one 3-channel feature `x` with the given per-channel lower ends and spreads.
fn stats(lo: &[f64], spread: &[f64]) -> Stats {
    let hi: Vec<f64> = lo.iter().zip(spread).map(|(l, s)| l + s).collect();
    let m = BTreeMap::from([
        ("mean".to_string(), sv(lo.to_vec())),
        ("std".to_string(), sv(spread.to_vec())),
        ("min".to_string(), sv(lo.to_vec())),
        ("max".to_string(), sv(hi.clone())),
        ("q01".to_string(), sv(lo.to_vec())),
        ("q99".to_string(), sv(hi.clone())),
        ("q10".to_string(), sv(lo.to_vec())),
        ("q90".to_string(), sv(hi)),
    ]);
    Stats::from([("x".to_string(), m)])
}

/// A metadata-only dataset whose episodes have the given task indices.
fn meta_with_tasks(tasks: &[usize]) -> DatasetMeta {
    let info = Info::from_json(
        Path::new("synthetic/meta/info.json"),
        serde_json::json!({
            "codebase_version": "v3.0", "fps": 10, "features": {},
            "total_episodes": tasks.len(), "total_frames": tasks.len(), "total_tasks": 4,
            "chunks_size": 1000, "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
        }),
    )
    .unwrap();
    let names: BTreeMap<i64, String> = (0..4).map(|t| (t, format!("task {t}"))).collect();
    let episodes = tasks
        .iter()
        .enumerate()
        .map(|(e, &t)| Episode {
            episode_index: e as i64,
            tasks: vec![names[&(t as i64)].clone()],
            length: 1,
            data_chunk_index: 0,
            data_file_index: 0,
            dataset_from_index: e,
            dataset_to_index: e + 1,
            videos: BTreeMap::new(),
            stats: None,
        })
        .collect();
    DatasetMeta {
        root: PathBuf::from("synthetic"),
        version: DatasetVersion::V30,
        info,
        tasks: names,
        episodes,
        stats: None,
    }
}

fn assert_partition(parts: &[Vec<usize>], n: usize) {
    let mut seen = BTreeSet::new();
    for p in parts {
        for &e in p {
            assert!(e < n, "episode {e} of {n}");
            assert!(seen.insert(e), "episode {e} given twice");
        }
    }
    assert_eq!(seen.len(), n, "some episodes were given to no client");
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn normalize_then_unnormalize_is_the_identity(
        lo in prop::collection::vec(-100.0f64..100.0, 3),
        spread in prop::collection::vec(1e-2f64..100.0, 3),
        values in prop::collection::vec(-300.0f32..300.0, 12),
        mode in prop::sample::select(vec![NormMode::MeanStd, NormMode::MinMax, NormMode::Quantiles, NormMode::Quantile10, NormMode::Identity]),
    ) {
        let st = stats(&lo, &spread);
        let n = Normalizer::new(&st, &BTreeMap::from([("x".to_string(), mode)])).unwrap();
        let shape = [4, 3];
        let mut v = values.clone();
        n.normalize("x", &shape, &mut v).unwrap();
        n.unnormalize("x", &shape, &mut v).unwrap();
        for (i, (a, b)) in v.iter().zip(&values).enumerate() {
            let c = i % 3;
            // f32 rounding on the way there and back, plus the 1e-8 of MEAN_STD's denominator.
            let tol = 1e-5 * (b.abs() + lo[c].abs() as f32 + spread[c] as f32) + 1e-5;
            prop_assert!((a - b).abs() <= tol, "{mode:?} ch {c}: {b} -> {a}");
        }
        // The range ends of the min/max-style modes map to -1 and 1.
        if matches!(mode, NormMode::MinMax | NormMode::Quantiles | NormMode::Quantile10) {
            let mut ends: Vec<f32> = lo.iter().chain(lo.iter().zip(&spread).map(|(l, s)| l + s).collect::<Vec<_>>().iter()).map(|&x| x as f32).collect();
            n.normalize("x", &[2, 3], &mut ends).unwrap();
            for (i, e) in ends.iter().enumerate() {
                let want = if i < 3 { -1.0 } else { 1.0 };
                prop_assert!((e - want).abs() < 1e-3, "{mode:?}: end {i} -> {e}");
            }
        }
    }

    #[test]
    fn iid_split_partitions_evenly(n in 1usize..200, clients in 1usize..20, seed in any::<u64>()) {
        prop_assume!(clients <= n);
        let parts = iid(n, clients, seed).unwrap();
        prop_assert_eq!(parts.len(), clients);
        assert_partition(&parts, n);
        let (min, max) = (parts.iter().map(Vec::len).min().unwrap(), parts.iter().map(Vec::len).max().unwrap());
        prop_assert!(max - min <= 1, "sizes {min}..{max}");
        prop_assert_eq!(parts, iid(n, clients, seed).unwrap(), "same seed, same split");
    }

    #[test]
    fn dirichlet_split_partitions_with_no_empty_client(
        tasks in prop::collection::vec(0usize..4, 8..80),
        clients in 1usize..6,
        beta in 0.3f64..5.0,
        seed in any::<u64>(),
    ) {
        let meta = meta_with_tasks(&tasks);
        let parts = dirichlet(&meta, clients, beta, seed).unwrap();
        prop_assert_eq!(parts.len(), clients);
        assert_partition(&parts, tasks.len());
        prop_assert!(parts.iter().all(|p| !p.is_empty()));
    }

    #[test]
    fn heldout_split_keeps_every_episode_once(
        sizes in prop::collection::vec(1usize..30, 1..6),
        fraction in 0.0f64..0.9,
        seed in any::<u64>(),
    ) {
        let mut next = 0;
        let parts: Vec<(usize, String, Vec<usize>)> = sizes
            .iter()
            .map(|&k| { let eps: Vec<usize> = (next..next + k).collect(); next += k; (0, String::new(), eps) })
            .collect();
        let out = with_heldout(parts.clone(), fraction, seed).unwrap();
        for (c, (_, _, eps)) in out.iter().zip(&parts) {
            let mut all: Vec<usize> = c.train.iter().chain(&c.heldout).copied().collect();
            all.sort_unstable();
            prop_assert_eq!(&all, eps);
            prop_assert!(!c.train.is_empty(), "a client kept no training episode");
            if fraction > 0.0 && eps.len() >= 2 {
                prop_assert!(!c.heldout.is_empty());
            }
        }
    }

    #[test]
    fn delta_window_clamps_to_the_episode_and_flags_padding(
        from in 0usize..100,
        len in 1usize..60,
        offset in 0usize..60,
        deltas in prop::collection::vec(-70i64..70, 1..50),
    ) {
        let to = from + len;
        let idx = from + offset % len;
        let (rows, pad) = delta_window(idx, &deltas, from, to);
        prop_assert_eq!(rows.len(), deltas.len());
        prop_assert_eq!(pad.len(), deltas.len());
        for ((&r, &p), &d) in rows.iter().zip(&pad).zip(&deltas) {
            let q = idx as i64 + d;
            prop_assert!((from..to).contains(&r), "row {r} outside [{from}, {to})");
            prop_assert_eq!(p, q < from as i64 || q >= to as i64);
            if p {
                // Padding repeats the first or last frame of the episode.
                prop_assert_eq!(r, if q < from as i64 { from } else { to - 1 });
            } else {
                prop_assert_eq!(r as i64, q);
            }
        }
    }

    #[test]
    fn histogram_quantiles_are_ordered_bounded_and_near_the_order_statistic(
        mut values in prop::collection::vec(-1e3f64..1e3, 1..300),
    ) {
        let levels = [0.01, 0.1, 0.5, 0.9, 0.99];
        let q = histogram_quantiles(&values, &levels);
        values.sort_by(f64::total_cmp);
        let (min, max) = (values[0], values[values.len() - 1]);
        let bin = (max - min + 2.0 * HISTOGRAM_MARGIN) / QUANTILE_BINS as f64;
        for w in q.windows(2) {
            prop_assert!(w[0] <= w[1], "not monotone: {q:?}");
        }
        for (&l, &r) in levels.iter().zip(&q) {
            prop_assert!(r >= min - HISTOGRAM_MARGIN - 1e-9 && r <= max + HISTOGRAM_MARGIN + 1e-9);
            // Within a bin of the ceil(l n)-th smallest value.
            let k = ((l * values.len() as f64).ceil() as usize).clamp(1, values.len()) - 1;
            prop_assert!((r - values[k]).abs() <= bin + 1e-9, "level {l}: {r} vs {}", values[k]);
        }
    }
}
