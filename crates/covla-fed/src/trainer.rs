use covla_params::ParamSet;

use crate::TrainError;

/// The quadratic proximal term `(rho/2)·‖x − center‖²` a strategy adds to the local loss.
#[derive(Debug, Clone, Copy)]
pub struct Prox<'a> {
    /// Weight of the term.
    pub rho: f64,
    /// Centre: Co-VLA's `z − u_i`, FedProx's `z`. Same layout as [`LocalTrainer::params`].
    pub center: &'a ParamSet,
}

/// One round of local work: minimise `loss_scale·f_i(x) + prox` for `steps` optimiser steps.
#[derive(Debug, Clone, Copy)]
pub struct LocalJob<'a> {
    /// Optimiser steps (the paper's K).
    pub steps: usize,
    /// Factor on f_i (1 unless a strategy weights clients by samples).
    pub loss_scale: f64,
    /// Proximal term, if the strategy has one.
    pub prox: Option<Prox<'a>>,
}

/// What local training reports.
#[derive(Debug, Clone, Copy, Default)]
pub struct LocalReport {
    /// Steps taken.
    pub steps: usize,
    /// Mean of the unscaled f_i over the steps (before each step's update).
    pub mean_loss: f64,
}

/// A client's local solver: owns the local model x_i and its optimiser.
///
/// Implemented by covla's policies (libtorch) and by the convex test objectives; strategies
/// drive it and never see the engine behind it.
pub trait LocalTrainer {
    /// Overwrites the parameters named in `params` (trainable ones, and frozen ones a strategy
    /// broadcasts such as FLoRA's merged base). Other parameters keep their values.
    fn load(&mut self, params: &ParamSet) -> Result<(), TrainError>;
    /// The current exchanged parameters (the trainable ones), in a fixed order.
    fn params(&self) -> Result<ParamSet, TrainError>;
    /// Runs the job, starting from the current parameters.
    fn train(&mut self, job: &LocalJob<'_>) -> Result<LocalReport, TrainError>;
    /// Forgets optimiser state (moments), as strategies that start fresh each round want.
    fn reset_optimizer(&mut self);
    /// Training samples this client holds.
    fn num_samples(&self) -> u64;
}
