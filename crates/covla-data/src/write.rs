//! Writing v3.0 datasets with images as PNG in the data parquet or as AV1 video (feature
//! `av1-encode`), and stats as lerobot computes them. All episodes go to
//! `data/chunk-000/file-000.parquet`, one row group per episode; each video camera goes to one
//! mp4, `videos/{key}/chunk-000/file-000.mp4`, episodes concatenated, each starting on a
//! keyframe.

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{Float64Builder, Int64Builder, ListBuilder, StringBuilder};
use arrow_array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Int64Array, ListArray,
    RecordBatch, StringArray, StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::{Value, json};

use crate::error::{DataError, Result};
use crate::meta::{Feature, FeatureKind, Stats, stat_to_json};
use crate::png_io::{HwcImage, encode_png};
use crate::stats::{
    Reduction, aggregate, feature_stats, feature_stats_with, image_sample_indices, image_stride,
};

/// One value of a frame.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameValue {
    /// float32 values (a vector feature, or one value for shape `[1]`).
    F32(Vec<f32>),
    /// int64 values.
    I64(Vec<i64>),
    /// An RGB image, HWC u8.
    Image(HwcImage),
}

/// One frame to record.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Frame {
    /// Values by feature key (every user feature must be present).
    pub values: BTreeMap<String, FrameValue>,
    /// The task string.
    pub task: String,
}

/// A named integer column of the episodes table.
type IntColumn<'a> = (&'a str, &'a dyn Fn(&EpisodeRecord) -> i64);

struct EpisodeRecord {
    index: usize,
    tasks: Vec<String>,
    length: usize,
    from: usize,
    stats: Stats,
}

/// The AV1 writer of one video camera.
#[cfg(feature = "av1-encode")]
type VideoSink = crate::av1_write::Av1VideoWriter;

/// Relative path of the single mp4 of camera `key`.
#[cfg(feature = "av1-encode")]
fn video_rel_path(key: &str) -> String {
    format!("videos/{key}/chunk-000/file-000.mp4")
}

/// The `info` block lerobot writes for a video feature (settings of this writer).
fn video_info(shape: &[usize], fps: u32) -> Value {
    #[cfg(feature = "av1-encode")]
    let s = crate::av1_write::Av1Settings::default();
    #[cfg(feature = "av1-encode")]
    let (g, crf, speed) = (s.g, s.crf, s.speed);
    #[cfg(not(feature = "av1-encode"))]
    let (g, crf, speed) = (2, 30, 10);
    json!({
        "video.height": shape[0],
        "video.width": shape[1],
        "video.codec": "av1",
        "video.pix_fmt": "yuv420p",
        "video.is_depth_map": false,
        "video.fps": fps,
        "video.channels": shape[2],
        "video.g": g,
        "video.crf": crf,
        "video.preset": speed,
        "video.encoder": "rav1e",
        "has_audio": false,
    })
}

/// Records episodes into a new v3.0 dataset (`create`, `add_frame`, `save_episode`, `finalize`).
pub struct DatasetWriter {
    root: PathBuf,
    fps: u32,
    robot_type: String,
    features: BTreeMap<String, Feature>,
    tasks: Vec<String>,
    episodes: Vec<EpisodeRecord>,
    buffer: Vec<Frame>,
    writer: Option<ArrowWriter<File>>,
    schema: Arc<Schema>,
    total_frames: usize,
    /// Open video writers by camera key (created at the camera's first frame).
    #[cfg(feature = "av1-encode")]
    videos: BTreeMap<String, VideoSink>,
}

impl std::fmt::Debug for DatasetWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DatasetWriter")
            .field("root", &self.root)
            .field("episodes", &self.episodes.len())
            .finish()
    }
}

fn perr(path: &Path) -> impl Fn(parquet::errors::ParquetError) -> DataError + '_ {
    move |e| DataError::Parquet { path: path.to_path_buf(), reason: e.to_string() }
}

fn aerr(path: &Path) -> impl Fn(arrow_schema::ArrowError) -> DataError + '_ {
    move |e| DataError::Parquet { path: path.to_path_buf(), reason: e.to_string() }
}

fn props() -> WriterProperties {
    WriterProperties::builder().set_compression(Compression::SNAPPY).build()
}

fn value_type(dtype: &str) -> Result<DataType> {
    match dtype {
        "float32" => Ok(DataType::Float32),
        "int64" => Ok(DataType::Int64),
        other => Err(DataError::InvalidArgument(format!(
            "the writer supports float32, int64 and image, not `{other}`"
        ))),
    }
}

