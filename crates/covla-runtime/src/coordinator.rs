//! The server side of a round, whatever carries the messages: draw participants, encode each
//! broadcast, hand the tasks to a [`Transport`], decode and validate what comes back, aggregate.
//! A bad upload (garbage bytes, wrong layout, NaN, wrong round) is dropped with its reason and
//! never reaches the strategy's state; the round fails only when fewer than `min_clients`
//! usable uploads remain, and then the state is unchanged.

use std::collections::BTreeMap;
use std::time::Instant;

use covla_fed::{AggregateReport, ServerStrategy, Upload};

use crate::node::{ClientNode, DeviceWorker};
use crate::protocol::{ResultMsg, TaskMsg, UploadDtype, decode_upload_as, encode_broadcast};
use crate::{Result, RuntimeError};

/// Carries tasks to clients and their results back.
pub trait Transport {
    /// Delivers `tasks` (client, task) and returns each client's result or the reason it has
    /// none (failed, late, disconnected).
    fn exchange(
        &mut self,
        round: u64,
        tasks: Vec<(usize, TaskMsg)>,
    ) -> Result<Vec<(usize, std::result::Result<ResultMsg, String>)>>;
}

/// The simulation's transport: every client in this process, turns taken on the device
/// workers (one thread per device, clients of a device one after another).
pub struct InMemory<'a> {
    /// The clients, by index.
    pub nodes: &'a mut [ClientNode],
    /// One worker per device.
    pub workers: &'a mut [DeviceWorker],
}

impl Transport for InMemory<'_> {
    fn exchange(
        &mut self,
        _round: u64,
        tasks: Vec<(usize, TaskMsg)>,
    ) -> Result<Vec<(usize, std::result::Result<ResultMsg, String>)>> {
        let nw = self.workers.len().max(1);
        let mut tasks: BTreeMap<usize, TaskMsg> = tasks.into_iter().collect();
        // Client i always runs on worker (position of i among participants) mod W, so the
        // assignment (and with it every result) is fixed by the participant list.
        let mut queues: Vec<Vec<(&mut ClientNode, TaskMsg)>> =
            (0..nw).map(|_| Vec::new()).collect();
        let mut k = 0;
        for node in self.nodes.iter_mut() {
            if let Some(t) = tasks.remove(&node.id) {
                queues[k % nw].push((node, t));
                k += 1;
            }
        }
        if let Some((&c, _)) = tasks.iter().next() {
            return Err(RuntimeError::Protocol(format!("task for unknown client {c}")));
        }
        let mut results: Vec<(usize, std::result::Result<ResultMsg, String>)> = Vec::new();
        if nw == 1 {
            let w = &mut self.workers[0];
            for (node, t) in queues.pop().unwrap_or_default() {
                results.push((node.id, node.handle(&t, w).map_err(|e| e.to_string())));
            }
        } else {
            std::thread::scope(|s| {
                let handles: Vec<_> = self
                    .workers
                    .iter_mut()
                    .zip(queues)
                    .map(|(w, q)| {
                        s.spawn(move || {
                            q.into_iter()
                                .map(|(node, t)| {
                                    (node.id, node.handle(&t, w).map_err(|e| e.to_string()))
                                })
                                .collect::<Vec<_>>()
                        })
                    })
                    .collect();
                for h in handles {
                    match h.join() {
                        Ok(r) => results.extend(r),
                        Err(_) => {
                            results.push((usize::MAX, Err("a device worker panicked".into())))
                        }
                    }
                }
            });
        }
        results.sort_by_key(|(c, _)| *c);
        Ok(results)
    }
}

/// What one round did.
#[derive(Debug, Clone, Default)]
pub struct RoundOutcome {
    /// The strategy's report (residuals, mean losses).
    pub report: AggregateReport,
    /// Clients asked.
    pub asked: Vec<usize>,
    /// Clients whose result was dropped, with the reason.
    pub rejected: Vec<(usize, String)>,
    /// Per-client metrics of the uploads used.
    pub client_metrics: BTreeMap<usize, BTreeMap<String, f64>>,
    /// Broadcast bytes sent.
    pub bytes_down: u64,
    /// Upload bytes received.
    pub bytes_up: u64,
    /// Seconds: encoding broadcasts, the exchange (local training), decoding + aggregation.
    pub time_broadcast_s: f64,
    /// See `time_broadcast_s`.
    pub time_exchange_s: f64,
    /// See `time_broadcast_s`.
    pub time_aggregate_s: f64,
}

