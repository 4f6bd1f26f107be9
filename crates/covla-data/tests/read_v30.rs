//! Reading the lerobot 0.6.1 v3.0 fixtures: values against their formulas, decoded frames against
//! the means LeRobot's own decoders return.
#![allow(clippy::unwrap_used, clippy::needless_range_loop)] // helpers outside #[test] fns unwrap too

mod common;

use common::*;
use covla_data::{DatasetOptions, LeRobotDataset, PolicyDeltas, Tensor};

fn episode_of(index: usize) -> (usize, usize) {
    // Episodes of 12, 16 and 20 frames.
    match index {
        0..12 => (0, index),
        12..28 => (1, index - 12),
        _ => (2, index - 28),
    }
}

fn check_values(ds: &LeRobotDataset) {
    assert_eq!(ds.len(), 48);
    for i in 0..48 {
        let (e, f) = episode_of(i);
        let item = ds.get(i).unwrap();
        let t = &item.tensors;
        let state = t["observation.state"].as_f32().unwrap();
        assert_eq!(t["observation.state"].shape, vec![6]);
        for (j, &v) in state.iter().enumerate() {
            assert_eq!(v, (1000 * e + 10 * f + j) as f32);
        }
        let action = t["action"].as_f32().unwrap();
        for (k, &v) in action.iter().enumerate() {
            assert_eq!(v, -((1000 * e + 10 * f + k) as f32) - 0.5);
        }
        assert_eq!(t["timestamp"].shape, Vec::<usize>::new());
        assert_eq!(t["timestamp"].as_f32().unwrap(), &[f as f32 / 10.0]);
        assert_eq!(t["index"].as_i64().unwrap(), &[i as i64]);
        assert_eq!(t["frame_index"].as_i64().unwrap(), &[f as i64]);
        assert_eq!(t["episode_index"].as_i64().unwrap(), &[e as i64]);
        let task_index = if e == 1 { 1 } else { 0 };
        assert_eq!(t["task_index"].as_i64().unwrap(), &[task_index]);
        assert_eq!(item.task, if e == 1 { "open the drawer" } else { "pick up the red cube" });
        assert_eq!(t["observation.images.front"].shape, vec![3, 48, 64]);
        assert_eq!(t["observation.images.wrist"].shape, vec![3, 32, 32]);
    }
}

#[test]
fn image_fixture_values_and_exact_pixels() {
    let ds = LeRobotDataset::open(fixture("lerobot_v30_image")).unwrap();
    check_values(&ds);
    for i in [0, 5, 11, 12, 27, 28, 40, 47] {
        let (e, f) = episode_of(i);
        let item = ds.get(i).unwrap();
        for cam in ["observation.images.front", "observation.images.wrist"] {
            let (h, w, img) = formula_image(cam, e, f);
            let got = item.tensors[cam].as_f32().unwrap();
            for y in 0..h {
                for x in 0..w {
                    for c in 0..3 {
                        let v = got[c * h * w + y * w + x];
                        assert_eq!(
                            (v * 255.0).round() as u8,
                            img[(y * w + x) * 3 + c],
                            "{cam} {i} {x},{y},{c}"
                        );
                    }
                }
            }
        }
    }
    for row in expected_means("lerobot_v30_image") {
        let item = ds.get(row.index).unwrap();
        let m = channel_means(item.tensors[&row.camera].as_f32().unwrap(), 3);
        for c in 0..3 {
            assert!((m[c] - row.decoded[c]).abs() < 6e-5, "{row:?} got {m:?}");
        }
    }
}

#[test]
fn video_fixture_values_and_lerobot_decoded_means() {
    let ds = LeRobotDataset::open(fixture("lerobot_v30_video")).unwrap();
    check_values(&ds);
    let rows = expected_means("lerobot_v30_video");
    let mut worst: f64 = 0.0;
    for row in &rows {
        let item = ds.get(row.index).unwrap();
        let m = channel_means(item.tensors[&row.camera].as_f32().unwrap(), 3);
        for c in 0..3 {
            worst = worst.max((m[c] - row.decoded[c]).abs());
        }
    }
    eprintln!("worst |mean - LeRobot mean| = {worst:.6}");
    // The README rounds to 4 decimals; an exact reproduction stays within half a unit of that.
    assert!(worst <= 5.1e-5, "decoded means differ from LeRobot's by {worst}");
}