fn hf_feature(f: &Feature) -> Value {
    match f.kind() {
        FeatureKind::Image | FeatureKind::Video => json!({"_type": "Image"}),
        FeatureKind::Value if f.shape == [1] => json!({"dtype": f.dtype, "_type": "Value"}),
        FeatureKind::Value => {
            json!({"feature": {"dtype": f.dtype, "_type": "Value"}, "length": f.shape.iter().product::<usize>(), "_type": "List"})
        }
    }
}

impl DatasetWriter {
    /// Starts a dataset at `root` (which must not exist) with user `features` (image or
    /// float32/int64 vectors); lerobot's default columns are added.
    pub fn create(
        root: impl AsRef<Path>,
        fps: u32,
        robot_type: &str,
        features: BTreeMap<String, Feature>,
    ) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        if root.exists() {
            return Err(DataError::InvalidArgument(format!("{} already exists", root.display())));
        }
        if fps == 0 {
            return Err(DataError::InvalidArgument("fps must be positive".into()));
        }
        let mut all = features;
        for (k, dtype) in [
            ("timestamp", "float32"),
            ("frame_index", "int64"),
            ("episode_index", "int64"),
            ("index", "int64"),
            ("task_index", "int64"),
        ] {
            all.insert(
                k.into(),
                Feature { dtype: dtype.into(), shape: vec![1], names: Value::Null, info: None },
            );
        }
        let mut fields = Vec::new();
        let mut hf = serde_json::Map::new();
        for (k, f) in &all {
            let dt = match f.kind() {
                FeatureKind::Video => {
                    if !cfg!(feature = "av1-encode") {
                        return Err(DataError::InvalidArgument(format!(
                            "`{k}`: video writing needs covla-data's cargo feature `av1-encode` \
                             (on by default); rebuild with it, or use dtype image"
                        )));
                    }
                    if f.shape.len() != 3 || f.shape[2] != 3 {
                        return Err(DataError::InvalidArgument(format!(
                            "`{k}`: video features must be RGB with shape [H, W, 3], not {:?}",
                            f.shape
                        )));
                    }
                    // Video frames live in the mp4, not in the data parquet.
                    continue;
                }
                FeatureKind::Image => DataType::Struct(Fields::from(vec![
                    Field::new("bytes", DataType::Binary, true),
                    Field::new("path", DataType::Utf8, true),
                ])),
                FeatureKind::Value if f.shape == [1] => value_type(&f.dtype)?,
                FeatureKind::Value => DataType::FixedSizeList(
                    Arc::new(Field::new("element", value_type(&f.dtype)?, true)),
                    f.shape.iter().product::<usize>() as i32,
                ),
            };
            fields.push(Field::new(k, dt, true));
            hf.insert(k.clone(), hf_feature(f));
        }
        let meta = std::collections::HashMap::from([(
            "huggingface".to_string(),
            json!({"info": {"features": hf}}).to_string(),
        )]);
        let schema = Arc::new(Schema::new_with_metadata(fields, meta));
        let data = root.join("data/chunk-000/file-000.parquet");
        let dir = data.parent().unwrap_or(&root).to_path_buf();
        std::fs::create_dir_all(&dir).map_err(|e| DataError::io(&dir, e))?;
        let file = File::create(&data).map_err(|e| DataError::io(&data, e))?;
        let writer =
            ArrowWriter::try_new(file, schema.clone(), Some(props())).map_err(perr(&data))?;
        Ok(Self {
            root,
            fps,
            robot_type: robot_type.to_string(),
            features: all,
            tasks: Vec::new(),
            episodes: Vec::new(),
            buffer: Vec::new(),
            writer: Some(writer),
            schema,
            total_frames: 0,
            #[cfg(feature = "av1-encode")]
            videos: BTreeMap::new(),
        })
    }

    /// Buffers one frame of the current episode (values are checked against the features).
    pub fn add_frame(&mut self, frame: Frame) -> Result<()> {
        for (k, f) in &self.features {
            if crate::meta::DEFAULT_FEATURES.contains(&k.as_str()) {
                continue;
            }
            let v = frame
                .values
                .get(k)
                .ok_or_else(|| DataError::InvalidArgument(format!("frame has no `{k}`")))?;
            let n: usize = f.shape.iter().product();
            let ok = match (v, f.kind()) {
                (FrameValue::Image(img), FeatureKind::Image | FeatureKind::Video) => {
                    [img.height, img.width, img.channels] == f.shape[..]
                }
                (FrameValue::F32(x), FeatureKind::Value) => f.dtype == "float32" && x.len() == n,
                (FrameValue::I64(x), FeatureKind::Value) => f.dtype == "int64" && x.len() == n,
                _ => false,
            };
            if !ok {
                return Err(DataError::InvalidArgument(format!(
                    "`{k}` does not match {} {:?}",
                    f.dtype, f.shape
                )));
            }
        }
        self.buffer.push(frame);
        Ok(())
    }

    /// Writes the buffered frames as one episode (one row group) and computes its stats.
    pub fn save_episode(&mut self) -> Result<()> {
        if self.buffer.is_empty() {
            return Err(DataError::InvalidArgument("save_episode with no frames".into()));
        }
        let frames = std::mem::take(&mut self.buffer);
        let ep = self.episodes.len();
        let from = self.total_frames;
        let len = frames.len();
        let mut task_idx = Vec::with_capacity(len);
        let mut ep_tasks = Vec::new();
        for f in &frames {
            let t = match self.tasks.iter().position(|t| *t == f.task) {
                Some(t) => t,
                None => {
                    self.tasks.push(f.task.clone());
                    self.tasks.len() - 1
                }
            };
            if !ep_tasks.contains(&f.task) {
                ep_tasks.push(f.task.clone());
            }
            task_idx.push(t as i64);
        }
        let data_path = self.root.join("data/chunk-000/file-000.parquet");
        let mut columns: Vec<ArrayRef> = Vec::new();
        let mut stats = Stats::new();
        let video_keys: Vec<String> = self
            .features
            .iter()
            .filter(|(_, f)| f.kind() == FeatureKind::Video)
            .map(|(k, _)| k.clone())
            .collect();
        for k in &video_keys {
            self.encode_video(k, &frames)?;
        }
        for (k, f) in &self.features {
            if f.kind() == FeatureKind::Video {
                stats.insert(k.clone(), image_stats(&frames, k));
                continue;
            }
            let n: usize = f.shape.iter().product();
            let default: Option<Vec<f64>> = match k.as_str() {
                // Stats use frame_index / fps in f64 (as lerobot's stats show); the column is float32.
                "timestamp" => Some((0..len).map(|i| i as f64 / f64::from(self.fps)).collect()),
                "frame_index" => Some((0..len).map(|i| i as f64).collect()),
                "episode_index" => Some(vec![ep as f64; len]),
                "index" => Some((from..from + len).map(|i| i as f64).collect()),
                "task_index" => Some(task_idx.iter().map(|&t| t as f64).collect()),
                _ => None,
            };
            let array: ArrayRef = if let Some(vals) = default {
                stats.insert(k.clone(), feature_stats(&vals, 1, len, &[1]));
                if k == "timestamp" {
                    let fps = self.fps as f32;
                    Arc::new(Float32Array::from(
                        (0..len).map(|i| i as f32 / fps).collect::<Vec<_>>(),
                    ))
                } else if f.dtype == "float32" {
                    Arc::new(Float32Array::from(vals.iter().map(|&v| v as f32).collect::<Vec<_>>()))
                } else {
                    Arc::new(Int64Array::from(vals.iter().map(|&v| v as i64).collect::<Vec<_>>()))
                }
            } else if f.kind() == FeatureKind::Image {
                let mut bytes = Vec::with_capacity(len);
                let mut names = Vec::with_capacity(len);
                for (i, fr) in frames.iter().enumerate() {
                    let Some(FrameValue::Image(img)) = fr.values.get(k) else { continue };
                    bytes.push(encode_png(img).map_err(|reason| DataError::Image {
                        key: k.clone(),
                        row: from + i,
                        reason,
                    })?);
                    names.push(format!("frame-{i:06}.png"));
                }
                stats.insert(k.clone(), image_stats(&frames, k));
                let fields = Fields::from(vec![
                    Field::new("bytes", DataType::Binary, true),
                    Field::new("path", DataType::Utf8, true),
                ]);
                let b: ArrayRef = Arc::new(BinaryArray::from_iter_values(bytes.iter()));
                let p: ArrayRef = Arc::new(StringArray::from(names));
                Arc::new(StructArray::try_new(fields, vec![b, p], None).map_err(aerr(&data_path))?)
            } else {
                let mut flat = Vec::with_capacity(len * n);
                let mut as_f64 = Vec::with_capacity(len * n);
                let mut ints = Vec::new();
                for fr in &frames {
                    match fr.values.get(k) {
                        Some(FrameValue::F32(x)) => {
                            flat.extend_from_slice(x);
                            as_f64.extend(x.iter().map(|&v| f64::from(v)));
                        }
                        Some(FrameValue::I64(x)) => {
                            ints.extend_from_slice(x);
                            as_f64.extend(x.iter().map(|&v| v as f64));
                        }
                        _ => {}
                    }
                }
                // float32 features reduce in float32 as lerobot's numpy arrays of them do.
                let reduction = if f.dtype == "float32" { Reduction::F32 } else { Reduction::F64 };
                stats.insert(k.clone(), feature_stats_with(&as_f64, n, len, &[n], 1.0, reduction));
                let values: ArrayRef = if f.dtype == "float32" {
                    Arc::new(Float32Array::from(flat))
                } else {
                    Arc::new(Int64Array::from(ints))
                };
                if f.shape == [1] {
                    values
                } else {
                    let item = Arc::new(Field::new("element", values.data_type().clone(), true));
                    Arc::new(
                        FixedSizeListArray::try_new(item, n as i32, values, None)
                            .map_err(aerr(&data_path))?,
                    )
                }
            };
            columns.push(array);
        }
        let batch = RecordBatch::try_new(self.schema.clone(), columns).map_err(aerr(&data_path))?;
        let writer = self
            .writer
            .as_mut()
            .ok_or_else(|| DataError::InvalidArgument("writer already finalized".into()))?;
        writer.write(&batch).map_err(perr(&data_path))?;
        // One row group per episode, as lerobot writes them.
        writer.flush().map_err(perr(&data_path))?;
        self.episodes.push(EpisodeRecord { index: ep, tasks: ep_tasks, length: len, from, stats });
        self.total_frames += len;
        Ok(())
    }

    /// Appends one episode's frames of video camera `key` to its mp4 (keyframe first).
    #[cfg(feature = "av1-encode")]
    fn encode_video(&mut self, key: &str, frames: &[Frame]) -> Result<()> {
        let f = &self.features[key];
        if !self.videos.contains_key(key) {
            let path = self.root.join(video_rel_path(key));
            let w = crate::av1_write::Av1VideoWriter::create(
                &path,
                f.shape[1],
                f.shape[0],
                self.fps,
                crate::av1_write::Av1Settings::default(),
            )?;
            self.videos.insert(key.to_string(), w);
        }
        let Some(w) = self.videos.get_mut(key) else { return Ok(()) };
        for (i, fr) in frames.iter().enumerate() {
            let Some(FrameValue::Image(img)) = fr.values.get(key) else {
                return Err(DataError::InvalidArgument(format!("frame {i} has no image `{key}`")));
            };
            // Every episode starts on a keyframe, as lerobot's per-episode encoding gives.
            w.push(&img.data, i == 0)?;
        }
        Ok(())
    }

    #[cfg(not(feature = "av1-encode"))]
    fn encode_video(&mut self, key: &str, _frames: &[Frame]) -> Result<()> {
        Err(DataError::InvalidArgument(format!(
            "`{key}`: video writing needs covla-data's cargo feature `av1-encode`"
        )))
    }

    /// Closes the data file and writes `meta/` (info, tasks, episodes, stats). Returns the root.
    pub fn finalize(mut self) -> Result<PathBuf> {
        if !self.buffer.is_empty() {
            self.save_episode()?;
        }
        #[cfg(feature = "av1-encode")]
        for (_, w) in std::mem::take(&mut self.videos) {
            w.finish()?;
        }
        let data_path = self.root.join("data/chunk-000/file-000.parquet");
        if let Some(w) = self.writer.take() {
            w.close().map_err(perr(&data_path))?;
        }
        let meta = self.root.join("meta");
        std::fs::create_dir_all(meta.join("episodes/chunk-000"))
            .map_err(|e| DataError::io(&meta, e))?;
        self.write_tasks(&meta.join("tasks.parquet"))?;
        self.write_episodes(&meta.join("episodes/chunk-000/file-000.parquet"))?;
        let all: Vec<Stats> = self.episodes.iter().map(|e| e.stats.clone()).collect();
        let stats = aggregate(&all);
        let stats_json: serde_json::Map<String, Value> = stats
            .iter()
            .map(|(k, m)| {
                let inner: serde_json::Map<String, Value> =
                    m.iter().map(|(s, v)| (s.clone(), stat_to_json(v))).collect();
                (k.clone(), Value::Object(inner))
            })
            .collect();
        write_json(&meta.join("stats.json"), &Value::Object(stats_json))?;
        let features: serde_json::Map<String, Value> = self
            .features
            .iter()
            .map(|(k, f)| {
                let mut o = json!({"dtype": f.dtype, "shape": f.shape, "names": f.names});
                let info = match f.kind() {
                    FeatureKind::Video => Some(video_info(&f.shape, self.fps)),
                    _ => f.info.clone(),
                };
                if let (Some(info), Some(obj)) = (info, o.as_object_mut()) {
                    obj.insert("info".into(), info);
                }
                (k.clone(), o)
            })
            .collect();
        let has_video = self.features.values().any(|f| f.kind() == FeatureKind::Video);
        let video_path = if has_video {
            json!("videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4")
        } else {
            Value::Null
        };
        let info = json!({
            "codebase_version": "v3.0",
            "robot_type": self.robot_type,
            "total_episodes": self.episodes.len(),
            "total_frames": self.total_frames,
            "total_tasks": self.tasks.len(),
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": self.fps,
            "splits": {"train": format!("0:{}", self.episodes.len())},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": video_path,
            "features": features,
        });
        write_json(&meta.join("info.json"), &info)?;
        Ok(self.root.clone())
    }

    fn write_tasks(&self, path: &Path) -> Result<()> {
        // LeRobot reads this file with pandas and looks tasks up by the index, so the `task`
        // column must be declared as the pandas index, as `DataFrame.to_parquet` does.
        let pandas = json!({
            "index_columns": ["task"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                 "numpy_type": "int64", "metadata": null},
                {"name": "task", "field_name": "task", "pandas_type": "unicode",
                 "numpy_type": "object", "metadata": null}
            ],
            "attributes": {},
            "creator": {"library": "covla", "version": env!("CARGO_PKG_VERSION")},
        });
        let schema = Arc::new(Schema::new_with_metadata(
            vec![
                Field::new("task_index", DataType::Int64, true),
                Field::new("task", DataType::Utf8, true),
            ],
            std::collections::HashMap::from([("pandas".to_string(), pandas.to_string())]),
        ));
        let cols: Vec<ArrayRef> = vec![
            Arc::new(Int64Array::from((0..self.tasks.len() as i64).collect::<Vec<_>>())),
            Arc::new(StringArray::from(self.tasks.clone())),
        ];
        write_batch(path, schema, cols)
    }

    fn write_episodes(&self, path: &Path) -> Result<()> {
        let int = |f: &dyn Fn(&EpisodeRecord) -> i64| -> ArrayRef {
            Arc::new(Int64Array::from(self.episodes.iter().map(f).collect::<Vec<_>>()))
        };
        let mut fields = vec![Field::new("episode_index", DataType::Int64, true)];
        let mut cols = vec![int(&|e| e.index as i64)];
        let mut tasks = ListBuilder::new(StringBuilder::new());
        for e in &self.episodes {
            for t in &e.tasks {
                tasks.values().append_value(t);
            }
            tasks.append(true);
        }
        let tasks = tasks.finish();
        fields.push(Field::new("tasks", tasks.data_type().clone(), true));
        cols.push(Arc::new(tasks));
        let plain: [IntColumn<'_>; 7] = [
            ("length", &|e| e.length as i64),
            ("data/chunk_index", &|_| 0),
            ("data/file_index", &|_| 0),
            ("dataset_from_index", &|e| e.from as i64),
            ("dataset_to_index", &|e| (e.from + e.length) as i64),
            ("meta/episodes/chunk_index", &|_| 0),
            ("meta/episodes/file_index", &|_| 0),
        ];
        for (name, f) in &plain {
            fields.push(Field::new(*name, DataType::Int64, true));
            cols.push(int(*f));
        }
        // All episodes of a camera share one mp4; an episode's frames start at its first row.
        let fps = f64::from(self.fps);
        for (key, _) in self.features.iter().filter(|(_, f)| f.kind() == FeatureKind::Video) {
            for col in ["chunk_index", "file_index"] {
                fields.push(Field::new(format!("videos/{key}/{col}"), DataType::Int64, true));
                cols.push(int(&|_| 0));
            }
            let ts = |f: &dyn Fn(&EpisodeRecord) -> usize| -> ArrayRef {
                Arc::new(arrow_array::Float64Array::from(
                    self.episodes.iter().map(|e| f(e) as f64 / fps).collect::<Vec<_>>(),
                ))
            };
            fields.push(Field::new(
                format!("videos/{key}/from_timestamp"),
                DataType::Float64,
                true,
            ));
            cols.push(ts(&|e| e.from));
            fields.push(Field::new(format!("videos/{key}/to_timestamp"), DataType::Float64, true));
            cols.push(ts(&|e| e.from + e.length));
        }
        if let Some(first) = self.episodes.first() {
            for (feat, m) in &first.stats {
                for (stat, v) in m {
                    let rows: Vec<&[f64]> = self
                        .episodes
                        .iter()
                        .map(|e| {
                            e.stats
                                .get(feat)
                                .and_then(|s| s.get(stat))
                                .map_or(&[][..], |s| s.values.as_slice())
                        })
                        .collect();
                    let arr = if stat == "count" {
                        let mut b = ListBuilder::new(Int64Builder::new());
                        for r in &rows {
                            for &x in *r {
                                b.values().append_value(x as i64);
                            }
                            b.append(true);
                        }
                        Arc::new(b.finish()) as ArrayRef
                    } else {
                        nested_f64(&v.shape, &rows)
                    };
                    fields.push(Field::new(
                        format!("stats/{feat}/{stat}"),
                        arr.data_type().clone(),
                        true,
                    ));
                    cols.push(arr);
                }
            }
        }
        write_batch(path, Arc::new(Schema::new(fields)), cols)
    }
}

