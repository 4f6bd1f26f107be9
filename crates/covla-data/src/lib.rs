//! LeRobot datasets in Rust: v3.0 and v2.1 reading (parquet, PNG, AV1 video), LeRobot's
//! `dataset[i]` with delta timestamps and `action_is_pad`, normalisation, image transforms,
//! federated client splits, a prefetching batch sampler, and v3.0 writing.

#[cfg(feature = "av1-encode")]
pub mod av1_write;
pub mod chunks;
pub mod dataset;
pub mod error;
pub mod ffmpeg;
pub mod meta;
pub mod mp4_write;
pub mod png_io;
pub mod table;
pub mod tensor;
pub mod v21;
pub mod video;
pub mod yuv;

pub use chunks::{DeltaTimestamps, PolicyDeltas};
pub use dataset::{DatasetOptions, Item, LeRobotDataset};
pub use error::{DataError, Result};
pub use meta::{DatasetMeta, DatasetVersion, Feature, FeatureKind, Info};
pub use tensor::{DType, Tensor, TensorData};
pub mod bench;
pub mod commands;
pub mod hub;
pub mod lerobot_baseline;
pub mod normalize;
pub mod sampler;
pub mod split;
pub mod stats;
pub mod transform;
pub mod write;
