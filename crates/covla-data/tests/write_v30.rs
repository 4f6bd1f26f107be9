//! Writing a v3.0 dataset with PNG images and reading it back; stats against lerobot's.
#![allow(clippy::unwrap_used, clippy::needless_range_loop)] // helpers outside #[test] fns unwrap too

mod common;

use std::collections::BTreeMap;

use common::*;
use covla_data::png_io::HwcImage;
use covla_data::write::{DatasetWriter, Frame, FrameValue};
use covla_data::{Feature, LeRobotDataset};
use serde_json::Value;

fn feature(dtype: &str, shape: Vec<usize>) -> Feature {
    Feature { dtype: dtype.into(), shape, names: Value::Null, info: None }
}

#[test]
fn write_then_read_back_matches_lerobot_fixture() {
    let dir = scratch("write").join("ds");
    let features = BTreeMap::from([
        ("observation.images.front".to_string(), feature("image", vec![48, 64, 3])),
        ("observation.images.wrist".to_string(), feature("image", vec![32, 32, 3])),
        ("observation.state".to_string(), feature("float32", vec![6])),
        ("action".to_string(), feature("float32", vec![5])),
    ]);
    let mut w = DatasetWriter::create(&dir, 10, "tiny_bot", features).unwrap();
    for (e, len) in [12usize, 16, 20].into_iter().enumerate() {
        for f in 0..len {
            let mut values = BTreeMap::new();
            for cam in ["observation.images.front", "observation.images.wrist"] {
                let (h, wd, data) = formula_image(cam, e, f);
                values.insert(
                    cam.to_string(),
                    FrameValue::Image(HwcImage { height: h, width: wd, channels: 3, data }),
                );
            }
            values.insert(
                "observation.state".into(),
                FrameValue::F32((0..6).map(|j| (1000 * e + 10 * f + j) as f32).collect()),
            );
            values.insert(
                "action".into(),
                FrameValue::F32((0..5).map(|k| -((1000 * e + 10 * f + k) as f32) - 0.5).collect()),
            );
            let task = if e == 1 { "open the drawer" } else { "pick up the red cube" };
            w.add_frame(Frame { values, task: task.into() }).unwrap();
        }
        w.save_episode().unwrap();
    }
    let bad = Frame { values: BTreeMap::new(), task: "x".into() };
    assert!(w.add_frame(bad).is_err());
    w.finalize().unwrap();

    // LeRobot looks tasks up through the pandas index: the schema must declare it, as the
    // fixture (written by pandas) does.
    let pandas = |p: std::path::PathBuf| -> Value {
        let f = std::fs::File::open(p).unwrap();
        let r = parquet::file::reader::SerializedFileReader::new(f).unwrap();
        use parquet::file::reader::FileReader;
        let kv = r.metadata().file_metadata().key_value_metadata().cloned().unwrap_or_default();
        let arrow = kv.iter().find(|k| k.key == "ARROW:schema");
        assert!(arrow.is_some(), "no arrow schema in tasks.parquet");
        let schema = parquet::arrow::parquet_to_arrow_schema(
            r.metadata().file_metadata().schema_descr(),
            Some(&kv),
        )
        .unwrap();
        serde_json::from_str(schema.metadata().get("pandas").expect("pandas metadata")).unwrap()
    };
    let ours_idx = pandas(dir.join("meta/tasks.parquet"))["index_columns"].clone();
    let theirs_idx =
        pandas(fixture("lerobot_v30_image").join("meta/tasks.parquet"))["index_columns"].clone();
    assert_eq!(ours_idx, theirs_idx);

    let ours = LeRobotDataset::open(&dir).unwrap();
    let theirs = LeRobotDataset::open(fixture("lerobot_v30_image")).unwrap();
    assert_eq!(ours.len(), 48);
    assert_eq!(ours.meta().episodes.len(), 3);
    for i in [0, 5, 11, 12, 27, 47] {
        let (a, b) = (ours.get(i).unwrap(), theirs.get(i).unwrap());
        assert_eq!(a.tensors, b.tensors, "item {i}");
        assert_eq!(a.task, b.task);
    }
    let (s, t) = (ours.meta().stats.as_ref().unwrap(), theirs.meta().stats.as_ref().unwrap());
    let mut worst = (0f64, String::new());
    for (feat, m) in t {
        for stat in ["min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"] {
            let (x, y) = (&s[feat][stat], &m[stat]);
            assert_eq!(x.shape, y.shape, "{feat}/{stat}");
            assert_eq!(x.values.len(), y.values.len(), "{feat}/{stat}");
            for (p, q) in x.values.iter().zip(&y.values) {
                // Per-episode mean and std follow lerobot's float32 arithmetic and quantiles its
                // 5,000-bin histogram estimate (numpy's linear rule would be off by up to half a
                // frame step here, e.g. timestamp q50 0.7833 instead of 0.7335); what remains
                // is float32 storage of the per-episode stats.
                let tol = 1e-7 * q.abs().max(1.0);
                let rel = (p - q).abs() / q.abs().max(1.0);
                if rel > worst.0 {
                    worst = (rel, format!("{feat}/{stat}"));
                }
                assert!((p - q).abs() <= tol, "{feat}/{stat}: {p} vs {q}");
            }
        }
    }
    println!("worst stats difference to lerobot: {:.2e} ({})", worst.0, worst.1);
    // Per-episode stats round-trip through the episodes parquet, images as (3, 1, 1).
    let ep = ours.meta().episodes[1].stats.as_ref().unwrap();
    assert_eq!(ep["observation.images.front"]["mean"].shape, vec![3, 1, 1]);
    assert_eq!(ep["observation.state"]["min"].values[0], 1000.0);
}

#[cfg(not(feature = "av1-encode"))]
#[test]
fn video_features_without_the_encoder_are_a_clear_error() {
    let dir = scratch("write-no-av1").join("ds");
    let features =
        BTreeMap::from([("observation.images.cam".to_string(), feature("video", vec![32, 32, 3]))]);
    let err = DatasetWriter::create(&dir, 10, "x", features).unwrap_err();
    assert!(err.to_string().contains("`av1-encode`"), "{err}");
}
