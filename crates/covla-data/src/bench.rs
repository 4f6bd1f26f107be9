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

/// One benchmark measurement, with the baseline measured in the same run.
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
    /// What the baseline is, when there is one.
    pub baseline: Option<String>,
    /// Frames per second of the baseline on the same data in the same run.
    pub baseline_fps: Option<f64>,
}

impl BenchResult {
    /// `fps / baseline_fps`.
    pub fn ratio(&self) -> Option<f64> {
        self.baseline_fps.map(|b| self.fps / b.max(1e-9))
    }
}

/// A plain-text table of results, one line per measurement, with the ratio to its baseline.
pub fn format_table(results: &[BenchResult]) -> String {
    let mut s = format!(
        "{:<34} {:>7} {:>10}  {:>10} {:>7}  baseline\n",
        "measurement", "frames", "frames/s", "base fr/s", "ratio"
    );
    for r in results {
        let (b, ratio) = match (r.baseline_fps, r.ratio()) {
            (Some(b), Some(x)) => (format!("{b:.1}"), format!("{x:.3}")),
            _ => ("-".into(), "-".into()),
        };
        s.push_str(&format!(
            "{:<34} {:>7} {:>10.1}  {:>10} {:>7}  {}\n",
            r.label,
            r.frames,
            r.fps,
            b,
            ratio,
            r.baseline.as_deref().unwrap_or("-")
        ));
    }
    s
}

fn timed(label: &str, f: impl FnOnce() -> Result<usize>) -> Result<BenchResult> {
    let start = Instant::now();
    let n = f()?;
    let seconds = start.elapsed().as_secs_f64();
    Ok(BenchResult {
        label: label.to_string(),
        frames: n,
        seconds,
        fps: n as f64 / seconds.max(1e-9),
        baseline: None,
        baseline_fps: None,
    })
}

/// Batches every frame of `ds` once (shuffled, batch 8) with the given transform and workers;
/// returns frames/s.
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
    timed(label, || {
        let mut n = 0;
        for b in BatchLoader::new(ds, &frames, cfg)? {
            n += b?.indices.len();
        }
        Ok(n)
    })
}

/// The pipeline (decode + SmolVLA resize-with-pad to 512 + batching, `workers` threads) against
/// the baseline of the same run: decode and batch only, no transform, on the caller's thread.
/// Each measurement opens the dataset afresh, so no decoded frame is cached from the other.
pub fn pipeline_vs_decode(root: &Path, label: &str, workers: usize) -> Result<BenchResult> {
    let base =
        bench_dataset(Arc::new(LeRobotDataset::open(root)?), label, ImageTransform::None, 0)?;
    let mut r = bench_dataset(
        Arc::new(LeRobotDataset::open(root)?),
        &format!("{label} smolvla512 w{workers}"),
        ImageTransform::SmolVla { size: 512 },
        workers,
    )?;
    r.baseline = Some(format!("{label}: decode + batch, no transform, 1 thread"));
    r.baseline_fps = Some(base.fps);
    Ok(r)
}

/// A smooth synthetic camera frame (gradients and a moving square, like the test fixtures), so
/// that PNG and AV1 see image-like content rather than noise.
pub fn synthetic_frame(size: usize, f: usize) -> Vec<u8> {
    let mut data = vec![0u8; size * size * 3];
    let side = (size / 8).max(1);
    let (x0, y0) =
        ((3 * f * size / 64) % (size - side + 1), (2 * f * size / 64) % (size - side + 1));
    for y in 0..size {
        for x in 0..size {
            let p = &mut data[(y * size + x) * 3..(y * size + x) * 3 + 3];
            let inside = (x0..x0 + side).contains(&x) && (y0..y0 + side).contains(&y);
            if inside {
                p.fill(255);
            } else {
                p[0] = (x * 255 / size) as u8;
                p[1] = (y * 255 / size) as u8;
                p[2] = ((20 * f) % 256) as u8;
            }
        }
    }
    data
}

/// Writes a synthetic dataset of `frames` frames (episodes of 50) with one `size` x `size`
/// camera stored as `dtype` ("image" for PNG, "video" for AV1) under `dir`.
pub fn synthetic_dataset(
    dir: &Path,
    dtype: &str,
    size: usize,
    frames: usize,
) -> Result<LeRobotDataset> {
    let features = BTreeMap::from([
        (
            "observation.images.cam".to_string(),
            Feature {
                dtype: dtype.into(),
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
        let data = synthetic_frame(size, f % 50);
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

/// Writes a synthetic PNG dataset of `frames` frames at `size` x `size` under `dir`.
pub fn synthetic_png_dataset(dir: &Path, size: usize, frames: usize) -> Result<LeRobotDataset> {
    synthetic_dataset(dir, "image", size, frames)
}

/// The standard run: synthetic PNG and (with feature `av1-encode`) AV1 datasets at 64x64 and
/// 512x512, plus `video_dataset` (e.g. the AV1 test fixture) when given; each measured as
/// [`pipeline_vs_decode`]. Scratch data goes under `scratch` and is removed afterwards.
pub fn run(
    scratch: &Path,
    video_dataset: Option<&Path>,
    frames: usize,
    workers: usize,
) -> Result<Vec<BenchResult>> {
    let mut out = Vec::new();
    let dtypes: &[(&str, &str)] = if cfg!(feature = "av1-encode") {
        &[("image", "png"), ("video", "av1")]
    } else {
        &[("image", "png")]
    };
    for &(dtype, name) in dtypes {
        for size in [64usize, 512] {
            let dir = scratch.join(format!("covla-bench-{name}-{size}"));
            let _ = std::fs::remove_dir_all(&dir);
            synthetic_dataset(&dir, dtype, size, frames)?;
            out.push(pipeline_vs_decode(&dir, &format!("{name} {size}x{size}"), workers)?);
            let _ = std::fs::remove_dir_all(&dir);
        }
    }
    if let Some(v) = video_dataset {
        let name = v
            .file_name()
            .map_or_else(|| v.display().to_string(), |n| n.to_string_lossy().into_owned());
        out.push(pipeline_vs_decode(v, &name, workers)?);
    }
    Ok(out)
}
