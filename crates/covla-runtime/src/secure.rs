//! Secure aggregation in a deployment: the phases of `covla_secagg::session` carried as hub
//! tasks, on the server ([`GrpcTransport`]'s exchange) and on the client ([`ClientPhases`]).
//!
//! One strategy round takes up to [`MAX_ATTEMPTS`] attempts of four hub rounds each, numbered
//! in the block of [`hub_round`]: keys, shares, training (whose upload is the masked input),
//! unmasking. The session id of an attempt is its keys phase's hub round, so every attempt
//! of every round masks afresh. An attempt starts again (with fresh keys, once the round's
//! clients are back or after a pause) when
//! - fewer than two clients answer the keys phase, or someone who sent keys sends no shares
//!   (the others would mask against a key nobody can rebuild);
//! - fewer masked inputs than the threshold arrive, or fewer unmasking answers;
//! - the keys repeat (a client replaying another's), or the unmasking answers do not rebuild
//!   the committed secrets (an answer altered in transit or by a hostile client).
//!
//! Clients whose masked input is missing are dropped and their pair masks removed from the
//! others' with the shares the survivors hold. Each client starts the training of a repeated
//! attempt from the state the server holds from it (the task's base round), so an attempt
//! that failed leaves no trace in the model.
//!
//! The server learns the sum of the survivors' clipped differences from the broadcast
//! global model (FlexLoRA's: of their dense products s·B·A, [`covla_fed::SecureSum`]), and
//! turns every survivor's upload into the global model plus their mean, which is what the
//! simulation's `covla_secagg::rule` does; with the same clients the
//! deployed model is bit-identical to the simulated one. The clients' scalar metrics
//! (losses, timings, the count of clipped values) still travel in the clear.

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant, SystemTime};

use bytes::Bytes;
use covla_fed::privacy::DpConfig;
use covla_fed::{Broadcast, ParamSet, SecureSum, Upload};
use covla_net::{NetError, Received, Task, TaskKind};
use covla_params::st::Limits;
use covla_secagg::rule::{NoiseShare, SecAggConfig, mean_around, prepare};
use covla_secagg::session::{self, ClientSession, ServerSession};

use crate::deploy::GrpcTransport;
use crate::protocol::{ResultMsg, TaskMsg, decode_broadcast, encode_upload};
use crate::{Result, RuntimeError};

/// Attempts of one round before it fails.
pub const MAX_ATTEMPTS: u64 = 4;

/// Hub rounds per strategy round: four phases per attempt.
const BLOCK: u64 = 4 * MAX_ATTEMPTS;

/// The hub round of `phase` (1 keys, 2 shares, 3 training, 4 unmasking) of `attempt` of
/// strategy round `round`.
pub fn hub_round(round: u64, attempt: u64, phase: u64) -> u64 {
    round * BLOCK + attempt * 4 + phase
}

/// The strategy round whose attempt hub round `hub` (at least 1) belongs to.
pub fn strategy_round(hub: u64) -> u64 {
    hub.saturating_sub(1) / BLOCK
}

/// Longest wait for the keys, shares or unmasking answers (they take milliseconds; the
/// training phase has the round's deadline).
const PHASE_DEADLINE: Duration = Duration::from_secs(60);

type Outcome = Vec<(usize, std::result::Result<ResultMsg, String>)>;

/// Why an attempt did not aggregate (the round is tried again), or why the round fails.
enum Attempt {
    Retry(String),
    Fatal(RuntimeError),
}

impl From<RuntimeError> for Attempt {
    fn from(e: RuntimeError) -> Self {
        Attempt::Fatal(e)
    }
}

fn secagg_err(context: &str) -> impl Fn(covla_secagg::SecAggError) -> RuntimeError + '_ {
    move |e| RuntimeError::Protocol(format!("{context}: {e}"))
}

