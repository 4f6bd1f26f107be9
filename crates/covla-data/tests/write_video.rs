//! AV1 video writing (rav1e + covla's MP4 writer) read back through covla's own reader, and,
//! when the `ffmpeg` program is present, through FFmpeg as an independent demuxer and decoder.
#![cfg(feature = "av1-encode")]
#![allow(clippy::unwrap_used, clippy::needless_range_loop)]

mod common;

use std::collections::BTreeMap;

use common::*;
use covla_data::png_io::HwcImage;
use covla_data::write::{DatasetWriter, Frame, FrameValue};
use covla_data::{Feature, LeRobotDataset};
use serde_json::Value;

const CAMS: [&str; 2] = ["observation.images.front", "observation.images.wrist"];

fn feature(dtype: &str, shape: Vec<usize>) -> Feature {
    Feature { dtype: dtype.into(), shape, names: Value::Null, info: None }
}

/// The fixtures' episodes (12, 16, 20 frames) with cameras stored as video.
fn write_fixture_as_video(dir: &std::path::Path) {
    let features = BTreeMap::from([
        (CAMS[0].to_string(), feature("video", vec![48, 64, 3])),
        (CAMS[1].to_string(), feature("video", vec![32, 32, 3])),
        ("observation.state".to_string(), feature("float32", vec![6])),
        ("action".to_string(), feature("float32", vec![5])),
    ]);
    let mut w = DatasetWriter::create(dir, 10, "tiny_bot", features).unwrap();
    for (e, len) in [12usize, 16, 20].into_iter().enumerate() {
        for f in 0..len {
            let mut values = BTreeMap::new();
            for cam in CAMS {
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
    w.finalize().unwrap();
}

fn mean_abs(a: &[f32], b: &[u8], h: usize, w: usize) -> f64 {
    let mut s = 0.0;
    for c in 0..3 {
        for p in 0..h * w {
            s += f64::from((a[c * h * w + p] - f32::from(b[p * 3 + c]) / 255.0).abs());
        }
    }
    s / (3 * h * w) as f64
}

#[test]
fn av1_video_round_trips_through_covla_reader() {
    let dir = scratch("write-video").join("ds");
    write_fixture_as_video(&dir);
    let ours = LeRobotDataset::open(&dir).unwrap();
    let image = LeRobotDataset::open(fixture("lerobot_v30_image")).unwrap();
    assert_eq!(ours.len(), 48);
    let info = &ours.meta().info;
    assert_eq!(info.video_keys(), CAMS.to_vec());
    assert_eq!(info.features[CAMS[0]].info.as_ref().unwrap()["video.codec"], "av1");
    // Episode e starts at its first row's time inside the camera's single mp4.
    let starts: Vec<f64> =
        ours.meta().episodes.iter().map(|e| e.videos[CAMS[0]].from_timestamp).collect();
    assert_eq!(starts, vec![0.0, 1.2, 2.8]);
    let mut worst_mean = 0f64;
    let mut worst_max = 0f32;
    for i in 0..48 {
        let (e, f) = match i {
            0..12 => (0, i),
            12..28 => (1, i - 12),
            _ => (2, i - 28),
        };
        let (a, b) = (ours.get(i).unwrap(), image.get(i).unwrap());
        for (k, t) in &b.tensors {
            if !k.starts_with("observation.images.") {
                assert_eq!(&a.tensors[k], t, "{k} at {i}");
            }
        }
        assert_eq!(a.task, b.task);
        for cam in CAMS {
            let (h, w, img) = formula_image(cam, e, f);
            let got = a.tensors[cam].as_f32().unwrap();
            assert_eq!(a.tensors[cam].shape, vec![3, h, w]);
            let own = mean_abs(got, &img, h, w);
            worst_mean = worst_mean.max(own);
            for c in 0..3 {
                for p in 0..h * w {
                    worst_max = worst_max
                        .max((got[c * h * w + p] - f32::from(img[p * 3 + c]) / 255.0).abs());
                }
            }
            // The decoded frame is the right one: its neighbours in time are further away.
            for g in [f.wrapping_sub(1), f + 1] {
                if g < [12, 16, 20][e] {
                    let (_, _, other) = formula_image(cam, e, g);
                    assert!(
                        mean_abs(got, &other, h, w) > own,
                        "{cam} item {i} looks like frame {g}"
                    );
                }
            }
        }
    }
    println!("AV1 round trip: worst frame mean |err| {worst_mean:.4}, max {worst_max:.4}");
    // LeRobot's own AV1 (SVT-AV1, crf 30) fixture: mean about 0.012, max 0.43 against the formula.
    assert!(worst_mean < 0.03, "mean error {worst_mean}");
    assert!(worst_max < 0.6, "max error {worst_max}");
    // Stats come from the uint8 frames before encoding, so they equal the PNG writer's.
    let (s, t) = (ours.meta().stats.as_ref().unwrap(), image.meta().stats.as_ref().unwrap());
    for cam in CAMS {
        for stat in ["min", "max", "mean", "count"] {
            for (p, q) in s[cam][stat].values.iter().zip(&t[cam][stat].values) {
                assert!((p - q).abs() < 1e-6, "{cam}/{stat}: {p} vs {q}");
            }
        }
    }

    // FFmpeg, when present, demuxes and decodes the same file to the same pixels.
    if covla_data::ffmpeg::find().is_none() {
        println!("skipping the FFmpeg cross-check: the `ffmpeg` program is not on PATH");
        return;
    }
    for (cam, (h, w)) in CAMS.iter().zip([(48, 64), (32, 32)]) {
        let path = dir.join(format!("videos/{cam}/chunk-000/file-000.mp4"));
        let frames = covla_data::ffmpeg::decode_all(&path, w, h).unwrap();
        assert_eq!(frames.len(), 48, "{cam}");
        let mut worst = 0u8;
        for (i, fr) in frames.iter().enumerate() {
            let mine = ours.get(i).unwrap().tensors[*cam].as_f32().unwrap().to_vec();
            for c in 0..3 {
                for p in 0..h * w {
                    let a = (mine[c * h * w + p] * 255.0).round() as u8;
                    worst = worst.max(a.abs_diff(fr.data[p * 3 + c]));
                }
            }
        }
        println!("{cam}: max |covla - ffmpeg| = {worst}/255");
        assert!(worst <= 3, "{cam}: covla and FFmpeg decode differently ({worst}/255)");
    }
}

#[test]
fn bad_video_features_are_refused() {
    let dir = scratch("write-video-bad").join("ds");
    let features =
        BTreeMap::from([("observation.images.x".to_string(), feature("video", vec![8, 8, 1]))]);
    let err = DatasetWriter::create(&dir, 10, "x", features).unwrap_err();
    assert!(err.to_string().contains("[H, W, 3]"), "{err}");
}
