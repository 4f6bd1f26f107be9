//! The FedAvg family: one aggregation rule (a weighted mean of client models) followed by a
//! server optimiser, and a client that trains from the global model.
//!
//! | strategy | weights | server step | client |
//! |---|---|---|---|
//! | FedAvg | n_i/Σn over participants | z = x̄ | fresh optimiser |
//! | FedProx | as FedAvg | z = x̄ | + μ/2‖x − z‖² |
//! | FedAvgM | as FedAvg | v = μv + (z − x̄); z −= η v | |
//! | FedAdam/FedYogi/FedAdagrad | as FedAvg | Δ = x̄ − z, adaptive (Flower's rules) | |
//! | DiLoCo | uniform | Δ = z − x̄; b = μb + Δ; z −= γ(Δ + μb) (Nesterov) | optimiser persists |
//! | centralized | one client | z = x | optimiser persists |

use std::collections::BTreeMap;

use covla_params::ops::{Block, Float, Kernel, accumulate, fused, sum_sq_diff};
use covla_params::{DType, ParamSet, ParamSpec};
use serde::{Deserialize, Serialize};

use crate::admm::client_metrics;
use crate::{
    AggregateReport, Broadcast, ClientInfo, ClientStrategy, FedError, LocalJob, LocalTrainer, Prox,
    ServerStrategy, StrategyState, Upload, check_uploads, known_client,
};

/// How client models are weighted in the mean.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Weighting {
    /// By sample count, normalised over the clients that replied.
    Samples,
    /// Equal weights over the clients that replied.
    Uniform,
}

/// The server's step after averaging.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "name", rename_all = "snake_case")]
pub enum ServerOpt {
    /// z = x̄.
    Average,
    /// FedAvgM heavy ball: v = μv + (z − x̄); z = z − η v.
    Momentum {
        /// Server learning rate η.
        lr: f64,
        /// Momentum μ.
        momentum: f64,
    },
    /// DiLoCo's outer Nesterov: Δ = z − x̄; b = μb + Δ; z = z − γ(Δ + μb).
    Nesterov {
        /// Outer learning rate γ.
        lr: f64,
        /// Outer momentum μ.
        momentum: f64,
    },
    /// FedAdam (Flower: bias-corrected step).
    Adam {
        /// η.
        lr: f64,
        /// β1.
        beta1: f64,
        /// β2.
        beta2: f64,
        /// τ.
        tau: f64,
    },
    /// FedYogi.
    Yogi {
        /// η.
        lr: f64,
        /// β1.
        beta1: f64,
        /// β2.
        beta2: f64,
        /// τ.
        tau: f64,
    },
    /// FedAdagrad.
    Adagrad {
        /// η.
        lr: f64,
        /// β1 (Flower keeps a first moment here too).
        beta1: f64,
        /// τ.
        tau: f64,
    },
}

/// A FedAvg-family strategy, fully specified.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FedOptSpec {
    /// Name reported in logs.
    pub name: &'static str,
    /// Mean weights.
    pub weighting: Weighting,
    /// Server step.
    pub server: ServerOpt,
    /// FedProx μ (0: none).
    pub prox_mu: f64,
    /// Keep the client optimiser's moments across rounds (DiLoCo, centralized).
    pub persist_optimizer: bool,
    /// Refuse more than one client (centralized training).
    pub single_client: bool,
}

