//! The federation service end to end over loopback TLS.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeMap;
use std::time::{Duration, SystemTime};

use common::{Pki, credentials, pki, pseudo_random};
use covla_net::proto::federation as pb;
use covla_net::proto::federation::federation_client::FederationClient;
use covla_net::{
    Assignment, BlockingFedClient, BlockingFederationServer, ClientCredential, ClientOptions,
    Compression, FedClient, Hub, HubConfig, NetError, RunningServer, ServerOptions, ServerSecurity,
    Task, TaskKind, serve_federation, upload_chunks,
};
use tonic::Code;

struct Fed {
    _pki: Pki,
    server: RunningServer,
    hub: Hub,
    creds: Vec<ClientCredential>,
}

async fn start(config: HubConfig, n: usize) -> Fed {
    let pki = pki();
    let (mut creds, registry) = credentials(n, Some(&pki.ca_path));
    let options = ServerOptions::new("127.0.0.1:0".parse().unwrap(), pki.security.clone());
    let hub = Hub::new(config);
    let server = serve_federation(&options, registry, hub.clone()).await.unwrap();
    let url = format!("https://localhost:{}", server.local_addr().port());
    for c in &mut creds {
        c.server_url.clone_from(&url);
    }
    Fed { _pki: pki, server, hub, creds }
}

async fn joined(fed: &Fed, i: usize, options: ClientOptions) -> FedClient {
    let mut client = FedClient::connect(&fed.creds[i], options).await.unwrap();
    let info = client.join(100 * (i as u64 + 1), "layout-1").await.unwrap();
    assert_eq!(info.client_id, fed.creds[i].client_id);
    client
}

/// The generated client with the token attached, for sending what FedClient never would.
async fn raw(
    cred: &ClientCredential,
) -> FederationClient<
    tonic::service::interceptor::InterceptedService<
        tonic::transport::Channel,
        covla_net::auth::BearerToken,
    >,
> {
    let ca = std::fs::read(cred.ca_cert.as_ref().unwrap()).unwrap();
    let tls = tonic::transport::ClientTlsConfig::new()
        .ca_certificate(tonic::transport::Certificate::from_pem(ca));
    let channel = tonic::transport::Endpoint::from_shared(cred.server_url.clone())
        .unwrap()
        .tls_config(tls)
        .unwrap()
        .connect()
        .await
        .unwrap();
    FederationClient::with_interceptor(
        channel,
        covla_net::auth::BearerToken::new(&cred.token).unwrap(),
    )
}

fn task(payload: Vec<u8>, deadline: SystemTime) -> Task {
    Task {
        kind: TaskKind::Train,
        steps: 7,
        deadline,
        payload: payload.into(),
        slot: 0,
        base_round: 0,
        secagg: bytes::Bytes::new(),
    }
}

fn metrics(loss: f64) -> BTreeMap<String, f64> {
    BTreeMap::from([("loss".to_owned(), loss), ("steps".to_owned(), 7.0)])
}

fn reason(e: NetError) -> String {
    match e {
        NetError::Rejected { reason, .. } => reason,
        other => panic!("expected a refusal, got {other:?}"),
    }
}

async fn raw_upload(
    cred: &ClientCredential,
    header: pb::UploadHeader,
    data: Vec<u8>,
    chunk: usize,
) -> pb::UploadReply {
    let mut rpc = raw(cred).await;
    let chunks = upload_chunks(header, data, chunk);
    rpc.upload(tokio_stream::iter(chunks)).await.unwrap().into_inner()
}

