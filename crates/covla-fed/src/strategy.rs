use covla_params::{ParamSet, ParamSpec};

use crate::{
    AggregateReport, Broadcast, ClientInfo, FedError, LocalTrainer, StrategyState, Upload,
};

/// The server half of a strategy: holds the global state, answers broadcasts, aggregates.
pub trait ServerStrategy: Send {
    /// Short name (`co_vla`, `fedavg`, ...).
    fn name(&self) -> &'static str;
    /// Number of clients the federation was built for.
    fn num_clients(&self) -> usize;
    /// What `client` declared when the federation was built (its sample count, the most its
    /// uploads may claim).
    fn client_info(&self, client: usize) -> Option<&ClientInfo>;
    /// Rounds aggregated so far (the round the next broadcast belongs to).
    fn round(&self) -> u64;
    /// The message for `client` this round.
    fn broadcast(&self, client: usize) -> Result<Broadcast, FedError>;
    /// Whether `broadcast` gives every client the same message this round, so that a
    /// transport may build, encode and hold it once for all of them.
    fn broadcast_is_shared(&self) -> bool {
        false
    }
    /// Whether the round's mean weighs each upload by its sample count (FedAvg's), rather
    /// than equally (Co-VLA's z-update); a rule that replaces the uploads by their mean
    /// (secure aggregation) must weigh as the strategy would.
    fn weights_by_samples(&self) -> bool {
        false
    }
    /// The layout `client`'s upload must have this round.
    fn upload_spec(&self, client: usize) -> Result<ParamSpec, FedError>;
    /// What a secure sum adds up for this strategy (the uploads' differences from the global
    /// model, or FlexLoRA's dense products).
    fn secure_sum(&self) -> SecureSum {
        SecureSum::Difference
    }
    /// Aggregates the uploads of the clients that took part. All uploads are validated first;
    /// on any error nothing changes.
    fn aggregate(&mut self, uploads: Vec<(usize, Upload)>) -> Result<AggregateReport, FedError>;
    /// Aggregates a round from what secure aggregation reveals: every upload (one per
    /// participant, with its metrics) carries the round's weighted mean in the layout of
    /// [`SecureSum::reference`] of the global model. The mean rules aggregate the mean as
    /// every client's upload, which is the default.
    fn aggregate_summed(
        &mut self,
        uploads: Vec<(usize, Upload)>,
    ) -> Result<AggregateReport, FedError> {
        self.aggregate(uploads)
    }
    /// The model to evaluate now (Co-VLA's z, FedAvg's global, FLoRA's merged base).
    fn global(&self) -> covla_params::ParamSet;
    /// Everything that persists between rounds.
    fn state(&self) -> Result<StrategyState, FedError>;
    /// Restores [`ServerStrategy::state`] output.
    fn restore(&mut self, state: &StrategyState) -> Result<(), FedError>;
    /// Forgets `client` for the rest of the run (its credential was revoked): whatever the
    /// strategy keeps of it leaves the aggregate and the state. True when something was
    /// dropped; the default keeps nothing per client beyond a round, so there is nothing to
    /// purge.
    fn retire(&mut self, client: usize) -> Result<bool, FedError> {
        known_client(client, self.num_clients())?;
        Ok(false)
    }
}

/// The client half of a strategy: holds per-client state (duals, relaxed iterates, ranks).
pub trait ClientStrategy: Send {
    /// Runs one round: reads the broadcast, drives local training, returns the upload.
    fn run_round(
        &mut self,
        broadcast: &Broadcast,
        trainer: &mut dyn LocalTrainer,
        steps: usize,
    ) -> Result<Upload, FedError>;
    /// Everything that persists between rounds on this client (not the trainer's own state).
    fn state(&self) -> Result<StrategyState, FedError>;
    /// Restores [`ClientStrategy::state`] output.
    fn restore(&mut self, state: &StrategyState) -> Result<(), FedError>;
}