impl FedOptSpec {
    fn validate(&self, clients: usize) -> Result<(), FedError> {
        let bad = |m: String| Err(FedError::Config(format!("{}: {m}", self.name)));
        if clients == 0 {
            return bad("needs at least one client".into());
        }
        if self.single_client && clients != 1 {
            return bad(format!("trains one client on pooled data, got {clients} clients"));
        }
        if !(self.prox_mu >= 0.0 && self.prox_mu.is_finite()) {
            return bad(format!("mu must be >= 0, got {}", self.prox_mu));
        }
        let positive = |x: f64| x > 0.0 && x.is_finite();
        let unit = |x: f64| (0.0..1.0).contains(&x);
        let ok = match self.server {
            ServerOpt::Average => true,
            ServerOpt::Momentum { lr, momentum } | ServerOpt::Nesterov { lr, momentum } => {
                positive(lr) && unit(momentum)
            }
            ServerOpt::Adam { lr, beta1, beta2, tau }
            | ServerOpt::Yogi { lr, beta1, beta2, tau } => {
                positive(lr) && unit(beta1) && unit(beta2) && positive(tau)
            }
            ServerOpt::Adagrad { lr, beta1, tau } => positive(lr) && unit(beta1) && positive(tau),
        };
        if !ok {
            return bad(format!("server optimiser settings out of range: {:?}", self.server));
        }
        Ok(())
    }
}

/// Server half of the FedAvg family.
#[derive(Debug)]
pub struct FedOptServer {
    spec: FedOptSpec,
    clients: Vec<ClientInfo>,
    z: ParamSet,
    m: Option<ParamSet>,
    v: Option<ParamSet>,
    round: u64,
}

impl FedOptServer {
    /// Starts from `init`.
    pub fn new(
        spec: FedOptSpec,
        init: ParamSet,
        clients: Vec<ClientInfo>,
    ) -> Result<Self, FedError> {
        spec.validate(clients.len())?;
        let sdt =
            if init.iter().any(|(_, t)| t.dtype() == DType::F64) { DType::F64 } else { DType::F32 };
        let (m, v) = match spec.server {
            ServerOpt::Average => (None, None),
            ServerOpt::Momentum { .. } | ServerOpt::Nesterov { .. } => {
                (Some(init.zeros_like(Some(sdt))), None)
            }
            _ => (Some(init.zeros_like(Some(sdt))), Some(init.zeros_like(Some(sdt)))),
        };
        Ok(Self { spec, clients, z: init, m, v, round: 0 })
    }
}

