//! `LeRobotDataset`: random access to frames, returning what LeRobot's `dataset[i]` returns.

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use crate::chunks::{
    DeltaIndices, DeltaTimestamps, check_delta_timestamps, delta_indices, delta_window,
};
use crate::error::{DataError, Result};
use crate::meta::{DatasetMeta, DatasetVersion, FeatureKind, files_with_ext};
use crate::png_io::decode_png;
use crate::table::{Column, ColumnData, Table};
use crate::tensor::{Tensor, TensorData};
use crate::video::{DEFAULT_CACHE_BYTES, VideoReader};

/// LeRobot's default `tolerance_s`.
pub const DEFAULT_TOLERANCE_S: f64 = 1e-4;

/// How a dataset is opened.
#[derive(Debug, Clone)]
pub struct DatasetOptions {
    /// Offsets in seconds per feature key (LeRobot's `delta_timestamps`).
    pub delta_timestamps: Option<DeltaTimestamps>,
    /// Allowed distance between a query timestamp and a video frame.
    pub tolerance_s: f64,
    /// Budget of the decoded-frame cache, bytes.
    pub video_cache_bytes: usize,
}

impl Default for DatasetOptions {
    fn default() -> Self {
        Self {
            delta_timestamps: None,
            tolerance_s: DEFAULT_TOLERANCE_S,
            video_cache_bytes: DEFAULT_CACHE_BYTES,
        }
    }
}

/// One frame as `LeRobotDataset.__getitem__` returns it.
#[derive(Debug, Clone, PartialEq)]
pub struct Item {
    /// The global index asked for.
    pub index: usize,
    /// Tensors by key (features, `{key}_is_pad` with deltas).
    pub tensors: BTreeMap<String, Tensor>,
    /// The task string.
    pub task: String,
}

/// A LeRobot dataset on disk (v3.0 or v2.1), opened for random access.
#[derive(Debug)]
pub struct LeRobotDataset {
    meta: DatasetMeta,
    tables: Vec<Table>,
    /// Global row -> (table, row in table).
    rows: Vec<(u32, u32)>,
    /// Global row -> position in `meta.episodes`.
    episode_of: Vec<u32>,
    delta: Option<DeltaIndices>,
    opts: DatasetOptions,
    video: VideoReader,
    /// Non-video features read from the parquet.
    columns: Vec<String>,
}