/// What a round's secure sum adds up, taken by each client from its upload and the broadcast
/// it trained from, as a difference from a reference that every client of the round shares.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SecureSum {
    /// The upload's difference from the one global model every client received (the mean
    /// rules: Co-VLA's z-update, FedAvg's weighted mean, DiLoCo's outer gradient).
    Difference,
    /// FlexLoRA's: each adapted layer's dense product s·B·A (s = `alpha` / rank), the sum
    /// its server's SVD needs, then the full tensors. The products' reference is zero, since
    /// clients of different ranks receive different factors; the full tensors' is the
    /// broadcast's, which every client shares.
    LoraProducts {
        /// LoRA's alpha.
        alpha: f64,
    },
}

impl SecureSum {
    /// What a client masks for its upload `params`, before its reference is subtracted.
    pub fn summand(&self, params: &ParamSet) -> Result<ParamSet, FedError> {
        match self {
            SecureSum::Difference => Ok(params.clone()),
            SecureSum::LoraProducts { alpha } => crate::lora::products(params, *alpha, false),
        }
    }

    /// The reference of a round whose broadcast carried `params`: the same for every client
    /// of the round, and the layout of the summands and of the decoded mean.
    pub fn reference(&self, params: &ParamSet) -> Result<ParamSet, FedError> {
        match self {
            SecureSum::Difference => Ok(params.clone()),
            SecureSum::LoraProducts { alpha } => crate::lora::products(params, *alpha, true),
        }
    }

    /// `params`' summand in `reference`'s tensor order, flat; an error naming `client` when
    /// its layout is another (FLoRA's stacked ranks, per-client ranks under the mean rules).
    pub fn flat_summand(
        &self,
        params: &ParamSet,
        reference: &ParamSpec,
        client: usize,
    ) -> Result<Vec<f64>, FedError> {
        let s = self.summand(params)?;
        let s = s.into_order(reference, "").map_err(|e| FedError::Rejected {
            client,
            reason: format!(
                "a secure sum adds uploads of one layout, and this one differs from the \
                 round's reference: {e}"
            ),
        })?;
        Ok(s.to_flat_f64())
    }
}

/// A server strategy as a deployment under secure aggregation drives it: the transport hands
/// it what the server learns, every survivor's upload being the round's decoded mean
/// ([`ServerStrategy::aggregate_summed`]), in the layout of [`SecureSum::reference`].
pub struct SummedServer(Box<dyn ServerStrategy>, ParamSpec);

impl SummedServer {
    /// `inner` fed the secure mean; the mean's layout is fixed for the run, so it is derived
    /// once here rather than for every upload.
    pub fn new(inner: Box<dyn ServerStrategy>) -> Result<Self, FedError> {
        let spec = inner.secure_sum().reference(&inner.global())?.spec();
        Ok(Self(inner, spec))
    }
}

impl ServerStrategy for SummedServer {
    fn name(&self) -> &'static str {
        self.0.name()
    }
    fn num_clients(&self) -> usize {
        self.0.num_clients()
    }
    fn client_info(&self, client: usize) -> Option<&ClientInfo> {
        self.0.client_info(client)
    }
    fn round(&self) -> u64 {
        self.0.round()
    }
    fn broadcast(&self, client: usize) -> Result<Broadcast, FedError> {
        self.0.broadcast(client)
    }
    fn broadcast_is_shared(&self) -> bool {
        self.0.broadcast_is_shared()
    }
    fn weights_by_samples(&self) -> bool {
        self.0.weights_by_samples()
    }
    fn upload_spec(&self, client: usize) -> Result<ParamSpec, FedError> {
        known_client(client, self.0.num_clients())?;
        Ok(self.1.clone())
    }
    fn secure_sum(&self) -> SecureSum {
        self.0.secure_sum()
    }
    fn aggregate(&mut self, uploads: Vec<(usize, Upload)>) -> Result<AggregateReport, FedError> {
        self.0.aggregate_summed(uploads)
    }
    fn global(&self) -> ParamSet {
        self.0.global()
    }
    fn state(&self) -> Result<StrategyState, FedError> {
        self.0.state()
    }
    fn restore(&mut self, state: &StrategyState) -> Result<(), FedError> {
        self.0.restore(state)
    }
    fn retire(&mut self, client: usize) -> Result<bool, FedError> {
        self.0.retire(client)
    }
}

