//! Strategy selection as it appears in experiment files (`[strategy] name = "co_vla" ...`).

use serde::{Deserialize, Serialize};

use crate::admm::{CoVlaClient, CoVlaConfig, CoVlaServer};
use crate::fedopt::{FedOptClient, FedOptServer, FedOptSpec, ServerOpt, Weighting};
use crate::lora::{FlexLoraClient, FlexLoraServer, FloraClient, FloraServer, LoraStrategyConfig};
use crate::{ClientInfo, ClientStrategy, FedError, ParamSet, ServerStrategy};

/// Every strategy covla runs, with its settings; defaults follow the references.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "name", deny_unknown_fields)]
pub enum StrategyConfig {
    /// Co-VLA consensus ADMM.
    #[serde(rename = "co_vla")]
    CoVla(CoVlaConfig),
    /// FedAvg (sample-weighted mean).
    #[serde(rename = "fedavg")]
    FedAvg {
        /// Keep the client optimiser's moments across rounds.
        #[serde(default)]
        persist_optimizer: bool,
    },
    /// FedProx.
    #[serde(rename = "fedprox")]
    FedProx {
        /// Proximal weight μ.
        #[serde(default = "mu")]
        mu: f64,
        /// Keep the client optimiser's moments across rounds.
        #[serde(default)]
        persist_optimizer: bool,
    },
    /// FedAvgM (server heavy-ball momentum).
    #[serde(rename = "fedavgm")]
    FedAvgM {
        /// Server learning rate.
        #[serde(default = "one")]
        server_lr: f64,
        /// Server momentum.
        #[serde(default = "nine_tenths")]
        momentum: f64,
    },
    /// FedAdam (Flower defaults: η 0.1, β 0.9/0.99, τ 1e-3).
    #[serde(rename = "fedadam")]
    FedAdam {
        /// η.
        #[serde(default = "adam_lr")]
        server_lr: f64,
        /// β1.
        #[serde(default = "nine_tenths")]
        beta1: f64,
        /// β2.
        #[serde(default = "beta2")]
        beta2: f64,
        /// τ.
        #[serde(default = "tau")]
        tau: f64,
    },
    /// FedYogi (Flower defaults: η 1e-2).
    #[serde(rename = "fedyogi")]
    FedYogi {
        /// η.
        #[serde(default = "yogi_lr")]
        server_lr: f64,
        /// β1.
        #[serde(default = "nine_tenths")]
        beta1: f64,
        /// β2.
        #[serde(default = "beta2")]
        beta2: f64,
        /// τ.
        #[serde(default = "tau")]
        tau: f64,
    },
    /// FedAdagrad.
    #[serde(rename = "fedadagrad")]
    FedAdagrad {
        /// η.
        #[serde(default = "adam_lr")]
        server_lr: f64,
        /// β1.
        #[serde(default)]
        beta1: f64,
        /// τ.
        #[serde(default = "tau")]
        tau: f64,
    },
    /// DiLoCo (outer Nesterov 0.7 / 0.9; inner optimiser state persists).
    #[serde(rename = "diloco")]
    DiLoCo {
        /// Outer learning rate γ.
        #[serde(default = "outer_lr")]
        outer_lr: f64,
        /// Outer momentum μ.
        #[serde(default = "nine_tenths")]
        outer_momentum: f64,
    },
    /// FLoRA (stacking, merge into the base, fresh adapter per round).
    #[serde(rename = "flora")]
    Flora(LoraStrategyConfig),
    /// FlexLoRA (SVD of the summed products, per-client ranks).
    #[serde(rename = "flexlora")]
    FlexLora(LoraStrategyConfig),
    /// One client on pooled data, no federation.
    #[serde(rename = "centralized")]
    Centralized,
}

fn mu() -> f64 {
    0.01
}
fn one() -> f64 {
    1.0
}
fn nine_tenths() -> f64 {
    0.9
}
fn adam_lr() -> f64 {
    0.1
}
fn yogi_lr() -> f64 {
    0.01
}
fn beta2() -> f64 {
    0.99
}
fn tau() -> f64 {
    1e-3
}
fn outer_lr() -> f64 {
    0.7
}

