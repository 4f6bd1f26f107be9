//! Co-VLA: over-relaxed consensus ADMM (paper Algorithm 1), for full models, LoRA factors and
//! SoRA gates, with two partial-participation rules.
//!
//! Round k, client i (scaled duals, the paper's indexing):
//!
//! ```text
//! u_i ← u_i + x̂_i − z                      dual update, once z^k is known
//! x_i ≈ argmin w_i·f_i(x) + ρ/2‖x − (z − u_i)‖²   K local steps
//! x̂_i = α·x_i + (1 − α)·z                  over-relaxation
//! upload s_i = x̂_i + u_i
//! ```
//!
//! Server: `z ← mean_i s_i` over **all N** clients, keeping each absent client's last `s_i`
//! (FedDR-style; with full participation this is the plain mean), then SoRA gates are
//! soft-thresholded with `λ/(Nρ)`. At a fixed point `x̂_i = x_i = z` and `Σ_i w_i∇f_i(z) = 0`:
//! the minimiser of the sum of client losses (`w_i = 1`), or of the pooled loss with the
//! sample-weighted option (`w_i = N·n_i/Σn`).
//!
//! The FedADMM-style rule (Gong, Li & Freris 2022) keeps unscaled duals on the clients and moves
//! the server by the mean increment of the clients that took part; it needs no per-client memory
//! on the server but lets absent clients' duals go stale.

use std::collections::BTreeMap;

use covla_params::ops::{Block, Float, Kernel, accumulate, all_finite, fused, sum_sq_diff};
use covla_params::{DType, ParamSet, ParamSpec, Role};
use serde::{Deserialize, Serialize};

use crate::{
    AggregateReport, Broadcast, ClientInfo, ClientStrategy, FedError, LocalJob, LocalTrainer, Prox,
    ServerStrategy, StrategyState, Upload, check_upload_headers, first_nonfinite_upload,
    known_client,
};

/// What the consensus variables are.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AdmmMode {
    /// Every trainable parameter (full-model training).
    #[default]
    Full,
    /// LoRA factors A and B themselves (plus any full trainable tensors).
    Lora,
    /// LoRA factors and SoRA gates; the server soft-thresholds the gates.
    Sora,
}

/// How clients that miss a round are handled.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Participation {
    /// FedDR-style: the server keeps every client's last `x̂_i + u_i` and averages over all N;
    /// an absent client's dual is untouched. Exact at its fixed point.
    #[default]
    Stale,
    /// FedADMM-style (Gong et al.): server step over the active clients' increments.
    Fedadmm,
}

/// Where local steps start.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WarmStart {
    /// From the client's own previous x_i (the ADMM x-step's natural iterate).
    #[default]
    Local,
    /// From the broadcast z^k every round.
    Consensus,
}

/// Co-VLA settings. Defaults are the paper's VLA settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CoVlaConfig {
    /// Penalty ρ.
    pub rho: f64,
    /// Over-relaxation α in (0, 2).
    pub alpha: f64,
    /// Consensus variables.
    pub mode: AdmmMode,
    /// SoRA's λ (gate L1 weight); the server threshold is λ/(Nρ).
    pub gate_lambda: f64,
    /// Scale each client's loss by N·n_i/Σn, so the fixed point minimises the pooled loss.
    pub sample_weighted: bool,
    /// Partial-participation rule.
    pub participation: Participation,
    /// Server step η of the FedADMM rule.
    pub server_lr: f64,
    /// Where local steps start.
    pub warm_start: WarmStart,
    /// Keep the local optimiser's moments across rounds.
    pub persist_optimizer: bool,
}

impl Default for CoVlaConfig {
    fn default() -> Self {
        Self {
            rho: 1e-4,
            alpha: 1.8,
            mode: AdmmMode::Full,
            gate_lambda: 1e-5,
            sample_weighted: false,
            participation: Participation::Stale,
            server_lr: 1.0,
            warm_start: WarmStart::Local,
            persist_optimizer: true,
        }
    }
}