impl LeRobotDataset {
    /// Opens the dataset folder with default options.
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        Self::open_with(root, DatasetOptions::default())
    }

    /// Opens the dataset folder.
    pub fn open_with(root: impl AsRef<Path>, opts: DatasetOptions) -> Result<Self> {
        let root = root.as_ref();
        let meta = DatasetMeta::read(root)?;
        let files = data_files(&meta)?;
        let mut tables = Vec::with_capacity(files.len());
        for f in &files {
            tables.push(Table::read(f)?);
        }
        let columns: Vec<String> = meta
            .info
            .features
            .iter()
            .filter(|(_, f)| f.kind() != FeatureKind::Video)
            .map(|(k, _)| k.clone())
            .collect();
        let mut rows = Vec::new();
        for (ti, t) in tables.iter().enumerate() {
            for c in &columns {
                let col = t.column(c)?;
                check_column(&t.path, c, col, &meta)?;
            }
            let idx = t.i64s("index")?;
            for (r, &g) in idx.iter().enumerate() {
                if g != rows.len() as i64 {
                    return Err(DataError::Inconsistent(format!(
                        "{}: row {r} has index {g}, expected {} (rows must be stored in index order)",
                        t.path.display(),
                        rows.len()
                    )));
                }
                rows.push((ti as u32, r as u32));
            }
        }
        let mut episode_of = vec![u32::MAX; rows.len()];
        for (e, ep) in meta.episodes.iter().enumerate() {
            if ep.dataset_to_index > rows.len() {
                return Err(DataError::Inconsistent(format!(
                    "episode {} covers rows [{}, {}) but the data files hold {} rows",
                    ep.episode_index,
                    ep.dataset_from_index,
                    ep.dataset_to_index,
                    rows.len()
                )));
            }
            episode_of[ep.dataset_from_index..ep.dataset_to_index].fill(e as u32);
        }
        if let Some(r) = episode_of.iter().position(|&e| e == u32::MAX) {
            return Err(DataError::Inconsistent(format!("row {r} belongs to no episode")));
        }
        let delta = match &opts.delta_timestamps {
            Some(dt) => {
                check_delta_timestamps(dt, meta.info.fps, opts.tolerance_s)?;
                if let Some(k) = dt.keys().find(|k| !meta.info.features.contains_key(*k)) {
                    return Err(DataError::InvalidArgument(format!(
                        "delta timestamps name `{k}`, which is not a feature of the dataset"
                    )));
                }
                Some(delta_indices(dt, meta.info.fps))
            }
            None => None,
        };
        let video = VideoReader::new(opts.video_cache_bytes);
        Ok(Self { meta, tables, rows, episode_of, delta, opts, video, columns })
    }

    /// The parsed metadata.
    pub fn meta(&self) -> &DatasetMeta {
        &self.meta
    }

    /// The dataset root.
    pub fn root(&self) -> &Path {
        &self.meta.root
    }

    /// Frames in the dataset.
    pub fn len(&self) -> usize {
        self.rows.len()
    }

    /// True without frames.
    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Frames per second.
    pub fn fps(&self) -> f64 {
        self.meta.info.fps
    }

    /// The delta indices in use, per key.
    pub fn delta_indices(&self) -> Option<&DeltaIndices> {
        self.delta.as_ref()
    }

    /// The video decoder (and its frame cache).
    pub fn video_reader(&self) -> &VideoReader {
        &self.video
    }

    /// Global rows of episode `episode_index`.
    pub fn episode_range(&self, episode_index: usize) -> Result<Range<usize>> {
        let ep = self.meta.episodes.get(episode_index).ok_or_else(|| {
            DataError::InvalidArgument(format!(
                "episode {episode_index} does not exist (the dataset has {})",
                self.meta.episodes.len()
            ))
        })?;
        Ok(ep.dataset_from_index..ep.dataset_to_index)
    }

    /// Episode (position in `meta().episodes`) of global row `index`.
    pub fn episode_of(&self, index: usize) -> Result<usize> {
        self.episode_of
            .get(index)
            .map(|&e| e as usize)
            .ok_or(DataError::IndexOutOfRange { index, len: self.len() })
    }

    fn column_at(&self, key: &str, index: usize) -> Result<(&Column, usize, &Path)> {
        let &(t, r) =
            self.rows.get(index).ok_or(DataError::IndexOutOfRange { index, len: self.len() })?;
        let table = &self.tables[t as usize];
        Ok((table.column(key)?, r as usize, &table.path))
    }

    /// The value of parquet feature `key` at global row `index` (images decoded to CHW float32 in [0, 1]).
    pub fn value(&self, key: &str, index: usize) -> Result<Tensor> {
        let (col, r, path) = self.column_at(key, index)?;
        let w = col.width();
        let shape = col.row_shape.clone();
        let span = r * w..(r + 1) * w;
        Ok(match &col.data {
            ColumnData::F32(v) => Tensor::f32(shape, v[span].to_vec()),
            ColumnData::F64(v) => Tensor { shape, data: TensorData::F64(v[span].to_vec()) },
            ColumnData::I64(v) => Tensor::i64(shape, v[span].to_vec()),
            ColumnData::Bool(v) => Tensor::bool(shape, v[span].to_vec()),
            ColumnData::Image(v) => {
                let img = decode_png(&v[r]).map_err(|reason| DataError::Image {
                    key: key.to_string(),
                    row: index,
                    reason: format!("{reason} (in {})", path.display()),
                })?;
                let (c, h, wd) = (img.channels, img.height, img.width);
                let mut out = vec![0f32; c * h * wd];
                for (p, px) in img.data.chunks_exact(c).enumerate() {
                    for (ch, &b) in px.iter().enumerate() {
                        out[ch * h * wd + p] = f32::from(b) / 255.0;
                    }
                }
                Tensor::f32(vec![c, h, wd], out)
            }
            ColumnData::Str(_) | ColumnData::StrList(_) => {
                return Err(DataError::schema(path, key, "string columns have no tensor value"));
            }
        })
    }

    /// Frames of video `key` for episode row `index` at the given in-episode timestamps:
    /// float32 `[T, C, H, W]` in [0, 1].
    pub fn video_frames(&self, key: &str, index: usize, timestamps: &[f64]) -> Result<Tensor> {
        let e = self.episode_of(index)?;
        let ep = &self.meta.episodes[e];
        let path = self.meta.video_file_path(ep, key)?;
        let from = ep.videos.get(key).map_or(0.0, |v| v.from_timestamp);
        let shifted: Vec<f64> = timestamps.iter().map(|t| from + t).collect();
        let frames = self.video.frames_at(&path, &shifted, self.opts.tolerance_s)?;
        let feat = &self.meta.info.features[key];
        let (c, h, w) = feat.chw().unwrap_or((3, 0, 0));
        let mut out = Vec::with_capacity(frames.len() * 3 * h * w);
        for f in &frames {
            if (f.height, f.width) != (h, w) || c != 3 {
                return Err(DataError::video(
                    &path,
                    format!(
                        "decoded frame is {}x{} RGB but info.json says `{key}` is {h}x{w}x{c}",
                        f.height, f.width
                    ),
                ));
            }
            out.extend(rgb_to_chw(&f.data, h, w));
        }
        Ok(Tensor::f32(vec![frames.len(), 3, h, w], out))
    }

    /// LeRobot's `dataset[index]`.
    pub fn get(&self, index: usize) -> Result<Item> {
        let e = self.episode_of(index)?;
        let ep = &self.meta.episodes[e];
        let mut tensors = BTreeMap::new();
        for key in &self.columns {
            tensors.insert(key.clone(), self.value(key, index)?);
        }
        let mut query: BTreeMap<&str, Vec<usize>> = BTreeMap::new();
        if let Some(delta) = &self.delta {
            for (key, d) in delta {
                let (rows, pad) =
                    delta_window(index, d, ep.dataset_from_index, ep.dataset_to_index);
                tensors.insert(format!("{key}_is_pad"), Tensor::bool(vec![pad.len()], pad));
                if self.meta.info.features[key].kind() != FeatureKind::Video {
                    let vals =
                        rows.iter().map(|&r| self.value(key, r)).collect::<Result<Vec<_>>>()?;
                    let stacked = Tensor::stack(&vals).ok_or_else(|| {
                        DataError::Inconsistent(format!("rows of `{key}` differ in shape"))
                    })?;
                    tensors.insert(key.clone(), stacked);
                }
                query.insert(key, rows);
            }
        }
        for key in self.meta.info.video_keys() {
            let ts: Vec<f64> = match query.get(key.as_str()) {
                Some(rows) => rows.iter().map(|&r| self.timestamp(r)).collect::<Result<_>>()?,
                None => vec![self.timestamp(index)?],
            };
            let mut frames = self.video_frames(&key, index, &ts)?;
            // LeRobot squeezes the time axis of a single decoded frame (`frames.squeeze(0)`).
            if frames.shape[0] == 1 {
                frames.shape.remove(0);
            }
            tensors.insert(key, frames);
        }
        let task_index = self.scalar_i64("task_index", index)?;
        let task = self.meta.task(task_index)?.to_string();
        Ok(Item { index, tensors, task })
    }

    /// The `timestamp` of a row, widened from float32 like Python's `.item()`.
    pub fn timestamp(&self, index: usize) -> Result<f64> {
        let (col, r, path) = self.column_at("timestamp", index)?;
        match &col.data {
            ColumnData::F32(v) => Ok(f64::from(v[r])),
            ColumnData::F64(v) => Ok(v[r]),
            _ => Err(DataError::schema(path, "timestamp", "expected float")),
        }
    }

    /// An integer scalar column at a row (`task_index`, `frame_index` ...).
    pub fn scalar_i64(&self, key: &str, index: usize) -> Result<i64> {
        let (col, r, path) = self.column_at(key, index)?;
        match (&col.data, col.width()) {
            (ColumnData::I64(v), 1) => Ok(v[r]),
            _ => Err(DataError::schema(path, key, "expected an integer scalar")),
        }
    }

    /// The stored options.
    pub fn options(&self) -> &DatasetOptions {
        &self.opts
    }

    /// Data parquet files in reading order.
    pub fn data_files(&self) -> Vec<PathBuf> {
        self.tables.iter().map(|t| t.path.clone()).collect()
    }
}

