//! LoRA layout, and the strategies that treat LoRA factors specially: FLoRA (stacking), FlexLoRA
//! (SVD of the summed products), and SoRA pruning.
//!
//! Naming convention inside a covla parameter set, for an adapted linear layer at path `P`
//! (PEFT's names are mapped to these at the policy boundary):
//!
//! | tensor | shape | role |
//! |---|---|---|
//! | `P.weight` | out x in | frozen base W (present only where a strategy needs it) |
//! | `P.lora_A.weight` | r x in | [`Role::LoraA`] |
//! | `P.lora_B.weight` | out x r | [`Role::LoraB`] |
//! | `P.lora_gate` | r | [`Role::SoraGate`] (SoRA only) |
//!
//! The update is ΔW = s·B·diag(g)·A with s = lora_alpha / r.

use std::collections::BTreeMap;

use covla_params::{DType, Data, ParamSet, ParamSpec, Role, Tensor};
use rand::{Rng, SeedableRng, rngs::StdRng};
use serde::{Deserialize, Serialize};

use crate::admm::client_metrics;
use crate::linalg::{Mat, Svd};
use crate::{
    AggregateReport, Broadcast, ClientInfo, ClientStrategy, FedError, LocalJob, LocalTrainer,
    SecureSum, ServerStrategy, StrategyState, Upload, check_uploads, known_client,
};

/// Suffix of LoRA A tensors.
pub const A_SUFFIX: &str = ".lora_A.weight";
/// Suffix of LoRA B tensors.
pub const B_SUFFIX: &str = ".lora_B.weight";
/// Suffix of SoRA gate tensors.
pub const GATE_SUFFIX: &str = ".lora_gate";
/// Suffix of base weights.
pub const BASE_SUFFIX: &str = ".weight";

/// One adapted layer.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoraModule {
    /// Layer path `P`.
    pub key: String,
    /// Rank r.
    pub rank: usize,
    /// Input features (columns of W).
    pub in_features: usize,
    /// Output features (rows of W).
    pub out_features: usize,
    /// Whether a SoRA gate is present.
    pub gated: bool,
}

impl LoraModule {
    /// Name of A.
    pub fn a(&self) -> String {
        format!("{}{A_SUFFIX}", self.key)
    }
    /// Name of B.
    pub fn b(&self) -> String {
        format!("{}{B_SUFFIX}", self.key)
    }
    /// Name of the gate.
    pub fn gate(&self) -> String {
        format!("{}{GATE_SUFFIX}", self.key)
    }
    /// Name of the base weight.
    pub fn base(&self) -> String {
        format!("{}{BASE_SUFFIX}", self.key)
    }
}

/// Finds the adapted layers of `params`, checking that A, B and gate shapes agree.
pub fn modules(params: &ParamSet) -> Result<Vec<LoraModule>, FedError> {
    let bad = |m: String| FedError::Config(format!("LoRA layout: {m}"));
    let mut out = Vec::new();
    for (name, t) in params.iter() {
        let Some(key) = name.strip_suffix(A_SUFFIX) else { continue };
        let [rank, in_features] = t.shape() else {
            return Err(bad(format!("`{name}` is not a matrix: {:?}", t.shape())));
        };
        let b_name = format!("{key}{B_SUFFIX}");
        let b = params.get(&b_name).ok_or_else(|| bad(format!("`{name}` has no `{b_name}`")))?;
        let [out_features, rb] = b.shape() else {
            return Err(bad(format!("`{b_name}` is not a matrix: {:?}", b.shape())));
        };
        if rb != rank {
            return Err(bad(format!("`{name}` has rank {rank} but `{b_name}` has {rb}")));
        }
        let gate = params.get(&format!("{key}{GATE_SUFFIX}"));
        if let Some(g) = gate.filter(|g| g.shape() != [*rank]) {
            return Err(bad(format!("gate of `{key}` has shape {:?}, rank is {rank}", g.shape())));
        }
        out.push(LoraModule {
            key: key.into(),
            rank: *rank,
            in_features: *in_features,
            out_features: *out_features,
            gated: gate.is_some(),
        });
    }
    for (name, _) in params.iter() {
        if let Some(key) = name.strip_suffix(B_SUFFIX)
            && !out.iter().any(|m| m.key == key)
        {
            return Err(bad(format!("`{name}` has no matching A")));
        }
    }
    Ok(out)
}

