//! Non-AV1 video: a clear error naming the `h264` feature without it; with it, decoding through
//! the `ffmpeg` program gives the frames of the AV1 fixture (the H.264 files are near-lossless
//! transcodes of it, with B-frames).
#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};

use common::*;

/// A copy of the AV1 video fixture whose mp4 files are replaced by the H.264 ones.
fn h264_dataset(name: &str) -> PathBuf {
    let dir = scratch(name).join("ds");
    copy_dir(&fixture("lerobot_v30_video"), &dir);
    for cam in ["observation.images.front", "observation.images.wrist"] {
        let src = fixture("h264").join(format!("{cam}.mp4"));
        let dst = dir.join("videos").join(cam).join("chunk-000/file-000.mp4");
        std::fs::copy(src, dst).unwrap();
    }
    dir
}

fn video_file(dir: &Path) -> PathBuf {
    dir.join("videos/observation.images.front/chunk-000/file-000.mp4")
}

#[cfg(not(feature = "h264"))]
#[test]
fn h264_without_the_feature_is_an_error_naming_it() {
    let dir = h264_dataset("h264-off");
    let ds = covla_data::LeRobotDataset::open(&dir).unwrap();
    let err = ds.get(0).unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(&err, covla_data::DataError::UnsupportedCodec { codec, .. } if codec.starts_with("avc1")),
        "{msg}"
    );
    assert!(msg.contains("`h264`") && msg.contains("ffmpeg"), "{msg}");
    assert!(msg.contains(&video_file(&dir).display().to_string()), "{msg}");
}

#[cfg(feature = "h264")]
fn ffmpeg_or_skip(test: &str) -> bool {
    if covla_data::ffmpeg::find().is_none() {
        println!("skipping {test}: the `ffmpeg` program is not on PATH");
        return false;
    }
    true
}

#[cfg(feature = "h264")]
#[test]
fn h264_through_ffmpeg_matches_the_av1_frames() {
    use covla_data::{DatasetOptions, LeRobotDataset};
    if !ffmpeg_or_skip("h264_through_ffmpeg_matches_the_av1_frames") {
        return;
    }
    let dir = h264_dataset("h264-on");
    let av1 = LeRobotDataset::open(fixture("lerobot_v30_video")).unwrap();
    let seq = LeRobotDataset::open(&dir).unwrap();
    // A cache too small for one frame: every item runs ffmpeg with a seek (`-ss`).
    let seek = LeRobotDataset::open_with(
        &dir,
        DatasetOptions { video_cache_bytes: 1, ..Default::default() },
    )
    .unwrap();
    let mut worst = 0f32;
    let mut compare = |got: covla_data::Item, want: covla_data::Item| {
        assert_eq!(got.task, want.task);
        for (k, w) in &want.tensors {
            let g = &got.tensors[k];
            assert_eq!(g.shape, w.shape, "{k} at {}", want.index);
            if k.starts_with("observation.images.") {
                for (a, b) in g.as_f32().unwrap().iter().zip(w.as_f32().unwrap()) {
                    worst = worst.max((a - b).abs());
                }
            } else {
                assert_eq!(g, w, "{k} at {}", want.index);
            }
        }
    };
    for i in 0..48 {
        compare(seq.get(i).unwrap(), av1.get(i).unwrap());
    }
    // Backwards over episode boundaries and mid-GOP frames, so no frame comes from an earlier run.
    for i in [47, 40, 29, 28, 27, 13, 12, 11, 5, 1] {
        compare(seek.get(i).unwrap(), av1.get(i).unwrap());
    }
    println!("max |h264 - av1| = {worst} ({} / 255)", worst * 255.0);
    // qp 1 is near-lossless: a wrong frame (off by one in time) differs by far more, since the
    // blue channel changes by 20/255 per frame and the square moves.
    assert!(worst <= 8.0 / 255.0, "H.264 frames differ from the AV1 ones by {worst}");
}

#[cfg(feature = "h264")]
#[test]
fn missing_ffmpeg_is_a_clear_error() {
    // PATH cannot be changed safely inside a multi-threaded test process, so this test runs
    // itself again as a child with an empty PATH.
    if std::env::var_os("COVLA_H264_CHILD").is_some() {
        let dir = h264_dataset("h264-noffmpeg");
        let ds = covla_data::LeRobotDataset::open(&dir).unwrap();
        let err = ds.get(3).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, covla_data::DataError::MissingProgram { .. }), "{msg}");
        assert!(msg.contains("ffmpeg") && msg.contains("PATH"), "{msg}");
        assert!(msg.contains(&video_file(&dir).display().to_string()), "{msg}");
        return;
    }
    let out = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "missing_ffmpeg_is_a_clear_error", "--nocapture"])
        .env("COVLA_H264_CHILD", "1")
        .env("PATH", "")
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "child failed:\n{text}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(text.contains("1 passed"), "{text}");
}
