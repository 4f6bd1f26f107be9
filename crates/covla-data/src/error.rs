//! Errors of the dataset crate: each names what is wrong and where.

use std::path::PathBuf;

/// Result alias for this crate.
pub type Result<T, E = DataError> = std::result::Result<T, E>;

/// Everything that can go wrong while reading, splitting, sampling or writing a dataset.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file could not be opened, read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A required file of the dataset layout is absent.
    #[error("missing file {path} ({what})")]
    MissingFile {
        /// The expected path.
        path: PathBuf,
        /// What the file should hold.
        what: String,
    },
    /// The folder is not a LeRobot dataset of a supported version.
    #[error("{path}: {reason}")]
    UnsupportedLayout {
        /// The dataset root.
        path: PathBuf,
        /// Why it was refused.
        reason: String,
    },
    /// A JSON file is malformed or misses a field.
    #[error("{path}: bad JSON: {reason}")]
    Json {
        /// The file.
        path: PathBuf,
        /// Parser message or the missing field.
        reason: String,
    },
    /// A parquet file could not be decoded.
    #[error("{path}: parquet: {reason}")]
    Parquet {
        /// The file.
        path: PathBuf,
        /// Decoder message.
        reason: String,
    },
    /// A column is missing or has an unexpected type or width.
    #[error("{path}: column `{column}`: {reason}")]
    Schema {
        /// The file.
        path: PathBuf,
        /// The column.
        column: String,
        /// What is wrong with it.
        reason: String,
    },
    /// An MP4 file could not be demuxed or its AV1 stream decoded.
    #[error("{path}: video: {reason}")]
    Video {
        /// The file.
        path: PathBuf,
        /// What failed.
        reason: String,
    },
    /// The video uses a codec this build cannot decode.
    #[error("{path}: codec `{codec}` is not supported by this build: {hint}")]
    UnsupportedCodec {
        /// The file.
        path: PathBuf,
        /// The codec string of the track.
        codec: String,
        /// How to get support (e.g. the cargo feature to enable).
        hint: String,
    },
    /// An external program (e.g. `ffmpeg`) needed for this file is not installed.
    #[error("{path}: {purpose} needs the `{program}` program, which was not found on PATH; {hint}")]
    MissingProgram {
        /// The file being read or written.
        path: PathBuf,
        /// The program searched for.
        program: String,
        /// What it was needed for.
        purpose: String,
        /// How to get it.
        hint: String,
    },
    /// No video frame lies within the tolerance of a query timestamp.
    #[error(
        "{path}: no frame within {tolerance_s} s of timestamp {query_s} s (closest frame at {closest_s} s; the video has {num_frames} frames)"
    )]
    FrameTimestamp {
        /// The file.
        path: PathBuf,
        /// The query, in seconds inside the file.
        query_s: f64,
        /// The nearest frame's time.
        closest_s: f64,
        /// The allowed distance.
        tolerance_s: f64,
        /// Frames in the file.
        num_frames: usize,
    },
    /// An embedded image could not be decoded or encoded.
    #[error("image `{key}` at row {row}: {reason}")]
    Image {
        /// The feature key.
        key: String,
        /// The global frame index.
        row: usize,
        /// What failed.
        reason: String,
    },
    /// A frame index is outside the dataset.
    #[error("frame index {index} is out of range: the dataset has {len} frames")]
    IndexOutOfRange {
        /// The requested index.
        index: usize,
        /// Number of frames.
        len: usize,
    },
    /// The dataset's metadata disagree with each other or with the data.
    #[error("inconsistent dataset: {0}")]
    Inconsistent(String),
    /// A caller-supplied argument is invalid (delta timestamps, split sizes, shapes ...).
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
}

impl DataError {
    /// An [`DataError::Io`] for `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io { path: path.into(), source }
    }

    /// A [`DataError::Schema`] for `column` in `path`.
    pub fn schema(path: impl Into<PathBuf>, column: &str, reason: impl Into<String>) -> Self {
        Self::Schema { path: path.into(), column: column.to_string(), reason: reason.into() }
    }

    /// A [`DataError::Video`] for `path`.
    pub fn video(path: impl Into<PathBuf>, reason: impl Into<String>) -> Self {
        Self::Video { path: path.into(), reason: reason.into() }
    }
}
