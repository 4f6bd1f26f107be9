//! Client splits, held-out episodes, the prefetching sampler, info/frames commands and bad input.
#![allow(clippy::unwrap_used, clippy::needless_range_loop)] // helpers outside #[test] fns unwrap too

mod common;

use std::sync::Arc;

use common::*;
use covla_data::commands::{frames, info, parse_indices};
use covla_data::sampler::{
    BatchLoader, ImageTransform, SamplerConfig, epoch_batches, frames_of_episodes,
};
use covla_data::split::{SplitStrategy, dirichlet, iid, max_dims, split};
use covla_data::{DataError, LeRobotDataset};

#[test]
fn splits_by_task_iid_dirichlet_and_source() {
    let ds = LeRobotDataset::open(fixture("lerobot_v30_image")).unwrap();
    let m = ds.meta();
    let by_task = split(&[m], &SplitStrategy::ByTask, 0.0, 1).unwrap();
    assert_eq!(by_task.len(), 2);
    assert_eq!(
        (by_task[0].label.as_str(), by_task[0].train.clone()),
        ("pick up the red cube", vec![0, 2])
    );
    assert_eq!(by_task[1].train, vec![1]);
    let held = split(&[m], &SplitStrategy::ByTask, 0.5, 7).unwrap();
    assert_eq!(held[0].heldout.len() + held[0].train.len(), 2);
    assert_eq!(held[0].heldout.len(), 1);
    assert!(held[1].heldout.is_empty(), "a client with one episode keeps it for training");
    let a = iid(10, 3, 42).unwrap();
    assert_eq!(a, iid(10, 3, 42).unwrap());
    assert_ne!(a, iid(10, 3, 43).unwrap());
    let mut all: Vec<usize> = a.concat();
    all.sort_unstable();
    assert_eq!(all, (0..10).collect::<Vec<_>>());
    let d = dirichlet(m, 2, 0.5, 3).unwrap();
    assert_eq!(d, dirichlet(m, 2, 0.5, 3).unwrap());
    assert!(d.iter().all(|c| !c.is_empty()));
    assert_eq!(d.concat().len(), 3);
    assert!(dirichlet(m, 4, 0.5, 3).is_err());
    let video = LeRobotDataset::open(fixture("lerobot_v30_video")).unwrap();
    let src = split(&[m, video.meta()], &SplitStrategy::BySource, 0.0, 0).unwrap();
    assert_eq!(src.len(), 2);
    assert_eq!((src[1].source, src[1].train.clone()), (1, vec![0, 1, 2]));
    assert_eq!(max_dims(&[m], &["observation.state", "action"])["action"], 5);
}

#[test]
fn sampler_is_seeded_bounded_and_pads() {
    let ds = Arc::new(LeRobotDataset::open(fixture("lerobot_v30_image")).unwrap());
    let frames = frames_of_episodes(&ds, &[0, 2]).unwrap();
    assert_eq!(frames.len(), 32);
    let mut cfg = SamplerConfig { batch_size: 5, seed: 9, num_workers: 2, ..Default::default() };
    cfg.pad_to.insert("action".into(), 8);
    let order = epoch_batches(&frames, &cfg);
    assert_eq!(order.len(), 7);
    assert_ne!(order.concat(), frames, "shuffled");
    let batches: Vec<_> =
        BatchLoader::new(ds.clone(), &frames, cfg.clone()).unwrap().map(Result::unwrap).collect();
    let again: Vec<_> =
        BatchLoader::new(ds.clone(), &frames, SamplerConfig { num_workers: 0, ..cfg.clone() })
            .unwrap()
            .map(Result::unwrap)
            .collect();
    assert_eq!(batches, again, "same seed, same batches with or without workers");
    let b = &batches[0];
    assert_eq!(b.indices, order[0]);
    let (shape, vals) = &b.tensors["action"];
    assert_eq!(shape, &vec![5, 8]);
    let i = b.indices[0];
    let (e, f) = if i < 12 {
        (0, i)
    } else if i < 28 {
        (1, i - 12)
    } else {
        (2, i - 28)
    };
    assert_eq!(vals[0], -((1000 * e + 10 * f) as f32) - 0.5);
    assert_eq!(&vals[5..8], &[0.0, 0.0, 0.0]);
    assert_eq!(b.tensors["observation.images.front"].0, vec![5, 3, 48, 64]);
    assert_eq!(batches.last().unwrap().indices.len(), 2);
    // Dropping the loader early stops its threads.
    let mut early = BatchLoader::new(ds.clone(), &frames, cfg.clone()).unwrap();
    assert!(early.next().is_some());
    drop(early);
    let smol = SamplerConfig {
        image_transform: ImageTransform::SmolVla { size: 64 },
        batch_size: 2,
        ..cfg
    };
    let b = BatchLoader::new(ds, &frames[..2], smol).unwrap().next().unwrap().unwrap();
    let (s, v) = &b.tensors["observation.images.front"];
    assert_eq!(s, &vec![2, 3, 64, 64]);
    assert_eq!(v[0], -1.0, "top-left padding");
    assert!(v.iter().all(|x| (-1.0..=1.0).contains(x)));
}

