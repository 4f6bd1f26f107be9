//! Federated strategies for covla, independent of any tensor engine, transport or file format.
//!
//! Every strategy is split into a **server half** ([`ServerStrategy`]) and a **client half**
//! ([`ClientStrategy`]) with explicit state on each side, exchanging [`Broadcast`] and [`Upload`]
//! messages of [`ParamSet`]s. Local training goes through one interface, [`LocalTrainer`]:
//! "K steps of an optimiser on f_i, scaled, plus the strategy's proximal term". The convex
//! quadratics of [`convex`] and the VLA policies implement it alike, so the algorithms proven
//! exact here are the ones that train policies.
//!
//! | strategy | module |
//! |---|---|
//! | Co-VLA consensus ADMM (full, LoRA, SoRA; partial participation) | [`admm`] |
//! | FedAvg, FedProx, FedAvgM, FedAdam, FedYogi, FedAdagrad, DiLoCo, centralized | [`fedopt`] |
//! | FLoRA, FlexLoRA, SoRA pruning, LoRA layout | [`lora`] |
//! | robust aggregation, client-level differential privacy (rules in front of any server) | [`robust`], [`privacy`] |

pub mod admm;
pub mod bench;
pub mod config;
pub mod convex;
mod error;
pub mod fedopt;
pub mod linalg;
pub mod lora;
mod message;
pub mod optim;
pub mod privacy;
pub mod reclaim;
pub mod robust;
pub mod sim;
mod state;
mod strategy;
mod trainer;

pub use config::StrategyConfig;
pub use covla_params::{DType, Data, ParamSet, ParamSpec, Role};
pub use error::{FedError, TrainError};
pub use message::{AggregateReport, Broadcast, ClientInfo, Upload};
pub use state::StrategyState;
pub use strategy::{
    ClientStrategy, RuledServer, SecureSum, ServerStrategy, SummedServer, UploadRule,
    align_to_global, check_upload_headers, check_uploads, first_nonfinite_upload, known_client,
};
pub use trainer::{LocalJob, LocalReport, LocalTrainer, Prox};
