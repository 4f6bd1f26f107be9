//! Data-pipeline benchmark for `covla bench data`: decode + transform + batch, frames per second.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use crate::dataset::LeRobotDataset;
use crate::error::Result;
use crate::meta::Feature;
use crate::png_io::HwcImage;
use crate::sampler::{BatchLoader, ImageTransform, SamplerConfig};
use crate::write::{DatasetWriter, Frame, FrameValue};

/// One benchmark measurement.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct BenchResult {
    /// What was measured.
    pub label: String,
    /// Frames delivered in batches.
    pub frames: usize,
    /// Wall seconds.
    pub seconds: f64,
    /// Frames per second.
    pub fps: f64,
}

/// Batches every frame of `ds` once with the given transform and workers; returns frames/s.
pub fn bench_dataset(
    ds: Arc<LeRobotDataset>,
    label: &str,
    transform: ImageTransform,
    workers: usize,
) -> Result<BenchResult> {
    let frames: Vec<usize> = (0..ds.len()).collect();
    let cfg = SamplerConfig {
        batch_size: 8,
        num_workers: workers,
        image_transform: transform,
        ..Default::default()
    };
    let start = Instant::now();
    let mut n = 0;
    for b in BatchLoader::new(ds, &frames, cfg)? {
        n += b?.indices.len();
    }
    let seconds = start.elapsed().as_secs_f64();
    Ok(BenchResult {
        label: label.to_string(),
        frames: n,
        seconds,
        fps: n as f64 / seconds.max(1e-9),
    })
}

/// Writes a synthetic PNG dataset of `frames` frames at `size` x `size` under `dir`.
pub fn synthetic_png_dataset(dir: &Path, size: usize, frames: usize) -> Result<LeRobotDataset> {
    let features = BTreeMap::from([
        (
            "observation.images.cam".to_string(),
            Feature {
                dtype: "image".into(),
                shape: vec![size, size, 3],
                names: serde_json::Value::Null,
                info: None,
            },
        ),
        (
            "observation.state".to_string(),
            Feature {
                dtype: "float32".into(),
                shape: vec![8],
                names: serde_json::Value::Null,
                info: None,
            },
        ),
        (
            "action".to_string(),
            Feature {
                dtype: "float32".into(),
                shape: vec![7],
                names: serde_json::Value::Null,
                info: None,
            },
        ),
    ]);
    let mut w = DatasetWriter::create(dir, 10, "synthetic", features)?;
    for f in 0..frames {
        let data: Vec<u8> = (0..size * size * 3).map(|i| ((i * 7 + f * 13) % 251) as u8).collect();
        let values = BTreeMap::from([
            (
                "observation.images.cam".to_string(),
                FrameValue::Image(HwcImage { height: size, width: size, channels: 3, data }),
            ),
            ("observation.state".to_string(), FrameValue::F32(vec![f as f32; 8])),
            ("action".to_string(), FrameValue::F32(vec![-(f as f32); 7])),
        ]);
        w.add_frame(Frame { values, task: "synthetic".into() })?;
        if (f + 1) % 50 == 0 {
            w.save_episode()?;
        }
    }
    w.finalize()?;
    LeRobotDataset::open(dir)
}

/// The standard run: PNG datasets at 64x64 and 512x512 (SmolVLA transform), and `video_dataset`
/// (an AV1 dataset, e.g. the test fixture) when given. Scratch data goes under `scratch`.
pub fn run(
    scratch: &Path,
    video_dataset: Option<&Path>,
    frames: usize,
    workers: usize,
) -> Result<Vec<BenchResult>> {
    let mut out = Vec::new();
    for size in [64usize, 512] {
        let dir = scratch.join(format!("covla-bench-png-{size}"));
        let _ = std::fs::remove_dir_all(&dir);
        let ds = Arc::new(synthetic_png_dataset(&dir, size, frames)?);
        out.push(bench_dataset(
            ds,
            &format!("png {size}x{size} + smolvla 512"),
            ImageTransform::SmolVla { size: 512 },
            workers,
        )?);
        let _ = std::fs::remove_dir_all(&dir);
    }
    if let Some(v) = video_dataset {
        let ds = Arc::new(LeRobotDataset::open(v)?);
        out.push(bench_dataset(
            ds,
            &format!("av1 {}", v.display()),
            ImageTransform::SmolVla { size: 512 },
            workers,
        )?);
    }
    Ok(out)
}