impl RoundOutcome {
    /// The round's scalars as logged: the strategy's report, the clients' mean local loss,
    /// participation, bytes and phase times.
    pub fn values(&self) -> BTreeMap<String, f64> {
        let mut v: BTreeMap<String, f64> = self.report.metrics.clone();
        let local: Vec<f64> =
            self.client_metrics.values().filter_map(|m| m.get("train_loss").copied()).collect();
        if !local.is_empty() {
            v.insert("local_train_loss".into(), local.iter().sum::<f64>() / local.len() as f64);
        }
        v.insert("participants".into(), self.report.participants.len() as f64);
        v.insert("rejected".into(), self.rejected.len() as f64);
        v.insert("bytes_down".into(), self.bytes_down as f64);
        v.insert("bytes_up".into(), self.bytes_up as f64);
        v.insert("time_broadcast_s".into(), self.time_broadcast_s);
        v.insert("time_local_s".into(), self.time_exchange_s);
        v.insert("time_aggregate_s".into(), self.time_aggregate_s);
        v
    }
}

/// Drives rounds of a server strategy.
pub struct Coordinator {
    /// The server half.
    pub server: Box<dyn ServerStrategy>,
    /// Local steps per round.
    pub local_steps: usize,
    /// Fewest usable uploads per round.
    pub min_clients: usize,
    /// The element type uploads travel in.
    pub upload_dtype: UploadDtype,
}

impl Coordinator {
    /// One round with `participants`.
    pub fn round(
        &mut self,
        participants: &[usize],
        transport: &mut dyn Transport,
    ) -> Result<RoundOutcome> {
        let round = self.server.round();
        let t0 = Instant::now();
        let mut tasks = Vec::with_capacity(participants.len());
        let mut bytes_down = 0u64;
        // One model's worth of broadcast whatever the number of clients, when they all get
        // the same message: built and encoded once, the bytes shared by every task.
        let mut shared: Option<bytes::Bytes> = None;
        for &i in participants {
            let payload = match &shared {
                Some(p) => p.clone(),
                None => {
                    let p = bytes::Bytes::from(encode_broadcast(&self.server.broadcast(i)?));
                    if self.server.broadcast_is_shared() {
                        shared = Some(p.clone());
                    }
                    p
                }
            };
            bytes_down += payload.len() as u64;
            tasks.push((
                i,
                TaskMsg {
                    round,
                    steps: self.local_steps,
                    client: i,
                    payload,
                    upload_dtype: self.upload_dtype,
                },
            ));
        }
        let t1 = Instant::now();
        let results = transport.exchange(round, tasks)?;
        let t2 = Instant::now();
        let mut uploads: Vec<(usize, Upload)> = Vec::new();
        let mut rejected = Vec::new();
        let mut client_metrics = BTreeMap::new();
        let mut bytes_up = 0u64;
        for (i, r) in results {
            let msg = match r {
                Ok(m) => m,
                Err(why) => {
                    rejected.push((i, why));
                    continue;
                }
            };
            bytes_up += msg.payload.len() as u64;
            if !participants.contains(&i) {
                rejected.push((i, "not asked this round".into()));
                continue;
            }
            let spec = self.server.upload_spec(i)?;
            let ctx = format!("upload of client {i}, round {round}");
            match decode_upload_as(
                &msg.payload,
                msg.metrics.clone(),
                &spec,
                self.upload_dtype,
                &ctx,
            )
            .and_then(|u| {
                // Validated one by one here so that one bad client cannot sink the round.
                covla_fed::check_uploads(
                    self.server.as_ref(),
                    std::slice::from_ref(&(i, u.clone())),
                )?;
                Ok(u)
            }) {
                Ok(u) => {
                    client_metrics.insert(i, msg.metrics);
                    uploads.push((i, u));
                }
                Err(e) => rejected.push((i, e.to_string())),
            }
        }
        if uploads.len() < self.min_clients.max(1) {
            return Err(RuntimeError::Protocol(format!(
                "round {round}: {} usable uploads, {} needed; dropped: {}",
                uploads.len(),
                self.min_clients.max(1),
                rejected
                    .iter()
                    .map(|(c, w)| format!("client {c}: {w}"))
                    .collect::<Vec<_>>()
                    .join("; ")
            )));
        }
        let report = self.server.aggregate(uploads)?;
        Ok(RoundOutcome {
            report,
            asked: participants.to_vec(),
            rejected,
            client_metrics,
            bytes_down,
            bytes_up,
            time_broadcast_s: (t1 - t0).as_secs_f64(),
            time_exchange_s: (t2 - t1).as_secs_f64(),
            time_aggregate_s: t2.elapsed().as_secs_f64(),
        })
    }
}