/// Fails unless `client` is one of the federation's `n` clients.
pub fn known_client(client: usize, n: usize) -> Result<(), FedError> {
    if client >= n {
        return Err(FedError::Protocol(format!("no client {client} (federation has {n})")));
    }
    Ok(())
}

/// Validates a round's uploads before any state changes: known and distinct clients, the
/// round number, the layout the server expects from each, finite values.
pub fn check_uploads(
    server: &dyn ServerStrategy,
    uploads: &[(usize, Upload)],
) -> Result<(), FedError> {
    check_upload_headers(server, uploads)?;
    // Uploads of one layout (every full-model strategy) are scanned side by side in one pass;
    // the per-upload scan runs when layouts differ or to name the culprit.
    let sets: Vec<&covla_params::ParamSet> = uploads.iter().map(|(_, up)| &up.params).collect();
    let one_layout = sets.windows(2).all(|w| w[0].same_layout(w[1]));
    if one_layout && covla_params::ops::all_sets_finite(&sets).unwrap_or(false) {
        return Ok(());
    }
    match first_nonfinite_upload(uploads.iter().map(|(i, up)| (*i, &up.params))) {
        Some(e) => Err(e),
        None => Ok(()),
    }
}

/// [`check_uploads`] without the scan of every value for NaN and infinity, for servers that
/// check finiteness inside their aggregation pass (and fall back to
/// [`first_nonfinite_upload`] to name the culprit).
pub fn check_upload_headers(
    server: &dyn ServerStrategy,
    uploads: &[(usize, Upload)],
) -> Result<(), FedError> {
    let n = server.num_clients();
    let mut seen = vec![false; n];
    for (client, up) in uploads {
        let client = *client;
        let reject = |reason: String| FedError::Rejected { client, reason };
        if client >= n {
            return Err(reject(format!("unknown client (federation has {n})")));
        }
        if std::mem::replace(&mut seen[client], true) {
            return Err(reject("second upload in the same round".into()));
        }
        if up.round != server.round() {
            return Err(reject(format!(
                "upload is for round {}, the server is at round {}",
                up.round,
                server.round()
            )));
        }
        // Sample counts weight the means: a client may not claim more than it declared when the
        // federation was built (a hostile 1e15 would otherwise take over the global model).
        let declared = server.client_info(client).map_or(0, |c| c.num_samples);
        if up.num_samples > declared {
            return Err(reject(format!(
                "upload claims {} samples, the client declared {declared} when it joined",
                up.num_samples
            )));
        }
        let spec = server.upload_spec(client)?;
        up.params.check_layout(&spec, "").map_err(|e| reject(e.to_string()))?;
        if let Some((k, v)) = up.metrics.iter().find(|(_, v)| !v.is_finite()) {
            return Err(reject(format!("metric `{k}` is not finite ({v})")));
        }
    }
    if uploads.is_empty() {
        return Err(FedError::Protocol("a round needs at least one upload".into()));
    }
    Ok(())
}

/// The rejection of the first upload holding a NaN or infinity, if any.
pub fn first_nonfinite_upload<'a>(
    uploads: impl IntoIterator<Item = (usize, &'a covla_params::ParamSet)>,
) -> Option<FedError> {
    uploads.into_iter().find_map(|(client, p)| {
        p.check_finite().err().map(|e| FedError::Rejected { client, reason: e.to_string() })
    })
}

/// Puts every upload in the global model's tensor order and returns the global model flat
/// (what rules that work around the global model need); an error starting with `why` when a
/// client's upload layout is not the global model's (FLoRA's stacked ranks, per-client ranks).
pub fn align_to_global(
    inner: &dyn ServerStrategy,
    uploads: &mut [(usize, Upload)],
    why: &str,
) -> Result<Vec<f64>, FedError> {
    let spec: ParamSpec = inner.global().spec();
    for (i, up) in uploads.iter_mut() {
        if inner.upload_spec(*i)? != spec {
            return Err(FedError::Config(format!(
                "{why}, but {} uploads another layout (FLoRA's stacked ranks or per-client \
                 ranks)",
                inner.name()
            )));
        }
        let p = std::mem::take(&mut up.params);
        up.params = p.into_order(&spec, "")?;
    }
    Ok(inner.global().into_order(&spec, " (global model)")?.to_flat_f64())
}

