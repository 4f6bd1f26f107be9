//! Where an experiment's data comes from: the built-in tabletop's expert demonstrations
//! (recorded once into a LeRobot v3.0 dataset and reused), or a LeRobot dataset on disk; then
//! the split into clients (one per task, LIBERO style) with held-out episodes.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use covla_data::normalize::{NormMode, Normalizer as HostNormalizer};
use covla_data::split::{ClientSplit, SplitStrategy, by_task, split, with_heldout};
use covla_data::{DatasetOptions, LeRobotDataset};
use covla_tabletop::Suite;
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
    /// The built-in robot recorded (`None`: the canonical robot of a split by task).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub embodiment: Option<String>,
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
    let env = match &stamp.embodiment {
        Some(name) => covla_tabletop::embodiment::builtin(name)?,
        None => covla_tabletop::EnvConfig::default(),
    };
    let env = covla_tabletop::EnvConfig { resolution: stamp.resolution, ..env };
    covla_tabletop::record_with(&covla_tabletop::DemoConfig::new(
        stamp.suite,
        stamp.episodes_per_task,
        stamp.seed,
        &tmp,
        &env,
    ))?;
    let text = serde_json::to_string(stamp).map_err(|e| RuntimeError::Config(e.to_string()))?;
    std::fs::write(tmp.join(STAMP), text).map_err(|e| RuntimeError::io(&tmp, e))?;
    covla_fs::replace_dir(&tmp, dir).map_err(|e| RuntimeError::io(dir, e))?;
    Ok(true)
}

/// Opened datasets split into clients: one dataset split one client per task, or several
/// datasets (one per robot) split one client per dataset.
#[derive(Debug, Clone)]
pub struct ClientData {
    /// The datasets, opened with the policy's action-chunk deltas.
    pub datasets: Vec<Arc<LeRobotDataset>>,
    /// Their folders.
    pub roots: Vec<PathBuf>,
    /// Per client: label (its task or dataset), source dataset, training and held-out
    /// episodes.
    pub clients: Vec<ClientSplit>,
    /// The datasets' `meta/stats.json` aggregated as LeRobot aggregates them (the one
    /// dataset's own when there is one); `None` when a dataset has none.
    stats: Option<covla_data::meta::Stats>,
}

/// Opens `root` with `action` deltas of `chunk_size` frames at the dataset's own rate.
fn open_chunked(root: &Path, chunk_size: usize) -> Result<LeRobotDataset> {
    let probe = LeRobotDataset::open(root)?;
    let fps = probe.fps();
    let dt = BTreeMap::from([(
        "action".to_string(),
        (0..chunk_size).map(|i| i as f64 / fps).collect::<Vec<f64>>(),
    )]);
    Ok(LeRobotDataset::open_with(
        root,
        DatasetOptions { delta_timestamps: Some(dt), ..DatasetOptions::default() },
    )?)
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
        let ds = open_chunked(root, chunk_size)?;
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
        let stats = ds.meta().stats.clone();
        Ok(Self { datasets: vec![Arc::new(ds)], roots: vec![root.to_path_buf()], clients, stats })
    }

    /// Opens each of `roots` as [`ClientData::open`] does and makes each dataset one client
    /// (labelled by its folder name), every dataset with its own rate and image size.
    pub fn open_by_dataset(
        roots: &[PathBuf],
        chunk_size: usize,
        heldout_fraction: f64,
        seed: u64,
    ) -> Result<Self> {
        if roots.is_empty() {
            return Err(RuntimeError::Config("a split by dataset needs a dataset".into()));
        }
        let mut datasets = Vec::new();
        for root in roots {
            datasets.push(Arc::new(open_chunked(root, chunk_size)?));
        }
        let metas: Vec<&covla_data::DatasetMeta> = datasets.iter().map(|d| d.meta()).collect();
        let clients = split(&metas, &SplitStrategy::BySource, heldout_fraction, seed)?;
        let all: Option<Vec<covla_data::meta::Stats>> =
            metas.iter().map(|m| m.stats.clone()).collect();
        let stats = all.map(|s| covla_data::stats::aggregate(&s));
        Ok(Self { datasets, roots: roots.to_vec(), clients, stats })
    }

    fn split_of(&self, c: usize) -> Result<&ClientSplit> {
        self.clients.get(c).ok_or_else(|| RuntimeError::Config(format!("no client {c}")))
    }

    /// The dataset client `c`'s episodes are in.
    pub fn dataset_of(&self, c: usize) -> Result<&Arc<LeRobotDataset>> {
        let s = self.split_of(c)?;
        self.datasets.get(s.source).ok_or_else(|| {
            RuntimeError::Config(format!(
                "client {c} names dataset {} of {}",
                s.source,
                self.datasets.len()
            ))
        })
    }

    /// Global frame indices (in [`ClientData::dataset_of`]) of client `c`'s training episodes.
    pub fn train_frames(&self, c: usize) -> Result<Vec<usize>> {
        let split = self.split_of(c)?;
        Ok(covla_data::sampler::frames_of_episodes(self.dataset_of(c)?, &split.train)?)
    }

    /// Training frames of every client together, per dataset (the centralized baseline's
    /// pooled data).
    pub fn pooled_frames(&self) -> Result<Vec<(Arc<LeRobotDataset>, Vec<usize>)>> {
        let mut per: Vec<Vec<usize>> = vec![Vec::new(); self.datasets.len()];
        for c in 0..self.clients.len() {
            per[self.split_of(c)?.source].extend(self.train_frames(c)?);
        }
        Ok(self
            .datasets
            .iter()
            .zip(per)
            .filter(|(_, f)| !f.is_empty())
            .map(|(d, mut f)| {
                f.sort_unstable();
                (d.clone(), f)
            })
            .collect())
    }

    /// The statistics the policy normalises with: the dataset's `meta/stats.json` (as LeRobot
    /// computes and ships them), aggregated over the datasets of a split by dataset; an error
    /// naming the folder when one has none.
    pub fn stats(&self) -> Result<&covla_data::meta::Stats> {
        self.stats.as_ref().ok_or_else(|| {
            let names: Vec<String> = self.roots.iter().map(|r| r.display().to_string()).collect();
            RuntimeError::Config(format!("{} has no meta/stats.json", names.join(" or ")))
        })
    }

    /// [`ClientData::stats`] as a host normaliser for `modes` (feature key -> mode).
    pub fn host_normalizer(&self, modes: &BTreeMap<String, NormMode>) -> Result<HostNormalizer> {
        Ok(HostNormalizer::new(self.stats()?, modes)?)
    }
}
