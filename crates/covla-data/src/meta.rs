//! Dataset metadata: `meta/info.json`, tasks, episodes and stats, for layouts v3.0 and v2.1.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::error::{DataError, Result};
use crate::table::{ColumnData, Table};

/// The on-disk layout of a LeRobot dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum DatasetVersion {
    /// `codebase_version` "v2.1": one parquet and one mp4 per episode, jsonl metadata.
    V21,
    /// `codebase_version` "v3.0": many episodes per file, parquet metadata.
    V30,
}

impl DatasetVersion {
    /// Detects the layout from the folder's shape (rerun's `re_lerobot` rule).
    pub fn detect(root: &Path) -> Result<Self> {
        if !root.is_dir() {
            return Err(DataError::MissingFile {
                path: root.to_path_buf(),
                what: "dataset folder".into(),
            });
        }
        if root.join("meta_data").is_dir() {
            return Err(DataError::UnsupportedLayout {
                path: root.to_path_buf(),
                reason: "LeRobot v1 layout (meta_data/) is not supported; convert it to v3.0"
                    .into(),
            });
        }
        let meta = root.join("meta");
        if !meta.join("info.json").is_file() {
            return Err(DataError::MissingFile {
                path: meta.join("info.json"),
                what: "dataset info (is this a LeRobot dataset folder?)".into(),
            });
        }
        if meta.join("episodes").is_dir() {
            Ok(Self::V30)
        } else if meta.join("episodes.jsonl").is_file() {
            Ok(Self::V21)
        } else {
            Err(DataError::UnsupportedLayout {
                path: root.to_path_buf(),
                reason: "neither meta/episodes/ (v3.0) nor meta/episodes.jsonl (v2.1) exists"
                    .into(),
            })
        }
    }

    /// The `codebase_version` string.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::V21 => "v2.1",
            Self::V30 => "v3.0",
        }
    }
}

/// How a feature is stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FeatureKind {
    /// Frames in an MP4 file.
    Video,
    /// Encoded images (PNG) inside the data parquet.
    Image,
    /// Numbers, strings or booleans in the data parquet.
    Value,
}

/// One entry of `info.json`'s `features`.
#[derive(Debug, Clone, PartialEq)]
pub struct Feature {
    /// `dtype`: "video", "image", "float32", "int64", "bool", "string" ...
    pub dtype: String,
    /// `shape` as written (HWC for images and videos).
    pub shape: Vec<usize>,
    /// `names` as written (null, a list, or a dict).
    pub names: Value,
    /// The `info` block of video features.
    pub info: Option<Value>,
}

impl Feature {
    /// Storage kind from the dtype.
    pub fn kind(&self) -> FeatureKind {
        match self.dtype.as_str() {
            "video" => FeatureKind::Video,
            "image" => FeatureKind::Image,
            _ => FeatureKind::Value,
        }
    }

    /// True for image and video features.
    pub fn is_visual(&self) -> bool {
        self.kind() != FeatureKind::Value
    }

    /// (C, H, W) of a visual feature, from its HWC shape.
    pub fn chw(&self) -> Option<(usize, usize, usize)> {
        match (self.is_visual(), self.shape.as_slice()) {
            (true, [h, w, c]) => Some((*c, *h, *w)),
            _ => None,
        }
    }
}

/// Highest `fps` an info.json may declare.
pub const MAX_FPS: f64 = 10_000.0;
/// Longest side of a camera frame (a crafted 65535x65535 video would ask for 12 GiB a frame).
pub const MAX_FRAME_SIDE: usize = 8192;
/// Most values one non-visual feature may hold per frame.
pub const MAX_FEATURE_VALUES: usize = 1 << 20;