/// A rule run on a round's validated uploads before the wrapped strategy aggregates them
/// (robust aggregation, differential privacy).
pub trait UploadRule: Send {
    /// Rewrites `uploads` in place (or refuses the round, before any state changes); returns
    /// scalars for the round's report.
    fn apply(
        &self,
        inner: &dyn ServerStrategy,
        uploads: &mut [(usize, Upload)],
    ) -> Result<std::collections::BTreeMap<String, f64>, FedError>;
    /// Whether `apply` leaves every upload as the round's secure mean, for
    /// [`ServerStrategy::aggregate_summed`] (secure aggregation's rule).
    fn yields_secure_mean(&self) -> bool {
        false
    }
}

/// A server strategy with an [`UploadRule`] in front of its aggregation; everything else is
/// the inner strategy's.
pub struct RuledServer<R> {
    pub(crate) inner: Box<dyn ServerStrategy>,
    pub(crate) rule: R,
}

impl<R: UploadRule> RuledServer<R> {
    /// `inner` behind `rule` (the rule's own constructors validate their settings first).
    pub fn with_rule(inner: Box<dyn ServerStrategy>, rule: R) -> Self {
        Self { inner, rule }
    }
}

impl<R: UploadRule> ServerStrategy for RuledServer<R> {
    fn name(&self) -> &'static str {
        self.inner.name()
    }

    fn num_clients(&self) -> usize {
        self.inner.num_clients()
    }

    fn client_info(&self, client: usize) -> Option<&ClientInfo> {
        self.inner.client_info(client)
    }

    fn round(&self) -> u64 {
        self.inner.round()
    }

    fn broadcast(&self, client: usize) -> Result<Broadcast, FedError> {
        self.inner.broadcast(client)
    }

    fn broadcast_is_shared(&self) -> bool {
        self.inner.broadcast_is_shared()
    }

    fn weights_by_samples(&self) -> bool {
        self.inner.weights_by_samples()
    }

    fn upload_spec(&self, client: usize) -> Result<ParamSpec, FedError> {
        self.inner.upload_spec(client)
    }

    /// Validates every upload (known clients, round, layout, finite values) before the rule
    /// reads them; the inner strategy validates again and commits only on success.
    fn aggregate(
        &mut self,
        mut uploads: Vec<(usize, Upload)>,
    ) -> Result<AggregateReport, FedError> {
        check_uploads(self.inner.as_ref(), &uploads)?;
        let metrics = self.rule.apply(self.inner.as_ref(), &mut uploads)?;
        let mut report = if self.rule.yields_secure_mean() {
            self.inner.aggregate_summed(uploads)?
        } else {
            self.inner.aggregate(uploads)?
        };
        report.metrics.extend(metrics);
        Ok(report)
    }

    /// Refused: the rule reads each client's upload, which a secure mean from a transport
    /// no longer holds.
    fn aggregate_summed(
        &mut self,
        _uploads: Vec<(usize, Upload)>,
    ) -> Result<AggregateReport, FedError> {
        Err(FedError::Config(format!(
            "{}'s upload rule reads each client's upload; a secure sum reveals only their mean",
            self.inner.name()
        )))
    }

    fn secure_sum(&self) -> SecureSum {
        self.inner.secure_sum()
    }

    fn global(&self) -> ParamSet {
        self.inner.global()
    }

    fn state(&self) -> Result<StrategyState, FedError> {
        self.inner.state()
    }

    fn restore(&mut self, state: &StrategyState) -> Result<(), FedError> {
        self.inner.restore(state)
    }

    fn retire(&mut self, client: usize) -> Result<bool, FedError> {
        self.inner.retire(client)
    }
}
