//! The policy service end to end over loopback TLS, with a deterministic test provider.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use common::{credentials, pki};
use covla_net::proto::policy as pb;
use covla_net::{
    ActionProvider, Actions, ClientCredential, ImageSpec, Observation, PolicyClient,
    PolicyDescription, ProviderError, RunningServer, ServerOptions, serve_policy,
};
use tonic::Code;

/// Actions are a closed form of the inputs, so the test can recompute them independently:
/// a[t][d] = seed + (t + 1) * sum(state) + d + first byte of each image (summed).
struct Echo {
    seeds: Mutex<HashMap<String, u64>>,
}

fn description() -> PolicyDescription {
    let spec =
        |key: &str, h, w| ImageSpec { key: key.to_owned(), height: h, width: w, channels: 3 };
    PolicyDescription {
        name: "echo".to_owned(),
        images: vec![spec("observation.images.top", 4, 6), spec("observation.images.wrist", 2, 2)],
        state_dim: 3,
        action_dim: 2,
        chunk_size: 4,
        n_action_steps: 2,
    }
}

impl ActionProvider for Echo {
    fn info(&self) -> PolicyDescription {
        description()
    }

    fn reset(&self, session: &str, seed: u64) -> Result<(), ProviderError> {
        self.seeds.lock().unwrap().insert(session.to_owned(), seed);
        Ok(())
    }

    fn infer(&self, obs: Observation) -> Result<Actions, ProviderError> {
        let seed =
            *self.seeds.lock().unwrap().get(&obs.session).ok_or_else(|| {
                ProviderError::Invalid(format!("unknown session {:?}", obs.session))
            })?;
        assert_eq!(obs.images[0].key, "observation.images.top");
        assert_eq!(obs.images[0].shape, [4, 6, 3]);
        let pixels: f32 = obs.images.iter().map(|i| f32::from(i.data[0])).sum();
        let s: f32 = obs.state.iter().sum();
        let mut actions = Vec::new();
        for t in 0..4 {
            for d in 0..2 {
                actions.push(seed as f32 + (t + 1) as f32 * s + d as f32 + pixels);
            }
        }
        Ok(Actions { actions, steps: 4, action_dim: 2 })
    }
}

async fn start(max_message: usize) -> (common::Pki, RunningServer, ClientCredential) {
    let pki = pki();
    let (mut creds, registry) = credentials(1, Some(&pki.ca_path));
    let options = ServerOptions::new("127.0.0.1:0".parse().unwrap(), pki.security.clone());
    let provider = Arc::new(Echo { seeds: Mutex::new(HashMap::new()) });
    let server = serve_policy(&options, registry, provider, max_message).await.unwrap();
    creds[0].server_url = format!("https://127.0.0.1:{}", server.local_addr().port());
    (pki, server, creds.remove(0))
}

fn image(key: &str, h: u32, w: u32, first: u8) -> pb::Image {
    let mut data = vec![0u8; (h * w * 3) as usize];
    data[0] = first;
    pb::Image { key: key.to_owned(), height: h, width: w, channels: 3, data: data.into() }
}

