//! `covla bench net`: a parameter set pulled (a task) and pushed (an upload) over TLS loopback
//! by the real federation client and server, against a plain TCP socket copy of the same bytes
//! timed in the same repeat.
//!
//! The server gets a throwaway CA and localhost certificate made for the run (rcgen); the
//! client trusts that CA only, as a deployed client trusts the operator's. Both sides share one
//! tokio runtime, so on a 2-core machine the client's and the server's TLS work compete for
//! the same cores, as they would not across two machines: the result is a lower bound.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant, SystemTime};

use bytes::Bytes;

use crate::{
    Assignment, ClientOptions, Compression, FedClient, Hub, HubConfig, NetError, RegistryFile,
    ServerOptions, ServerSecurity, Task, TaskKind, TokenRegistry, issue_credential,
    serve_federation,
};

/// What to measure.
#[derive(Debug, Clone, Copy)]
pub struct NetBenchConfig {
    /// Payload size in bytes.
    pub bytes: usize,
    /// Timed repeats (one untimed repeat runs first).
    pub repeats: usize,
    /// How the task and the upload travel.
    pub compression: Compression,
}

/// One measured transfer: seconds per repeat, and its ratio to the socket copy of the same
/// repeat (bandwidth over bandwidth).
#[derive(Debug, Clone)]
pub struct NetRow {
    /// What moved.
    pub name: String,
    /// Seconds, one per timed repeat.
    pub seconds: Vec<f64>,
    /// Per repeat: socket seconds / these seconds (1: as fast as the plain socket).
    pub vs_socket: Vec<f64>,
}

/// The result of [`run`].
#[derive(Debug, Clone)]
pub struct NetReport {
    /// Payload size in bytes.
    pub bytes: usize,
    /// Bytes on the wire when compressed (the payload size otherwise).
    pub wire_bytes: usize,
    /// The socket baseline, the pull and the push.
    pub rows: Vec<NetRow>,
}

/// Median, min and max.
pub fn spread(v: &[f64]) -> (f64, f64, f64) {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    match (s.first(), s.last()) {
        (Some(&lo), Some(&hi)) => (s[s.len() / 2], lo, hi),
        _ => (f64::NAN, f64::NAN, f64::NAN),
    }
}

/// Bytes that look like trained f32 weights (normal, σ = 0.02, from a fixed xorshift), so
/// that zstd's ratio on them means something.
pub fn weights_like(bytes: usize) -> Vec<u8> {
    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
    let mut next = || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        ((x >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    };
    let mut out = Vec::with_capacity(bytes + 8);
    while out.len() < bytes {
        // Box-Muller: two uniforms in (0, 1) give two normals.
        let (u, v) = (next(), next());
        let r = (-2.0 * u.ln()).sqrt() * 0.02;
        let t = std::f64::consts::TAU * v;
        out.extend_from_slice(&((r * t.cos()) as f32).to_le_bytes());
        out.extend_from_slice(&((r * t.sin()) as f32).to_le_bytes());
    }
    out.truncate(bytes);
    out
}

fn fail(what: &str, e: impl std::fmt::Display) -> NetError {
    NetError::Protocol(format!("net benchmark: {what}: {e}"))
}

/// A throwaway CA and a localhost server certificate; the CA's PEM is written to `dir`.
fn ephemeral_tls(dir: &std::path::Path) -> Result<(ServerSecurity, PathBuf), NetError> {
    use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair};
    let ca_key = KeyPair::generate().map_err(|e| fail("CA key", e))?;
    let mut ca_params =
        CertificateParams::new(Vec::<String>::new()).map_err(|e| fail("CA params", e))?;
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params.distinguished_name.push(DnType::CommonName, "covla bench net CA");
    let ca_cert = ca_params.self_signed(&ca_key).map_err(|e| fail("CA certificate", e))?;
    let issuer = Issuer::new(ca_params, ca_key);
    let key = KeyPair::generate().map_err(|e| fail("server key", e))?;
    let params = CertificateParams::new(vec!["localhost".to_owned(), "127.0.0.1".to_owned()])
        .map_err(|e| fail("server params", e))?;
    let cert = params.signed_by(&key, &issuer).map_err(|e| fail("server certificate", e))?;
    let ca_path = dir.join("ca.pem");
    std::fs::write(&ca_path, ca_cert.pem())
        .map_err(|e| NetError::Io { path: ca_path.clone(), source: e })?;
    let security = ServerSecurity::Tls {
        cert_pem: cert.pem().into_bytes(),
        key_pem: key.serialize_pem().into_bytes(),
        client_ca_pem: None,
    };
    Ok((security, ca_path))
}