impl CoVlaConfig {
    /// Rejects settings ADMM cannot run with.
    pub fn validate(&self) -> Result<(), FedError> {
        let bad = |m: String| Err(FedError::Config(format!("co_vla: {m}")));
        if !(self.rho > 0.0 && self.rho.is_finite()) {
            return bad(format!("rho must be positive, got {}", self.rho));
        }
        if !(self.alpha > 0.0 && self.alpha < 2.0) {
            return bad(format!("alpha must lie in (0, 2), got {}", self.alpha));
        }
        if !(self.gate_lambda >= 0.0 && self.gate_lambda.is_finite()) {
            return bad(format!("gate_lambda must be >= 0, got {}", self.gate_lambda));
        }
        if !(self.server_lr > 0.0 && self.server_lr.is_finite()) {
            return bad(format!("server_lr must be positive, got {}", self.server_lr));
        }
        Ok(())
    }
}

/// Soft threshold `sign(v)·max(|v| − τ, 0)`.
pub fn soft_threshold<T: Float>(v: T, tau: T) -> T {
    if v > tau {
        v - tau
    } else if v < -tau {
        v + tau
    } else {
        T::ZERO
    }
}

/// Server mean over all N contributions: reads `[z, s_1..s_m, (x^0)]`, writes `[z_new]`;
/// returns ‖z_new − z‖², or NaN when some mean (before the gate threshold) is not finite.
///
/// Every input carries weight 1/N (x^0 weighs `missing`/N), so no partial sum can overflow
/// when the inputs are finite: a non-finite mean means a non-finite input. That lets the
/// server validate uploads inside this one pass instead of a separate read of every upload.
struct ServerMean {
    fresh: usize,
    missing: usize,
    inv_n: f64,
    tau: f64,
}

impl Kernel for ServerMean {
    fn apply<T: Float>(&self, b: &mut Block<'_, T>) -> f64 {
        let mut w = vec![T::of(self.inv_n); self.fresh];
        if self.missing > 0 {
            w.push(T::of(self.missing as f64 * self.inv_n));
        }
        let out = &mut *b.writes[0];
        accumulate(out, &b.reads[1..], &w);
        finish_server_block(out, b.reads[0], b.role, self.tau)
    }
}

/// Shared tail of the server kernels: checks the new values, soft-thresholds SoRA gates and
/// returns ‖new − old‖² (NaN when a value before the threshold is not finite).
fn finish_server_block<T: Float>(out: &mut [T], old: &[T], role: Role, tau: f64) -> f64 {
    // Checked before the threshold, which maps NaN to 0 and would hide it.
    if !all_finite(out) {
        return f64::NAN;
    }
    if role == Role::SoraGate && tau > 0.0 {
        let tau = T::of(tau);
        for o in out.iter_mut() {
            *o = soft_threshold(*o, tau);
        }
    }
    sum_sq_diff(out, old)
}

/// FedADMM server step: reads `[θ, Δ_1..Δ_m]`, writes `[θ_new]`; returns ‖θ_new − θ‖², or
/// NaN when a value before the gate threshold is not finite.
struct FedAdmmServer {
    step: f64,
    tau: f64,
}

impl Kernel for FedAdmmServer {
    fn apply<T: Float>(&self, b: &mut Block<'_, T>) -> f64 {
        let mut w = vec![T::of(self.step); b.reads.len()];
        w[0] = T::ONE;
        let out = &mut *b.writes[0];
        accumulate(out, &b.reads, &w);
        finish_server_block(out, b.reads[0], b.role, self.tau)
    }
}

// The client kernels bind every operand to a local slice of the block's length first: indexing
// `b.reads[o][k]` inside the loop makes the compiler reload the slice from the `Vec` each
// iteration (the writes might alias it), which keeps the loop scalar.

/// Client dual update: reads `[u, x̂, z]`, writes `[u + x̂ − z, z − (u + x̂ − z)]` (the new dual
/// and the prox centre) into fresh buffers, so the old state survives a failed round; returns
/// ‖x̂ − z‖².
struct Dual;

impl Kernel for Dual {
    fn apply<T: Float>(&self, b: &mut Block<'_, T>) -> f64 {
        let n = b.len;
        let (u0, xh, z) = (&b.reads[0][..n], &b.reads[1][..n], &b.reads[2][..n]);
        let (first, rest) = b.writes.split_at_mut(1);
        let (u, c) = (&mut first[0][..n], &mut rest[0][..n]);
        for k in 0..n {
            let v = u0[k] + (xh[k] - z[k]);
            u[k] = v;
            c[k] = z[k] - v;
        }
        sum_sq_diff(xh, z)
    }
}