#[test]
fn video_frames_close_to_plain_bt601_and_formula() {
    use covla_data::yuv::YuvToRgb;
    let simd = LeRobotDataset::open(fixture("lerobot_v30_video")).unwrap();
    let plain = LeRobotDataset::open_with(
        fixture("lerobot_v30_video"),
        DatasetOptions { yuv: YuvToRgb::Plain, ..Default::default() },
    )
    .unwrap();
    let mut max_diff = 0f32;
    let mut max_formula = 0f32;
    for i in 0..48 {
        let (e, f) = episode_of(i);
        let a = simd.get(i).unwrap();
        let b = plain.get(i).unwrap();
        for cam in ["observation.images.front", "observation.images.wrist"] {
            let (x, y) = (a.tensors[cam].as_f32().unwrap(), b.tensors[cam].as_f32().unwrap());
            for (p, q) in x.iter().zip(y) {
                max_diff = max_diff.max((p - q).abs());
            }
            let (h, w, img) = formula_image(cam, e, f);
            for c in 0..3 {
                for p in 0..h * w {
                    let d = (x[c * h * w + p] - f32::from(img[p * 3 + c]) / 255.0).abs();
                    max_formula = max_formula.max(d);
                }
            }
        }
    }
    // The fixture README: plain BT.601 differs from FFmpeg's rgb24 by at most 3/255; AV1 at
    // crf 30 differs from the formula by at most 0.4275.
    assert!(max_diff <= 3.0 / 255.0 + 1e-6, "max diff to plain BT.601 {max_diff}");
    assert!(max_formula <= 0.4275 + 2.0 / 255.0, "max diff to formula {max_formula}");
}

#[test]
fn action_chunk_pads_at_episode_end() {
    for name in ["lerobot_v30_image", "lerobot_v30_video"] {
        let mut dt = covla_data::DeltaTimestamps::new();
        dt.insert("action".into(), vec![0.0, 0.1, 0.2, 0.3]);
        let ds = LeRobotDataset::open_with(
            fixture(name),
            DatasetOptions { delta_timestamps: Some(dt), ..Default::default() },
        )
        .unwrap();
        let item = ds.get(10).unwrap();
        let a = &item.tensors["action"];
        assert_eq!(a.shape, vec![4, 5]);
        let col0: Vec<f32> = (0..4).map(|t| a.as_f32().unwrap()[t * 5]).collect();
        assert_eq!(col0, vec![-100.5, -110.5, -110.5, -110.5]);
        assert_eq!(item.tensors["action_is_pad"].as_bool().unwrap(), &[false, false, true, true]);
        assert_eq!(item.tensors["observation.state"].shape, vec![6]);
    }
}

#[test]
fn smolvla_deltas_give_chunk_of_50_and_observation_time_axis() {
    let meta_keys: Vec<String> = LeRobotDataset::open(fixture("lerobot_v30_video"))
        .unwrap()
        .meta()
        .info
        .features
        .keys()
        .cloned()
        .collect();
    let dt = PolicyDeltas::smolvla(50).resolve(&meta_keys, 10.0);
    let ds = LeRobotDataset::open_with(
        fixture("lerobot_v30_video"),
        DatasetOptions { delta_timestamps: Some(dt), ..Default::default() },
    )
    .unwrap();
    let item = ds.get(30).unwrap();
    assert_eq!(item.tensors["action"].shape, vec![50, 5]);
    let pad = item.tensors["action_is_pad"].as_bool().unwrap();
    // Item 30 is frame 2 of the 20-frame episode 2: 18 real steps, then padding.
    assert_eq!(pad.iter().filter(|p| !**p).count(), 18);
    assert!(pad[18..].iter().all(|p| *p));
    let last = &item.tensors["action"].as_f32().unwrap()[49 * 5..];
    assert_eq!(last[0], -(1000.0 * 2.0 + 10.0 * 19.0) - 0.5);
    // Observations with deltas [0]: parquet keys get a time axis, videos are squeezed (LeRobot).
    assert_eq!(item.tensors["observation.state"].shape, vec![1, 6]);
    assert_eq!(item.tensors["observation.images.front"].shape, vec![3, 48, 64]);
    assert_eq!(item.tensors["observation.images.front_is_pad"].as_bool().unwrap(), &[false]);
    let _ = Tensor::stack(&[]);
}
