//! Server-side state of a federated run, shared by the gRPC service and the coordinator.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use bytes::Bytes;
use tokio::sync::watch;

use crate::compress::{Compression, compress};
use crate::proto::federation as pb;
use crate::{NetError, PROTOCOL_VERSION};

/// Limits and timings of a federated run.
#[derive(Clone, Debug)]
pub struct HubConfig {
    /// Identifier of the run, returned on Join.
    pub run_id: String,
    /// How often clients must heartbeat.
    pub heartbeat_interval: Duration,
    /// A client unheard of for this long counts as disconnected.
    pub heartbeat_timeout: Duration,
    /// Largest payload in either direction, on the wire and decompressed.
    pub max_payload_bytes: u64,
    /// Size of each payload chunk on the NextTask stream.
    pub chunk_bytes: usize,
    /// How long one NextTask call waits for a task before returning an empty stream.
    pub long_poll: Duration,
    /// When set, a client whose layout digest differs is refused at Join.
    pub layout_digest: Option<String>,
    /// How task payloads are sent.
    pub compression: Compression,
    /// An upload that sends nothing for this long is refused (and its slot freed), so a
    /// client cannot hold a round's slot and buffers by trickling.
    pub upload_idle_timeout: Duration,
    /// NextTask calls one client may have open at once (one long poll, plus one while a
    /// reconnect overlaps the old call); more are refused.
    pub max_task_streams_per_client: usize,
    /// Joins one client may make per minute (a reconnecting client joins once per outage);
    /// more are refused with RESOURCE_EXHAUSTED, so a client re-joining in a loop costs the
    /// server one refused call each time and disturbs no one else.
    pub max_joins_per_minute: u32,
    /// Heartbeats one client may send per minute (a covla client sends one every
    /// `heartbeat_interval`, 12 a minute by default); more are refused with RESOURCE_EXHAUSTED.
    pub max_heartbeats_per_minute: u32,
}

impl Default for HubConfig {
    fn default() -> Self {
        Self {
            run_id: "covla".to_owned(),
            heartbeat_interval: Duration::from_secs(5),
            heartbeat_timeout: Duration::from_secs(20),
            max_payload_bytes: 2 << 30,
            chunk_bytes: crate::DEFAULT_CHUNK_BYTES,
            long_poll: Duration::from_secs(30),
            layout_digest: None,
            compression: Compression::None,
            upload_idle_timeout: Duration::from_secs(60),
            max_task_streams_per_client: 2,
            max_joins_per_minute: 30,
            max_heartbeats_per_minute: 120,
        }
    }
}

/// What the coordinator knows about a client.
#[derive(Clone, Debug, PartialEq)]
pub struct ClientStatus {
    /// The client id (from its credential).
    pub id: String,
    /// Training samples it reported at Join.
    pub num_samples: u64,
    /// When it was last heard from.
    pub last_seen: SystemTime,
    /// Whether it was heard from within the heartbeat timeout.
    pub connected: bool,
    /// Layout digest it reported at Join.
    pub layout_digest: String,
    /// Software it reported at Join.
    pub client_software: String,
}

/// What a task asks the client to do.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TaskKind {
    /// Train locally, upload parameters.
    Train,
    /// Evaluate, upload metrics.
    Eval,
    /// Secure aggregation's keys phase (see [`Task::secagg`]).
    SecAggKeys,
    /// Secure aggregation's shares phase.
    SecAggShares,
    /// Secure aggregation's unmasking phase.
    SecAggUnmask,
}

impl TaskKind {
    pub(crate) fn wire(self) -> pb::TaskKind {
        match self {
            TaskKind::Train => pb::TaskKind::Train,
            TaskKind::Eval => pb::TaskKind::Eval,
            TaskKind::SecAggKeys => pb::TaskKind::SecaggKeys,
            TaskKind::SecAggShares => pb::TaskKind::SecaggShares,
            TaskKind::SecAggUnmask => pb::TaskKind::SecaggUnmask,
        }
    }