/// A feature's shape, bounded before anything is sized from it: no zero-size or more than four
/// dimensions; cameras (H, W, C) with sides up to [`MAX_FRAME_SIDE`] and 1, 3 or 4 channels;
/// other features up to [`MAX_FEATURE_VALUES`] values.
fn check_feature_shape(path: &Path, name: &str, f: &Feature) -> Result<()> {
    let bad = |m: String| json_err(path, format!("feature `{name}`: {m}"));
    if f.shape.len() > 4 {
        return Err(bad(format!("shape {:?} has more than 4 dimensions", f.shape)));
    }
    if f.shape.contains(&0) {
        return Err(bad(format!("shape {:?} has a zero-size dimension", f.shape)));
    }
    if f.is_visual() {
        let [h, w, c] = f.shape[..] else {
            return Err(bad(format!(
                "a camera needs shape [height, width, channels], got {:?}",
                f.shape
            )));
        };
        if h > MAX_FRAME_SIDE || w > MAX_FRAME_SIDE {
            return Err(bad(format!("{h}x{w} frames exceed {MAX_FRAME_SIDE} pixels a side")));
        }
        if ![1, 3, 4].contains(&c) {
            return Err(bad(format!("{c} channels (expected 1, 3 or 4)")));
        }
    } else {
        let n = f.shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        if n.is_none_or(|n| n > MAX_FEATURE_VALUES) {
            return Err(bad(format!(
                "shape {:?} holds more than {MAX_FEATURE_VALUES} values",
                f.shape
            )));
        }
    }
    Ok(())
}

/// The parsed `meta/info.json`.
#[derive(Debug, Clone)]
pub struct Info {
    /// `codebase_version`.
    pub codebase_version: String,
    /// Frames per second.
    pub fps: f64,
    /// `robot_type`, if any.
    pub robot_type: Option<String>,
    /// Episodes in the dataset.
    pub total_episodes: usize,
    /// Frames in the dataset.
    pub total_frames: usize,
    /// Distinct tasks.
    pub total_tasks: usize,
    /// Files per chunk directory (v3.0) or episodes per chunk (v2.1).
    pub chunks_size: usize,
    /// Template of the data file paths.
    pub data_path: String,
    /// Template of the video file paths (None without video features).
    pub video_path: Option<String>,
    /// Features by name.
    pub features: BTreeMap<String, Feature>,
    /// The whole JSON document, to keep keys this crate does not interpret.
    pub raw: Value,
}

/// The five columns every LeRobot dataset has.
pub const DEFAULT_FEATURES: [&str; 5] =
    ["timestamp", "frame_index", "episode_index", "index", "task_index"];

fn json_err(path: &Path, reason: impl Into<String>) -> DataError {
    DataError::Json { path: path.to_path_buf(), reason: reason.into() }
}

/// Reads a JSON file.
pub fn read_json(path: &Path) -> Result<Value> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            DataError::MissingFile { path: path.to_path_buf(), what: "JSON metadata".into() }
        } else {
            DataError::io(path, e)
        }
    })?;
    serde_json::from_str(&text).map_err(|e| json_err(path, e.to_string()))
}

impl Info {
    /// Parses `meta/info.json` under `root`.
    pub fn read(root: &Path) -> Result<Self> {
        let path = root.join("meta").join("info.json");
        resolve_inside(root, &path, "meta/info.json")?;
        let raw = read_json(&path)?;
        Self::from_json(&path, raw)
    }