impl GrpcTransport<'_> {
    /// One strategy round under secure aggregation (see the module docs).
    pub(crate) fn exchange_secure(
        &mut self,
        round: u64,
        tasks: Vec<(usize, TaskMsg)>,
        config: &SecAggConfig,
    ) -> Result<Outcome> {
        let z = reference_of(&tasks, self.secure_sum)?;
        let asked: Vec<usize> = tasks.iter().map(|(i, _)| *i).collect();
        let tasks: BTreeMap<usize, TaskMsg> = tasks.into_iter().collect();
        let mut reasons = Vec::new();
        // Clients that sent invalid keys, shares or unmasking answers: left out of the round's
        // later attempts, so one hostile client cannot spend them all.
        let mut excluded = BTreeSet::new();
        for attempt in 0..MAX_ATTEMPTS {
            if attempt > 0 {
                self.wait_for_return(&asked);
            }
            match self.attempt(round, attempt, &tasks, &z, config, &mut excluded) {
                Ok(out) => {
                    self.phase_metrics.insert("secagg_attempts".into(), (attempt + 1) as f64);
                    return Ok(out);
                }
                Err(Attempt::Retry(why)) => {
                    tracing::warn!(round, attempt, %why, "secure aggregation: retrying the round");
                    reasons.push(format!("attempt {}: {why}", attempt + 1));
                }
                Err(Attempt::Fatal(e)) => return Err(e),
            }
        }
        let why =
            format!("secure aggregation failed {MAX_ATTEMPTS} times ({})", reasons.join("; "));
        Ok(asked.into_iter().map(|i| (i, Err(why.clone()))).collect())
    }

    /// Waits (at most a phase's deadline) for the round's clients to be connected again.
    fn wait_for_return(&self, asked: &[usize]) {
        let until = Instant::now() + PHASE_DEADLINE.min(self.deadline);
        while Instant::now() < until && self.connected(asked.iter().copied()).len() < asked.len() {
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Dispatches one phase's tasks (client index -> task) and collects what arrives.
    fn phase(
        &self,
        hr: u64,
        deadline: SystemTime,
        tasks: Vec<(usize, Task)>,
    ) -> Result<BTreeMap<usize, Received>> {
        let mut by_id = BTreeMap::new();
        let mut dispatch = Vec::with_capacity(tasks.len());
        for (i, t) in tasks {
            let id = self.ids.get(i).cloned().ok_or_else(|| {
                RuntimeError::Protocol(format!(
                    "task for client {i}, the registry has {}",
                    self.ids.len()
                ))
            })?;
            by_id.insert(id.clone(), i);
            dispatch.push((id, t));
        }
        let net = |e: NetError| RuntimeError::Protocol(format!("hub round {hr}: {e}"));
        self.server.dispatch(hr, dispatch).map_err(net)?;
        let got = self.server.collect(hr, deadline, 0).map_err(net)?;
        Ok(got.into_iter().filter_map(|(id, r)| by_id.get(&id).map(|&i| (i, r))).collect())
    }

    fn task(&self, i: usize, kind: TaskKind, deadline: SystemTime, secagg: Vec<u8>) -> Task {
        Task {
            kind,
            steps: 0,
            deadline,
            payload: Bytes::new(),
            slot: i as u64,
            base_round: self.client_rounds.get(&i).copied().unwrap_or(0),
            secagg: Bytes::from(secagg),
        }
    }

    fn attempt(
        &mut self,
        round: u64,
        attempt: u64,
        tasks: &BTreeMap<usize, TaskMsg>,
        z: &covla_params::ParamSet,
        config: &SecAggConfig,
        excluded: &mut BTreeSet<usize>,
    ) -> std::result::Result<Outcome, Attempt> {
        let retry = |m: String| Err(Attempt::Retry(m));
        if let Some((dp, acc)) = &self.dp {
            acc.check_budget(dp, self.dp_releases).map_err(|e| Attempt::Fatal(e.into()))?;
        }
        let short = SystemTime::now() + PHASE_DEADLINE.min(self.deadline);
        let live = self.connected(tasks.keys().copied().filter(|i| !excluded.contains(i)));
        if live.len() < 2 {
            return retry(format!("{} client(s) connected, two needed", live.len()));
        }
        // Keys.
        let t = Instant::now();
        let session_id = hub_round(round, attempt, 1);
        let begin = session::begin(session_id);
        let keys_tasks =
            live.iter().map(|&i| (i, self.task(i, TaskKind::SecAggKeys, short, begin.clone())));
        let got = self.phase(session_id, short, keys_tasks.collect())?;
        let mut members = Vec::new();
        let mut keys = Vec::new();
        for (i, r) in got {
            match session::parse_keys(session_id, &r.payload) {
                Ok(k) => {
                    members.push(i);
                    keys.push(k);
                }
                Err(e) => {
                    tracing::warn!(round, client = i, %e, "secure aggregation: bad keys; excluded");
                    excluded.insert(i);
                }
            }
        }
        // A client replaying another's public key would receive shares meant for that client.
        // Which of the two is the copy cannot be told, so both leave the round's attempts:
        // the others aggregate, and a hostile client can cost one honest client a round, not
        // the run.
        let mut seen: BTreeMap<[u8; 32], usize> = BTreeMap::new();
        let mut shared = BTreeSet::new();
        for (&i, k) in members.iter().zip(&keys) {
            for pk in [k.c_pk, k.s_pk] {
                if let Some(&j) = seen.get(&pk) {
                    shared.extend([i, j]);
                }
                seen.insert(pk, i);
            }
        }
        if !shared.is_empty() {
            tracing::warn!(round, clients = ?shared, "secure aggregation: a public key advertised twice; excluded");
            excluded.extend(shared.iter().copied());
            let kept: Vec<(usize, covla_secagg::Keys)> =
                members.into_iter().zip(keys).filter(|(i, _)| !shared.contains(i)).collect();
            (members, keys) = kept.into_iter().unzip();
        }
        if members.len() < 2 {
            return retry(format!("{} client(s) sent keys, two needed", members.len()));
        }
        let ctx = format!("round {round}, session {session_id}");
        let mut sess = match ServerSession::new(session_id, config, keys) {
            Ok(s) => s,
            Err(e) => return retry(e.to_string()),
        };
        if self.weighted {
            // The counts the clients reported at Join, which their uploads weigh themselves by.
            let joined: BTreeMap<String, u64> =
                self.server.hub().clients().into_iter().map(|c| (c.id, c.num_samples)).collect();
            let samples =
                members.iter().map(|&i| joined.get(&self.ids[i]).copied().unwrap_or(0)).collect();
            sess.weigh_by_samples(samples).map_err(secagg_err(&ctx))?;
        }
        let keys_s = t.elapsed().as_secs_f64();
        // Shares.
        let t = Instant::now();
        let mut share_tasks = Vec::new();
        for (pos, &i) in members.iter().enumerate() {
            let roster = sess.roster(pos).map_err(secagg_err(&ctx))?;
            share_tasks.push((i, self.task(i, TaskKind::SecAggShares, short, roster)));
        }
        let got = self.phase(hub_round(round, attempt, 2), short, share_tasks)?;
        for (pos, &i) in members.iter().enumerate() {
            if let Some(r) = got.get(&i)
                && let Err(e) = sess.accept_shares(pos, &r.payload)
            {
                tracing::warn!(round, client = i, %e, "secure aggregation: bad shares; excluded");
                excluded.insert(i);
            }
        }
        if !sess.everyone_shared() {
            return retry("a client that sent keys sent no valid shares".into());
        }
        let shares_s = t.elapsed().as_secs_f64();
        // Training and masked inputs.
        let t = Instant::now();
        let deadline = SystemTime::now() + self.deadline;
        let mut train_tasks = Vec::new();
        for (pos, &i) in members.iter().enumerate() {
            let msg = &tasks[&i];
            let mut task = self.task(
                i,
                TaskKind::Train,
                deadline,
                sess.masking(pos).map_err(secagg_err(&ctx))?,
            );
            task.steps = msg.steps as u64;
            task.payload = msg.payload.clone();
            train_tasks.push((i, task));
        }
        let train_round = hub_round(round, attempt, 3);
        // Charged now: from here on the clients send their noised inputs whatever becomes of
        // the attempt.
        if self.dp.is_some() {
            self.dp_releases += 1;
        }
        let mut got = self.phase(train_round, deadline, train_tasks)?;
        let len = z.numel();
        let mut masked = BTreeMap::new();
        let mut metrics = BTreeMap::new();
        for (pos, &i) in members.iter().enumerate() {
            let Some(r) = got.remove(&i) else { continue };
            if r.payload.is_empty() {
                tracing::warn!(
                    round,
                    client = i,
                    "secure aggregation: answered empty (lost its session)"
                );
                continue;
            }
            match sess.parse_masked(&r.payload, len) {
                Ok(y) => {
                    masked.insert(pos, y);
                    metrics.insert(i, r.metrics);
                }
                Err(e) => {
                    tracing::warn!(round, client = i, %e, "secure aggregation: no masked input")
                }
            }
        }
        let train_s = t.elapsed().as_secs_f64();
        let survivors: Vec<usize> = masked.keys().copied().collect();
        if survivors.len() < sess.threshold() {
            return retry(format!(
                "{} masked input(s) arrived, the threshold is {}",
                survivors.len(),
                sess.threshold()
            ));
        }
        // Unmasking.
        let t = Instant::now();
        let ask = sess.survivors(&survivors).map_err(secagg_err(&ctx))?;
        let unmask_tasks = survivors.iter().map(|&p| {
            (members[p], self.task(members[p], TaskKind::SecAggUnmask, short, ask.clone()))
        });
        let got = self.phase(hub_round(round, attempt, 4), short, unmask_tasks.collect())?;
        let mut answers = BTreeMap::new();
        for &p in &survivors {
            let Some(r) = got.get(&members[p]) else { continue };
            match sess.parse_unmasking(&r.payload, &survivors) {
                Ok(u) => {
                    answers.insert(p, u);
                }
                Err(e) => {
                    tracing::warn!(
                        round,
                        client = members[p],
                        %e,
                        "secure aggregation: bad unmasking; excluded"
                    );
                    excluded.insert(members[p]);
                }
            }
        }
        let unmask_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let sum = match sess.aggregate(&masked, &answers) {
            Ok(s) => s,
            // An answer that does not rebuild a committed secret (altered in transit, or a
            // hostile client's) does not say whose it is. With answers to spare, the one whose
            // removal lets the others rebuild every secret is the culprit: it is left out of
            // later attempts, and the sum the others rebuilt stands. Else (too few answers, or
            // more than one bad) the attempt's sum is unknown: try again.
            Err(e) => match culprit(&sess, &masked, &answers) {
                Some((p, s)) => {
                    tracing::warn!(
                        round,
                        client = members[p],
                        "secure aggregation: unmasking answer rebuilds no committed secret; \
                         excluded"
                    );
                    excluded.insert(members[p]);
                    s
                }
                None => return retry(e.to_string()),
            },
        };
        let mean = mean_around(&z.to_flat_f64(), &sum, sess.total_weight(&survivors));
        let params = z.with_flat_f64(&mean).map_err(RuntimeError::from)?;
        let server_s = t.elapsed().as_secs_f64();
        let mut out: Outcome = Vec::new();
        for (pos, &i) in members.iter().enumerate() {
            let Some(m) = metrics.remove(&i).filter(|_| masked.contains_key(&pos)) else {
                out.push((
                    i,
                    Err("dropped out of the secure aggregation (no masked input)".into()),
                ));
                continue;
            };
            let up = Upload { round, params: params.clone(), num_samples: 1, metrics: m.clone() };
            out.push((i, Ok(ResultMsg { round, payload: encode_upload(&up), metrics: m })));
            self.train_rounds.insert(i, train_round);
        }
        for &i in tasks.keys().filter(|i| !members.contains(i)) {
            out.push((i, Err("not in the secure aggregation (no keys)".into())));
        }
        if let Some((dp, acc)) = &self.dp {
            self.phase_metrics.insert("dp_epsilon".into(), acc.epsilon(self.dp_releases, dp.delta));
            self.phase_metrics.insert("dp_releases".into(), self.dp_releases as f64);
        }
        let pm = &mut self.phase_metrics;
        pm.insert("secagg_clients".into(), members.len() as f64);
        pm.insert("secagg_dropped".into(), (members.len() - survivors.len()) as f64);
        pm.insert("secagg_bits".into(), f64::from(sess.encoding().bits));
        pm.insert("secagg_values".into(), len as f64);
        pm.insert("time_secagg_keys_s".into(), keys_s);
        pm.insert("time_secagg_shares_s".into(), shares_s);
        pm.insert("time_secagg_train_s".into(), train_s);
        pm.insert("time_secagg_unmask_s".into(), unmask_s);
        pm.insert("time_secagg_server_s".into(), server_s);
        out.sort_by_key(|(i, _)| *i);
        Ok(out)
    }
}

/// The one unmasking answer without which the others rebuild every secret, with the sum they
/// give; `None` when there is no answer to spare or no single answer is to blame.
fn culprit(
    sess: &ServerSession,
    masked: &BTreeMap<usize, Vec<u32>>,
    answers: &BTreeMap<usize, covla_secagg::Unmasking>,
) -> Option<(usize, Vec<f64>)> {
    if answers.len() <= sess.threshold() {
        return None;
    }
    answers.keys().find_map(|&p| {
        let mut rest = answers.clone();
        rest.remove(&p);
        sess.aggregate(masked, &rest).ok().map(|s| (p, s))
    })
}

/// The reference every client's summand is taken from ([`SecureSum::reference`] of its
/// broadcast), which must be the same for every client of the round: the broadcasts may
/// differ only in their loss scale, or, for FlexLoRA, in the factors cut to each rank.
fn reference_of(tasks: &[(usize, TaskMsg)], form: SecureSum) -> Result<ParamSet> {
    let mut first: Option<(Bytes, ParamSet)> = None;
    for (i, t) in tasks {
        match &first {
            Some((bytes, _)) if bytes.as_ptr() == t.payload.as_ptr() => {}
            Some((_, r)) => {
                let other = decode_broadcast(&t.payload, Limits::default())?;
                if form.reference(&other.params)? != *r {
                    return Err(RuntimeError::Config(format!(
                        "secure aggregation needs one global model for every client, but \
                         client {i}'s broadcast differs"
                    )));
                }
            }
            None => {
                let b = decode_broadcast(&t.payload, Limits::default())?;
                first = Some((t.payload.clone(), form.reference(&b.params)?));
            }
        }
    }
    first.map(|(_, r)| r).ok_or_else(|| RuntimeError::Protocol("a round with no tasks".into()))
}

/// A deployed client's side of the secure-aggregation phases.
#[derive(Debug)]
pub struct ClientPhases {
    session: Option<ClientSession>,
    /// The client's own privacy settings (distributed DP when set): it trusts its own
    /// configuration, not the server, for the noise it adds.
    dp: Option<DpConfig>,
    /// What it masks (its strategy's).
    form: SecureSum,
}

impl ClientPhases {
    /// Answers a keys, shares or unmasking task; an error names why this client cannot take
    /// part (the server then counts it as dropped).
    pub fn answer(&mut self, kind: TaskKind, msg: &[u8]) -> Result<Vec<u8>> {
        let ctx = "secure aggregation";
        match kind {
            TaskKind::SecAggKeys => {
                let entropy = session::os_entropy().map_err(secagg_err(ctx))?;
                let (s, keys) = ClientSession::begin(msg, entropy).map_err(secagg_err(ctx))?;
                self.session = Some(s);
                Ok(keys)
            }
            TaskKind::SecAggShares => self.current()?.share(msg).map_err(secagg_err(ctx)),
            TaskKind::SecAggUnmask => {
                let out = self.current()?.unmask(msg).map_err(secagg_err(ctx));
                // One unmasking per session, answered or refused: its secrets go now.
                self.session = None;
                out
            }
            TaskKind::Train | TaskKind::Eval => {
                Err(RuntimeError::Protocol(format!("{kind:?} is not a secure-aggregation phase")))
            }
        }
    }

    fn current(&mut self) -> Result<&mut ClientSession> {
        self.session.as_mut().ok_or_else(|| {
            RuntimeError::Protocol(
                "secure aggregation: no session open (this client restarted mid-round?)".into(),
            )
        })
    }

    /// What of a masked round's metrics may travel in clear: everything without DP; under
    /// distributed DP only the client's timings, since its training loss, update norm and
    /// clipping are functions of its data that the noise does not cover.
    pub fn clear_metrics(&self, metrics: &BTreeMap<String, f64>) -> BTreeMap<String, f64> {
        match self.dp {
            None => metrics.clone(),
            Some(_) => metrics
                .iter()
                .filter(|(k, _)| k.starts_with("time_"))
                .map(|(k, v)| (k.clone(), *v))
                .collect(),
        }
    }

    /// Takes the shares relayed on a training task, before training, so that a task of a
    /// session this client does not hold is refused without training.
    pub fn receive(&mut self, msg: &[u8]) -> Result<()> {
        self.current()?.receive(msg).map_err(secagg_err("secure aggregation"))
    }

    /// The masked input of `up`'s differences from the broadcast's global model (clipped and
    /// with this client's noise share under distributed DP, drawn from the OS), with the count
    /// of values the encoding clipped (none under DP: see [`Self::clear_metrics`]).
    pub fn mask(
        &mut self,
        up: &Upload,
        bc: &Broadcast,
    ) -> Result<(Vec<u8>, BTreeMap<String, f64>)> {
        let ctx = "secure aggregation";
        let z = self.form.reference(&bc.params)?;
        let x = self.form.summand(&up.params)?;
        let x = x.into_order(&z.spec(), "the upload under secure aggregation")?;
        let dp = self.dp;
        let s = self.current()?;
        let range = s.encoding().map_err(secagg_err(ctx))?.range;
        let threshold = s.threshold().map_err(secagg_err(ctx))?;
        let mut rng = match dp {
            Some(_) => Some(session::os_rng().map_err(secagg_err(ctx))?),
            None => None,
        };
        let share = dp.as_ref().map(|config| NoiseShare { config, threshold });
        let weight = s.weight(up.num_samples).map_err(secagg_err(ctx))?;
        let p = prepare(&x.to_flat_f64(), &z.to_flat_f64(), range, weight, share.zip(rng.as_mut()));
        let y = s.mask(&p.values).map_err(secagg_err(ctx))?;
        // Under distributed DP the server must learn nothing of one client's update beyond
        // the noised sum: not its norm, nor whether it was clipped, nor how many values the
        // encoding clipped (all data-dependent, and sent in clear).
        let m = if dp.is_some() {
            BTreeMap::new()
        } else {
            BTreeMap::from([("secagg_clipped_values".to_owned(), p.clipped_values as f64)])
        };
        Ok((y, m))
    }
}

impl ClientPhases {
    /// A client with no session yet, masking what `form` says, under distributed DP when
    /// `dp` is set.
    pub fn new(dp: Option<DpConfig>, form: SecureSum) -> Self {
        Self { session: None, dp, form }
    }
}
