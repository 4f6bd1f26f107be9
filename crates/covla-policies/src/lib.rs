//! VLA policies on libtorch (tch): SmolVLA and X-VLA faithful to LeRobot 0.6.1, its checkpoints in and
//! out, and the pieces local federated training needs.
//!
//! The engine sits behind [`nn`]; models are written against it, with variable names equal to
//! LeRobot's state-dict keys. CPU and CUDA run the same code, selected by [`nn::Device`].

mod error;
pub mod features;
pub mod forward;
pub mod hub;
pub mod info;
pub mod lora;
pub mod nn;
pub mod pretrained;
pub mod processor;
pub mod queue;
pub mod runner;
pub mod smolvla;
pub mod st_torch;
pub mod tabletop;
pub mod tokenizer;
pub mod train;
mod util;
pub mod vla;
pub mod xvla;

pub use error::{PolicyError, Result};
pub use util::{write_atomic, write_dir_atomic};