impl ServerStrategy for FedOptServer {
    fn name(&self) -> &'static str {
        self.spec.name
    }

    fn client_info(&self, client: usize) -> Option<&ClientInfo> {
        self.clients.get(client)
    }

    fn num_clients(&self) -> usize {
        self.clients.len()
    }

    fn round(&self) -> u64 {
        self.round
    }

    fn broadcast(&self, client: usize) -> Result<Broadcast, FedError> {
        known_client(client, self.clients.len())?;
        Ok(Broadcast { round: self.round, params: self.z.clone(), loss_scale: 1.0 })
    }

    fn broadcast_is_shared(&self) -> bool {
        true
    }

    fn weights_by_samples(&self) -> bool {
        matches!(self.spec.weighting, Weighting::Samples)
    }

    fn upload_spec(&self, _client: usize) -> Result<ParamSpec, FedError> {
        Ok(self.z.spec())
    }

    fn aggregate(&mut self, uploads: Vec<(usize, Upload)>) -> Result<AggregateReport, FedError> {
        check_uploads(self, &uploads)?;
        let spec = self.z.spec();
        let mut report = AggregateReport { round: self.round, ..Default::default() };
        report.metrics = client_metrics(&uploads);
        let weights: Vec<f64> = match self.spec.weighting {
            Weighting::Uniform => vec![1.0 / uploads.len() as f64; uploads.len()],
            Weighting::Samples => {
                // u128: declared counts are u64 and their sum must not wrap.
                let total: u128 = uploads.iter().map(|(_, u)| u128::from(u.num_samples)).sum();
                if total == 0 {
                    return Err(FedError::Protocol(format!(
                        "{}: sample-weighted mean but every upload reports 0 samples",
                        self.spec.name
                    )));
                }
                uploads.iter().map(|(_, u)| u.num_samples as f64 / total as f64).collect()
            }
        };
        let mut models = Vec::with_capacity(uploads.len());
        for (i, up) in uploads {
            report.participants.push(i);
            models.push(up.params.into_order(&spec, "")?);
        }
        let reads: Vec<&ParamSet> = models.iter().collect();
        let t = self.round as i32;
        let server = self.spec.server;
        let mut updates: Vec<&mut ParamSet> = vec![&mut self.z];
        if let Some(m) = self.m.as_mut() {
            updates.push(m);
        }
        if let Some(v) = self.v.as_mut() {
            updates.push(v);
        }
        // One pass: the weighted mean x̄ and the server step, element by element.
        let change_sq = fused(
            "fedopt.aggregate",
            &reads,
            &mut updates,
            &mut [],
            &Aggregate { weights: &weights, server, t },
        )?;
        self.round += 1;
        report.metrics.insert("global_change".into(), change_sq.sqrt());
        Ok(report)
    }

    fn global(&self) -> ParamSet {
        self.z.clone()
    }

    fn state(&self) -> Result<StrategyState, FedError> {
        let mut st = StrategyState::default();
        st.sets.insert("z".into(), self.z.clone());
        if let Some(m) = &self.m {
            st.sets.insert("m".into(), m.clone());
        }
        if let Some(v) = &self.v {
            st.sets.insert("v".into(), v.clone());
        }
        st.scalars.insert("round".into(), self.round as f64);
        Ok(st)
    }

    fn restore(&mut self, st: &StrategyState) -> Result<(), FedError> {
        let spec = self.z.spec();
        let z = st.set("z")?.clone().into_order(&spec, " in restored z")?;
        let take = |name: &str, cur: &Option<ParamSet>| -> Result<Option<ParamSet>, FedError> {
            match cur {
                None => Ok(None),
                Some(c) => {
                    Ok(Some(st.set(name)?.clone().into_order(&c.spec(), " in restored state")?))
                }
            }
        };
        let m = take("m", &self.m)?;
        let v = take("v", &self.v)?;
        self.round = st.scalar("round")? as u64;
        self.z = z;
        self.m = m;
        self.v = v;
        Ok(())
    }
}

/// `np.sign`: 0 at 0 (Rust's `signum` gives ±1 there).
fn sign<T: Float>(v: T) -> T {
    if v > T::ZERO {
        T::ONE
    } else if v < T::ZERO {
        -T::ONE
    } else {
        T::ZERO
    }
}

/// The second-moment update of the adaptive server optimisers.
#[derive(Clone, Copy)]
enum SecondMoment<T> {
    /// v = β2·v + (1 − β2)·d² (coefficients β2, 1 − β2).
    Adam(T, T),
    /// v = v − (1 − β2)·d²·sign(v − d²) (coefficient 1 − β2).
    Yogi(T),
    /// v = v + d².
    Adagrad,
}

/// Weighted mean of the client models and the server step: reads `[x_1..x_m]`, updates
/// `[z, (m), (v)]`; returns ‖z_new − z‖².
struct Aggregate<'a> {
    weights: &'a [f64],
    server: ServerOpt,
    t: i32,
}

