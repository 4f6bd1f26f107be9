//! SmolVLA as LeRobot 0.6.1 implements it (module paths mirror its state-dict keys).

pub mod config;
pub mod llama;
pub mod model;
pub mod ops;
pub mod policy;
pub mod presets;
pub mod vision;
pub mod vlm_with_expert;

pub use config::{Feature, SmolVlaConfig, VlmConfig};
pub use model::{Observation, TrainOutputs, VlaFlowMatching};
pub use policy::{Batch, LossOutput, SmolVlaPolicy, TrainMode};