/// Per-row nested lists of doubles with the given shape (e.g. (3, 1, 1) for images).
fn nested_f64(shape: &[usize], rows: &[&[f64]]) -> ArrayRef {
    let mut b = Float64Builder::new();
    for r in rows {
        b.append_slice(r);
    }
    let mut arr: ArrayRef = Arc::new(b.finish());
    let sizes: Vec<usize> = if shape.is_empty() { vec![1] } else { shape.to_vec() };
    // Wrap from the innermost axis out: each level groups `dim` children per entry.
    let mut entries = rows.len() * sizes.iter().product::<usize>();
    for &dim in sizes.iter().rev() {
        let dim = dim.max(1);
        entries /= dim;
        let offsets =
            arrow_buffer::OffsetBuffer::<i32>::from_lengths(std::iter::repeat_n(dim, entries));
        let field = Arc::new(Field::new_list_field(arr.data_type().clone(), true));
        match ListArray::try_new(field, offsets, arr.clone(), None) {
            Ok(l) => arr = Arc::new(l),
            Err(_) => return arr,
        }
    }
    arr
}

fn image_stats(frames: &[Frame], key: &str) -> BTreeMap<String, crate::meta::StatValue> {
    let idx = image_sample_indices(frames.len());
    let mut data = Vec::new();
    for &i in &idx {
        let Some(FrameValue::Image(img)) = frames[i].values.get(key) else { continue };
        let s = image_stride(img.height, img.width);
        for y in (0..img.height).step_by(s) {
            for x in (0..img.width).step_by(s) {
                let p = (y * img.width + x) * img.channels;
                data.extend(img.data[p..p + img.channels].iter().map(|&v| f64::from(v)));
            }
        }
    }
    let c = frames.iter().find_map(|f| match f.values.get(key) {
        Some(FrameValue::Image(img)) => Some(img.channels),
        _ => None,
    });
    let c = c.unwrap_or(3);
    // On the 0..=255 scale, then divided by 255, as lerobot does (this only shows in the
    // histogram margin of the quantiles).
    feature_stats_with(&data, c, idx.len(), &[c, 1, 1], 1.0 / 255.0, Reduction::F32)
}

fn write_batch(path: &Path, schema: Arc<Schema>, cols: Vec<ArrayRef>) -> Result<()> {
    let batch = RecordBatch::try_new(schema.clone(), cols).map_err(aerr(path))?;
    let file = File::create(path).map_err(|e| DataError::io(path, e))?;
    let mut w = ArrowWriter::try_new(file, schema, Some(props())).map_err(perr(path))?;
    w.write(&batch).map_err(perr(path))?;
    w.close().map_err(perr(path))?;
    Ok(())
}

fn write_json(path: &Path, v: &Value) -> Result<()> {
    let text = serde_json::to_string_pretty(v)
        .map_err(|e| DataError::Json { path: path.to_path_buf(), reason: e.to_string() })?;
    std::fs::write(path, text).map_err(|e| DataError::io(path, e))
}
