//! covla's federated runtime: experiments described in TOML, the data behind each client, the
//! round coordinator that drives the strategy halves over a transport (in memory here, gRPC in
//! a deployment), clients time-sharing devices, checkpoints, metrics and reports.

pub mod checkpoint;
pub mod config;
pub mod coordinator;
pub mod cross_task;
pub mod data;
pub mod deploy;
pub mod error;
pub mod experiment;
pub mod model;
pub mod node;
pub mod openloop;
pub mod protocol;
pub mod report;
pub mod secure;
pub mod seeds;
pub mod source;

pub use config::ExperimentConfig;
pub use error::{Result, RuntimeError};
pub use experiment::{ExperimentSummary, Progress, RunOptions, RunSummary, run_experiment};