fn mat_of(t: &Tensor) -> Result<Mat, FedError> {
    match t.shape() {
        [r, c] => Mat::from_vec(*r, *c, t.to_f64_vec()),
        [r] => Mat::from_vec(*r, 1, t.to_f64_vec()),
        s => Err(FedError::Linalg(format!("not a matrix: {s:?}"))),
    }
}

fn tensor_of(
    m: &Mat,
    shape: Vec<usize>,
    role: Role,
    dtype: DType,
    name: &str,
) -> Result<Tensor, FedError> {
    Ok(Tensor::new(name, shape, role, Data::from_f64(dtype, &m.data))?)
}

/// PEFT's default A initialisation (Kaiming-uniform with a = √5: U(−1/√in, 1/√in)), seeded.
pub fn kaiming_a(rank: usize, in_features: usize, rng: &mut StdRng) -> Vec<f64> {
    let bound = 1.0 / (in_features.max(1) as f64).sqrt();
    (0..rank * in_features).map(|_| rng.random_range(-bound..bound)).collect()
}

/// FLoRA's stacked factors: `A_stack = [w_1 s_1 A_1; …]` (rows), `B_stack = [B_1, …]` (columns),
/// so that `B_stack · A_stack = Σ_k w_k s_k B_k A_k` exactly.
pub fn stack(factors: &[(Mat, Mat, f64)]) -> Result<(Mat, Mat), FedError> {
    let Some((a0, b0, _)) = factors.first() else {
        return Err(FedError::Linalg("nothing to stack".into()));
    };
    let (n, m) = (a0.cols, b0.rows);
    let total: usize = factors.iter().map(|(a, _, _)| a.rows).sum();
    let mut a_stack = Mat::zeros(total, n);
    let mut b_stack = Mat::zeros(m, total);
    let mut off = 0;
    for (a, b, w) in factors {
        if a.cols != n || b.rows != m || b.cols != a.rows {
            return Err(FedError::Linalg(format!(
                "cannot stack A {}x{} / B {}x{} with A {}x{} / B {}x{}",
                a.rows, a.cols, b.rows, b.cols, a0.rows, a0.cols, b0.rows, b0.cols
            )));
        }
        for i in 0..a.rows {
            for j in 0..n {
                a_stack.set(off + i, j, w * a.at(i, j));
            }
            for row in 0..m {
                b_stack.set(row, off + i, b.at(row, i));
            }
        }
        off += a.rows;
    }
    Ok((a_stack, b_stack))
}

/// Settings shared by FLoRA and FlexLoRA.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoraStrategyConfig {
    /// PEFT's lora_alpha; the scale is alpha / r.
    pub lora_alpha: f64,
    /// Rank per client (empty: every client uses the initial adapter's rank).
    pub ranks: Vec<usize>,
    /// Seed of FLoRA's fresh per-round factors.
    pub seed: u64,
}

impl Default for LoraStrategyConfig {
    fn default() -> Self {
        Self { lora_alpha: 16.0, ranks: Vec::new(), seed: 0 }
    }
}

impl LoraStrategyConfig {
    fn rank_of(&self, client: usize, default: usize) -> usize {
        if self.ranks.is_empty() { default } else { self.ranks[client % self.ranks.len()] }
    }
}

/// Suffix of the dense products s·B·A a secure sum of FlexLoRA's uploads adds up.
pub const PRODUCT_SUFFIX: &str = ".lora_product";

