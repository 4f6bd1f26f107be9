//! 200 clients on loopback TLS: a round's broadcast is held once by the server (memory
//! O(model), not O(clients × model)), and a client's long poll wakes for its own task only,
//! not for every other client's upload.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeMap;
use std::time::{Duration, Instant, SystemTime};

use bytes::Bytes;
use common::{credentials, pki, pseudo_random};
use covla_net::{
    Assignment, ClientOptions, FedClient, Hub, HubConfig, ServerOptions, Task, TaskKind,
    serve_federation,
};

const CLIENTS: usize = 200;
const MODEL_BYTES: usize = 1 << 20;
const UPLOAD_BYTES: usize = 4096;
const ROUNDS: u64 = 2;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_hundred_clients_share_one_broadcast() {
    let pki = pki();
    let (mut creds, registry) = credentials(CLIENTS, Some(&pki.ca_path));
    let options = ServerOptions::new("127.0.0.1:0".parse().unwrap(), pki.security.clone());
    let config = HubConfig {
        max_payload_bytes: 2 * MODEL_BYTES as u64,
        long_poll: Duration::from_secs(60),
        ..HubConfig::default()
    };
    let hub = Hub::new(config);
    let server = serve_federation(&options, registry, hub.clone()).await.unwrap();
    let url = format!("https://localhost:{}", server.local_addr().port());
    for c in &mut creds {
        c.server_url.clone_from(&url);
    }
    let t_join = Instant::now();
    let mut tasks = Vec::new();
    for (i, cred) in creds.iter().enumerate() {
        let cred = cred.clone();
        tasks.push(tokio::spawn(async move {
            let mut c = FedClient::connect(&cred, ClientOptions::default()).await.unwrap();
            c.join(10, "").await.unwrap();
            let mut after = 0;
            let mut seen = Vec::new();
            loop {
                match c.next_task(after).await.unwrap() {
                    Assignment::Stop => return seen,
                    Assignment::Task { round, task } => {
                        assert_eq!(task.slot, i as u64);
                        assert_eq!(task.base_round, round - 1);
                        // A digest of what arrived, so the payload need not be kept.
                        seen.push((round, task.payload.len(), task.payload[..8].to_vec()));
                        let up = vec![i as u8; UPLOAD_BYTES];
                        c.upload(round, up.clone(), &BTreeMap::new()).await.unwrap();
                        after = round;
                    }
                }
            }
        }));
    }
    hub.wait_for_clients(CLIENTS, Duration::from_secs(120)).await.unwrap();
    let join_s = t_join.elapsed().as_secs_f64();

    let mut held = Vec::new();
    let mut round_s = Vec::new();
    for round in 1..=ROUNDS {
        let model = Bytes::from(pseudo_random(MODEL_BYTES, round));
        let wakeups_before = hub.poll_wakeups();
        let deadline = SystemTime::now() + Duration::from_secs(120);
        let t0 = Instant::now();
        let work = (0..CLIENTS)
            .map(|i| {
                let task = Task {
                    kind: TaskKind::Train,
                    steps: 1,
                    deadline,
                    payload: model.clone(),
                    slot: i as u64,
                    base_round: round - 1,
                    secagg: bytes::Bytes::new(),
                };
                (format!("site-{i}"), task)
            })
            .collect();
        hub.dispatch(round, work).unwrap();
        held.push(hub.held_task_bytes());
        let got = hub.collect(round, deadline, CLIENTS).await.unwrap();
        round_s.push(t0.elapsed().as_secs_f64());
        assert_eq!(got.len(), CLIENTS);
        for (id, r) in &got {
            let i: usize = id.trim_start_matches("site-").parse().unwrap();
            assert_eq!(r.payload, vec![i as u8; UPLOAD_BYTES], "{id}");
        }
        // Each client's poll wakes for its own task (once, maybe twice if it re-polled as
        // the task landed); with one shared wake-up for every change it was woken by each
        // of the 200 uploads, about CLIENTS²/2 wake-ups a round.
        let wakeups = hub.poll_wakeups() - wakeups_before;
        assert!(wakeups <= 2 * CLIENTS as u64, "round {round}: {wakeups} long-poll wake-ups");
        println!("round {round}: {wakeups} long-poll wake-ups for {CLIENTS} clients");
    }
    hub.stop();
    for t in tasks {
        let seen = t.await.unwrap();
        assert_eq!(seen.len(), ROUNDS as usize);
        for (k, (round, len, head)) in seen.into_iter().enumerate() {
            assert_eq!((round, len), (k as u64 + 1, MODEL_BYTES));
            assert_eq!(head, pseudo_random(8, round));
        }
    }
    // One model's worth of task payload, not one per client.
    for (r, h) in held.iter().enumerate() {
        assert_eq!(*h, MODEL_BYTES as u64, "round {}: the hub holds {h} task bytes", r + 1);
    }
    println!(
        "{CLIENTS} clients, {} KiB model: joined in {join_s:.2} s, rounds {round_s:.2?} s, \
         task bytes held by the server {held:?}",
        MODEL_BYTES / 1024
    );
    server.shutdown().await.unwrap();
}