impl StrategyConfig {
    /// The short name used in files and reports.
    pub fn name(&self) -> &'static str {
        match self {
            Self::CoVla(_) => "co_vla",
            Self::FedAvg { .. } => "fedavg",
            Self::FedProx { .. } => "fedprox",
            Self::FedAvgM { .. } => "fedavgm",
            Self::FedAdam { .. } => "fedadam",
            Self::FedYogi { .. } => "fedyogi",
            Self::FedAdagrad { .. } => "fedadagrad",
            Self::DiLoCo { .. } => "diloco",
            Self::Flora(_) => "flora",
            Self::FlexLora(_) => "flexlora",
            Self::Centralized => "centralized",
        }
    }

    /// The FedAvg-family description, for the strategies that are one.
    pub fn fedopt_spec(&self) -> Option<FedOptSpec> {
        let base = |name, server, weighting| FedOptSpec {
            name,
            weighting,
            server,
            prox_mu: 0.0,
            persist_optimizer: false,
            single_client: false,
        };
        Some(match *self {
            Self::FedAvg { persist_optimizer } => FedOptSpec {
                persist_optimizer,
                ..base("fedavg", ServerOpt::Average, Weighting::Samples)
            },
            Self::FedProx { mu, persist_optimizer } => FedOptSpec {
                prox_mu: mu,
                persist_optimizer,
                ..base("fedprox", ServerOpt::Average, Weighting::Samples)
            },
            Self::FedAvgM { server_lr, momentum } => {
                base("fedavgm", ServerOpt::Momentum { lr: server_lr, momentum }, Weighting::Samples)
            }
            Self::FedAdam { server_lr, beta1, beta2, tau } => base(
                "fedadam",
                ServerOpt::Adam { lr: server_lr, beta1, beta2, tau },
                Weighting::Samples,
            ),
            Self::FedYogi { server_lr, beta1, beta2, tau } => base(
                "fedyogi",
                ServerOpt::Yogi { lr: server_lr, beta1, beta2, tau },
                Weighting::Samples,
            ),
            Self::FedAdagrad { server_lr, beta1, tau } => base(
                "fedadagrad",
                ServerOpt::Adagrad { lr: server_lr, beta1, tau },
                Weighting::Samples,
            ),
            Self::DiLoCo { outer_lr, outer_momentum } => FedOptSpec {
                persist_optimizer: true,
                ..base(
                    "diloco",
                    ServerOpt::Nesterov { lr: outer_lr, momentum: outer_momentum },
                    Weighting::Uniform,
                )
            },
            Self::Centralized => FedOptSpec {
                persist_optimizer: true,
                single_client: true,
                ..base("centralized", ServerOpt::Average, Weighting::Uniform)
            },
            Self::CoVla(_) | Self::Flora(_) | Self::FlexLora(_) => return None,
        })
    }

    /// The server half, starting from `init` for these clients.
    pub fn server(
        &self,
        init: &ParamSet,
        clients: &[ClientInfo],
    ) -> Result<Box<dyn ServerStrategy>, FedError> {
        if let Some(spec) = self.fedopt_spec() {
            return Ok(Box::new(FedOptServer::new(spec, init.clone(), clients.to_vec())?));
        }
        Ok(match self {
            Self::CoVla(c) => Box::new(CoVlaServer::new(*c, init.clone(), clients.to_vec())?),
            Self::Flora(c) => Box::new(FloraServer::new(c.clone(), init, clients.to_vec())?),
            Self::FlexLora(c) => Box::new(FlexLoraServer::new(c.clone(), init, clients.to_vec())?),
            _ => return Err(FedError::Config(format!("no server for {}", self.name()))),
        })
    }

    /// What a secure sum adds up for this strategy, as a client derives it from its own
    /// configuration (its server's [`ServerStrategy::secure_sum`] says the same).
    pub fn secure_sum(&self) -> crate::SecureSum {
        match self {
            Self::FlexLora(c) => crate::SecureSum::LoraProducts { alpha: c.lora_alpha },
            _ => crate::SecureSum::Difference,
        }
    }

    /// The client half for client `id`.
    pub fn client(&self, id: usize) -> Result<Box<dyn ClientStrategy>, FedError> {
        if let Some(spec) = self.fedopt_spec() {
            return Ok(Box::new(FedOptClient::new(spec)));
        }
        Ok(match self {
            Self::CoVla(c) => Box::new(CoVlaClient::new(*c)?),
            Self::Flora(c) => Box::new(FloraClient::new(c.clone(), id)),
            Self::FlexLora(_) => Box::new(FlexLoraClient),
            _ => return Err(FedError::Config(format!("no client for {}", self.name()))),
        })
    }
}