#[test]
fn info_and_frames_export() {
    let ds = LeRobotDataset::open(fixture("lerobot_v30_video")).unwrap();
    let s = info(&ds);
    assert_eq!((s.version.as_str(), s.fps, s.episodes, s.frames), ("v3.0", 10.0, 3, 48));
    assert_eq!(
        s.tasks,
        vec![(0, "pick up the red cube".to_string()), (1, "open the drawer".to_string())]
    );
    let front = s.features.iter().find(|f| f.name == "observation.images.front").unwrap();
    assert_eq!((front.dtype.as_str(), front.shape.clone()), ("video", vec![48, 64, 3]));
    assert!(s.to_json().contains("\"fps\": 10.0"));
    assert!(s.to_text().contains("frames: 48"));
    let idx = parse_indices("5, 12").unwrap();
    let out = frames(&ds, &idx).unwrap();
    let names: Vec<&str> = out.tensors.iter().map(|t| t.name.as_str()).collect();
    for key in [
        "observation.images.front",
        "observation.images.wrist",
        "observation.state",
        "action",
        "timestamp",
        "index",
        "episode_index",
        "frame_index",
        "task_index",
    ] {
        assert!(names.contains(&format!("5.{key}").as_str()), "{key}");
    }
    assert_eq!(out.metadata["12.task"], "open the drawer");
    let st = out.tensors.iter().find(|t| t.name == "5.observation.state").unwrap();
    assert_eq!(st.tensor.dtype().safetensors_name(), "F32");
    assert_eq!(st.tensor.to_le_bytes()[..4], 50f32.to_le_bytes());
    assert!(parse_indices("1,x").is_err());
}

#[test]
fn bad_input_is_an_error_not_a_panic() {
    // Missing folder and missing files.
    assert!(matches!(
        LeRobotDataset::open("/nonexistent/covla"),
        Err(DataError::MissingFile { .. })
    ));
    let dir = scratch("bad-missing-data");
    copy_dir(&fixture("lerobot_v30_image"), &dir);
    std::fs::remove_file(dir.join("data/chunk-000/file-000.parquet")).unwrap();
    let e = LeRobotDataset::open(&dir).unwrap_err();
    assert!(e.to_string().contains("data"), "{e}");
    // Wrong schema: info.json says state has 7 values.
    let dir = scratch("bad-schema");
    copy_dir(&fixture("lerobot_v30_image"), &dir);
    let p = dir.join("meta/info.json");
    let text = std::fs::read_to_string(&p).unwrap().replacen(
        "\"shape\": [\n                6\n            ]",
        "\"shape\": [\n                7\n            ]",
        1,
    );
    std::fs::write(&p, text).unwrap();
    let e = LeRobotDataset::open(&dir).unwrap_err();
    assert!(
        matches!(e, DataError::Schema { ref column, .. } if column == "observation.state"),
        "{e}"
    );
    // Not a parquet file.
    let dir = scratch("bad-parquet");
    copy_dir(&fixture("lerobot_v30_image"), &dir);
    std::fs::write(dir.join("data/chunk-000/file-000.parquet"), b"not parquet").unwrap();
    assert!(matches!(LeRobotDataset::open(&dir), Err(DataError::Parquet { .. })));
    // Truncated MP4.
    let dir = scratch("bad-mp4");
    copy_dir(&fixture("lerobot_v30_video"), &dir);
    let mp4 = dir.join("videos/observation.images.front/chunk-000/file-000.mp4");
    let bytes = std::fs::read(&mp4).unwrap();
    for cut in [bytes.len() / 2, 100, 9] {
        std::fs::write(&mp4, &bytes[..cut]).unwrap();
        let ds = LeRobotDataset::open(&dir).unwrap();
        let e = ds.get(40).unwrap_err();
        assert!(matches!(e, DataError::Video { .. }), "cut {cut}: {e}");
    }
    // Garbage inside the samples: a decode error, not a panic.
    let mut corrupt = bytes.clone();
    let n = corrupt.len();
    for b in &mut corrupt[n / 3..n - 200] {
        *b = b.wrapping_mul(31).wrapping_add(7);
    }
    std::fs::write(&mp4, &corrupt).unwrap();
    let ds = LeRobotDataset::open(&dir).unwrap();
    let _ = ds.get(30); // either an error or a (garbled) frame; must not panic
    // Timestamp outside the video.
    let ds = LeRobotDataset::open(fixture("lerobot_v30_video")).unwrap();
    let e = ds.video_frames("observation.images.front", 47, &[5.0]).unwrap_err();
    assert!(matches!(e, DataError::FrameTimestamp { .. }), "{e}");
    let e = ds.video_frames("observation.images.front", 0, &[0.05]).unwrap_err();
    assert!(e.to_string().contains("no frame within"), "{e}");
    assert!(matches!(ds.get(48), Err(DataError::IndexOutOfRange { index: 48, len: 48 })));
}