/// HWC RGB bytes to CHW float32 in [0, 1].
pub fn rgb_to_chw(data: &[u8], h: usize, w: usize) -> Vec<f32> {
    let mut out = vec![0f32; 3 * h * w];
    for (p, px) in data.chunks_exact(3).enumerate() {
        out[p] = f32::from(px[0]) / 255.0;
        out[h * w + p] = f32::from(px[1]) / 255.0;
        out[2 * h * w + p] = f32::from(px[2]) / 255.0;
    }
    out
}

fn data_files(meta: &DatasetMeta) -> Result<Vec<PathBuf>> {
    let dir = meta.root.join("data");
    if !dir.is_dir() {
        return Err(DataError::MissingFile { path: dir, what: "data folder".into() });
    }
    let files = files_with_ext(&dir, "parquet")?;
    if files.is_empty() {
        return Err(DataError::MissingFile { path: dir, what: "data parquet files".into() });
    }
    for f in &files {
        crate::meta::resolve_inside(&meta.root, f, "a data parquet file")?;
    }
    // Every episode's file must be among them: a missing file is an error, not silently fewer rows.
    for ep in &meta.episodes {
        let p = meta.data_file_path(ep)?;
        if !p.is_file() {
            return Err(DataError::MissingFile {
                path: p,
                what: format!("data of episode {}", ep.episode_index),
            });
        }
    }
    if meta.version == DatasetVersion::V21 {
        // v2.1 names files episode_XXXXXX.parquet; sorting the paths keeps episode order.
        return Ok(files);
    }
    Ok(files)
}

fn check_column(path: &Path, key: &str, col: &Column, meta: &DatasetMeta) -> Result<()> {
    let f = &meta.info.features[key];
    let numeric = matches!(
        col.data,
        ColumnData::F32(_) | ColumnData::F64(_) | ColumnData::I64(_) | ColumnData::Bool(_)
    );
    match f.kind() {
        FeatureKind::Image if !matches!(col.data, ColumnData::Image(_)) => Err(DataError::schema(
            path,
            key,
            "info.json says `image` but the column is not a {bytes, path} struct",
        )),
        FeatureKind::Value if numeric => {
            let expected: usize = f.shape.iter().product();
            if col.width() != expected {
                return Err(DataError::schema(
                    path,
                    key,
                    format!(
                        "holds {} values per row but info.json says shape {:?}",
                        col.width(),
                        f.shape
                    ),
                ));
            }
            Ok(())
        }
        _ => Ok(()),
    }
}