    /// Parses an info document; `path` is only used in error messages.
    pub fn from_json(path: &Path, raw: Value) -> Result<Self> {
        let get = |k: &str| raw.get(k).ok_or_else(|| json_err(path, format!("missing `{k}`")));
        let get_usize = |k: &str| -> Result<usize> {
            get(k)?
                .as_u64()
                .map(|v| v as usize)
                .ok_or_else(|| json_err(path, format!("`{k}` is not a non-negative integer")))
        };
        let codebase_version = get("codebase_version")?
            .as_str()
            .ok_or_else(|| json_err(path, "`codebase_version` is not a string"))?
            .to_string();
        let fps = get("fps")?.as_f64().ok_or_else(|| json_err(path, "`fps` is not a number"))?;
        if !(fps > 0.0 && fps <= MAX_FPS) {
            return Err(json_err(path, format!("`fps` must be in (0, {MAX_FPS}], got {fps}")));
        }
        let mut features = BTreeMap::new();
        let fmap = get("features")?
            .as_object()
            .ok_or_else(|| json_err(path, "`features` is not an object"))?;
        for (name, f) in fmap {
            let dtype = f
                .get("dtype")
                .and_then(Value::as_str)
                .ok_or_else(|| json_err(path, format!("feature `{name}` has no string `dtype`")))?
                .to_string();
            let shape = f
                .get("shape")
                .and_then(Value::as_array)
                .ok_or_else(|| json_err(path, format!("feature `{name}` has no `shape` list")))?
                .iter()
                .map(|d| d.as_u64().map(|d| d as usize))
                .collect::<Option<Vec<_>>>()
                .ok_or_else(|| json_err(path, format!("feature `{name}`: bad `shape`")))?;
            let feature = Feature {
                dtype,
                shape,
                names: f.get("names").cloned().unwrap_or(Value::Null),
                info: f.get("info").cloned(),
            };
            check_feature_shape(path, name, &feature)?;
            features.insert(name.clone(), feature);
        }
        Ok(Self {
            codebase_version,
            fps,
            robot_type: raw.get("robot_type").and_then(Value::as_str).map(str::to_string),
            total_episodes: get_usize("total_episodes")?,
            total_frames: get_usize("total_frames")?,
            total_tasks: get_usize("total_tasks")?,
            chunks_size: get_usize("chunks_size")?,
            data_path: get("data_path")?
                .as_str()
                .ok_or_else(|| json_err(path, "`data_path` is not a string"))?
                .to_string(),
            video_path: raw.get("video_path").and_then(Value::as_str).map(str::to_string),
            features,
            raw,
        })
    }

    /// Names of the video features, sorted.
    pub fn video_keys(&self) -> Vec<String> {
        self.keys_of(FeatureKind::Video)
    }

    /// Names of the image (PNG in parquet) features, sorted.
    pub fn image_keys(&self) -> Vec<String> {
        self.keys_of(FeatureKind::Image)
    }

    /// Names of the video and image features, sorted.
    pub fn camera_keys(&self) -> Vec<String> {
        self.features.iter().filter(|(_, f)| f.is_visual()).map(|(k, _)| k.clone()).collect()
    }

    fn keys_of(&self, kind: FeatureKind) -> Vec<String> {
        self.features.iter().filter(|(_, f)| f.kind() == kind).map(|(k, _)| k.clone()).collect()
    }
}

