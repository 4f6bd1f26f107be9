//! Library side of `covla dataset info` and `covla dataset frames`.

use std::collections::BTreeMap;

use crate::dataset::LeRobotDataset;
use crate::error::Result;
use crate::tensor::Tensor;

/// One feature in the `info` summary.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FeatureSummary {
    /// Feature key.
    pub name: String,
    /// `dtype` from info.json ("video", "image", "float32" ...).
    pub dtype: String,
    /// Shape from info.json (HWC for cameras).
    pub shape: Vec<usize>,
}

/// What `covla dataset info` shows.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct DatasetSummary {
    /// Layout version ("v3.0" or "v2.1").
    pub version: String,
    /// Frames per second.
    pub fps: f64,
    /// `robot_type`.
    pub robot_type: Option<String>,
    /// Features, sorted by name.
    pub features: Vec<FeatureSummary>,
    /// Episodes.
    pub episodes: usize,
    /// Frames.
    pub frames: usize,
    /// Tasks as (task_index, task).
    pub tasks: Vec<(i64, String)>,
}

impl DatasetSummary {
    /// Summarises an opened dataset.
    pub fn of(ds: &LeRobotDataset) -> Self {
        let m = ds.meta();
        Self {
            version: m.version.as_str().to_string(),
            fps: m.info.fps,
            robot_type: m.info.robot_type.clone(),
            features: m
                .info
                .features
                .iter()
                .map(|(k, f)| FeatureSummary {
                    name: k.clone(),
                    dtype: f.dtype.clone(),
                    shape: f.shape.clone(),
                })
                .collect(),
            episodes: m.episodes.len(),
            frames: ds.len(),
            tasks: m.tasks.iter().map(|(i, t)| (*i, t.clone())).collect(),
        }
    }

    /// Pretty JSON (`--json`).
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"))
    }

    /// Human-readable text.
    pub fn to_text(&self) -> String {
        let mut s = format!(
            "version: {}\nfps: {}\nrobot_type: {}\nepisodes: {}\nframes: {}\nfeatures:\n",
            self.version,
            self.fps,
            self.robot_type.as_deref().unwrap_or("-"),
            self.episodes,
            self.frames
        );
        let width = self.features.iter().map(|f| f.name.len()).max().unwrap_or(0);
        for f in &self.features {
            s.push_str(&format!("  {:width$}  {:8} {:?}\n", f.name, f.dtype, f.shape));
        }
        s.push_str(&format!("tasks ({}):\n", self.tasks.len()));
        for (i, t) in &self.tasks {
            s.push_str(&format!("  {i}: {t}\n"));
        }
        s
    }
}

/// `covla dataset info DIR`.
pub fn info(ds: &LeRobotDataset) -> DatasetSummary {
    DatasetSummary::of(ds)
}

/// A named tensor for a safetensors file.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedTensor {
    /// Tensor name, `"{i}.{feature}"`.
    pub name: String,
    /// The tensor (dtype, shape, values; `to_le_bytes()` gives the safetensors payload).
    pub tensor: Tensor,
}

/// What `covla dataset frames` writes: tensors plus string metadata.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FramesExport {
    /// Tensors, in index order then key order.
    pub tensors: Vec<NamedTensor>,
    /// `"{i}.task"` -> task string.
    pub metadata: BTreeMap<String, String>,
}

/// Every tensor `dataset[i]` returns for each `i`, named `"{i}.{key}"`, and `"{i}.task"` in metadata.
pub fn frames(ds: &LeRobotDataset, indices: &[usize]) -> Result<FramesExport> {
    let mut out = FramesExport::default();
    for &i in indices {
        let item = ds.get(i)?;
        for (k, t) in item.tensors {
            out.tensors.push(NamedTensor { name: format!("{i}.{k}"), tensor: t });
        }
        out.metadata.insert(format!("{i}.task"), item.task);
    }
    Ok(out)
}

/// Parses `--index 1,5,9` (also accepts ranges `3..7`).
pub fn parse_indices(s: &str) -> Result<Vec<usize>> {
    let bad =
        |p: &str| crate::DataError::InvalidArgument(format!("bad frame index `{p}` in `{s}`"));
    let mut out = Vec::new();
    for part in s.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        if let Some((a, b)) = part.split_once("..") {
            let (a, b): (usize, usize) =
                (a.parse().map_err(|_| bad(part))?, b.parse().map_err(|_| bad(part))?);
            out.extend(a..b);
        } else {
            out.push(part.parse().map_err(|_| bad(part))?);
        }
    }
    Ok(out)
}
