//! v2.1 reading: the fixtures converted to the v2.1 layout read back as the same items (per-
//! episode parquet files and, for video, per-episode mp4 files starting at 0), and the
//! per-episode stats of `episodes_stats.jsonl` aggregate to lerobot's `stats.json`.
#![allow(clippy::unwrap_used)]

mod common;
mod v21_support;

use common::*;
use covla_data::{DatasetOptions, DatasetVersion, LeRobotDataset};

#[test]
fn v21_conversion_of_the_image_fixture_reads_as_the_v30_fixture() {
    let dir = scratch("v21").join("ds");
    v21_support::convert_v30_to_v21(&fixture("lerobot_v30_image"), &dir);
    assert!(dir.join("data/chunk-000/episode_000002.parquet").is_file());
    assert!(!dir.join("meta/episodes").exists());

    let v21 = LeRobotDataset::open(&dir).unwrap();
    let v30 = LeRobotDataset::open(fixture("lerobot_v30_image")).unwrap();
    assert_eq!(v21.meta().version, DatasetVersion::V21);
    assert_eq!(v21.len(), v30.len());
    assert_eq!(v21.data_files().len(), 3, "one parquet per episode");
    assert_eq!(v21.meta().tasks, v30.meta().tasks);
    for (a, b) in v21.meta().episodes.iter().zip(&v30.meta().episodes) {
        assert_eq!(
            (a.episode_index, &a.tasks, a.length, a.dataset_from_index, a.dataset_to_index),
            (b.episode_index, &b.tasks, b.length, b.dataset_from_index, b.dataset_to_index)
        );
    }
    for i in 0..v30.len() {
        let (a, b) = (v21.get(i).unwrap(), v30.get(i).unwrap());
        assert_eq!(a.tensors, b.tensors, "item {i}");
        assert_eq!(a.task, b.task, "item {i}");
    }

    // Delta windows clamp to the episode in v2.1 too (rows come from the per-episode files).
    let mut dt = covla_data::DeltaTimestamps::new();
    dt.insert("action".into(), vec![-0.1, 0.0, 0.1, 0.2, 0.3]);
    let opts = || DatasetOptions { delta_timestamps: Some(dt.clone()), ..Default::default() };
    let a = LeRobotDataset::open_with(&dir, opts()).unwrap();
    let b = LeRobotDataset::open_with(fixture("lerobot_v30_image"), opts()).unwrap();
    for i in [0, 10, 11, 12, 27, 28, 47] {
        assert_eq!(a.get(i).unwrap().tensors, b.get(i).unwrap().tensors, "delta item {i}");
    }

    // v2.1 has no meta/stats.json: the reader aggregates episodes_stats.jsonl as lerobot does,
    // which must give lerobot's own aggregate of the same episodes.
    let (s, t) = (v21.meta().stats.as_ref().unwrap(), v30.meta().stats.as_ref().unwrap());
    for (feat, m) in t {
        for stat in ["min", "max", "mean", "std", "count"] {
            let (x, y) = (&s[feat][stat], &m[stat]);
            assert_eq!(x.shape, y.shape, "{feat}/{stat}");
            for (p, q) in x.values.iter().zip(&y.values) {
                assert!((p - q).abs() <= 1e-6 * q.abs().max(1.0), "{feat}/{stat}: {p} vs {q}");
            }
        }
    }
}

#[test]
fn v21_conversion_of_the_video_fixture_reads_as_the_v30_fixture() {
    let dir = scratch("v21-video").join("ds");
    v21_support::convert_v30_to_v21(&fixture("lerobot_v30_video"), &dir);
    assert!(dir.join("videos/chunk-000/observation.images.front/episode_000001.mp4").is_file());
    let v21 = LeRobotDataset::open(&dir).unwrap();
    let v30 = LeRobotDataset::open(fixture("lerobot_v30_video")).unwrap();
    assert_eq!(v21.meta().version, DatasetVersion::V21);
    // Each episode's video starts at 0 in its own file.
    assert!(v21.meta().episodes.iter().all(|e| e.videos.values().all(|v| v.from_timestamp == 0.0)));
    // Same AV1 samples, same decoder: identical pixels, also across episode boundaries.
    for i in 0..v30.len() {
        let (a, b) = (v21.get(i).unwrap(), v30.get(i).unwrap());
        assert_eq!(a.tensors, b.tensors, "item {i}");
        assert_eq!(a.task, b.task, "item {i}");
    }
}