    pub(crate) fn from_wire(k: pb::TaskKind) -> Option<Self> {
        match k {
            pb::TaskKind::Train => Some(TaskKind::Train),
            pb::TaskKind::Eval => Some(TaskKind::Eval),
            pb::TaskKind::SecaggKeys => Some(TaskKind::SecAggKeys),
            pb::TaskKind::SecaggShares => Some(TaskKind::SecAggShares),
            pb::TaskKind::SecaggUnmask => Some(TaskKind::SecAggUnmask),
            pb::TaskKind::Unspecified | pb::TaskKind::Stop => None,
        }
    }
}

/// Largest secure-aggregation message of a task (a roster or the shares relayed to one
/// client of 255 take under 20 KiB).
pub const MAX_SECAGG_BYTES: usize = 256 * 1024;

/// One client's work for a round.
#[derive(Clone, Debug, PartialEq)]
pub struct Task {
    /// Train or evaluate.
    pub kind: TaskKind,
    /// Local steps.
    pub steps: u64,
    /// When the upload must have arrived.
    pub deadline: SystemTime,
    /// Opaque payload (safetensors bytes). Tasks of one round that share these bytes are
    /// compressed and held once.
    pub payload: Bytes,
    /// The client's federation slot.
    pub slot: u64,
    /// The round whose state the server holds from this client (0: none).
    pub base_round: u64,
    /// This client's secure-aggregation message of the phase (empty: none); at most
    /// [`MAX_SECAGG_BYTES`].
    pub secagg: Bytes,
}

/// An accepted upload.
#[derive(Clone, Debug, PartialEq)]
pub struct Received {
    /// Decompressed payload.
    pub payload: Vec<u8>,
    /// Metrics the client reported.
    pub metrics: BTreeMap<String, f64>,
}

/// The shared state of a run; cheap to clone (all clones are the same hub).
#[derive(Clone, Debug)]
pub struct Hub {
    inner: Arc<Inner>,
}

#[derive(Debug)]
struct Inner {
    config: HubConfig,
    state: Mutex<State>,
    // Bumped when a client joins or an upload lands: the coordinator's waits re-check then.
    // A client's long poll waits on its own channel (`ClientEntry::wake`) instead, so neither
    // uploads nor joins wake the other clients' polls.
    tick: watch::Sender<u64>,
    // Times a long poll woke to re-check its condition (a cost the scale test bounds).
    poll_wakeups: std::sync::atomic::AtomicU64,
}

#[derive(Debug, Default)]
struct State {
    clients: BTreeMap<String, ClientEntry>,
    round: u64,
    stopped: bool,
    closed: bool,
    tasks: BTreeMap<String, Pending>,
    uploads: BTreeMap<String, Received>,
}

#[derive(Debug)]
struct ClientEntry {
    num_samples: u64,
    /// The count of this run's first Join, which every later Join must repeat.
    declared: Option<u64>,
    layout_digest: String,
    software: String,
    last_seen: Instant,
    last_seen_wall: SystemTime,
    /// Bumped when this client's long poll has something new: a task for it, or STOP.
    wake: watch::Sender<u64>,
    /// Start of the current one-minute join window and the joins in it.
    join_window: (Instant, u32),
    /// Start and count of the current minute's heartbeats.
    beat_window: (Instant, u32),
}

#[derive(Debug)]
struct Pending {
    kind: TaskKind,
    steps: u64,
    deadline: SystemTime,
    wire: Bytes,
    slot: u64,
    base_round: u64,
    secagg: Bytes,
    uploading: bool,
    uploaded: bool,
}

/// What NextTask hands a client.
#[derive(Debug)]
pub(crate) enum Offer {
    Stop,
    Task { header: pb::TaskHeader, wire: Bytes },
}

/// Why a call was refused, for the log and the client.
pub(crate) type Refusal = String;

/// Why a Join was refused.
#[derive(Debug)]
pub(crate) enum JoinRefusal {
    /// The request does not fit the run (version, layout).
    Invalid(Refusal),
    /// The client joined too often lately.
    TooOften(Refusal),
}

/// Counts one call of `what` in a client's minute `window` (start, count), refusing it past
/// `limit` a minute.
fn per_minute(
    window: &mut (Instant, u32),
    now: Instant,
    limit: u32,
    what: &str,
) -> Result<(), JoinRefusal> {
    let (start, n) = window;
    if now.duration_since(*start) >= Duration::from_secs(60) {
        (*start, *n) = (now, 0);
    }
    if *n >= limit {
        return Err(JoinRefusal::TooOften(format!("at most {limit} {what} per minute per client")));
    }
    *n += 1;
    Ok(())
}

