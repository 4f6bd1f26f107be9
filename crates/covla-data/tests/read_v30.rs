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

/// Largest per-channel |frame mean - LeRobot's frame mean| allowed. covla converts YUV by the
/// BT.601 formula in floating point and rounds; LeRobot takes FFmpeg's fixed-point rgb24, which
/// comes out slightly darker on average. Measured on the 16 README rows: max 0.00595 (1.5/255),
/// mean 0.00434; the README rounds to 4 decimals. The margin is 0.0005; a neighbouring frame is
/// at least 0.05 away.
const MEAN_TOL: f64 = 0.0065;

#[test]
fn video_fixture_values_and_lerobot_decoded_means() {
    let ds = LeRobotDataset::open(fixture("lerobot_v30_video")).unwrap();
    check_values(&ds);
    let rows = expected_means("lerobot_v30_video");
    let means =
        |i: usize, cam: &str| channel_means(ds.get(i).unwrap().tensors[cam].as_f32().unwrap(), 3);
    let worst_of = |m: &[f64], row: &ExpectedMeans| {
        (0..3).map(|c| (m[c] - row.decoded[c]).abs()).fold(0.0, f64::max)
    };
    let (mut worst, mut sum) = (0f64, 0f64);
    for row in &rows {
        let m = means(row.index, &row.camera);
        worst = worst.max(worst_of(&m, row));
        for c in 0..3 {
            sum += (m[c] - row.decoded[c]).abs();
        }
        // The neighbouring frame must not pass: an off-by-one-frame lookup fails this test.
        let other = if row.index + 1 < 48 { row.index + 1 } else { row.index - 1 };
        let off = worst_of(&means(other, &row.camera), row);
        assert!(off > MEAN_TOL, "frame {other} passes as frame {} ({off})", row.index);
    }
    let mean = sum / (3 * rows.len()) as f64;
    eprintln!("|frame mean - LeRobot frame mean|: max {worst:.6}, mean {mean:.6}");
    assert!(
        worst <= MEAN_TOL,
        "decoded per-channel means differ from LeRobot's by up to {worst:.6} (mean {mean:.6}), \
         allowed {MEAN_TOL}"
    );
}

#[test]
fn video_frames_within_3_of_ffmpeg_rgb24_and_close_to_formula() {
    let ds = LeRobotDataset::open(fixture("lerobot_v30_video")).unwrap();
    let cams = [("observation.images.front", 48, 64), ("observation.images.wrist", 32, 32)];
    let mut max_formula = 0f32;
    for i in 0..48 {
        let (e, f) = episode_of(i);
        let item = ds.get(i).unwrap();
        for (cam, _, _) in cams {
            let x = item.tensors[cam].as_f32().unwrap();
            let (h, w, img) = formula_image(cam, e, f);
            for c in 0..3 {
                for p in 0..h * w {
                    let d = (x[c * h * w + p] - f32::from(img[p * 3 + c]) / 255.0).abs();
                    max_formula = max_formula.max(d);
                }
            }
        }
    }
    eprintln!("max |covla - formula| = {max_formula:.4}");
    // The fixture README: AV1 at crf 30 puts LeRobot's frames up to 0.4275 from the formula, and
    // the BT.601 formula is within 3/255 of LeRobot's (FFmpeg's) conversion.
    assert!(max_formula <= 0.4275 + 3.0 / 255.0, "max diff to formula {max_formula}");

    // Per pixel against FFmpeg's rgb24 output, what LeRobot's decoders return.
    if covla_data::ffmpeg::find().is_none() {
        println!("skipping the per-pixel FFmpeg check: the `ffmpeg` program is not on PATH");
        return;
    }
    for (cam, h, w) in cams {
        let path =
            fixture("lerobot_v30_video").join(format!("videos/{cam}/chunk-000/file-000.mp4"));
        let frames = covla_data::ffmpeg::decode_all(&path, w, h).unwrap();
        assert_eq!(frames.len(), 48, "{cam}");
        let (mut worst, mut sum, mut n) = (0u8, 0u64, 0u64);
        for (i, fr) in frames.iter().enumerate() {
            let mine = ds.get(i).unwrap().tensors[cam].as_f32().unwrap().to_vec();
            for c in 0..3 {
                for p in 0..h * w {
                    let d =
                        ((mine[c * h * w + p] * 255.0).round() as u8).abs_diff(fr.data[p * 3 + c]);
                    worst = worst.max(d);
                    sum += u64::from(d);
                    n += 1;
                }
            }
        }
        let mean = sum as f64 / n as f64;
        eprintln!("{cam}: |covla - ffmpeg rgb24| max {worst}/255, mean {mean:.3}/255");
        assert!(worst <= 3, "{cam}: {worst}/255 from FFmpeg's rgb24 (mean {mean:.3}/255)");
    }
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