/// Relaxation and upload: reads `[x, z, u]`, writes `[x̂ = αx + (1 − α)z, s = x̂ + u]`; returns
/// ‖x − z‖².
pub(crate) struct Relax {
    pub(crate) alpha: f64,
}

impl Kernel for Relax {
    fn apply<T: Float>(&self, b: &mut Block<'_, T>) -> f64 {
        let (a, c) = (T::of(self.alpha), T::of(1.0 - self.alpha));
        let n = b.len;
        let (x, z, u) = (&b.reads[0][..n], &b.reads[1][..n], &b.reads[2][..n]);
        let (first, rest) = b.writes.split_at_mut(1);
        let (xh, s) = (&mut first[0][..n], &mut rest[0][..n]);
        for k in 0..n {
            let h = a * x[k] + c * z[k];
            xh[k] = h;
            s[k] = h + u[k];
        }
        sum_sq_diff(x, z)
    }
}

/// FedADMM prox centre: reads `[θ, α]`, writes `[θ − α/ρ]`.
struct FedAdmmCenter {
    rho: f64,
}

impl Kernel for FedAdmmCenter {
    fn apply<T: Float>(&self, b: &mut Block<'_, T>) -> f64 {
        let inv = T::of(1.0 / self.rho);
        let n = b.len;
        let (theta, alpha) = (&b.reads[0][..n], &b.reads[1][..n]);
        let out = &mut b.writes[0][..n];
        for k in 0..n {
            out[k] = theta[k] - alpha[k] * inv;
        }
        0.0
    }
}

/// FedADMM dual and increment: reads `[w, θ]`, updates `[α ← α + ρ(w − θ)]`, writes
/// `[Δ = (w − θ) + (α_new − α_old)/ρ]` as the reference computes it; returns ‖w − θ‖².
struct FedAdmmDual {
    rho: f64,
}

impl Kernel for FedAdmmDual {
    fn apply<T: Float>(&self, b: &mut Block<'_, T>) -> f64 {
        let rho = T::of(self.rho);
        let n = b.len;
        let (w, theta) = (&b.reads[0][..n], &b.reads[1][..n]);
        let (alpha, delta) = (&mut b.updates[0][..n], &mut b.writes[0][..n]);
        for k in 0..n {
            let d = w[k] - theta[k];
            let old = alpha[k];
            let new = old + rho * d;
            alpha[k] = new;
            delta[k] = d + (new - old) / rho;
        }
        sum_sq_diff(w, theta)
    }
}

/// Dtype for duals and relaxed iterates: never below f32, so bf16 models keep exact duals.
fn state_dtype(z: &ParamSet) -> DType {
    if z.iter().any(|(_, t)| t.dtype() == DType::F64) { DType::F64 } else { DType::F32 }
}

fn check_mode(mode: AdmmMode, init: &ParamSet) -> Result<(), FedError> {
    let has = |r: Role| init.iter().any(|(_, t)| t.role() == r);
    match mode {
        AdmmMode::Full => Ok(()),
        AdmmMode::Lora if has(Role::LoraA) && has(Role::LoraB) => Ok(()),
        AdmmMode::Sora if has(Role::LoraA) && has(Role::SoraGate) => Ok(()),
        m => Err(FedError::Config(format!(
            "co_vla mode {m:?} needs LoRA factors{} among the trainable parameters",
            if m == AdmmMode::Sora { " and SoRA gates" } else { "" }
        ))),
    }
}

/// Co-VLA's server half.
#[derive(Debug)]
pub struct CoVlaServer {
    cfg: CoVlaConfig,
    clients: Vec<ClientInfo>,
    z: ParamSet,
    /// x^0: the contribution of a client that has never uploaded (x̂^0 + u^0 = x^0).
    z0: ParamSet,
    /// Each client's last `x̂_i + u_i` (stale rule only).
    contrib: Vec<Option<ParamSet>>,
    /// Clients forgotten for the rest of the run (revoked): outside the mean and the state.
    retired: std::collections::BTreeSet<usize>,
    /// The previous z, reused as the next round's output buffer (not state).
    spare: Option<ParamSet>,
    /// Frees the contributions a round replaces while the clients train.
    reclaim: crate::reclaim::Reclaimer,
    round: u64,
}