/// Each adapted layer of `params` as its dense product s·B·diag(g)·A (out x in, f64, named
/// `P.lora_product`, s = `alpha` / rank), or zeros when `zero`, then `params`' full tensors:
/// what clients of any rank can add up ([`crate::SecureSum::LoraProducts`]).
pub fn products(params: &ParamSet, alpha: f64, zero: bool) -> Result<ParamSet, FedError> {
    let mods = modules(params)?;
    if mods.is_empty() {
        return Err(FedError::Config("a sum of LoRA products needs LoRA factors".into()));
    }
    let mut out = ParamSet::new();
    for m in &mods {
        let data = if zero {
            vec![0.0; m.out_features * m.in_features]
        } else {
            let mut a = mat_of(params.require(&m.a())?)?;
            if m.gated {
                let g = params.require(&m.gate())?.to_f64_vec();
                for (r, gr) in g.iter().enumerate() {
                    for c in 0..m.in_features {
                        a.set(r, c, a.at(r, c) * gr);
                    }
                }
            }
            let b = mat_of(params.require(&m.b())?)?;
            let s = alpha / m.rank as f64;
            b.matmul(&a)?.data.into_iter().map(|v| s * v).collect()
        };
        out.insert(
            format!("{}{PRODUCT_SUFFIX}", m.key),
            vec![m.out_features, m.in_features],
            Role::Frozen,
            Data::F64(data),
        )?;
    }
    for (n, t) in params.iter().filter(|(_, t)| t.role() == Role::Full) {
        out.push(n, t.clone())?;
    }
    Ok(out)
}

/// Splits a parameter set into its LoRA part and its other (full, trainable) part.
fn split(params: &ParamSet) -> (ParamSet, ParamSet) {
    let lora = params.filter(|_, t| matches!(t.role(), Role::LoraA | Role::LoraB | Role::SoraGate));
    let other = params.filter(|_, t| t.role() == Role::Full);
    (lora, other)
}

fn weights(uploads: &[(usize, Upload)]) -> Result<Vec<f64>, FedError> {
    // u128: declared counts are u64 and their sum must not wrap.
    let total: u128 = uploads.iter().map(|(_, u)| u128::from(u.num_samples)).sum();
    if total == 0 {
        return Err(FedError::Protocol("every upload reports 0 samples".into()));
    }
    Ok(uploads.iter().map(|(_, u)| u.num_samples as f64 / total as f64).collect())
}

fn average_full(
    full: &mut ParamSet,
    uploads: &[(usize, Upload)],
    w: &[f64],
) -> Result<(), FedError> {
    if full.is_empty() {
        return Ok(());
    }
    let parts: Vec<ParamSet> = uploads
        .iter()
        .map(|(_, u)| u.params.filter(|_, t| t.role() == Role::Full).into_order(&full.spec(), ""))
        .collect::<Result<_, _>>()?;
    let refs: Vec<&ParamSet> = parts.iter().collect();
    covla_params::ops::weighted_sum(full, &refs, w)?;
    Ok(())
}

fn lora_spec(mods: &[LoraModule], rank: usize, dtype: DType) -> Vec<covla_params::TensorSpec> {
    mods.iter()
        .flat_map(|m| {
            [
                covla_params::TensorSpec {
                    name: m.a(),
                    shape: vec![rank, m.in_features],
                    dtype,
                    role: Role::LoraA,
                },
                covla_params::TensorSpec {
                    name: m.b(),
                    shape: vec![m.out_features, rank],
                    dtype,
                    role: Role::LoraB,
                },
            ]
        })
        .collect()
}

fn lora_dtype(init: &ParamSet, mods: &[LoraModule]) -> DType {
    mods.first().and_then(|m| init.get(&m.a())).map(|t| t.dtype()).unwrap_or(DType::F32)
}

/// FLoRA's server: merges the stacked client adapters into the dense base every round.
#[derive(Debug)]
pub struct FloraServer {
    cfg: LoraStrategyConfig,
    clients: Vec<ClientInfo>,
    mods: Vec<LoraModule>,
    /// Merged base weights (`P.weight`, frozen) of the adapted layers.
    base: ParamSet,
    /// Other trainable tensors, FedAvg-averaged.
    full: ParamSet,
    init_lora: ParamSet,
    dtype: DType,
    round: u64,
}