fn far() -> SystemTime {
    SystemTime::now() + Duration::from_secs(60)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn full_round_with_three_clients() {
    let fed = start(HubConfig::default(), 3).await;
    let mut clients = Vec::new();
    for i in 0..3 {
        let options = ClientOptions {
            // One client compresses its upload, to cover both encodings in one round.
            upload_compression: if i == 1 {
                Compression::Zstd { level: 3 }
            } else {
                Compression::None
            },
            ..ClientOptions::default()
        };
        clients.push(joined(&fed, i, options).await);
    }
    assert_eq!(clients[0].heartbeat().await.unwrap(), 0);
    let status = fed.hub.wait_for_clients(3, Duration::from_secs(5)).await.unwrap();
    let samples: Vec<_> =
        status.iter().map(|c| (c.id.as_str(), c.num_samples, c.connected)).collect();
    assert_eq!(samples, [("site-0", 100, true), ("site-1", 200, true), ("site-2", 300, true)]);

    let deadline = SystemTime::now() + Duration::from_secs(120);
    let sent: Vec<Vec<u8>> = (0..3).map(|i| pseudo_random(3_000_000 + i, i as u64)).collect();
    let tasks = (0..3).map(|i| (format!("site-{i}"), task(sent[i].clone(), deadline))).collect();
    fed.hub.dispatch(1, tasks).unwrap();

    // The 3 MB task travels as a header and three 1 MiB-or-less data chunks.
    let mut rpc = raw(&fed.creds[0]).await;
    let mut stream = rpc.next_task(pb::TaskRequest { after_round: 0 }).await.unwrap().into_inner();
    let mut sizes = Vec::new();
    while let Some(chunk) = stream.message().await.unwrap() {
        match chunk.body.unwrap() {
            pb::task_chunk::Body::Header(h) => {
                assert_eq!((h.round, h.payload_bytes, h.steps), (1, 3_000_000, 7));
                sizes.push(0);
            }
            pb::task_chunk::Body::Data(d) => sizes.push(d.len()),
        }
    }
    assert_eq!(sizes, [0, 1 << 20, 1 << 20, 3_000_000 - (2 << 20)]);

    let mut uploads = Vec::new();
    for (i, client) in clients.iter_mut().enumerate() {
        let Assignment::Task { round, task } = client.next_task(0).await.unwrap() else {
            panic!("expected a task")
        };
        assert_eq!(round, 1);
        assert_eq!(task.payload, sent[i]);
        assert_eq!(task.steps, 7);
        assert_eq!(task.kind, TaskKind::Train);
        let ms = |t: SystemTime| t.duration_since(SystemTime::UNIX_EPOCH).unwrap().as_millis();
        assert_eq!(ms(task.deadline), ms(deadline));
        // Uploads are the client's own bytes, so a mix-up between clients would show.
        let mut back = task.payload.to_vec();
        back.reverse();
        back.truncate(2_500_000 + i);
        if i == 1 {
            back = vec![i as u8; 2_000_000];
        }
        client.upload(1, back.clone(), &metrics(i as f64 + 0.5)).await.unwrap();
        uploads.push(back);
    }
    let got = fed.hub.collect(1, deadline, 3).await.unwrap();
    assert_eq!(got.len(), 3);
    for (i, (id, received)) in got.iter().enumerate() {
        assert_eq!(id, &format!("site-{i}"));
        assert_eq!(received.payload, uploads[i]);
        assert_eq!(received.metrics, metrics(i as f64 + 0.5));
    }
    assert_eq!(clients[2].heartbeat().await.unwrap(), 1);

    fed.hub.stop();
    assert_eq!(clients[0].next_task(1).await.unwrap(), Assignment::Stop);
    fed.server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_and_missing_tokens_are_unauthenticated() {
    let fed = start(HubConfig::default(), 1).await;
    let mut wrong = fed.creds[0].clone();
    wrong.token = "00".repeat(32);
    let mut client = FedClient::connect(&wrong, ClientOptions::default()).await.unwrap();
    let err = client.join(1, "").await.unwrap_err();
    assert_eq!(err.code(), Some(Code::Unauthenticated), "{err}");

    let ca = std::fs::read(fed.creds[0].ca_cert.as_ref().unwrap()).unwrap();
    let tls = tonic::transport::ClientTlsConfig::new()
        .ca_certificate(tonic::transport::Certificate::from_pem(ca));
    let channel = tonic::transport::Endpoint::from_shared(fed.creds[0].server_url.clone())
        .unwrap()
        .tls_config(tls)
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut bare = FederationClient::new(channel);
    let status = bare.heartbeat(pb::HeartbeatRequest {}).await.unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated);
    assert!(fed.hub.clients().is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn uploads_only_for_the_round_given() {
    let fed = start(HubConfig::default(), 2).await;
    let mut a = joined(&fed, 0, ClientOptions::default()).await;
    let mut b = joined(&fed, 1, ClientOptions::default()).await;
    fed.hub.dispatch(1, vec![("site-0".to_owned(), task(vec![1; 10], far()))]).unwrap();
    let r = reason(b.upload(1, &b"x"[..], &metrics(0.0)).await.unwrap_err());
    assert!(r.contains("not given"), "{r}");
    let r = reason(a.upload(2, &b"x"[..], &metrics(0.0)).await.unwrap_err());
    assert!(r.contains("not given"), "{r}");
    // The refusals left the round untouched: site-0 can still upload round 1.
    a.upload(1, &b"ok"[..], &metrics(0.0)).await.unwrap();
    let got = fed.hub.collect(1, far(), 1).await.unwrap();
    assert_eq!(got[0].1.payload, b"ok");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn size_violations_are_refused() {
    let config = HubConfig { max_payload_bytes: 1 << 20, ..HubConfig::default() };
    let fed = start(config, 1).await;
    let mut a = joined(&fed, 0, ClientOptions::default()).await;
    fed.hub.dispatch(1, vec![("site-0".to_owned(), task(vec![1; 10], far()))]).unwrap();
    let header = |bytes: u64, compression: pb::Compression| pb::UploadHeader {
        round: 1,
        payload_bytes: bytes,
        compression: compression.into(),
        metrics: Default::default(),
    };

    // Declared over the limit: refused on the header, no data needed.
    let reply = raw_upload(&fed.creds[0], header(2 << 20, pb::Compression::None), vec![], 1).await;
    assert!(!reply.accepted);
    assert!(reply.reason.contains("exceeds the limit"), "{}", reply.reason);
    let r = reason(a.upload(1, vec![0; (1 << 20) + 1], &metrics(0.0)).await.unwrap_err());
    assert!(r.contains("exceeds the limit"), "{r}");

    // More bytes than declared.
    let reply = raw_upload(&fed.creds[0], header(10, pb::Compression::None), vec![7; 20], 4).await;
    assert!(!reply.accepted);
    assert!(reply.reason.contains("more than the declared 10"), "{}", reply.reason);

    // Fewer bytes than declared.
    let reply = raw_upload(&fed.creds[0], header(30, pb::Compression::None), vec![7; 20], 4).await;
    assert!(reply.reason.contains("ended after 20 of 30"), "{}", reply.reason);

    // Garbage declared as zstd.
    let garbage = b"this is not a zstd frame at all".to_vec();
    let n = garbage.len() as u64;
    let reply = raw_upload(&fed.creds[0], header(n, pb::Compression::Zstd), garbage, 8).await;
    assert!(!reply.accepted);
    assert!(reply.reason.contains("decompress"), "{}", reply.reason);

    // A zstd bomb: small on the wire, far over the limit once decoded.
    let bomb = zstd::bulk::compress(&vec![0u8; 64 << 20], 3).unwrap();
    let n = bomb.len() as u64;
    assert!(n < 1 << 20);
    let reply = raw_upload(&fed.creds[0], header(n, pb::Compression::Zstd), bomb, 1 << 20).await;
    assert!(!reply.accepted);
    assert!(reply.reason.contains("exceeds the limit"), "{}", reply.reason);

    // None of that consumed the client's upload for the round.
    a.upload(1, &b"fine"[..], &metrics(1.0)).await.unwrap();
    assert_eq!(fed.hub.collect(1, far(), 1).await.unwrap()[0].1.payload, b"fine");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn second_upload_is_refused() {
    let fed = start(HubConfig::default(), 1).await;
    let mut a = joined(&fed, 0, ClientOptions::default()).await;
    fed.hub.dispatch(1, vec![("site-0".to_owned(), task(vec![1; 10], far()))]).unwrap();
    a.upload(1, &b"first"[..], &metrics(1.0)).await.unwrap();
    let r = reason(a.upload(1, &b"second"[..], &metrics(2.0)).await.unwrap_err());
    assert!(r.contains("already uploaded"), "{r}");
    let got = fed.hub.collect(1, far(), 1).await.unwrap();
    assert_eq!((got[0].1.payload.as_slice(), got[0].1.metrics["loss"]), (&b"first"[..], 1.0));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn collect_returns_at_the_deadline_without_the_silent_client() {
    let fed = start(HubConfig::default(), 3).await;
    let mut clients = Vec::new();
    for i in 0..3 {
        clients.push(joined(&fed, i, ClientOptions::default()).await);
    }
    let deadline = SystemTime::now() + Duration::from_millis(1500);
    let tasks =
        (0..3).map(|i| (format!("site-{i}"), task(vec![i as u8; 1000], deadline))).collect();
    fed.hub.dispatch(1, tasks).unwrap();
    for (i, c) in clients.iter_mut().enumerate().take(2) {
        assert!(matches!(c.next_task(0).await.unwrap(), Assignment::Task { round: 1, .. }));
        c.upload(1, vec![i as u8; 5], &metrics(0.0)).await.unwrap();
    }
    let got = fed.hub.collect(1, deadline, 2).await.unwrap();
    assert!(SystemTime::now() >= deadline);
    let ids: Vec<_> = got.iter().map(|(id, r)| (id.as_str(), r.payload.clone())).collect();
    assert_eq!(ids, [("site-0", vec![0; 5]), ("site-1", vec![1; 5])]);
    // The late client is refused once the round has closed.
    let r = reason(clients[2].upload(1, &b"late"[..], &metrics(0.0)).await.unwrap_err());
    assert!(r.contains("deadline"), "{r}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn too_few_uploads_is_an_error() {
    let fed = start(HubConfig::default(), 2).await;
    let mut a = joined(&fed, 0, ClientOptions::default()).await;
    let _b = joined(&fed, 1, ClientOptions::default()).await;
    let deadline = SystemTime::now() + Duration::from_millis(500);
    let tasks = (0..2).map(|i| (format!("site-{i}"), task(vec![0; 4], deadline))).collect();
    fed.hub.dispatch(1, tasks).unwrap();
    a.upload(1, &b"a"[..], &metrics(0.0)).await.unwrap();
    match fed.hub.collect(1, deadline, 2).await {
        Err(NetError::TooFewUploads { round: 1, got: 1, need: 2 }) => {}
        other => panic!("expected TooFewUploads, got {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn long_poll_waits_for_a_later_dispatch() {
    let config = HubConfig { long_poll: Duration::from_millis(200), ..HubConfig::default() };
    let fed = start(config, 1).await;
    let mut a = joined(&fed, 0, ClientOptions::default()).await;
    let hub = fed.hub.clone();
    let dispatcher = tokio::spawn(async move {
        // Several long polls expire before the task exists.
        tokio::time::sleep(Duration::from_millis(700)).await;
        hub.dispatch(3, vec![("site-0".to_owned(), task(b"later".to_vec(), far()))]).unwrap();
    });
    match a.next_task(0).await.unwrap() {
        Assignment::Task { round, task } => {
            assert_eq!((round, &task.payload[..]), (3, &b"later"[..]))
        }
        Assignment::Stop => panic!("unexpected stop"),
    }
    dispatcher.await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn join_checks_version_and_layout() {
    let config = HubConfig { layout_digest: Some("layout-1".to_owned()), ..HubConfig::default() };
    let fed = start(config, 1).await;
    let mut rpc = raw(&fed.creds[0]).await;
    let req = |v: u32, layout: &str| pb::JoinRequest {
        protocol_version: v,
        num_samples: 1,
        layout_digest: layout.to_owned(),
        client_software: "test".to_owned(),
    };
    let s = rpc.join(req(99, "layout-1")).await.unwrap_err();
    assert_eq!(s.code(), Code::FailedPrecondition);
    assert!(s.message().contains("protocol version 99"), "{}", s.message());
    let s = rpc.join(req(covla_net::PROTOCOL_VERSION, "layout-2")).await.unwrap_err();
    assert!(s.message().contains("layout digest"), "{}", s.message());
    // Heartbeats before a successful join are refused too.
    let s = rpc.heartbeat(pb::HeartbeatRequest {}).await.unwrap_err();
    assert_eq!(s.code(), Code::FailedPrecondition);
    let reply = rpc.join(req(covla_net::PROTOCOL_VERSION, "layout-1")).await.unwrap().into_inner();
    assert_eq!(reply.client_id, "site-0");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn plaintext_is_loopback_only() {
    let (mut creds, registry) = credentials(1, None);
    let open =
        ServerOptions::new("0.0.0.0:0".parse().unwrap(), ServerSecurity::PlaintextLoopbackOnly);
    let err = serve_federation(&open, registry.clone(), Hub::new(HubConfig::default())).await;
    assert!(matches!(err, Err(NetError::PlaintextNotLoopback { .. })), "{err:?}");

    // The client refuses http:// to a routable host before opening any connection.
    creds[0].server_url = "http://10.1.2.3:7443".to_owned();
    let err = FedClient::connect(&creds[0], ClientOptions::default()).await.unwrap_err();
    assert!(matches!(err, NetError::PlaintextNotLoopback { .. }), "{err:?}");

    // On loopback, plain text works when asked for.
    let local =
        ServerOptions::new("127.0.0.1:0".parse().unwrap(), ServerSecurity::PlaintextLoopbackOnly);
    let server = serve_federation(&local, registry, Hub::new(HubConfig::default())).await.unwrap();
    creds[0].server_url = format!("http://127.0.0.1:{}", server.local_addr().port());
    let mut client = FedClient::connect(&creds[0], ClientOptions::default()).await.unwrap();
    assert_eq!(client.join(5, "").await.unwrap().client_id, "site-0");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wait_for_clients_times_out() {
    let fed = start(HubConfig::default(), 2).await;
    let _a = joined(&fed, 0, ClientOptions::default()).await;
    match fed.hub.wait_for_clients(2, Duration::from_millis(300)).await {
        Err(NetError::NotEnoughClients { have: 1, need: 2 }) => {}
        other => panic!("expected NotEnoughClients, got {other:?}"),
    }
}

#[test]
fn blocking_round_trip_and_heartbeat_lapse() {
    let pki = pki();
    let (mut creds, registry) = credentials(1, Some(&pki.ca_path));
    let options = ServerOptions::new("127.0.0.1:0".parse().unwrap(), pki.security.clone());
    // The client heartbeats every second; a 3 s timeout sees it connected until it goes away.
    let config = HubConfig {
        heartbeat_interval: Duration::from_secs(1),
        heartbeat_timeout: Duration::from_secs(3),
        ..HubConfig::default()
    };
    let server = BlockingFederationServer::start(&options, registry, config).unwrap();
    creds[0].server_url = format!("https://localhost:{}", server.local_addr().unwrap().port());
    let cred = creds[0].clone();
    let client = std::thread::spawn(move || {
        let mut c = BlockingFedClient::connect(&cred, ClientOptions::default()).unwrap();
        c.join(42, "l").unwrap();
        let Assignment::Task { round, task } = c.next_task(0).unwrap() else { panic!("stop") };
        // Longer than the heartbeat timeout: only the background heartbeat keeps it connected.
        std::thread::sleep(Duration::from_secs(4));
        let mut out = task.payload.to_vec();
        out.push(round as u8);
        c.upload(round, out.clone(), &BTreeMap::new()).unwrap();
        assert_eq!(c.next_task(round).unwrap(), Assignment::Stop);
    });
    server.wait_for_clients(1, Duration::from_secs(10)).unwrap();
    let deadline = SystemTime::now() + Duration::from_secs(60);
    server.dispatch(1, vec![("site-0".to_owned(), task(vec![9; 3], deadline))]).unwrap();
    std::thread::sleep(Duration::from_millis(3500));
    assert!(server.hub().clients()[0].connected);
    let got = server.collect(1, deadline, 1).unwrap();
    assert_eq!(got[0].1.payload, [9, 9, 9, 1]);
    server.stop();
    client.join().unwrap();
    // The client is gone: no more heartbeats, so it lapses.
    std::thread::sleep(Duration::from_millis(3500));
    assert!(!server.hub().clients()[0].connected);
    server.shutdown().unwrap();
}

/// A client that opens an upload and then trickles (here: sends nothing after the header)
/// loses the upload after the idle timeout, not at the end of the round; its slot is free
/// again for a real upload.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_upload_is_dropped_after_the_idle_timeout() {
    let config =
        HubConfig { upload_idle_timeout: Duration::from_millis(300), ..HubConfig::default() };
    let fed = start(config, 1).await;
    let mut a = joined(&fed, 0, ClientOptions::default()).await;
    fed.hub.dispatch(1, vec![("site-0".to_owned(), task(vec![1; 10], far()))]).unwrap();
    let header = pb::UploadHeader {
        round: 1,
        payload_bytes: 1000,
        compression: pb::Compression::None.into(),
        metrics: Default::default(),
    };
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut chunks = upload_chunks(header, vec![0u8; 10], 10).into_iter();
    tx.send(chunks.next().unwrap()).await.unwrap();
    tx.send(chunks.next().unwrap()).await.unwrap();
    let mut rpc = raw(&fed.creds[0]).await;
    let t0 = std::time::Instant::now();
    let call = rpc.upload(tokio_stream::wrappers::ReceiverStream::new(rx));
    let reply = tokio::time::timeout(Duration::from_secs(10), call).await.unwrap().unwrap();
    let reply = reply.into_inner();
    drop(tx);
    assert!(!reply.accepted);
    assert!(reply.reason.contains("no upload data"), "{}", reply.reason);
    assert!(t0.elapsed() < Duration::from_secs(5), "dropped after {:?}", t0.elapsed());
    a.upload(1, &b"fine"[..], &metrics(1.0)).await.unwrap();
    assert_eq!(fed.hub.collect(1, far(), 1).await.unwrap()[0].1.payload, b"fine");
}

/// NextTask long polls past the per-client limit are refused at once; closing one frees its
/// place.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn next_task_streams_are_limited_per_client() {
    let config = HubConfig {
        long_poll: Duration::from_secs(3),
        max_task_streams_per_client: 2,
        ..HubConfig::default()
    };
    let fed = start(config, 1).await;
    let _a = joined(&fed, 0, ClientOptions::default()).await;
    let poll = || {
        let cred = fed.creds[0].clone();
        tokio::spawn(async move {
            let mut rpc = raw(&cred).await;
            rpc.next_task(pb::TaskRequest { after_round: 0 }).await.map(|_| ())
        })
    };
    let (p1, p2) = (poll(), poll());
    tokio::time::sleep(Duration::from_millis(300)).await;
    let t0 = std::time::Instant::now();
    let third = poll().await.unwrap().unwrap_err();
    assert_eq!(third.code(), tonic::Code::ResourceExhausted, "{third}");
    assert!(t0.elapsed() < Duration::from_secs(2), "refused after {:?}", t0.elapsed());
    // The first two end at the long-poll timeout with an empty stream.
    p1.await.unwrap().unwrap();
    p2.await.unwrap().unwrap();
    poll().await.unwrap().unwrap();
}

/// A client re-joining in a loop is refused past `max_joins_per_minute` with
/// RESOURCE_EXHAUSTED, and its joins wake no other client's long poll: another client's
/// poll still ends at its own timeout, with nothing, and that client joins as usual.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_rejoining_in_a_loop_is_refused_and_disturbs_no_one() {
    let config = HubConfig {
        long_poll: Duration::from_secs(2),
        max_joins_per_minute: 3,
        ..HubConfig::default()
    };
    let fed = start(config, 2).await;
    let mut other = joined(&fed, 1, ClientOptions::default()).await;
    let wakeups = fed.hub.poll_wakeups();
    let poll = tokio::spawn(async move { other.next_task(0).await.unwrap() });
    tokio::time::sleep(Duration::from_millis(200)).await;
    let mut looping = FedClient::connect(&fed.creds[0], ClientOptions::default()).await.unwrap();
    for _ in 0..3 {
        looping.join(1, "").await.unwrap();
    }
    let e = looping.join(1, "").await.unwrap_err();
    match &e {
        NetError::Rpc { status, .. } => {
            assert_eq!(status.code(), Code::ResourceExhausted, "{e}");
            assert!(status.message().contains("3 joins per minute"), "{e}");
        }
        other => panic!("expected a refusal, got {other:?}"),
    }
    assert_eq!(fed.hub.poll_wakeups(), wakeups, "the joins woke another client's long poll");
    // The other client's poll is still open (no task, no STOP): stop the run to end it.
    assert!(!poll.is_finished());
    fed.hub.stop();
    assert_eq!(poll.await.unwrap(), Assignment::Stop);
    assert_eq!(fed.hub.clients().len(), 2);
}

/// A client with a valid token cannot take over a sample-weighted mean: its Join may declare
/// at most the cap the operator put in its registry entry (or 2^40 without one, so no total
/// of weights can overflow), and the count of its first Join is fixed for the run.
#[tokio::test]
async fn declared_sample_counts_are_capped_by_the_registry_and_fixed_for_the_run() {
    let pki = pki();
    let mut file = covla_net::RegistryFile::default();
    let mut creds = Vec::new();
    for (i, cap) in [Some(500u64), None].into_iter().enumerate() {
        let (c, e) =
            covla_net::issue_credential(&format!("site-{i}"), "unset", Some(pki.ca_path.clone()))
                .unwrap();
        creds.push(c);
        file.clients.push(covla_net::RegistryEntry { max_samples: cap, ..e });
    }
    let registry = covla_net::TokenRegistry::new(&file).unwrap();
    let options = ServerOptions::new("127.0.0.1:0".parse().unwrap(), pki.security.clone());
    let hub = Hub::new(HubConfig::default());
    let server = serve_federation(&options, registry, hub.clone()).await.unwrap();
    for c in &mut creds {
        c.server_url = format!("https://localhost:{}", server.local_addr().port());
    }
    let refused = |e: NetError, want: &str| match &e {
        NetError::Rpc { status, .. } => {
            assert_eq!(status.code(), Code::FailedPrecondition, "{e}");
            assert!(status.message().contains(want), "{e}");
        }
        other => panic!("expected a refusal, got {other:?}"),
    };
    let mut capped = FedClient::connect(&creds[0], ClientOptions::default()).await.unwrap();
    refused(capped.join(1_000_000_000_000_000, "").await.unwrap_err(), "more than the 500");
    assert!(hub.clients().is_empty(), "a refused Join must not register the client");
    capped.join(400, "").await.unwrap();
    refused(capped.join(450, "").await.unwrap_err(), "fixed for the run");
    refused(capped.join(500, "").await.unwrap_err(), "fixed for the run");
    capped.join(400, "").await.unwrap();
    let mut uncapped = FedClient::connect(&creds[1], ClientOptions::default()).await.unwrap();
    refused(uncapped.join(u64::MAX, "").await.unwrap_err(), "no max_samples");
    uncapped.join(1 << 40, "").await.unwrap();
    let weights: BTreeMap<String, u64> =
        hub.clients().into_iter().map(|c| (c.id, c.num_samples)).collect();
    assert_eq!(weights, BTreeMap::from([("site-0".into(), 400), ("site-1".into(), 1 << 40)]));
    // The registry refuses a cap above the bound when it is loaded.
    file.clients[1].max_samples = Some((1 << 40) + 1);
    let e = covla_net::TokenRegistry::new(&file).unwrap_err().to_string();
    assert!(e.contains("max_samples"), "{e}");
}

/// An Upload call that never sends its header held its stream open forever (only later
/// messages had the idle timeout); it is now refused after `upload_idle_timeout`. Heartbeats
/// past `max_heartbeats_per_minute` are refused with RESOURCE_EXHAUSTED, and the client is
/// still served.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_headerless_upload_times_out_and_heartbeats_are_rate_limited() {
    let config = HubConfig {
        upload_idle_timeout: Duration::from_millis(300),
        max_heartbeats_per_minute: 5,
        ..HubConfig::default()
    };
    let fed = start(config, 1).await;
    let mut a = joined(&fed, 0, ClientOptions::default()).await;
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::UploadChunk>(1);
    let mut rpc = raw(&fed.creds[0]).await;
    let t0 = std::time::Instant::now();
    let call = rpc.upload(tokio_stream::wrappers::ReceiverStream::new(rx));
    let reply = tokio::time::timeout(Duration::from_secs(10), call)
        .await
        .expect("an Upload with no header is held open")
        .unwrap()
        .into_inner();
    drop(tx);
    assert!(!reply.accepted);
    assert!(reply.reason.contains("no upload header"), "{}", reply.reason);
    assert!(t0.elapsed() < Duration::from_secs(5), "dropped after {:?}", t0.elapsed());

    // The joined client's own background heartbeat may have used some of the five.
    let mut answered = 0;
    let mut refusal = None;
    for _ in 0..10 {
        match rpc.heartbeat(pb::HeartbeatRequest::default()).await {
            Ok(_) => answered += 1,
            Err(e) => {
                refusal = Some(e);
                break;
            }
        }
    }
    assert!((1..=5).contains(&answered), "{answered} heartbeats answered");
    let e = refusal.expect("heartbeats are not limited");
    assert_eq!(e.code(), Code::ResourceExhausted, "{e}");
    assert!(e.message().contains("5 heartbeats per minute"), "{e}");
    fed.hub.dispatch(1, vec![("site-0".to_owned(), task(vec![1; 10], far()))]).unwrap();
    a.upload(1, &b"fine"[..], &metrics(1.0)).await.unwrap();
    assert_eq!(fed.hub.collect(1, far(), 1).await.unwrap()[0].1.payload, b"fine");
}

/// A client with a valid token cannot hold every connection permit: past
/// `max_connections_per_client` its further connections are refused (RESOURCE_EXHAUSTED), and
/// closing one frees its place.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_are_limited_per_client() {
    let pki = pki();
    let (mut creds, registry) = credentials(2, Some(&pki.ca_path));
    let mut options = ServerOptions::new("127.0.0.1:0".parse().unwrap(), pki.security.clone());
    options.limits.max_connections_per_client = 2;
    let hub = Hub::new(HubConfig::default());
    let server = serve_federation(&options, registry, hub.clone()).await.unwrap();
    for c in &mut creds {
        c.server_url = format!("https://localhost:{}", server.local_addr().port());
    }
    let mut held = Vec::new();
    for _ in 0..2 {
        let mut c = FedClient::connect(&creds[0], ClientOptions::default()).await.unwrap();
        c.join(1, "").await.unwrap();
        held.push(c);
    }
    let mut third = FedClient::connect(&creds[0], ClientOptions::default()).await.unwrap();
    match third.join(1, "").await.unwrap_err() {
        NetError::Rpc { status, .. } => {
            assert_eq!(status.code(), Code::ResourceExhausted, "{status}");
            assert!(status.message().contains("2 connections per client"), "{status}");
        }
        other => panic!("expected a refusal, got {other:?}"),
    }
    // Another client is not affected.
    let mut other = FedClient::connect(&creds[1], ClientOptions::default()).await.unwrap();
    other.join(1, "").await.unwrap();
    // Closing a connection frees its place.
    drop(held.pop());
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut again = FedClient::connect(&creds[0], ClientOptions::default()).await.unwrap();
    again.join(1, "").await.unwrap();
}
