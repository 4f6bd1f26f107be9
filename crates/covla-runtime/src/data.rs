//! Where an experiment's data comes from: the built-in tabletop's expert demonstrations
//! (recorded once into a LeRobot v3.0 dataset and reused), or a LeRobot dataset on disk; then
//! the split into clients (one per task, LIBERO style) with held-out episodes.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use covla_data::normalize::{NormMode, Normalizer as HostNormalizer};
use covla_data::split::{ClientSplit, by_task, with_heldout};
use covla_data::{DatasetOptions, LeRobotDataset};
use covla_tabletop::Suite;
use covla_tabletop::record;
use serde::{Deserialize, Serialize};

use crate::{Result, RuntimeError};

/// What the demonstrations are, stamped beside them so a changed setting re-records.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoStamp {
    /// Suite.
    pub suite: Suite,
    /// Successful episodes per task.
    pub episodes_per_task: usize,
    /// Seed of initial states and expert noise.
    pub seed: u64,
    /// Camera side.
    pub resolution: usize,
}

const STAMP: &str = "covla_demos.json";

/// Records the demonstrations into `dir` unless an identical recording is already there.
/// The recording is written beside `dir` and renamed into place, so a crash leaves no
/// half-written dataset behind.
pub fn ensure_demos(stamp: &DemoStamp, dir: &Path) -> Result<bool> {
    let stamp_path = dir.join(STAMP);
    if let Ok(text) = std::fs::read_to_string(&stamp_path) {
        if serde_json::from_str::<DemoStamp>(&text).ok().as_ref() == Some(stamp) {
            return Ok(false);
        }
        return Err(RuntimeError::Config(format!(
            "{} holds demonstrations recorded with other settings ({}); remove it or choose \
             another data folder",
            dir.display(),
            text.trim()
        )));
    }
    if dir.exists() {
        return Err(RuntimeError::Config(format!(
            "{} exists but is not a covla demonstration folder (no {STAMP})",
            dir.display()
        )));
    }
    let parent = dir.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| RuntimeError::io(parent, e))?;
    let tmp = parent.join(format!(
        ".{}.partial-{}",
        dir.file_name().and_then(|n| n.to_str()).unwrap_or("demos"),
        std::process::id()
    ));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| RuntimeError::io(&tmp, e))?;
    }
    record(stamp.suite, stamp.episodes_per_task, stamp.seed, &tmp, false, stamp.resolution)?;
    let text = serde_json::to_string(stamp).map_err(|e| RuntimeError::Config(e.to_string()))?;
    std::fs::write(tmp.join(STAMP), text).map_err(|e| RuntimeError::io(&tmp, e))?;
    std::fs::rename(&tmp, dir).map_err(|e| RuntimeError::io(dir, e))?;
    Ok(true)
}

/// An opened dataset split into clients.
#[derive(Debug, Clone)]
pub struct ClientData {
    /// The dataset, opened with the policy's action-chunk deltas.
    pub ds: Arc<LeRobotDataset>,
    /// Dataset folder.
    pub root: PathBuf,
    /// Per client: label (its task), training and held-out episodes.
    pub clients: Vec<ClientSplit>,
}

impl ClientData {
    /// Opens `root` with `action` deltas of `chunk_size` frames and splits it one client per
    /// task, holding out `heldout_fraction` of each client's episodes (seeded).
    pub fn open(
        root: &Path,
        chunk_size: usize,
        heldout_fraction: f64,
        seed: u64,
        max_clients: Option<usize>,
    ) -> Result<Self> {
        let probe = LeRobotDataset::open(root)?;
        let fps = probe.fps();
        let dt = BTreeMap::from([(
            "action".to_string(),
            (0..chunk_size).map(|i| i as f64 / fps).collect::<Vec<f64>>(),
        )]);
        let ds = LeRobotDataset::open_with(
            root,
            DatasetOptions { delta_timestamps: Some(dt), ..DatasetOptions::default() },
        )?;
        let mut parts: Vec<(usize, String, Vec<usize>)> =
            by_task(ds.meta())?.into_iter().map(|(label, eps)| (0, label, eps)).collect();
        if let Some(n) = max_clients {
            if n == 0 || n > parts.len() {
                return Err(RuntimeError::Config(format!(
                    "{n} clients asked for, but {} has {} tasks (one client per task)",
                    root.display(),
                    parts.len()
                )));
            }
            parts.truncate(n);
        }
        let clients = with_heldout(parts, heldout_fraction, seed)?;
        Ok(Self { ds: Arc::new(ds), root: root.to_path_buf(), clients })
    }

    /// Global frame indices of client `c`'s training episodes.
    pub fn train_frames(&self, c: usize) -> Result<Vec<usize>> {
        let split =
            self.clients.get(c).ok_or_else(|| RuntimeError::Config(format!("no client {c}")))?;
        Ok(covla_data::sampler::frames_of_episodes(&self.ds, &split.train)?)
    }

    /// Training frames of every client together (the centralized baseline's pooled data).
    pub fn pooled_frames(&self) -> Result<Vec<usize>> {
        let mut all = Vec::new();
        for c in 0..self.clients.len() {
            all.extend(self.train_frames(c)?);
        }
        all.sort_unstable();
        Ok(all)
    }

    /// The dataset's `meta/stats.json` (the whole dataset's, as LeRobot computes and ships
    /// them); an error naming the folder when it has none.
    pub fn stats(&self) -> Result<&covla_data::meta::Stats> {
        self.ds.meta().stats.as_ref().ok_or_else(|| {
            RuntimeError::Config(format!("{} has no meta/stats.json", self.root.display()))
        })
    }

    /// [`ClientData::stats`] as a host normaliser for `modes` (feature key -> mode).
    pub fn host_normalizer(&self, modes: &BTreeMap<String, NormMode>) -> Result<HostNormalizer> {
        Ok(HostNormalizer::new(self.stats()?, modes)?)
    }
}