impl FloraServer {
    /// `init` holds the adapters (to learn the layout), their base weights and any full tensors.
    pub fn new(
        cfg: LoraStrategyConfig,
        init: &ParamSet,
        clients: Vec<ClientInfo>,
    ) -> Result<Self, FedError> {
        let mods = modules(init)?;
        if mods.is_empty() {
            return Err(FedError::Config(
                "flora needs LoRA factors in the initial parameters".into(),
            ));
        }
        let mut base = ParamSet::new();
        for m in &mods {
            let t = init.get(&m.base()).ok_or_else(|| {
                FedError::Config(format!(
                    "flora merges into the base, but `{}` is missing",
                    m.base()
                ))
            })?;
            if t.shape() != [m.out_features, m.in_features] {
                return Err(FedError::Config(format!(
                    "`{}` has shape {:?}, the adapter needs {:?}",
                    m.base(),
                    t.shape(),
                    [m.out_features, m.in_features]
                )));
            }
            base.insert(m.base(), t.shape().to_vec(), Role::Frozen, t.data().clone())?;
        }
        let (lora, full) = split(init);
        let full = full.filter(|n, _| !mods.iter().any(|m| m.base() == n));
        let dtype = lora_dtype(init, &mods);
        Ok(Self { cfg, clients, mods, base, full, init_lora: lora, dtype, round: 0 })
    }
}

impl ServerStrategy for FloraServer {
    fn name(&self) -> &'static str {
        "flora"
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
        let mut params = self.base.clone();
        for (n, t) in self.full.iter() {
            params.push(n, t.clone())?;
        }
        Ok(Broadcast { round: self.round, params, loss_scale: 1.0 })
    }
    fn broadcast_is_shared(&self) -> bool {
        true
    }
    fn weights_by_samples(&self) -> bool {
        true
    }
    fn upload_spec(&self, client: usize) -> Result<ParamSpec, FedError> {
        let rank = self.cfg.rank_of(client, self.mods[0].rank);
        let mut tensors = lora_spec(&self.mods, rank, self.dtype);
        tensors.extend(self.full.spec().tensors);
        Ok(ParamSpec { tensors })
    }
    fn aggregate(&mut self, uploads: Vec<(usize, Upload)>) -> Result<AggregateReport, FedError> {
        check_uploads(self, &uploads)?;
        let w = weights(&uploads)?;
        let mut report = AggregateReport {
            round: self.round,
            metrics: client_metrics(&uploads),
            ..Default::default()
        };
        let mut merged = self.base.clone();
        for m in &self.mods {
            let mut factors = Vec::with_capacity(uploads.len());
            for ((_, up), &wk) in uploads.iter().zip(&w) {
                let a = mat_of(up.params.require(&m.a())?)?;
                let b = mat_of(up.params.require(&m.b())?)?;
                let s = self.cfg.lora_alpha / a.rows as f64;
                factors.push((a, b, wk * s));
            }
            let (a_stack, b_stack) = stack(&factors)?;
            let delta = b_stack.matmul(&a_stack)?;
            let base = mat_of(merged.require(&m.base())?)?;
            let t = tensor_of(
                &base.add_scaled(1.0, &delta),
                vec![m.out_features, m.in_features],
                Role::Frozen,
                merged.require(&m.base())?.dtype(),
                &m.base(),
            )?;
            if let Some(dst) = merged.get_mut(&m.base()) {
                *dst = t;
            }
            report.metrics.insert("stacked_rank".into(), a_stack.rows as f64);
        }
        let mut full = self.full.clone();
        average_full(&mut full, &uploads, &w)?;
        self.base = merged;
        self.full = full;
        report.participants = uploads.iter().map(|(i, _)| *i).collect();
        self.round += 1;
        Ok(report)
    }
    fn global(&self) -> ParamSet {
        // The merged model with a zero adapter: loading it into a policy gives exactly W.
        let mut out = self.base.clone();
        for (n, t) in self.full.iter() {
            let _ = out.push(n, t.clone());
        }
        for (n, t) in self.init_lora.iter() {
            let mut z = t.clone();
            if t.role() == Role::LoraB {
                z = Tensor::new(
                    n,
                    t.shape().to_vec(),
                    Role::LoraB,
                    Data::zeros(t.dtype(), t.numel()),
                )
                .unwrap_or(z);
            }
            let _ = out.push(n, z);
        }
        out
    }
    fn state(&self) -> Result<StrategyState, FedError> {
        let mut st = StrategyState::default();
        st.sets.insert("base".into(), self.base.clone());
        st.sets.insert("full".into(), self.full.clone());
        st.scalars.insert("round".into(), self.round as f64);
        Ok(st)
    }
    fn restore(&mut self, st: &StrategyState) -> Result<(), FedError> {
        let base = st.set("base")?.clone().into_order(&self.base.spec(), " in restored base")?;
        let full = st
            .sets
            .get("full")
            .cloned()
            .unwrap_or_default()
            .into_order(&self.full.spec(), " in restored full")?;
        self.round = st.scalar("round")? as u64;
        self.base = base;
        self.full = full;
        Ok(())
    }
}

