//! X-VLA as LeRobot 0.6.1 implements it (module paths mirror its state-dict keys): Florence-2's
//! DaViT tower, projector and BART encoder (`florence`, `davit`, `bart`), the soft-prompted
//! transformer, the action spaces, and the policy.

pub mod action_hub;
pub mod bart;
pub mod config;
pub mod davit;
pub mod florence;
pub mod policy;
pub mod presets;
pub mod soft_transformer;

pub use action_hub::ActionSpace;
pub use config::{FlorenceConfig, XVlaConfig};
pub use policy::{XVlaLoss, XVlaPolicy, XVlaTrainMode};