fn request() -> pb::InferRequest {
    pb::InferRequest {
        session: "ep".to_owned(),
        // Given in the opposite order from the description: the server reorders.
        images: vec![
            image("observation.images.wrist", 2, 2, 20),
            image("observation.images.top", 4, 6, 10),
        ],
        state: vec![0.5, 1.0, 1.5],
        instruction: "put the bowl on the plate".to_owned(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn info_reset_infer_round_trip() {
    let (_pki, server, cred) = start(covla_net::DEFAULT_POLICY_MESSAGE_BYTES).await;
    let mut client = PolicyClient::connect(&cred, 1 << 20).await.unwrap();
    let info = client.info().await.unwrap();
    assert_eq!(info.name, "echo");
    let keys: Vec<_> =
        info.image_keys.iter().map(|k| (k.key.as_str(), k.height, k.width)).collect();
    assert_eq!(keys, [("observation.images.top", 4, 6), ("observation.images.wrist", 2, 2)]);
    assert_eq!(
        (info.state_dim, info.action_dim, info.chunk_size, info.n_action_steps),
        (3, 2, 4, 2)
    );

    client.reset("ep", 100).await.unwrap();
    let chunk = client.infer(request()).await.unwrap();
    assert_eq!((chunk.steps, chunk.action_dim), (4, 2));
    // seed 100, sum(state) 3, pixels 10 + 20.
    let expected: Vec<f32> =
        (0..4).flat_map(|t| (0..2).map(move |d| 130.0 + 3.0 * (t + 1) as f32 + d as f32)).collect();
    assert_eq!(chunk.actions, expected);
    assert!(chunk.latency_ms >= 0.0);
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn malformed_requests_are_invalid_arguments() {
    let (_pki, _server, cred) = start(64 << 10).await;
    let mut client = PolicyClient::connect(&cred, 1 << 20).await.unwrap();
    client.reset("ep", 1).await.unwrap();
    let check = |req: pb::InferRequest, needle: &'static str| {
        let mut client = client.clone();
        async move {
            let err = client.infer(req).await.unwrap_err();
            assert_eq!(err.code(), Some(Code::InvalidArgument), "{err}");
            assert!(err.to_string().contains(needle), "{err} lacks {needle:?}");
        }
    };
    let mut r = request();
    r.images[1].data.truncate(10);
    check(r, "has 10 bytes").await;
    let mut r = request();
    r.images[1].width = 5;
    check(r, "the policy expects 4x6x3").await;
    let mut r = request();
    r.images.pop();
    check(r, "is missing").await;
    let mut r = request();
    r.images.push(image("observation.images.top", 4, 6, 0));
    check(r, "given twice").await;
    let mut r = request();
    r.images.push(image("observation.images.side", 1, 1, 0));
    check(r, "not one the policy takes").await;
    let mut r = request();
    r.state[1] = f32::NAN;
    check(r, "state[1] is not finite").await;
    let mut r = request();
    r.state.push(0.0);
    check(r, "state has 4 values").await;
    let mut r = request();
    r.session = "never-reset".to_owned();
    check(r, "unknown session").await;

    // Over the server's message limit: refused by the transport, never decoded.
    let mut r = request();
    r.instruction = "x".repeat(128 << 10);
    let err = client.infer(r).await.unwrap_err();
    assert_eq!(err.code(), Some(Code::OutOfRange), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_token_is_unauthenticated() {
    let (_pki, _server, mut cred) = start(1 << 20).await;
    cred.token = "ab".repeat(32);
    let mut client = PolicyClient::connect(&cred, 1 << 20).await.unwrap();
    let err = client.info().await.unwrap_err();
    assert_eq!(err.code(), Some(Code::Unauthenticated), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_belong_to_their_caller() {
    let pki = pki();
    let (mut creds, registry) = credentials(2, Some(&pki.ca_path));
    let options = ServerOptions::new("127.0.0.1:0".parse().unwrap(), pki.security.clone());
    let provider = Arc::new(Echo { seeds: Mutex::new(HashMap::new()) });
    let server =
        serve_policy(&options, registry, provider, covla_net::DEFAULT_POLICY_MESSAGE_BYTES)
            .await
            .unwrap();
    for c in &mut creds {
        c.server_url = format!("https://127.0.0.1:{}", server.local_addr().port());
    }
    let mut alice = PolicyClient::connect(&creds[0], 1 << 20).await.unwrap();
    let mut mallory = PolicyClient::connect(&creds[1], 1 << 20).await.unwrap();
    alice.reset("ep", 100).await.unwrap();
    let before = alice.infer(request()).await.unwrap().actions;
    // The same session name from another caller is another session: it cannot drive
    // alice's episode before resetting its own, and its reset does not touch hers.
    let err = mallory.infer(request()).await.unwrap_err();
    assert_eq!(err.code(), Some(Code::InvalidArgument), "{err}");
    mallory.reset("ep", 7).await.unwrap();
    assert_ne!(mallory.infer(request()).await.unwrap().actions, before);
    assert_eq!(alice.infer(request()).await.unwrap().actions, before);
    server.shutdown().await.unwrap();
}

/// Silent sockets that never start TLS, from a peer with no token: beyond the cap they are
/// closed at accept, within it the handshake deadline closes them, and a real client still
/// gets through. Bounded: 40 sockets, a few seconds.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silent_connections_cannot_starve_a_client() {
    use std::time::{Duration, Instant};
    use tokio::io::AsyncReadExt;

    let pki = pki();
    let (mut creds, registry) = credentials(1, Some(&pki.ca_path));
    let mut options = ServerOptions::new("127.0.0.1:0".parse().unwrap(), pki.security.clone());
    options.limits.max_connections = 8;
    options.limits.handshake_timeout = Duration::from_millis(700);
    let provider = Arc::new(Echo { seeds: Mutex::new(HashMap::new()) });
    let server = serve_policy(&options, registry, provider, 1 << 20).await.unwrap();
    let addr = server.local_addr();
    creds[0].server_url = format!("https://127.0.0.1:{}", addr.port());

    let mut silent = Vec::with_capacity(40);
    for _ in 0..40 {
        silent.push(tokio::net::TcpStream::connect(addr).await.unwrap());
    }
    // Every silent socket is closed by the server (EOF or reset): the 32 over the cap at
    // accept, well before the handshake deadline, the first eight at the deadline; none is
    // left holding a slot.
    let t0 = Instant::now();
    let waits: Vec<_> = silent
        .into_iter()
        .map(|mut s| {
            tokio::spawn(async move {
                let mut b = [0u8; 1];
                match tokio::time::timeout(Duration::from_secs(5), s.read(&mut b)).await {
                    Ok(Ok(0) | Err(_)) => Some(t0.elapsed()),
                    Ok(Ok(n)) => panic!("the server sent {n} bytes to a silent socket"),
                    Err(_) => None,
                }
            })
        })
        .collect();
    let mut closed_at = Vec::new();
    for w in waits {
        closed_at.extend(w.await.unwrap());
    }
    assert_eq!(closed_at.len(), 40, "silent sockets still open after {:?}", t0.elapsed());
    let early = closed_at.iter().filter(|t| **t < Duration::from_millis(500)).count();
    assert!(early >= 32, "only {early} sockets refused at accept: {closed_at:?}");
    assert!(t0.elapsed() < Duration::from_secs(4), "closing took {:?}", t0.elapsed());

    let mut client = PolicyClient::connect(&creds[0], 1 << 20).await.unwrap();
    assert_eq!(client.info().await.unwrap().name, "echo");
    server.shutdown().await.unwrap();
}

/// A CA (PEM) and its issuer, for client certificates.
fn client_ca(name: &str) -> (String, rcgen::Issuer<'static, rcgen::KeyPair>) {
    use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair};
    let key = KeyPair::generate().unwrap();
    let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
    params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    params.distinguished_name.push(DnType::CommonName, name);
    let cert = params.self_signed(&key).unwrap();
    (cert.pem(), Issuer::new(params, key))
}

/// A client certificate for `id` signed by `issuer`, written as PEM files into `dir`.
fn client_cert(
    dir: &std::path::Path,
    id: &str,
    issuer: &rcgen::Issuer<'static, rcgen::KeyPair>,
) -> (std::path::PathBuf, std::path::PathBuf) {
    use rcgen::{CertificateParams, DnType, KeyPair};
    let key = KeyPair::generate().unwrap();
    let mut params = CertificateParams::new(Vec::<String>::new()).unwrap();
    params.distinguished_name.push(DnType::CommonName, id);
    let cert = params.signed_by(&key, issuer).unwrap();
    let (c, k) = (dir.join(format!("{id}.pem")), dir.join(format!("{id}.key")));
    std::fs::write(&c, cert.pem()).unwrap();
    std::fs::write(&k, key.serialize_pem()).unwrap();
    (c, k)
}

/// Mutual TLS on top of bearer tokens: a valid token alone, or with a certificate from
/// another CA, is refused; with a certificate from the operator's client CA it is served.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn mutual_tls_requires_a_certificate_from_the_operators_ca() {
    let pki = pki();
    let (ca_pem, issuer) = client_ca("covla operator client CA");
    let (_, stranger) = client_ca("someone else's CA");
    let covla_net::ServerSecurity::Tls { cert_pem, key_pem, .. } = pki.security.clone() else {
        panic!("the test PKI serves TLS")
    };
    let security = covla_net::ServerSecurity::Tls {
        cert_pem,
        key_pem,
        client_ca_pem: Some(ca_pem.into_bytes()),
    };
    let (mut creds, registry) = credentials(1, Some(&pki.ca_path));
    let options = ServerOptions::new("127.0.0.1:0".parse().unwrap(), security);
    let provider = Arc::new(Echo { seeds: Mutex::new(HashMap::new()) });
    let server = serve_policy(&options, registry, provider, 1 << 20).await.unwrap();
    creds[0].server_url = format!("https://127.0.0.1:{}", server.local_addr().port());
    let try_info = |cred: ClientCredential| async move {
        let mut c = PolicyClient::connect(&cred, 1 << 20).await?;
        c.info().await
    };
    let token_only = creds[0].clone();
    assert!(try_info(token_only).await.is_err(), "served without a client certificate");
    let (c, k) = client_cert(&pki.dir, "site-0-stranger", &stranger);
    let mut forged = creds[0].clone();
    (forged.client_cert, forged.client_key) = (Some(c), Some(k));
    assert!(try_info(forged).await.is_err(), "served a certificate from another CA");
    let (c, k) = client_cert(&pki.dir, "site-0", &issuer);
    let mut good = creds[0].clone();
    (good.client_cert, good.client_key) = (Some(c), Some(k));
    assert_eq!(try_info(good).await.unwrap().name, "echo");
    server.shutdown().await.unwrap();
}

/// Connections from a peer with no token that finish TLS and the HTTP/2 handshake and then
/// send no request: before, each held a connection permit for as long as it stayed open (the
/// handshake deadline covers TLS only), so as many as the cap kept every real client out.
/// Now a connection that has carried no authenticated request `auth_timeout` after accept is
/// closed, and a real client is served once they are gone, while the flood is still open.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_connections_after_tls_cannot_starve_a_client() {
    use std::time::{Duration, Instant};
    use tonic::transport::{Certificate, ClientTlsConfig, Endpoint};

    let pki = pki();
    let (mut creds, registry) = credentials(1, Some(&pki.ca_path));
    let mut options = ServerOptions::new("127.0.0.1:0".parse().unwrap(), pki.security.clone());
    options.limits.max_connections = 8;
    options.limits.auth_timeout = Duration::from_secs(3);
    let provider = Arc::new(Echo { seeds: Mutex::new(HashMap::new()) });
    let server = serve_policy(&options, registry, provider, 1 << 20).await.unwrap();
    let url = format!("https://127.0.0.1:{}", server.local_addr().port());
    creds[0].server_url.clone_from(&url);
    let ca = std::fs::read(&pki.ca_path).unwrap();
    let tls = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(&ca));

    // Fill every permit with connections that are fully set up (TLS, HTTP/2 preface and
    // settings) and never send a request; they answer the server's pings, so keepalive alone
    // never closes them.
    let t0 = Instant::now();
    let mut idle = Vec::new();
    for _ in 0..8 {
        let ep = Endpoint::from_shared(url.clone()).unwrap().tls_config(tls.clone()).unwrap();
        idle.push(ep.connect().await.unwrap());
    }
    // While they hold the permits, a real client is refused at accept.
    let early =
        tokio::time::timeout(Duration::from_millis(500), PolicyClient::connect(&creds[0], 1 << 20))
            .await;
    assert!(t0.elapsed() < Duration::from_secs(3), "the flood took {:?}", t0.elapsed());
    assert!(!matches!(early, Ok(Ok(_))), "a client got through while the permits were held");
    // After the auth timeout they are closed, and the real client gets through; the idle
    // channels are still held by this test, so nothing but the server freed the permits.
    tokio::time::sleep(Duration::from_millis(3300).saturating_sub(t0.elapsed())).await;
    let mut client =
        tokio::time::timeout(Duration::from_secs(10), PolicyClient::connect(&creds[0], 1 << 20))
            .await
            .expect("the idle connections still hold every permit")
            .unwrap();
    assert_eq!(client.info().await.unwrap().name, "echo");
    // An authenticated connection is not closed by the same rule.
    tokio::time::sleep(Duration::from_millis(3500)).await;
    assert_eq!(client.info().await.unwrap().name, "echo");
    drop(idle);
    server.shutdown().await.unwrap();
}

/// The Echo policy taking 300 ms per call, as a real forward pass might under load.
struct Slow(Echo);

impl ActionProvider for Slow {
    fn info(&self) -> PolicyDescription {
        self.0.info()
    }
    fn reset(&self, session: &str, seed: u64) -> Result<(), ProviderError> {
        self.0.reset(session, seed)
    }
    fn infer(&self, obs: Observation) -> Result<Actions, ProviderError> {
        std::thread::sleep(std::time::Duration::from_millis(300));
        self.0.infer(obs)
    }
}

/// A flood of Infer calls is shed past `MAX_QUEUED_INFERS` with RESOURCE_EXHAUSTED at once
/// (before, every call parked a blocking task holding its message behind the one policy), and
/// an instruction longer than `MAX_INSTRUCTION_BYTES` is refused before it is tokenized.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn infer_floods_are_shed_and_long_instructions_refused() {
    let pki = pki();
    let (mut creds, registry) = credentials(1, Some(&pki.ca_path));
    let options = ServerOptions::new("127.0.0.1:0".parse().unwrap(), pki.security.clone());
    let provider = Arc::new(Slow(Echo { seeds: Mutex::new(HashMap::new()) }));
    let server = serve_policy(&options, registry, provider, 1 << 20).await.unwrap();
    creds[0].server_url = format!("https://127.0.0.1:{}", server.local_addr().port());
    let mut client = PolicyClient::connect(&creds[0], 1 << 20).await.unwrap();
    client.reset("ep", 1).await.unwrap();

    let mut long = request();
    long.instruction = "x".repeat(covla_net::MAX_INSTRUCTION_BYTES + 1);
    let e = client.infer(long).await.unwrap_err().to_string();
    assert!(e.contains("instruction") && e.contains("bytes"), "{e}");

    let n = covla_net::MAX_QUEUED_INFERS + 8;
    let calls: Vec<_> = (0..n)
        .map(|_| {
            let mut c = client.clone();
            tokio::spawn(async move { c.infer(request()).await })
        })
        .collect();
    let (mut served, mut shed) = (0, 0);
    for call in calls {
        match call.await.unwrap() {
            Ok(_) => served += 1,
            Err(covla_net::NetError::Rpc { status, .. })
                if status.code() == Code::ResourceExhausted =>
            {
                shed += 1
            }
            Err(e) => panic!("{e}"),
        }
    }
    // All n arrive within one inference's 300 ms on an idle machine, so 8 are shed there; a
    // loaded machine may spread them out, so only some shedding is required.
    assert!(shed >= 1, "none of {n} shed, {served} served");
    assert_eq!(served + shed, n);
    // Once the queue drains, calls are served again.
    client.infer(request()).await.unwrap();
    server.shutdown().await.unwrap();
}