/// FLoRA's client: a fresh adapter every round on top of the merged base, fresh optimiser.
#[derive(Debug)]
pub struct FloraClient {
    cfg: LoraStrategyConfig,
    id: usize,
}

impl FloraClient {
    /// Client `id`.
    pub fn new(cfg: LoraStrategyConfig, id: usize) -> Self {
        Self { cfg, id }
    }
}

impl ClientStrategy for FloraClient {
    fn run_round(
        &mut self,
        bc: &Broadcast,
        trainer: &mut dyn LocalTrainer,
        steps: usize,
    ) -> Result<Upload, FedError> {
        let current = trainer.params().map_err(FedError::Train)?;
        let mods = modules(&current)?;
        let rank = self.cfg.rank_of(self.id, mods.first().map(|m| m.rank).unwrap_or(0));
        let mut rng = StdRng::seed_from_u64(
            self.cfg.seed
                ^ (bc.round.wrapping_mul(0x9E37_79B9_7F4A_7C15))
                ^ ((self.id as u64) << 32),
        );
        let mut load = bc.params.clone();
        for m in &mods {
            let dtype = current.require(&m.a())?.dtype();
            load.insert(
                m.a(),
                vec![rank, m.in_features],
                Role::LoraA,
                Data::from_f64(dtype, &kaiming_a(rank, m.in_features, &mut rng)),
            )?;
            load.insert(
                m.b(),
                vec![m.out_features, rank],
                Role::LoraB,
                Data::zeros(dtype, m.out_features * rank),
            )?;
        }
        trainer.load(&load).map_err(FedError::Train)?;
        trainer.reset_optimizer();
        let report = trainer
            .train(&LocalJob { steps, loss_scale: bc.loss_scale, prox: None })
            .map_err(FedError::Train)?;
        let params = trainer.params().map_err(FedError::Train)?;
        Ok(Upload {
            round: bc.round,
            params,
            num_samples: trainer.num_samples(),
            metrics: BTreeMap::from([("train_loss".into(), report.mean_loss)]),
        })
    }
    fn state(&self) -> Result<StrategyState, FedError> {
        Ok(StrategyState::default())
    }
    fn restore(&mut self, _state: &StrategyState) -> Result<(), FedError> {
        Ok(())
    }
}

/// Best rank-`r` factors of `s·B·A ≈ W` from an SVD of W: B = U_r·Σ_r / s, A = V_rᵀ.
pub fn svd_factors(svd: &Svd, rank: usize, scale: f64) -> (Mat, Mat) {
    let (m, n) = (svd.u.rows, svd.v.rows);
    let k = rank.min(svd.s.len());
    let mut a = Mat::zeros(rank, n);
    let mut b = Mat::zeros(m, rank);
    for j in 0..k {
        for col in 0..n {
            a.set(j, col, svd.v.at(col, j));
        }
        for row in 0..m {
            b.set(row, j, svd.u.at(row, j) * svd.s[j] / scale);
        }
    }
    (a, b)
}

/// FlexLoRA's server: W_g = Σ p_i s_i B_i A_i, SVD, each client gets its rank's best factors.
#[derive(Debug)]
pub struct FlexLoraServer {
    cfg: LoraStrategyConfig,
    clients: Vec<ClientInfo>,
    mods: Vec<LoraModule>,
    init_lora: ParamSet,
    full: ParamSet,
    /// Dense aggregated products, one per module (None before the first aggregation).
    dense: Option<Vec<Mat>>,
    svds: Option<Vec<Svd>>,
    dtype: DType,
    round: u64,
}