/// Copies `payload` through a loopback TCP socket (blocking std I/O on two threads);
/// seconds until the reader has every byte.
fn socket_copy(payload: &[u8]) -> Result<f64, NetError> {
    use std::io::{Read, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").map_err(|e| fail("bind", e))?;
    let addr = listener.local_addr().map_err(|e| fail("local address", e))?;
    // Filled while timed, in the same kind of buffer the real receivers reassemble into, so
    // page faults fall on both sides alike.
    let mut buf = crate::buffer::payload_buffer(payload.len());
    let t0 = Instant::now();
    std::thread::scope(|sc| {
        let reader = sc.spawn(|| -> std::io::Result<()> {
            let (s, _) = listener.accept()?;
            s.take(payload.len() as u64).read_to_end(&mut buf).map(drop)
        });
        let mut s = std::net::TcpStream::connect(addr).map_err(|e| fail("connect", e))?;
        s.write_all(payload).map_err(|e| fail("socket write", e))?;
        reader.join().map_err(|_| fail("socket reader", "panicked"))?.map_err(|e| fail("read", e))
    })?;
    let secs = t0.elapsed().as_secs_f64();
    if buf[..] != payload[..] {
        return Err(fail("socket copy", "bytes differ"));
    }
    Ok(secs)
}

/// Runs the benchmark on the current tokio runtime.
pub async fn run(cfg: NetBenchConfig) -> Result<NetReport, NetError> {
    let dir = std::env::temp_dir().join(format!("covla-bench-net-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| NetError::Io { path: dir.clone(), source: e })?;
    let out = measure(cfg, &dir).await;
    let _ = std::fs::remove_dir_all(&dir);
    out
}

async fn measure(cfg: NetBenchConfig, dir: &std::path::Path) -> Result<NetReport, NetError> {
    let (security, ca_path) = ephemeral_tls(dir)?;
    let (mut cred, entry) = issue_credential("bench", "unset", Some(ca_path))?;
    let registry =
        TokenRegistry::new(&RegistryFile { clients: vec![entry], ..RegistryFile::default() })?;
    let limit = cfg.bytes as u64 + (1 << 20);
    let hub = Hub::new(HubConfig {
        max_payload_bytes: limit,
        long_poll: Duration::from_secs(600),
        compression: cfg.compression,
        upload_idle_timeout: Duration::from_secs(600),
        ..HubConfig::default()
    });
    let bind = "127.0.0.1:0".parse().map_err(|e| fail("address", e))?;
    let server =
        serve_federation(&ServerOptions::new(bind, security), registry, hub.clone()).await?;
    cred.server_url = format!("https://localhost:{}", server.local_addr().port());
    let options = ClientOptions {
        max_payload_bytes: limit,
        upload_compression: cfg.compression,
        ..ClientOptions::default()
    };
    let mut client = FedClient::connect(&cred, options).await?;
    client.join(1, "").await?;
    let payload = Bytes::from(weights_like(cfg.bytes));
    let wire_bytes = crate::compress(&payload, cfg.compression)?.len();
    let mut rows: Vec<NetRow> = [
        "plain TCP socket copy (baseline)",
        "pull: task over TLS gRPC",
        "push: upload over TLS gRPC",
    ]
    .iter()
    .map(|n| NetRow { name: (*n).to_owned(), seconds: Vec::new(), vs_socket: Vec::new() })
    .collect();
    let no_metrics = BTreeMap::new();
    for rep in 0..=cfg.repeats {
        let round = rep as u64 + 1;
        let sock = socket_copy(&payload)?;
        let deadline = SystemTime::now() + Duration::from_secs(600);
        let task = Task {
            kind: TaskKind::Train,
            steps: 1,
            deadline,
            payload: payload.clone(),
            slot: 0,
            base_round: round - 1,
            secagg: bytes::Bytes::new(),
        };
        let t0 = Instant::now();
        hub.dispatch(round, vec![("bench".to_owned(), task)])?;
        let got = match client.next_task(round - 1).await? {
            Assignment::Task { round: r, task } if r == round => task.payload,
            _ => return Err(fail("pull", "no task for the round")),
        };
        let pull = t0.elapsed().as_secs_f64();
        if got[..] != payload[..] {
            return Err(fail("pull", "the task's bytes differ"));
        }
        drop(got);
        let t0 = Instant::now();
        client.upload(round, payload.clone(), &no_metrics).await?;
        let received = hub.collect(round, deadline, 1).await?;
        let push = t0.elapsed().as_secs_f64();
        match received.first() {
            Some((_, r)) if r.payload[..] == payload[..] => {}
            _ => return Err(fail("push", "the upload's bytes differ")),
        }
        drop(received);
        if rep > 0 {
            for (row, secs) in rows.iter_mut().zip([sock, pull, push]) {
                row.seconds.push(secs);
                row.vs_socket.push(sock / secs);
            }
        }
    }
    hub.stop();
    drop(client);
    server.shutdown().await?;
    Ok(NetReport { bytes: cfg.bytes, wire_bytes, rows })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn moves_the_bytes_both_ways_plain_and_compressed() {
        for compression in [Compression::None, Compression::Zstd { level: 1 }] {
            let cfg = NetBenchConfig { bytes: 3 << 20, repeats: 1, compression };
            let r = run(cfg).await.unwrap();
            assert_eq!(r.rows.len(), 3);
            for row in &r.rows {
                assert_eq!(row.seconds.len(), 1, "{}", row.name);
                assert!(row.seconds[0] > 0.0 && row.vs_socket[0] > 0.0, "{}", row.name);
            }
            if compression == Compression::None {
                assert_eq!(r.wire_bytes, r.bytes);
            } else {
                // Weight-like floats compress a little, never to nothing.
                assert!(r.wire_bytes < r.bytes && r.wire_bytes > r.bytes / 2, "{}", r.wire_bytes);
            }
        }
    }

    #[test]
    fn weights_like_is_deterministic_and_small() {
        let a = weights_like(4096);
        assert_eq!(a, weights_like(4096));
        let f: Vec<f32> =
            a.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        let sd = (f.iter().map(|x| x * x).sum::<f32>() / f.len() as f32).sqrt();
        assert!((sd - 0.02).abs() < 0.002, "{sd}");
    }
}