impl CoVlaServer {
    /// Starts from `init` (x^0, shared by every client) for the given clients.
    pub fn new(
        cfg: CoVlaConfig,
        init: ParamSet,
        clients: Vec<ClientInfo>,
    ) -> Result<Self, FedError> {
        cfg.validate()?;
        check_mode(cfg.mode, &init)?;
        if clients.is_empty() {
            return Err(FedError::Config("co_vla needs at least one client".into()));
        }
        // The server mean reads x^0 and z without re-checking them (see `ServerMean`).
        init.check_finite().map_err(|e| FedError::Config(format!("co_vla initial model: {e}")))?;
        if cfg.sample_weighted && clients.iter().all(|c| c.num_samples == 0) {
            return Err(FedError::Config("sample_weighted needs client sample counts".into()));
        }
        let n = clients.len();
        Ok(Self {
            cfg,
            clients,
            z0: init.clone(),
            z: init,
            contrib: vec![None; n],
            retired: Default::default(),
            spare: None,
            reclaim: Default::default(),
            round: 0,
        })
    }

    fn threshold(&self) -> f64 {
        if self.cfg.mode == AdmmMode::Sora {
            self.cfg.gate_lambda / (self.clients.len() as f64 * self.cfg.rho)
        } else {
            0.0
        }
    }

    /// Blocks until the sets the last round replaced are freed (benchmarks call it between
    /// timed rounds).
    pub fn wait_reclaimed(&mut self) {
        self.reclaim.wait();
    }

    fn loss_scale(&self, client: usize) -> f64 {
        if !self.cfg.sample_weighted {
            return 1.0;
        }
        let total: u128 = self.clients.iter().map(|c| u128::from(c.num_samples)).sum();
        self.clients.len() as f64 * self.clients[client].num_samples as f64 / total as f64
    }
}