impl FlexLoraServer {
    /// `init` holds the initial adapters (the largest rank any client uses) and full tensors.
    pub fn new(
        cfg: LoraStrategyConfig,
        init: &ParamSet,
        clients: Vec<ClientInfo>,
    ) -> Result<Self, FedError> {
        let mods = modules(init)?;
        let Some(first) = mods.first() else {
            return Err(FedError::Config(
                "flexlora needs LoRA factors in the initial parameters".into(),
            ));
        };
        for c in 0..clients.len() {
            let r = cfg.rank_of(c, first.rank);
            if r == 0 || mods.iter().any(|m| r > m.rank || r > m.in_features.min(m.out_features)) {
                return Err(FedError::Config(format!(
                    "client {c}'s rank {r} exceeds the initial adapter's rank or the layer size"
                )));
            }
        }
        let (lora, full) = split(init);
        let full = full.filter(|n, _| !mods.iter().any(|m| m.base() == n));
        let dtype = lora_dtype(init, &mods);
        Ok(Self {
            cfg,
            clients,
            mods,
            init_lora: lora,
            full,
            dense: None,
            svds: None,
            dtype,
            round: 0,
        })
    }

    /// The dense aggregated products of the last round.
    pub fn dense(&self) -> Option<&[Mat]> {
        self.dense.as_deref()
    }

    /// Ends a round on its aggregated products and full tensors: the SVDs every client's
    /// factors are cut from, and the energy the largest rank keeps.
    fn commit(
        &mut self,
        dense: Vec<Mat>,
        full: ParamSet,
        uploads: &[(usize, Upload)],
    ) -> Result<AggregateReport, FedError> {
        let max_rank = (0..self.clients.len())
            .map(|c| self.cfg.rank_of(c, self.mods[0].rank))
            .max()
            .unwrap_or(0);
        let mut svds = Vec::with_capacity(dense.len());
        let (mut kept, mut energy) = (0.0, 0.0);
        for wg in &dense {
            let svd = wg.svd()?;
            energy += svd.s.iter().map(|x| x * x).sum::<f64>();
            kept += svd.s.iter().take(max_rank).map(|x| x * x).sum::<f64>();
            svds.push(svd);
        }
        let mut report = AggregateReport {
            round: self.round,
            metrics: client_metrics(uploads),
            ..Default::default()
        };
        self.full = full;
        self.dense = Some(dense);
        self.svds = Some(svds);
        report.participants = uploads.iter().map(|(i, _)| *i).collect();
        report
            .metrics
            .insert("svd_energy_kept".into(), if energy > 0.0 { kept / energy } else { 1.0 });
        self.round += 1;
        Ok(report)
    }

    fn factors_for(&self, client: usize) -> Result<ParamSet, FedError> {
        let rank = self.cfg.rank_of(client, self.mods[0].rank);
        let scale = self.cfg.lora_alpha / rank as f64;
        let mut out = ParamSet::new();
        for (i, m) in self.mods.iter().enumerate() {
            let (a, b) = match &self.svds {
                Some(svds) => svd_factors(&svds[i], rank, scale),
                None => {
                    // Round 0: the initial adapter cut to this client's rank.
                    let a0 = mat_of(self.init_lora.require(&m.a())?)?;
                    let b0 = mat_of(self.init_lora.require(&m.b())?)?;
                    let a = Mat::from_vec(
                        rank,
                        m.in_features,
                        a0.data[..rank * m.in_features].to_vec(),
                    )?;
                    let mut b = Mat::zeros(m.out_features, rank);
                    for r in 0..m.out_features {
                        for j in 0..rank {
                            b.set(r, j, b0.at(r, j));
                        }
                    }
                    (a, b)
                }
            };
            out.push(
                m.a(),
                tensor_of(&a, vec![rank, m.in_features], Role::LoraA, self.dtype, &m.a())?,
            )?;
            out.push(
                m.b(),
                tensor_of(&b, vec![m.out_features, rank], Role::LoraB, self.dtype, &m.b())?,
            )?;
        }
        for (n, t) in self.full.iter() {
            out.push(n, t.clone())?;
        }
        Ok(out)
    }
}