impl Kernel for Aggregate<'_> {
    fn apply<T: Float>(&self, b: &mut Block<'_, T>) -> f64 {
        let n = b.len;
        let w: Vec<T> = self.weights.iter().map(|&w| T::of(w)).collect();
        // x̄ first (one blocked pass over the inputs), then the server step overwrites it with
        // the new z in place; the state slices are bound once so the loops vectorise.
        let mut next = vec![T::ZERO; n];
        accumulate(&mut next, &b.reads, &w);
        let (zs, state) = b.updates.split_at_mut(1);
        let z = &mut zs[0][..n];
        match self.server {
            ServerOpt::Average => {}
            ServerOpt::Momentum { lr, momentum } => {
                let (lr, mu, m) = (T::of(lr), T::of(momentum), &mut state[0][..n]);
                for k in 0..n {
                    m[k] = mu * m[k] + (z[k] - next[k]);
                    next[k] = z[k] - lr * m[k];
                }
            }
            ServerOpt::Nesterov { lr, momentum } => {
                let (lr, mu, m) = (T::of(lr), T::of(momentum), &mut state[0][..n]);
                for k in 0..n {
                    let g = z[k] - next[k];
                    m[k] = mu * m[k] + g;
                    next[k] = z[k] - lr * (g + mu * m[k]);
                }
            }
            ServerOpt::Adam { lr, beta1, tau, .. }
            | ServerOpt::Yogi { lr, beta1, tau, .. }
            | ServerOpt::Adagrad { lr, beta1, tau } => {
                // The three adaptive rules share m and the step; only v's update differs.
                let (b1, c1) = (T::of(beta1), T::of(1.0 - beta1));
                let (rule, step) = match self.server {
                    ServerOpt::Adam { beta2, .. } => {
                        let t = self.t;
                        let bc = (1.0 - beta2.powi(t + 1)).sqrt() / (1.0 - beta1.powi(t + 1));
                        (SecondMoment::Adam(T::of(beta2), T::of(1.0 - beta2)), lr * bc)
                    }
                    ServerOpt::Yogi { beta2, .. } => (SecondMoment::Yogi(T::of(1.0 - beta2)), lr),
                    _ => (SecondMoment::Adagrad, lr),
                };
                let (step, tau) = (T::of(step), T::of(tau));
                let (ms, vs) = state.split_at_mut(1);
                let (m, v) = (&mut ms[0][..n], &mut vs[0][..n]);
                for k in 0..n {
                    let d = next[k] - z[k];
                    m[k] = b1 * m[k] + c1 * d;
                    v[k] = match rule {
                        SecondMoment::Adam(b2, c2) => b2 * v[k] + c2 * d * d,
                        SecondMoment::Yogi(c2) => v[k] - c2 * d * d * sign(v[k] - d * d),
                        SecondMoment::Adagrad => v[k] + d * d,
                    };
                    next[k] = z[k] + step * m[k] / (v[k].sqrt() + tau);
                }
            }
        }
        let d2 = sum_sq_diff(&next, z);
        z.copy_from_slice(&next);
        d2
    }
}

/// Client half of the FedAvg family.
#[derive(Debug)]
pub struct FedOptClient {
    spec: FedOptSpec,
}

impl FedOptClient {
    /// A client for `spec`.
    pub fn new(spec: FedOptSpec) -> Self {
        Self { spec }
    }
}

impl ClientStrategy for FedOptClient {
    fn run_round(
        &mut self,
        bc: &Broadcast,
        trainer: &mut dyn LocalTrainer,
        steps: usize,
    ) -> Result<Upload, FedError> {
        let z = &bc.params;
        trainer.load(z).map_err(FedError::Train)?;
        if !self.spec.persist_optimizer {
            trainer.reset_optimizer();
        }
        let prox = (self.spec.prox_mu > 0.0).then_some(Prox { rho: self.spec.prox_mu, center: z });
        let job = LocalJob { steps, loss_scale: bc.loss_scale, prox };
        let report = trainer.train(&job).map_err(FedError::Train)?;
        let x = trainer
            .params()
            .map_err(FedError::Train)?
            .into_order(&z.spec(), " in the trainer's parameters")?;
        let gap_sq = covla_params::ops::squared_distance(&x, z)?;
        Ok(Upload {
            round: bc.round,
            params: x,
            num_samples: trainer.num_samples(),
            metrics: BTreeMap::from([
                ("train_loss".into(), report.mean_loss),
                ("gap_sq".into(), gap_sq),
            ]),
        })
    }

    fn state(&self) -> Result<StrategyState, FedError> {
        Ok(StrategyState::default())
    }

    fn restore(&mut self, _state: &StrategyState) -> Result<(), FedError> {
        Ok(())
    }
}