impl ServerStrategy for CoVlaServer {
    fn name(&self) -> &'static str {
        "co_vla"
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
        Ok(Broadcast {
            round: self.round,
            params: self.z.clone(),
            loss_scale: self.loss_scale(client),
        })
    }

    fn broadcast_is_shared(&self) -> bool {
        // Only the sample-weighted loss scale differs between clients.
        let first = self.clients.first().map(|c| c.num_samples);
        !self.cfg.sample_weighted || self.clients.iter().all(|c| Some(c.num_samples) == first)
    }

    fn upload_spec(&self, _client: usize) -> Result<ParamSpec, FedError> {
        Ok(self.z.spec())
    }

    fn aggregate(&mut self, uploads: Vec<(usize, Upload)>) -> Result<AggregateReport, FedError> {
        // Values are checked inside the aggregation pass (a non-finite mean can only come from
        // a non-finite upload), so each upload is read once. Nothing is committed before the
        // pass succeeds: a rejected round leaves the server as it was.
        check_upload_headers(self, &uploads)?;
        let spec = self.z.spec();
        if let Some((i, _)) = uploads.iter().find(|(i, _)| self.retired.contains(i)) {
            return Err(FedError::Protocol(format!("client {i} was retired from this run")));
        }
        // The mean runs over the clients still in the run.
        let n = self.clients.len() - self.retired.len();
        if n == 0 {
            return Err(FedError::Protocol("every client of this run was retired".into()));
        }
        let tau = self.threshold();
        let mut report = AggregateReport { round: self.round, ..Default::default() };
        report.metrics = client_metrics(&uploads);
        let mut incoming: Vec<Option<ParamSet>> = vec![None; self.clients.len()];
        for (i, up) in uploads {
            report.participants.push(i);
            incoming[i] = Some(up.params.into_order(&spec, "")?);
        }
        // The previous round's z is this round's output buffer: no fresh allocation to fault in.
        let mut z_new = self.spare.take().unwrap_or_else(|| self.z.zeros_like(None));
        let change_sq = match self.cfg.participation {
            Participation::Stale => {
                let current: Vec<&ParamSet> = incoming
                    .iter()
                    .zip(&self.contrib)
                    .enumerate()
                    .filter(|(i, _)| !self.retired.contains(i))
                    .filter_map(|(_, (new, old))| new.as_ref().or(old.as_ref()))
                    .collect();
                let missing = n - current.len();
                // reads: z, the current contributions, then x^0 standing in for never-seen clients.
                let mut reads: Vec<&ParamSet> = vec![&self.z];
                reads.extend(current.iter().copied());
                if missing > 0 {
                    reads.push(&self.z0);
                }
                let inv_n = 1.0 / n as f64;
                fused(
                    "co_vla.server_mean",
                    &reads,
                    &mut [],
                    &mut [&mut z_new],
                    &ServerMean { fresh: current.len(), missing, inv_n, tau },
                )?
            }
            Participation::Fedadmm => {
                let mut reads: Vec<&ParamSet> = vec![&self.z];
                reads.extend(incoming.iter().flatten());
                let step = self.cfg.server_lr / (reads.len() - 1) as f64;
                fused(
                    "co_vla.fedadmm_server",
                    &reads,
                    &mut [],
                    &mut [&mut z_new],
                    &FedAdmmServer { step, tau },
                )?
            }
        };
        if !change_sq.is_finite() {
            self.spare = Some(z_new);
            let culprit = first_nonfinite_upload(
                incoming.iter().enumerate().filter_map(|(i, p)| Some((i, p.as_ref()?))),
            );
            return Err(culprit.unwrap_or_else(|| {
                FedError::Protocol(
                    "the server mean is not finite although every upload is (overflow)".into(),
                )
            }));
        }
        let mut replaced = Vec::new();
        if self.cfg.participation == Participation::Stale {
            for (slot, new) in self.contrib.iter_mut().zip(incoming) {
                if new.is_some() {
                    replaced.extend(std::mem::replace(slot, new));
                }
            }
        } else {
            replaced.extend(incoming.into_iter().flatten());
        }
        self.reclaim.free(replaced);
        self.spare = Some(std::mem::replace(&mut self.z, z_new));
        self.round += 1;
        report
            .metrics
            .insert("dual_residual".into(), self.cfg.rho * (n as f64).sqrt() * change_sq.sqrt());
        if tau > 0.0 {
            let (zero, total) = gate_counts(&self.z);
            report.metrics.insert("gates_zero".into(), zero as f64);
            report.metrics.insert("gates_total".into(), total as f64);
        }
        Ok(report)
    }

    fn global(&self) -> ParamSet {
        self.z.clone()
    }

    fn state(&self) -> Result<StrategyState, FedError> {
        let mut st = StrategyState::default();
        st.sets.insert("z".into(), self.z.clone());
        st.sets.insert("z0".into(), self.z0.clone());
        for (i, c) in self.contrib.iter().enumerate() {
            if let Some(c) = c {
                st.sets.insert(format!("contrib{i:05}"), c.clone());
            }
        }
        st.scalars.insert("round".into(), self.round as f64);
        for i in &self.retired {
            st.scalars.insert(format!("retired{i:05}"), 1.0);
        }
        Ok(st)
    }

    fn retire(&mut self, client: usize) -> Result<bool, FedError> {
        crate::strategy::known_client(client, self.clients.len())?;
        if !self.retired.insert(client) {
            return Ok(false);
        }
        self.reclaim.free(self.contrib[client].take().into_iter().collect());
        Ok(true)
    }

    fn restore(&mut self, st: &StrategyState) -> Result<(), FedError> {
        let spec = self.z.spec();
        let retired: std::collections::BTreeSet<usize> = (0..self.clients.len())
            .filter(|i| st.scalars.contains_key(&format!("retired{i:05}")))
            .collect();
        let z = st.set("z")?.clone().into_order(&spec, " in restored z")?;
        let z0 = st.set("z0")?.clone().into_order(&spec, " in restored z0")?;
        let mut contrib = vec![None; self.clients.len()];
        for (i, c) in contrib.iter_mut().enumerate() {
            if let Some(s) = st.sets.get(&format!("contrib{i:05}")) {
                *c = Some(s.clone().into_order(&spec, " in a restored contribution")?);
            }
        }
        for (what, set) in [("z", &z), ("z0", &z0)]
            .into_iter()
            .chain(contrib.iter().flatten().map(|c| ("a contribution", c)))
        {
            set.check_finite()
                .map_err(|e| FedError::Protocol(format!("restored co_vla state, {what}: {e}")))?;
        }
        self.round = st.scalar("round")? as u64;
        self.z = z;
        self.z0 = z0;
        self.contrib = contrib;
        self.retired = retired;
        self.spare = None;
        Ok(())
    }
}