impl ServerStrategy for FlexLoraServer {
    fn name(&self) -> &'static str {
        "flexlora"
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
        Ok(Broadcast { round: self.round, params: self.factors_for(client)?, loss_scale: 1.0 })
    }
    fn weights_by_samples(&self) -> bool {
        true
    }
    fn upload_spec(&self, client: usize) -> Result<ParamSpec, FedError> {
        let rank = self.cfg.rank_of(client, self.mods[0].rank);
        let mut tensors = lora_spec(&self.mods, rank, self.dtype);
        tensors.extend(self.full.spec().tensors);
        Ok(ParamSpec { tensors })
    }
    fn secure_sum(&self) -> SecureSum {
        SecureSum::LoraProducts { alpha: self.cfg.lora_alpha }
    }
    fn aggregate(&mut self, uploads: Vec<(usize, Upload)>) -> Result<AggregateReport, FedError> {
        check_uploads(self, &uploads)?;
        let w = weights(&uploads)?;
        let mut dense = Vec::with_capacity(self.mods.len());
        for m in &self.mods {
            let mut wg = Mat::zeros(m.out_features, m.in_features);
            for ((_, up), &wk) in uploads.iter().zip(&w) {
                let a = mat_of(up.params.require(&m.a())?)?;
                let b = mat_of(up.params.require(&m.b())?)?;
                let s = self.cfg.lora_alpha / a.rows as f64;
                wg = wg.add_scaled(wk * s, &b.matmul(&a)?);
            }
            dense.push(wg);
        }
        let mut full = self.full.clone();
        average_full(&mut full, &uploads, &w)?;
        self.commit(dense, full, &uploads)
    }
    /// The decoded mean already is Σ p_i s_i B_i A_i and the full tensors' mean: the SVD
    /// runs on it directly.
    fn aggregate_summed(
        &mut self,
        uploads: Vec<(usize, Upload)>,
    ) -> Result<AggregateReport, FedError> {
        let spec = self.secure_sum().reference(&self.global())?.spec();
        let Some((_, first)) = uploads.first() else {
            return Err(FedError::Protocol("a round needs at least one upload".into()));
        };
        for (i, up) in &uploads {
            up.params.check_layout(&spec, " (secure mean)")?;
            if up.params != first.params || up.round != self.round {
                return Err(FedError::Protocol(format!(
                    "secure mean of client {i}: every upload must carry the round's one mean"
                )));
            }
        }
        first.params.check_finite()?;
        let mut dense = Vec::with_capacity(self.mods.len());
        for m in &self.mods {
            dense.push(mat_of(first.params.require(&format!("{}{PRODUCT_SUFFIX}", m.key))?)?);
        }
        let full = first
            .params
            .filter(|_, t| t.role() == Role::Full)
            .into_order(&self.full.spec(), " (secure mean)")?;
        self.commit(dense, full, &uploads)
    }
    fn global(&self) -> ParamSet {
        // The largest rank's factors: the best approximation any client receives.
        let best = (0..self.clients.len())
            .max_by_key(|&c| self.cfg.rank_of(c, self.mods[0].rank))
            .unwrap_or(0);
        self.factors_for(best).unwrap_or_else(|_| self.init_lora.clone())
    }
    fn state(&self) -> Result<StrategyState, FedError> {
        let mut st = StrategyState::default();
        st.sets.insert("full".into(), self.full.clone());
        if let Some(dense) = &self.dense {
            let mut d = ParamSet::new();
            for (m, w) in self.mods.iter().zip(dense) {
                d.insert(
                    m.key.clone(),
                    vec![w.rows, w.cols],
                    Role::Frozen,
                    Data::F64(w.data.clone()),
                )?;
            }
            st.sets.insert("dense".into(), d);
        }
        st.scalars.insert("round".into(), self.round as f64);
        Ok(st)
    }
    fn restore(&mut self, st: &StrategyState) -> Result<(), FedError> {
        let full = st
            .sets
            .get("full")
            .cloned()
            .unwrap_or_default()
            .into_order(&self.full.spec(), " in restored full")?;
        let (dense, svds) = match st.sets.get("dense") {
            None => (None, None),
            Some(d) => {
                let mut dense = Vec::new();
                let mut svds = Vec::new();
                for m in &self.mods {
                    let w = mat_of(d.require(&m.key)?)?;
                    if (w.rows, w.cols) != (m.out_features, m.in_features) {
                        return Err(FedError::Protocol(format!(
                            "restored product of `{}` has the wrong shape",
                            m.key
                        )));
                    }
                    svds.push(w.svd()?);
                    dense.push(w);
                }
                (Some(dense), Some(svds))
            }
        };
        self.round = st.scalar("round")? as u64;
        self.full = full;
        self.dense = dense;
        self.svds = svds;
        Ok(())
    }
}

