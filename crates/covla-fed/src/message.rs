use std::collections::BTreeMap;

use covla_params::ParamSet;

/// What the server sends one client at the start of a round.
#[derive(Debug, Clone)]
pub struct Broadcast {
    /// Round index, from 0.
    pub round: u64,
    /// Parameters: the consensus/global model, or what the strategy sends instead (FLoRA's
    /// merged base, FlexLoRA's per-client factors).
    pub params: ParamSet,
    /// Factor on the client's loss (Co-VLA's sample-weighted option: N·n_i/Σn; otherwise 1).
    pub loss_scale: f64,
}

/// What a client sends back at the end of a round.
#[derive(Debug, Clone)]
pub struct Upload {
    /// Round this answers.
    pub round: u64,
    /// Parameters (Co-VLA: x̂_i + u_i; FedAvg family: x_i; LoRA strategies: the factors).
    pub params: ParamSet,
    /// Samples the client holds (FedAvg weights).
    pub num_samples: u64,
    /// Scalars for the server's report (`train_loss`, `primal_sq`, `gap_sq`, ...).
    pub metrics: BTreeMap<String, f64>,
}

/// What the server knows of a client before any round.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ClientInfo {
    /// Training samples at that client.
    pub num_samples: u64,
}

/// What one aggregation did, for logs and plots.
#[derive(Debug, Clone, Default)]
pub struct AggregateReport {
    /// Round that was aggregated.
    pub round: u64,
    /// Clients whose uploads were used.
    pub participants: Vec<usize>,
    /// Named scalars (e.g. `dual_residual`, `primal_residual_prev`, `mean_train_loss`).
    pub metrics: BTreeMap<String, f64>,
}