/// Zeroed and total SoRA gate entries.
pub fn gate_counts(p: &ParamSet) -> (usize, usize) {
    p.iter().filter(|(_, t)| t.role() == Role::SoraGate).fold((0, 0), |(z, n), (_, t)| {
        let zeros = t.to_f64_vec().iter().filter(|v| **v == 0.0).count();
        (z + zeros, n + t.numel())
    })
}

/// Server-side summaries of what clients reported.
pub(crate) fn client_metrics(uploads: &[(usize, Upload)]) -> BTreeMap<String, f64> {
    let mut m = BTreeMap::new();
    let mean = |key: &str, f: &dyn Fn(f64) -> f64| -> Option<f64> {
        let v: Vec<f64> = uploads.iter().filter_map(|(_, u)| u.metrics.get(key).copied()).collect();
        (!v.is_empty()).then(|| v.iter().map(|x| f(*x)).sum::<f64>() / v.len() as f64)
    };
    if let Some(l) = mean("train_loss", &|x| x) {
        m.insert("mean_train_loss".into(), l);
    }
    if let Some(g) = mean("gap_sq", &f64::sqrt) {
        m.insert("mean_consensus_gap".into(), g);
    }
    let primal: Vec<f64> =
        uploads.iter().filter_map(|(_, u)| u.metrics.get("primal_sq").copied()).collect();
    if !primal.is_empty() {
        m.insert("primal_residual_prev".into(), primal.iter().sum::<f64>().sqrt());
    }
    m
}

/// Co-VLA's client half: the dual u_i and relaxed iterate x̂_i persist here.
#[derive(Debug)]
pub struct CoVlaClient {
    cfg: CoVlaConfig,
    /// Scaled dual u_i (stale rule) or unscaled dual α_i (FedADMM rule).
    dual: Option<ParamSet>,
    /// Relaxed iterate x̂_i (stale rule).
    xhat: Option<ParamSet>,
}

impl CoVlaClient {
    /// A client that has not taken part yet.
    pub fn new(cfg: CoVlaConfig) -> Result<Self, FedError> {
        cfg.validate()?;
        Ok(Self { cfg, dual: None, xhat: None })
    }

    /// The current dual (None before the first round).
    pub fn dual(&self) -> Option<&ParamSet> {
        self.dual.as_ref()
    }

    fn local_params(trainer: &dyn LocalTrainer, spec: &ParamSpec) -> Result<ParamSet, FedError> {
        trainer
            .params()
            .map_err(FedError::Train)?
            .into_order(spec, " in the trainer's parameters")
            .map_err(FedError::from)
    }

    fn train(
        &self,
        trainer: &mut dyn LocalTrainer,
        steps: usize,
        loss_scale: f64,
        center: &ParamSet,
    ) -> Result<f64, FedError> {
        if !self.cfg.persist_optimizer {
            trainer.reset_optimizer();
        }
        let job = LocalJob { steps, loss_scale, prox: Some(Prox { rho: self.cfg.rho, center }) };
        let r = trainer.train(&job).map_err(FedError::Train)?;
        Ok(r.mean_loss)
    }

    fn round_stale(
        &mut self,
        bc: &Broadcast,
        trainer: &mut dyn LocalTrainer,
        steps: usize,
    ) -> Result<Upload, FedError> {
        let z = &bc.params;
        let spec = z.spec();
        let sdt = state_dtype(z);
        let first = self.dual.is_none();
        // The round's new state goes into fresh buffers and replaces (u, x̂) only when it
        // completes: a client whose training fails keeps its duals and relaxed iterate, so the
        // next round continues the ADMM iteration instead of restarting it from u = 0.
        let zeros = z.zeros_like(Some(sdt));
        let first_xhat;
        let (u_old, xhat_old) = match (&self.dual, &self.xhat) {
            (Some(u), Some(x)) => (u, x),
            _ => {
                first_xhat = z.cast(sdt);
                (&zeros, &first_xhat)
            }
        };
        // u ← u + x̂ − z; centre v = z − u; ‖x̂ − z‖² is the previous round's primal residual.
        let mut u = z.zeros_like(Some(sdt));
        let mut center = z.zeros_like(Some(sdt));
        let primal_sq = fused(
            "co_vla.dual",
            &[u_old, xhat_old, z],
            &mut [],
            &mut [&mut u, &mut center],
            &Dual,
        )?;
        drop(zeros);
        if first || self.cfg.warm_start == WarmStart::Consensus {
            trainer.load(z).map_err(FedError::Train)?;
        }
        let loss = self.train(trainer, steps, bc.loss_scale, &center)?;
        let x = Self::local_params(trainer, &spec)?;
        let alpha = self.cfg.alpha;
        let mut s = z.zeros_like(None);
        // x̂ = αx + (1 − α)z into the centre's buffer (no longer needed); s = x̂ + u; ‖x − z‖²
        // is the consensus gap.
        let mut xhat = center;
        let gap_sq = fused(
            "co_vla.relax",
            &[&x, z, &u],
            &mut [],
            &mut [&mut xhat, &mut s],
            &Relax { alpha },
        )?;
        self.dual = Some(u);
        self.xhat = Some(xhat);
        Ok(Upload {
            round: bc.round,
            params: s,
            num_samples: trainer.num_samples(),
            metrics: BTreeMap::from([
                ("train_loss".into(), loss),
                ("primal_sq".into(), primal_sq),
                ("gap_sq".into(), gap_sq),
            ]),
        })
    }