/// FlexLoRA's client: warm-starts from the server's factors, fresh optimiser, no base change.
#[derive(Debug, Default)]
pub struct FlexLoraClient;

impl ClientStrategy for FlexLoraClient {
    fn run_round(
        &mut self,
        bc: &Broadcast,
        trainer: &mut dyn LocalTrainer,
        steps: usize,
    ) -> Result<Upload, FedError> {
        trainer.load(&bc.params).map_err(FedError::Train)?;
        trainer.reset_optimizer();
        let report = trainer
            .train(&LocalJob { steps, loss_scale: bc.loss_scale, prox: None })
            .map_err(FedError::Train)?;
        let params = trainer
            .params()
            .map_err(FedError::Train)?
            .into_order(&bc.params.spec(), " in the trainer's parameters")?;
        Ok(Upload {
            round: bc.round,
            params,
            num_samples: trainer.num_samples(),
            metrics: BTreeMap::from([("train_loss".into(), report.mean_loss)]),
        })
    }
    fn state(&self) -> Result<StrategyState, FedError> {
        Ok(StrategyState::default())
    }
    fn restore(&mut self, _state: &StrategyState) -> Result<(), FedError> {
        Ok(())
    }
}

/// A SoRA adapter with its zero-gate ranks removed.
#[derive(Debug, Clone)]
pub struct Pruned {
    /// Compact LoRA: per module A' (r' x in) and B' = B·diag(g) restricted (out x r'); no gates.
    pub params: ParamSet,
    /// Kept rank per module key.
    pub ranks: BTreeMap<String, usize>,
    /// Adapter elements before and after.
    pub numel_before: usize,
    /// Adapter elements after pruning.
    pub numel_after: usize,
}

/// Drops the ranks whose gate is exactly zero and folds the gates into B, so that
/// s·B'·A' equals s·B·diag(g)·A (s = lora_alpha / original rank is unchanged: exporters must
/// write a per-module alpha of s·r'). Non-LoRA tensors pass through.
pub fn prune(params: &ParamSet) -> Result<Pruned, FedError> {
    let mods = modules(params)?;
    let mut out = ParamSet::new();
    let mut ranks = BTreeMap::new();
    let mut before = 0;
    let mut after = 0;
    let lora_names: std::collections::HashSet<String> =
        mods.iter().flat_map(|m| [m.a(), m.b(), m.gate()]).collect();
    for (n, t) in params.iter() {
        if !lora_names.contains(n) {
            out.push(n, t.clone())?;
        }
    }
    for m in &mods {
        let a = mat_of(params.require(&m.a())?)?;
        let b = mat_of(params.require(&m.b())?)?;
        let dtype = params.require(&m.a())?.dtype();
        let gate =
            if m.gated { params.require(&m.gate())?.to_f64_vec() } else { vec![1.0; m.rank] };
        let keep: Vec<usize> = (0..m.rank).filter(|&j| gate[j] != 0.0).collect();
        let r = keep.len();
        let mut a2 = Mat::zeros(r, m.in_features);
        let mut b2 = Mat::zeros(m.out_features, r);
        for (jj, &j) in keep.iter().enumerate() {
            for c in 0..m.in_features {
                a2.set(jj, c, a.at(j, c));
            }
            for row in 0..m.out_features {
                b2.set(row, jj, b.at(row, j) * gate[j]);
            }
        }
        before += m.rank * (m.in_features + m.out_features) + if m.gated { m.rank } else { 0 };
        after += r * (m.in_features + m.out_features);
        out.push(m.a(), tensor_of(&a2, vec![r, m.in_features], Role::LoraA, dtype, &m.a())?)?;
        out.push(
            m.b(),
            tensor_of(
                &b2,
                vec![m.out_features, r],
                Role::LoraB,
                params.require(&m.b())?.dtype(),
                &m.b(),
            )?,
        )?;
        ranks.insert(m.key.clone(), r);
    }
    Ok(Pruned { params: out, ranks, numel_before: before, numel_after: after })
}