impl Hub {
    /// A hub with no clients and no round yet.
    pub fn new(config: HubConfig) -> Self {
        let (tick, _) = watch::channel(0);
        Self {
            inner: Arc::new(Inner {
                config,
                state: Mutex::new(State::default()),
                tick,
                poll_wakeups: std::sync::atomic::AtomicU64::new(0),
            }),
        }
    }

    /// The hub's configuration.
    pub fn config(&self) -> &HubConfig {
        &self.inner.config
    }

    fn lock(&self) -> MutexGuard<'_, State> {
        // A panic while holding the lock cannot leave State half-updated (every mutation
        // validates first), so a poisoned lock is still consistent.
        self.inner.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    fn notify(&self) {
        self.inner.tick.send_modify(|t| *t = t.wrapping_add(1));
    }

    fn wake(entry: &ClientEntry) {
        entry.wake.send_modify(|t| *t = t.wrapping_add(1));
    }

    /// How many times a client's long poll was woken to re-check for work, since the start:
    /// once per task or STOP for that client, never for other clients' joins or uploads.
    pub fn poll_wakeups(&self) -> u64 {
        self.inner.poll_wakeups.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Bytes of task payloads the hub holds for the current round, each shared buffer
    /// counted once: one model's worth when every client gets the same broadcast.
    pub fn held_task_bytes(&self) -> u64 {
        let state = self.lock();
        let mut seen = std::collections::BTreeSet::new();
        state
            .tasks
            .values()
            .filter(|t| seen.insert((t.wire.as_ptr() as usize, t.wire.len())))
            .map(|t| t.wire.len() as u64)
            .sum()
    }

    /// Waits until the state changes or `until` passes; false when the time is up.
    async fn wait_change(rx: &mut watch::Receiver<u64>, until: tokio::time::Instant) -> bool {
        tokio::time::timeout_at(until, rx.changed()).await.is_ok()
    }

    /// Every client that has joined, by id.
    pub fn clients(&self) -> Vec<ClientStatus> {
        let timeout = self.inner.config.heartbeat_timeout;
        self.lock()
            .clients
            .iter()
            .map(|(id, c)| ClientStatus {
                id: id.clone(),
                num_samples: c.num_samples,
                last_seen: c.last_seen_wall,
                connected: c.last_seen.elapsed() < timeout,
                layout_digest: c.layout_digest.clone(),
                client_software: c.software.clone(),
            })
            .collect()
    }

    /// Waits until at least `min` clients are connected; returns them all.
    pub async fn wait_for_clients(
        &self,
        min: usize,
        timeout: Duration,
    ) -> Result<Vec<ClientStatus>, NetError> {
        let until = tokio::time::Instant::now() + timeout;
        let mut rx = self.inner.tick.subscribe();
        loop {
            rx.borrow_and_update();
            let clients = self.clients();
            let have = clients.iter().filter(|c| c.connected).count();
            if have >= min {
                return Ok(clients);
            }
            if !Self::wait_change(&mut rx, until).await {
                return Err(NetError::NotEnoughClients { have, need: min });
            }
        }
    }

    /// The latest dispatched round (0 before the first).
    pub fn round(&self) -> u64 {
        self.lock().round
    }

    /// Starts `round`: each listed client gets its task on its next NextTask call. Rounds must
    /// increase; every client must have joined; payloads must fit the limit.
    pub fn dispatch(&self, round: u64, tasks: Vec<(String, Task)>) -> Result<(), NetError> {
        let max = self.inner.config.max_payload_bytes;
        {
            let state = self.lock();
            validate_dispatch(&state, round, &tasks, max)?;
        }
        // Compression runs outside the lock: it can take seconds on large payloads. Tasks
        // sharing one payload buffer share one wire buffer too, so a round's broadcast is
        // compressed and held once however many clients it goes to.
        let mut prepared = BTreeMap::new();
        let mut wires: BTreeMap<(usize, usize), Bytes> = BTreeMap::new();
        for (id, task) in tasks {
            let key = (task.payload.as_ptr() as usize, task.payload.len());
            let wire = match wires.get(&key) {
                Some(w) => w.clone(),
                None => {
                    let w = match self.inner.config.compression {
                        Compression::None => task.payload.clone(),
                        c => Bytes::from(compress(&task.payload, c)?),
                    };
                    wires.insert(key, w.clone());
                    w
                }
            };
            let pending = Pending {
                kind: task.kind,
                steps: task.steps,
                deadline: task.deadline,
                wire,
                slot: task.slot,
                base_round: task.base_round,
                secagg: task.secagg,
                uploading: false,
                uploaded: false,
            };
            prepared.insert(id, pending);
        }
        drop(wires);
        let mut state = self.lock();
        if round <= state.round {
            return Err(NetError::Coordinator(format!(
                "round {round} raced with round {} dispatched meanwhile",
                state.round
            )));
        }
        state.round = round;
        state.closed = false;
        state.tasks = prepared;
        state.uploads.clear();
        for id in state.tasks.keys() {
            if let Some(c) = state.clients.get(id) {
                Self::wake(c);
            }
        }
        drop(state);
        tracing::info!(round, "dispatched");
        Ok(())
    }

    /// Waits until every client of `round` has uploaded or `deadline` passes, closes the round
    /// to further uploads, and returns what arrived (by client id); fewer than `min_uploads` is
    /// an error.
    pub async fn collect(
        &self,
        round: u64,
        deadline: SystemTime,
        min_uploads: usize,
    ) -> Result<Vec<(String, Received)>, NetError> {
        let until = tokio::time::Instant::now()
            + deadline.duration_since(SystemTime::now()).unwrap_or(Duration::ZERO);
        let mut rx = self.inner.tick.subscribe();
        loop {
            rx.borrow_and_update();
            {
                let state = self.lock();
                if state.round != round {
                    return Err(NetError::Coordinator(format!(
                        "collect for round {round}, but the current round is {}",
                        state.round
                    )));
                }
                if state.tasks.values().all(|t| t.uploaded) {
                    break;
                }
            }
            if !Self::wait_change(&mut rx, until).await {
                break;
            }
        }
        let mut state = self.lock();
        state.closed = true;
        let uploads: Vec<_> = std::mem::take(&mut state.uploads).into_iter().collect();
        let missing: Vec<_> =
            state.tasks.iter().filter(|(_, t)| !t.uploaded).map(|(id, _)| id.clone()).collect();
        drop(state);
        if !missing.is_empty() {
            tracing::warn!(round, ?missing, "round closed without these uploads");
        }
        if uploads.len() < min_uploads {
            return Err(NetError::TooFewUploads { round, got: uploads.len(), need: min_uploads });
        }
        Ok(uploads)
    }

    /// Ends the run: every client's next (or pending) NextTask returns STOP.
    pub fn stop(&self) {
        let mut state = self.lock();
        state.stopped = true;
        state.clients.values().for_each(Self::wake);
        drop(state);
        tracing::info!("run stopped");
        self.notify();
    }

    fn touch(state: &mut State, id: &str) -> bool {
        match state.clients.get_mut(id) {
            Some(c) => {
                c.last_seen = Instant::now();
                c.last_seen_wall = SystemTime::now();
                true
            }
            None => false,
        }
    }

    /// Admits `id`'s Join; `max_samples` is the operator's cap on its declared sample count.
    pub(crate) fn join(
        &self,
        id: &str,
        req: &pb::JoinRequest,
        max_samples: Option<u64>,
    ) -> Result<pb::JoinReply, JoinRefusal> {
        // The weight is the operator's to bound and, once declared, fixed for the run: a
        // re-join cannot re-weight the client mid-run.
        let cap = max_samples.unwrap_or(crate::auth::MAX_SAMPLES).min(crate::auth::MAX_SAMPLES);
        if req.num_samples > cap {
            return Err(JoinRefusal::Invalid(format!(
                "declares {} samples, more than the {cap} the operator allows this client{}",
                req.num_samples,
                if max_samples.is_some() { "" } else { " (no max_samples in the registry)" }
            )));
        }
        if req.protocol_version != PROTOCOL_VERSION {
            return Err(JoinRefusal::Invalid(format!(
                "protocol version {} is not supported (server speaks {PROTOCOL_VERSION})",
                req.protocol_version
            )));
        }
        if let Some(expected) = &self.inner.config.layout_digest
            && *expected != req.layout_digest
        {
            return Err(JoinRefusal::Invalid(format!(
                "layout digest {:?} differs from the run's {expected:?}",
                req.layout_digest
            )));
        }
        let now = Instant::now();
        let limit = self.inner.config.max_joins_per_minute.max(1);
        let mut state = self.lock();
        if let Some(first) = state.clients.get(id).and_then(|c| c.declared)
            && first != req.num_samples
        {
            return Err(JoinRefusal::Invalid(format!(
                "declares {} samples, but joined this run with {first}: a client's weight is \
                 fixed for the run",
                req.num_samples
            )));
        }
        // A re-join keeps the client's entry and with it its wake channel, so a long poll it
        // still has open (a reconnect overlapping the old call) keeps working.
        let c = state.clients.entry(id.to_owned()).or_insert_with(|| ClientEntry {
            num_samples: 0,
            declared: None,
            layout_digest: String::new(),
            software: String::new(),
            last_seen: now,
            last_seen_wall: SystemTime::now(),
            wake: watch::channel(0).0,
            join_window: (now, 0),
            beat_window: (now, 0),
        });
        per_minute(&mut c.join_window, now, limit, "joins")?;
        c.declared = Some(req.num_samples);
        c.num_samples = req.num_samples;
        c.layout_digest.clone_from(&req.layout_digest);
        c.software.clone_from(&req.client_software);
        c.last_seen = now;
        c.last_seen_wall = SystemTime::now();
        drop(state);
        self.notify();
        let interval = self.inner.config.heartbeat_interval;
        Ok(pb::JoinReply {
            client_id: id.to_owned(),
            run_id: self.inner.config.run_id.clone(),
            heartbeat_interval_ms: u64::try_from(interval.as_millis()).unwrap_or(u64::MAX),
        })
    }

    pub(crate) fn heartbeat(&self, id: &str) -> Result<u64, JoinRefusal> {
        let limit = self.inner.config.max_heartbeats_per_minute.max(1);
        let mut state = self.lock();
        let round = state.round;
        let Some(c) = state.clients.get_mut(id) else {
            return Err(JoinRefusal::Invalid("join first".to_owned()));
        };
        let now = Instant::now();
        per_minute(&mut c.beat_window, now, limit, "heartbeats")?;
        c.last_seen = now;
        c.last_seen_wall = SystemTime::now();
        Ok(round)
    }

    /// Waits (up to the long-poll time) for a task of a round after `after_round`, or STOP.
    pub(crate) async fn next_task(
        &self,
        id: &str,
        after_round: u64,
    ) -> Result<Option<Offer>, Refusal> {
        let until = tokio::time::Instant::now() + self.inner.config.long_poll;
        let mut rx = match self.lock().clients.get(id) {
            Some(c) => c.wake.subscribe(),
            None => return Err("join first".to_owned()),
        };
        loop {
            rx.borrow_and_update();
            {
                let mut state = self.lock();
                if !Self::touch(&mut state, id) {
                    return Err("join first".to_owned());
                }
                if state.stopped {
                    return Ok(Some(Offer::Stop));
                }
                let round = state.round;
                if let Some(task) = state.tasks.get(id)
                    && round > after_round
                    && !task.uploaded
                {
                    let header = pb::TaskHeader {
                        round,
                        steps: task.steps,
                        deadline_unix_ms: unix_ms(task.deadline),
                        payload_bytes: task.wire.len() as u64,
                        compression: self.inner.config.compression.wire().into(),
                        kind: task.kind.wire().into(),
                        slot: task.slot,
                        base_round: task.base_round,
                        secagg: task.secagg.clone(),
                    };
                    return Ok(Some(Offer::Task { header, wire: task.wire.clone() }));
                }
            }
            if !Self::wait_change(&mut rx, until).await {
                return Ok(None);
            }
            self.inner.poll_wakeups.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
    }

    /// Checks an upload header against the client's task and reserves the slot, so that a
    /// second concurrent upload for the same round is refused.
    pub(crate) fn begin_upload(
        &self,
        id: &str,
        header: &pb::UploadHeader,
    ) -> Result<UploadSlot, Refusal> {
        let max = self.inner.config.max_payload_bytes;
        if header.payload_bytes > max {
            return Err(format!(
                "declared payload of {} bytes exceeds the limit of {max} bytes",
                header.payload_bytes
            ));
        }
        if pb::Compression::try_from(header.compression).is_err() {
            return Err(format!("unknown compression {}", header.compression));
        }
        if let Some((k, v)) = header.metrics.iter().find(|(_, v)| !v.is_finite()) {
            return Err(format!("metric {k:?} is not finite ({v})"));
        }
        let mut state = self.lock();
        if !Self::touch(&mut state, id) {
            return Err("join first".to_owned());
        }
        let round = state.round;
        let closed = state.closed;
        let Some(task) = state.tasks.get_mut(id).filter(|_| header.round == round) else {
            return Err(format!("round {} was not given to this client", header.round));
        };
        if task.uploaded || task.uploading {
            return Err(format!("already uploaded for round {round}"));
        }
        if closed || SystemTime::now() > task.deadline {
            return Err(format!("the deadline of round {round} has passed"));
        }
        task.uploading = true;
        let deadline = task.deadline;
        Ok(UploadSlot { hub: self.clone(), id: id.to_owned(), round, deadline, committed: false })
    }

    fn commit(&self, slot: &mut UploadSlot, received: Received) -> Result<(), Refusal> {
        let mut state = self.lock();
        let closed = state.closed;
        let current = state.round == slot.round;
        let task = state.tasks.get_mut(&slot.id).filter(|_| current);
        let Some(task) = task else {
            return Err(format!("round {} ended while uploading", slot.round));
        };
        if closed || SystemTime::now() > task.deadline {
            return Err(format!("the deadline of round {} passed while uploading", slot.round));
        }
        task.uploaded = true;
        task.uploading = false;
        state.uploads.insert(slot.id.clone(), received);
        slot.committed = true;
        drop(state);
        self.notify();
        Ok(())
    }
}

/// A reserved upload; dropping it uncommitted frees the slot for a retry.
#[derive(Debug)]
pub(crate) struct UploadSlot {
    hub: Hub,
    id: String,
    round: u64,
    /// The round's deadline for this client: an upload still arriving then is refused.
    pub(crate) deadline: SystemTime,
    committed: bool,
}

impl UploadSlot {
    /// Stores the upload if the round is still open.
    pub(crate) fn commit(mut self, received: Received) -> Result<(), Refusal> {
        let hub = self.hub.clone();
        hub.commit(&mut self, received)
    }
}

impl Drop for UploadSlot {
    fn drop(&mut self) {
        if self.committed {
            return;
        }
        let mut state = self.hub.lock();
        let current = state.round == self.round;
        if let Some(task) = state.tasks.get_mut(&self.id).filter(|_| current) {
            task.uploading = false;
        }
    }
}

fn validate_dispatch(
    state: &State,
    round: u64,
    tasks: &[(String, Task)],
    max: u64,
) -> Result<(), NetError> {
    let bad = |m: String| Err(NetError::Coordinator(m));
    if state.stopped {
        return bad("the run was stopped".to_owned());
    }
    if round <= state.round {
        return bad(format!("round {round} is not after the current round {}", state.round));
    }
    if tasks.is_empty() {
        return bad(format!("round {round} has no tasks"));
    }
    let mut seen = std::collections::BTreeSet::new();
    for (id, task) in tasks {
        if !state.clients.contains_key(id) {
            return bad(format!("round {round}: client {id:?} has not joined"));
        }
        if !seen.insert(id.as_str()) {
            return bad(format!("round {round}: client {id:?} listed twice"));
        }
        let bytes = task.payload.len() as u64;
        if bytes > max {
            return Err(NetError::TooLarge { bytes, limit: max });
        }
        if task.secagg.len() > MAX_SECAGG_BYTES {
            return Err(NetError::TooLarge {
                bytes: task.secagg.len() as u64,
                limit: MAX_SECAGG_BYTES as u64,
            });
        }
    }
    Ok(())
}

/// Milliseconds since the Unix epoch (0 for earlier times).
pub(crate) fn unix_ms(t: SystemTime) -> u64 {
    t.duration_since(UNIX_EPOCH).map_or(0, |d| u64::try_from(d.as_millis()).unwrap_or(u64::MAX))
}