    fn round_fedadmm(
        &mut self,
        bc: &Broadcast,
        trainer: &mut dyn LocalTrainer,
        steps: usize,
    ) -> Result<Upload, FedError> {
        let theta = &bc.params;
        let spec = theta.spec();
        let sdt = state_dtype(theta);
        let rho = self.cfg.rho;
        let mut dual = self.dual.take().unwrap_or_else(|| theta.zeros_like(Some(sdt)));
        // ∇f + α + ρ(w − θ) is the gradient of f + ρ/2‖w − (θ − α/ρ)‖².
        let mut center = theta.zeros_like(Some(sdt));
        let centred = fused(
            "co_vla.fedadmm_center",
            &[theta, &dual],
            &mut [],
            &mut [&mut center],
            &FedAdmmCenter { rho },
        );
        if let Err(e) = centred {
            self.dual = Some(dual);
            return Err(e.into());
        }
        let loaded = trainer.load(theta);
        let trained = loaded
            .map_err(FedError::Train)
            .and_then(|_| self.train(trainer, steps, bc.loss_scale, &center));
        let loss = match trained {
            Ok(l) => l,
            Err(e) => {
                self.dual = Some(dual);
                return Err(e);
            }
        };
        let w = Self::local_params(trainer, &spec)?;
        let mut delta = theta.zeros_like(None);
        // α_new = α + ρ(w − θ); Δ = (w − θ) + (α_new − α)/ρ, as the reference computes it.
        let gap_sq = fused(
            "co_vla.fedadmm_dual",
            &[&w, theta],
            &mut [&mut dual],
            &mut [&mut delta],
            &FedAdmmDual { rho },
        )?;
        self.dual = Some(dual);
        Ok(Upload {
            round: bc.round,
            params: delta,
            num_samples: trainer.num_samples(),
            metrics: BTreeMap::from([("train_loss".into(), loss), ("gap_sq".into(), gap_sq)]),
        })
    }
}

impl ClientStrategy for CoVlaClient {
    fn run_round(
        &mut self,
        bc: &Broadcast,
        trainer: &mut dyn LocalTrainer,
        steps: usize,
    ) -> Result<Upload, FedError> {
        match self.cfg.participation {
            Participation::Stale => self.round_stale(bc, trainer, steps),
            Participation::Fedadmm => self.round_fedadmm(bc, trainer, steps),
        }
    }

    fn state(&self) -> Result<StrategyState, FedError> {
        let mut st = StrategyState::default();
        if let Some(u) = &self.dual {
            st.sets.insert("dual".into(), u.clone());
        }
        if let Some(x) = &self.xhat {
            st.sets.insert("xhat".into(), x.clone());
        }
        Ok(st)
    }

    fn restore(&mut self, st: &StrategyState) -> Result<(), FedError> {
        self.dual = st.sets.get("dual").cloned();
        self.xhat = st.sets.get("xhat").cloned();
        if self.cfg.participation == Participation::Stale
            && self.dual.is_some() != self.xhat.is_some()
        {
            return Err(FedError::Protocol("co_vla client state needs both dual and xhat".into()));
        }
        Ok(())
    }
}