/// Expands a Python format template such as `data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`.
pub fn expand_template(template: &str, values: &[(&str, TemplateValue<'_>)]) -> Result<String> {
    let mut out = String::with_capacity(template.len() + 16);
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let after = &rest[open + 1..];
        let close = after.find('}').ok_or_else(|| {
            DataError::InvalidArgument(format!("unclosed `{{` in path template `{template}`"))
        })?;
        let field = &after[..close];
        let (name, spec) = field.split_once(':').unwrap_or((field, ""));
        let value = values.iter().find(|(n, _)| *n == name).map(|(_, v)| v).ok_or_else(|| {
            DataError::InvalidArgument(format!("path template `{template}` uses unknown `{name}`"))
        })?;
        match value {
            TemplateValue::Int(i) => {
                let width: usize =
                    spec.trim_end_matches('d').trim_start_matches('0').parse().unwrap_or(0);
                // A crafted `{chunk_index:0999999999d}` must not allocate a gigabyte.
                if width > MAX_TEMPLATE_WIDTH {
                    return Err(DataError::InvalidArgument(format!(
                        "path template `{template}`: width {width} of `{name}` exceeds \
                         {MAX_TEMPLATE_WIDTH}"
                    )));
                }
                out.push_str(&format!("{i:0width$}"));
            }
            TemplateValue::Str(s) => out.push_str(s),
        }
        rest = &after[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// Widest zero padding a path template may ask for (LeRobot's use 3).
pub const MAX_TEMPLATE_WIDTH: usize = 32;

/// `root` joined with a path built from info.json's templates, refused when it would leave the
/// dataset: an absolute path, a `..` component, or a drive prefix (a template or a video key
/// from a crafted info.json).
pub fn confined(root: &Path, rel: &str, what: &str) -> Result<PathBuf> {
    use std::path::Component;
    let p = Path::new(rel);
    if rel.is_empty()
        || p.components().any(|c| !matches!(c, Component::Normal(_) | Component::CurDir))
    {
        return Err(DataError::InvalidArgument(format!(
            "{what} `{rel}` leaves the dataset folder (absolute, or with `..`)"
        )));
    }
    let path = root.join(p);
    resolve_inside(root, &path, what)?;
    Ok(path)
}

/// Refuses `path` (under `root`) when a symbolic link on its way leads out of the dataset:
/// the lexical check above cannot see one, and a crafted dataset could point
/// `data/chunk-000/file-000.parquet` at any file the process may read. A link that stays in
/// the folder is followed, and so is one into the blob store of the Hugging Face cache the
/// dataset is a snapshot of (`…/datasets--org--name/snapshots/REV` links every file into
/// `…/datasets--org--name/blobs`). A path that does not exist yet is left to the caller's
/// open to report.
pub fn resolve_inside(root: &Path, path: &Path, what: &str) -> Result<()> {
    if std::fs::symlink_metadata(path).is_err() {
        return Ok(());
    }
    let outside = |why: String| {
        DataError::InvalidArgument(format!(
            "{what} `{}` {why}; covla reads only files inside the dataset folder",
            path.display()
        ))
    };
    let real = path.canonicalize().map_err(|e| outside(format!("cannot be resolved ({e})")))?;
    let base = root.canonicalize().map_err(|e| DataError::io(root, e))?;
    let blobs = (base.parent().and_then(Path::file_name) == Some("snapshots".as_ref()))
        .then(|| base.parent().and_then(Path::parent).map(|repo| repo.join("blobs")))
        .flatten();
    if real.starts_with(&base) || blobs.is_some_and(|b| real.starts_with(b)) {
        return Ok(());
    }
    Err(outside(format!("is a link to {}, outside the dataset folder", real.display())))
}

/// A value substituted into a path template.
#[derive(Debug, Clone, Copy)]
pub enum TemplateValue<'a> {
    /// Integer, zero-padded as the template says.
    Int(i64),
    /// String, inserted as is.
    Str(&'a str),
}

/// Where one camera's frames of an episode live.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeVideo {
    /// Chunk of the mp4.
    pub chunk_index: i64,
    /// File within the chunk.
    pub file_index: i64,
    /// Start of the episode inside the mp4, seconds.
    pub from_timestamp: f64,
    /// End of the episode inside the mp4, seconds.
    pub to_timestamp: f64,
}

/// One row of the episodes metadata.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// `episode_index`.
    pub episode_index: i64,
    /// Task strings of the episode.
    pub tasks: Vec<String>,
    /// Frames.
    pub length: usize,
    /// Data file chunk.
    pub data_chunk_index: i64,
    /// Data file index.
    pub data_file_index: i64,
    /// First global row, inclusive.
    pub dataset_from_index: usize,
    /// Last global row, exclusive.
    pub dataset_to_index: usize,
    /// Per camera video location (v3.0; for v2.1 the file is per episode and starts at 0).
    pub videos: BTreeMap<String, EpisodeVideo>,
    /// Per-episode statistics, when the metadata carries them.
    pub stats: Option<Stats>,
}

/// One statistic: shape and row-major values.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct StatValue {
    /// Shape (e.g. `[6]` for a state vector, `[3, 1, 1]` for an image).
    pub shape: Vec<usize>,
    /// Values.
    pub values: Vec<f64>,
}

/// Statistics per feature, then per statistic name (`min`, `max`, `mean`, `std`, `count`, `q01` ...).
pub type Stats = BTreeMap<String, BTreeMap<String, StatValue>>;

/// Parses a nested JSON list of numbers into (shape, values).
pub fn stat_from_json(v: &Value) -> Option<StatValue> {
    fn walk(v: &Value, depth: usize, shape: &mut Vec<usize>, out: &mut Vec<f64>) -> Option<()> {
        match v {
            Value::Array(items) => {
                if shape.len() == depth {
                    shape.push(items.len());
                } else if shape[depth] != items.len() {
                    return None;
                }
                items.iter().try_for_each(|i| walk(i, depth + 1, shape, out))
            }
            Value::Number(n) => {
                out.push(n.as_f64()?);
                Some(())
            }
            _ => None,
        }
    }
    let mut shape = Vec::new();
    let mut values = Vec::new();
    walk(v, 0, &mut shape, &mut values)?;
    Some(StatValue { shape, values })
}

/// Turns a statistic into nested JSON lists.
pub fn stat_to_json(s: &StatValue) -> Value {
    fn build(shape: &[usize], vals: &[f64], is_count: bool) -> Value {
        match shape.split_first() {
            None => vals.first().map_or(Value::Null, |&x| num(x, is_count)),
            Some((&n, rest)) => {
                let step: usize = rest.iter().product();
                Value::Array(
                    (0..n)
                        .map(|i| build(rest, &vals[i * step..(i + 1) * step], is_count))
                        .collect(),
                )
            }
        }
    }
    fn num(x: f64, is_count: bool) -> Value {
        if is_count && x.fract() == 0.0 {
            Value::from(x as i64)
        } else {
            serde_json::Number::from_f64(x).map_or(Value::Null, Value::Number)
        }
    }
    build(&s.shape, &s.values, false)
}

/// Parses a `meta/stats.json`-style document.
pub fn stats_from_json(path: &Path, v: &Value) -> Result<Stats> {
    let obj = v.as_object().ok_or_else(|| json_err(path, "stats is not an object"))?;
    let mut out = Stats::new();
    for (feat, stats) in obj {
        let sobj = stats
            .as_object()
            .ok_or_else(|| json_err(path, format!("stats of `{feat}` is not an object")))?;
        let mut m = BTreeMap::new();
        for (name, val) in sobj {
            let s = stat_from_json(val).ok_or_else(|| {
                json_err(path, format!("stat `{feat}/{name}` is not a numeric list"))
            })?;
            m.insert(name.clone(), s);
        }
        out.insert(feat.clone(), m);
    }
    Ok(out)
}

/// Everything under `meta/`, parsed.
#[derive(Debug, Clone)]
pub struct DatasetMeta {
    /// The dataset root folder.
    pub root: PathBuf,
    /// Detected layout.
    pub version: DatasetVersion,
    /// `info.json`.
    pub info: Info,
    /// Task strings by `task_index`.
    pub tasks: BTreeMap<i64, String>,
    /// Episodes, sorted by `episode_index`.
    pub episodes: Vec<Episode>,
    /// `meta/stats.json`, if present; for v2.1 without it, the aggregate of
    /// `meta/episodes_stats.jsonl`.
    pub stats: Option<Stats>,
}

impl DatasetMeta {
    /// Reads the metadata of the dataset at `root` (v3.0 or v2.1).
    pub fn read(root: &Path) -> Result<Self> {
        let version = DatasetVersion::detect(root)?;
        let info = Info::read(root)?;
        let stats_path = root.join("meta").join("stats.json");
        resolve_inside(root, &stats_path, "meta/stats.json")?;
        let stats = if stats_path.is_file() {
            Some(stats_from_json(&stats_path, &read_json(&stats_path)?)?)
        } else {
            None
        };
        let (tasks, episodes) = match version {
            DatasetVersion::V30 => (read_tasks_v30(root)?, read_episodes_v30(root, &info)?),
            DatasetVersion::V21 => crate::v21::read_tasks_and_episodes(root, &info)?,
        };
        // v2.1 keeps only per-episode stats; lerobot aggregates them on load.
        let stats = match stats {
            None if version == DatasetVersion::V21
                && !episodes.is_empty()
                && episodes.iter().all(|e| e.stats.is_some()) =>
            {
                let per_episode: Vec<Stats> =
                    episodes.iter().filter_map(|e| e.stats.clone()).collect();
                Some(crate::stats::aggregate(&per_episode))
            }
            s => s,
        };
        let meta = Self { root: root.to_path_buf(), version, info, tasks, episodes, stats };
        meta.check()?;
        Ok(meta)
    }

    fn check(&self) -> Result<()> {
        for (i, ep) in self.episodes.iter().enumerate() {
            if ep.episode_index != i as i64 {
                return Err(DataError::Inconsistent(format!(
                    "episode at position {i} has episode_index {}; episodes must be 0..{}",
                    ep.episode_index,
                    self.episodes.len()
                )));
            }
            if ep.dataset_to_index < ep.dataset_from_index
                || ep.dataset_to_index - ep.dataset_from_index != ep.length
            {
                return Err(DataError::Inconsistent(format!(
                    "episode {i}: length {} but rows [{}, {})",
                    ep.length, ep.dataset_from_index, ep.dataset_to_index
                )));
            }
            for key in self.info.video_keys() {
                if !ep.videos.contains_key(&key) {
                    return Err(DataError::Inconsistent(format!(
                        "episode {i} has no video location for camera `{key}`"
                    )));
                }
            }
        }
        Ok(())
    }

    /// Path of the data parquet holding episode `ep`.
    pub fn data_file_path(&self, ep: &Episode) -> Result<PathBuf> {
        let rel = match self.version {
            DatasetVersion::V30 => expand_template(
                &self.info.data_path,
                &[
                    ("chunk_index", TemplateValue::Int(ep.data_chunk_index)),
                    ("file_index", TemplateValue::Int(ep.data_file_index)),
                ],
            )?,
            DatasetVersion::V21 => expand_template(
                &self.info.data_path,
                &[
                    ("episode_chunk", TemplateValue::Int(ep.data_chunk_index)),
                    ("episode_index", TemplateValue::Int(ep.episode_index)),
                ],
            )?,
        };
        confined(&self.root, &rel, "info.json data_path")
    }

    /// Path of the mp4 holding camera `key` of episode `ep`.
    pub fn video_file_path(&self, ep: &Episode, key: &str) -> Result<PathBuf> {
        let template = self.info.video_path.as_deref().ok_or_else(|| {
            DataError::Inconsistent(format!(
                "camera `{key}` is a video but info.json has no video_path"
            ))
        })?;
        let v = ep.videos.get(key).ok_or_else(|| {
            DataError::Inconsistent(format!(
                "episode {} has no video for `{key}`",
                ep.episode_index
            ))
        })?;
        let rel = match self.version {
            DatasetVersion::V30 => expand_template(
                template,
                &[
                    ("video_key", TemplateValue::Str(key)),
                    ("chunk_index", TemplateValue::Int(v.chunk_index)),
                    ("file_index", TemplateValue::Int(v.file_index)),
                ],
            )?,
            DatasetVersion::V21 => expand_template(
                template,
                &[
                    ("video_key", TemplateValue::Str(key)),
                    ("episode_chunk", TemplateValue::Int(v.chunk_index)),
                    ("episode_index", TemplateValue::Int(ep.episode_index)),
                ],
            )?,
        };
        confined(&self.root, &rel, &format!("info.json video_path for camera `{key}`"))
    }

    /// The task string of `task_index`.
    pub fn task(&self, task_index: i64) -> Result<&str> {
        self.tasks.get(&task_index).map(String::as_str).ok_or_else(|| {
            DataError::Inconsistent(format!("task_index {task_index} is not in the tasks table"))
        })
    }
}

fn read_tasks_v30(root: &Path) -> Result<BTreeMap<i64, String>> {
    let path = root.join("meta").join("tasks.parquet");
    resolve_inside(root, &path, "meta/tasks.parquet")?;
    let t = Table::read(&path)?;
    let idx = t.i64s("task_index")?;
    // pandas writes the `task` index as a regular column; older writers may call it `__index_level_0__`.
    let col = t
        .columns
        .get("task")
        .or_else(|| t.columns.get("__index_level_0__"))
        .ok_or_else(|| DataError::schema(&path, "task", "column is missing"))?;
    let ColumnData::Str(names) = &col.data else {
        return Err(DataError::schema(&path, "task", "expected strings"));
    };
    Ok(idx.iter().copied().zip(names.iter().cloned()).collect())
}

fn list_files(dir: &Path, ext: &str) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let rd = std::fs::read_dir(&d).map_err(|e| DataError::io(&d, e))?;
        for entry in rd {
            let entry = entry.map_err(|e| DataError::io(&d, e))?;
            let p = entry.path();
            // A linked folder is not entered: a link loop would never end, and a link out
            // of the dataset would bring in files its owner never meant to share. Linked
            // files are listed; their readers check where they lead (`resolve_inside`).
            if entry.file_type().map_err(|e| DataError::io(&p, e))?.is_dir() {
                stack.push(p);
            } else if p.extension().and_then(|e| e.to_str()) == Some(ext) {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// All `*.{ext}` files below `dir`, sorted by path.
pub fn files_with_ext(dir: &Path, ext: &str) -> Result<Vec<PathBuf>> {
    list_files(dir, ext)
}

fn read_episodes_v30(root: &Path, info: &Info) -> Result<Vec<Episode>> {
    let dir = root.join("meta").join("episodes");
    let files = list_files(&dir, "parquet")?;
    if files.is_empty() {
        return Err(DataError::MissingFile { path: dir, what: "episodes parquet files".into() });
    }
    let mut episodes = Vec::new();
    for path in files {
        resolve_inside(root, &path, "an episodes parquet file")?;
        let t = Table::read(&path)?;
        let ep_idx = t.i64s("episode_index")?;
        let length = t.i64s("length")?;
        let from = t.i64s("dataset_from_index")?;
        let to = t.i64s("dataset_to_index")?;
        let dchunk = t.i64s("data/chunk_index")?;
        let dfile = t.i64s("data/file_index")?;
        let tasks = match &t.column("tasks")?.data {
            ColumnData::StrList(v) => v.clone(),
            ColumnData::Str(v) => v.iter().map(|s| vec![s.clone()]).collect(),
            _ => return Err(DataError::schema(&path, "tasks", "expected a list of strings")),
        };
        let mut videos: Vec<BTreeMap<String, EpisodeVideo>> = vec![BTreeMap::new(); t.num_rows];
        for key in info.video_keys() {
            let c = t.i64s(&format!("videos/{key}/chunk_index"))?;
            let f = t.i64s(&format!("videos/{key}/file_index"))?;
            let a = t.f64s(&format!("videos/{key}/from_timestamp"))?;
            let b = t.f64s(&format!("videos/{key}/to_timestamp"))?;
            for r in 0..t.num_rows {
                videos[r].insert(
                    key.clone(),
                    EpisodeVideo {
                        chunk_index: c[r],
                        file_index: f[r],
                        from_timestamp: a[r],
                        to_timestamp: b[r],
                    },
                );
            }
        }
        let stats = episode_stats_from_table(&t);
        for r in 0..t.num_rows {
            let nonneg = |v: i64, col: &str| {
                usize::try_from(v).map_err(|_| {
                    DataError::schema(&path, col, format!("negative value {v} at row {r}"))
                })
            };
            episodes.push(Episode {
                episode_index: ep_idx[r],
                tasks: tasks[r].clone(),
                length: nonneg(length[r], "length")?,
                data_chunk_index: dchunk[r],
                data_file_index: dfile[r],
                dataset_from_index: nonneg(from[r], "dataset_from_index")?,
                dataset_to_index: nonneg(to[r], "dataset_to_index")?,
                videos: std::mem::take(&mut videos[r]),
                stats: stats.as_ref().map(|s| s[r].clone()),
            });
        }
    }
    episodes.sort_by_key(|e| e.episode_index);
    Ok(episodes)
}

/// Collects the `stats/<feature>/<stat>` columns into one [`Stats`] per row.
fn episode_stats_from_table(t: &Table) -> Option<Vec<Stats>> {
    let mut rows: Vec<Stats> = vec![Stats::new(); t.num_rows];
    let mut any = false;
    for (name, col) in &t.columns {
        let Some(rest) = name.strip_prefix("stats/") else { continue };
        let Some((feat, stat)) = rest.rsplit_once('/') else { continue };
        let w = col.width();
        let vals: Vec<f64> = match &col.data {
            ColumnData::F64(v) => v.clone(),
            ColumnData::F32(v) => v.iter().map(|&x| f64::from(x)).collect(),
            ColumnData::I64(v) => v.iter().map(|&x| x as f64).collect(),
            _ => continue,
        };
        any = true;
        for (r, row) in rows.iter_mut().enumerate() {
            let shape = if col.row_shape.is_empty() { vec![1] } else { col.row_shape.clone() };
            row.entry(feat.to_string()).or_default().insert(
                stat.to_string(),
                StatValue { shape, values: vals[r * w..(r + 1) * w].to_vec() },
            );
        }
    }
    any.then_some(rows)
}

#[cfg(test)]
mod confinement_tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn crafted_feature_shapes_and_rates_are_refused_with_the_field_named() {
        let info = |feature: Value, fps: f64| {
            serde_json::json!({
                "codebase_version": "v3.0", "fps": fps, "total_episodes": 1, "total_frames": 1,
                "total_tasks": 1, "chunks_size": 1000, "data_path": "data/x.parquet",
                "features": {"f": feature}
            })
        };
        let p = Path::new("meta/info.json");
        let video = |shape: Value| serde_json::json!({"dtype": "video", "shape": shape});
        let state = |shape: Value| serde_json::json!({"dtype": "float32", "shape": shape});
        assert!(Info::from_json(p, info(video(serde_json::json!([64, 64, 3])), 30.0)).is_ok());
        assert!(Info::from_json(p, info(state(serde_json::json!([8])), 30.0)).is_ok());
        for (feature, want) in [
            (video(serde_json::json!([65535, 65535, 3])), "exceed"),
            (video(serde_json::json!([64, 64, 7])), "channels"),
            (video(serde_json::json!([64, 64])), "height, width"),
            (state(serde_json::json!([0])), "zero-size"),
            (state(serde_json::json!([1, 1, 1, 1, 1])), "more than 4"),
            (state(serde_json::json!([4096, 4096])), "more than"),
            (state(serde_json::json!([u64::MAX, 2])), "more than"),
        ] {
            let e = Info::from_json(p, info(feature.clone(), 30.0)).unwrap_err().to_string();
            assert!(e.contains("feature `f`") && e.contains(want), "{feature}: {e}");
        }
        for fps in [0.0, -1.0, 1e9] {
            let e = Info::from_json(p, info(state(serde_json::json!([8])), fps)).unwrap_err();
            assert!(e.to_string().contains("fps"), "{fps}: {e}");
        }
    }

    #[test]
    fn templates_cannot_leave_the_dataset_or_pad_without_bound() {
        let root = Path::new("/data/ds");
        assert_eq!(
            confined(root, "videos/cam/chunk-000/file-000.mp4", "t").unwrap(),
            root.join("videos/cam/chunk-000/file-000.mp4")
        );
        for bad in ["/etc/passwd", "../x.parquet", "data/../../x", "videos/../../../etc/shadow", ""]
        {
            let e = confined(root, bad, "info.json data_path").unwrap_err().to_string();
            assert!(e.contains("info.json data_path") && e.contains("leaves"), "{bad}: {e}");
        }
        // A video key that is a path is caught once expanded into the template.
        let rel = expand_template(
            "videos/{video_key}/file.mp4",
            &[("video_key", TemplateValue::Str("../../../etc"))],
        )
        .unwrap();
        assert!(confined(root, &rel, "video").is_err());
        let e = expand_template(
            "data/{chunk_index:0999999999d}",
            &[("chunk_index", TemplateValue::Int(1))],
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("width") && e.contains("chunk_index"), "{e}");
        assert_eq!(
            expand_template("c-{chunk_index:03d}", &[("chunk_index", TemplateValue::Int(7))])
                .unwrap(),
            "c-007"
        );
    }
}
