//! `covla credentials issue` and `covla serve` as binaries: a tiny tabletop policy served over
//! TLS on loopback, asked through covla-net's client, compared with the same folder in-process.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::tempdir;
use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use covla_data::meta::{StatValue, Stats};
use covla_net::proto::policy::{Image, InferRequest};
use covla_net::{ClientCredential, DEFAULT_POLICY_MESSAGE_BYTES, PolicyClient};
use covla_policies::nn::Device;
use covla_policies::processor::PolicyProcessors;
use covla_policies::tabletop::{
    TOP_IMAGE, WRIST_IMAGE, load_policy_dir, save_policy_dir, tabletop_tokenizer_json,
    tiny_tabletop_policy,
};
use covla_tabletop::{Env, EnvConfig, Policy, PolicyInput, Suite};
use tonic::Code;

fn covla(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_covla")).args(args).output().unwrap()
}

/// Kills the server however the test ends.
struct ChildGuard(Child);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn stat(values: &[f64]) -> StatValue {
    StatValue { shape: vec![values.len()], values: values.to_vec() }
}

/// A saved tiny policy whose stats move actions far from the model's raw output, so a server
/// that skipped the unnormaliser (or the normaliser) could not match the in-process numbers.
fn policy_dir(dir: &Path) -> PathBuf {
    let (policy, _) = tiny_tabletop_policy(64, 3, Device::Cpu).unwrap();
    let mut stats = Stats::new();
    let feature = |mean: &[f64], std: &[f64]| {
        BTreeMap::from([("mean".to_owned(), stat(mean)), ("std".to_owned(), stat(std))])
    };
    stats
        .insert("observation.state".into(), feature(&[0.1, -0.2, 0.3, 0.5], &[0.5, 0.7, 0.2, 0.4]));
    stats.insert("action".into(), feature(&[10.0, -5.0, 2.0], &[3.0, 0.5, 2.0]));
    let processors = PolicyProcessors::from_dataset_stats(&policy.config, &stats, None).unwrap();
    let out = dir.join("policy");
    let tok =
        covla_policies::tokenizer::TokenizerFiles::from_json(tabletop_tokenizer_json().unwrap());
    save_policy_dir(&out, &policy, &tok, &processors).unwrap();
    out
}

/// Starts `covla serve` and waits for its "listening on ADDR" line; returns the port.
fn start_server(args: &[&str]) -> (ChildGuard, u16) {
    let mut command = Command::new(env!("CARGO_BIN_EXE_covla"));
    command.arg("serve").args(args);
    start_command(command)
}

/// Starts `command` (a `covla serve`, possibly behind a shell) and waits for its "listening on
/// ADDR" line; returns the port.
fn start_command(mut command: Command) -> (ChildGuard, u16) {
    let mut child = command.stdout(Stdio::piped()).stderr(Stdio::inherit()).spawn().unwrap();
    let stdout = child.stdout.take().unwrap();
    let guard = ChildGuard(child);
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in std::io::BufReader::new(stdout).lines() {
            let Ok(line) = line else { break };
            println!("server: {line}");
            let _ = tx.send(line);
        }
    });
    loop {
        let line = rx
            .recv_timeout(Duration::from_secs(300))
            .expect("covla serve did not report listening (exited or too slow)");
        if let Some(addr) = line.strip_prefix("covla serve: listening on ") {
            let port = addr.trim().rsplit(':').next().unwrap().parse().unwrap();
            return (guard, port);
        }
    }
}

/// `covla serve` of `policy` on a free loopback port over TLS with `registry`.
fn serve_tls(policy: &Path, cert: &Path, key: &Path, registry: &Path) -> (ChildGuard, u16) {
    start_server(&[
        "--policy",
        policy.to_str().unwrap(),
        "--port",
        "0",
        "--tls-cert",
        cert.to_str().unwrap(),
        "--tls-key",
        key.to_str().unwrap(),
        "--registry",
        registry.to_str().unwrap(),
    ])
}

fn image(key: &str, img: &covla_tabletop::Image) -> Image {
    Image {
        key: key.to_owned(),
        height: img.height() as u32,
        width: img.width() as u32,
        channels: 3,
        data: img.data().to_vec().into(),
    }
}

#[test]
fn credentials_are_issued_once_with_private_permissions() {
    let dir = tempdir("cred");
    let (cred, reg) = (dir.join("a.toml"), dir.join("registry.toml"));
    let issue = |id: &str, out: &Path| {
        covla(&[
            "credentials",
            "issue",
            "--client-id",
            id,
            "--server-url",
            "http://127.0.0.1:1",
            "--out",
            out.to_str().unwrap(),
            "--registry",
            reg.to_str().unwrap(),
        ])
    };
    let out = issue("site-a", &cred);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let c = ClientCredential::load(&cred).unwrap();
    assert_eq!(c.client_id, "site-a");
    assert!(!String::from_utf8_lossy(&out.stdout).contains(&c.token), "token printed");
    let registry = covla_net::RegistryFile::load(&reg).unwrap();
    let tokens = covla_net::TokenRegistry::new(&registry).unwrap();
    assert_eq!(tokens.identify(&c.token).as_deref(), Some("site-a"));
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&cred).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o600, "credential mode {mode:o}");
    }
    // The same file again, or the same id elsewhere: refused, nothing changed.
    let before = std::fs::read(&cred).unwrap();
    assert!(!issue("site-b", &cred).status.success());
    assert_eq!(std::fs::read(&cred).unwrap(), before);
    assert!(!issue("site-a", &dir.join("b.toml")).status.success());
    assert!(!dir.join("b.toml").exists());
    // A second id is appended next to the first.
    assert!(issue("site-b", &dir.join("b.toml")).status.success());
    let ids: Vec<String> =
        covla_net::RegistryFile::load(&reg).unwrap().clients.into_iter().map(|e| e.id).collect();
    assert_eq!(ids, ["site-a", "site-b"]);
}

#[test]
fn serve_answers_like_the_policy_in_process() {
    let dir = tempdir("serve");
    let policy = policy_dir(&dir);
    serve_case(&dir, &policy, 5);
}

/// A trained X-VLA folder (covla-policies' xvla_pipeline golden: the tabletop's features,
/// LeRobot's X-VLA processors, all 10 chunk actions executed) through the same server.
#[test]
fn serve_answers_an_xvla_like_the_policy_in_process() {
    let dir = tempdir("serve-xvla");
    let policy = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../covla-policies/tests/data/xvla_pipeline/policy");
    serve_case(&dir, &policy, 10);
}

/// Serves `policy` (the tabletop's features: two 64x64 cameras, state 4, action 3, chunk 10,
/// `steps` executed) and checks it against the folder in-process, input checks and
/// authentication.
fn serve_case(dir: &Path, policy: &Path, steps: u32) {
    let (ca, cert, key) = common::pki(dir);
    let (cred_path, reg) = common::issue_serve_credential(dir, &ca);
    let (_server, port) = serve_tls(policy, &cert, &key, &reg);
    let mut cred = ClientCredential::load(&cred_path).unwrap();
    cred.server_url = format!("https://127.0.0.1:{port}");

    // What the served folder does in-process, through the tabletop `Policy` path.
    let task = Suite::ALL[0].tasks().remove(0);
    let info = task.info().clone();
    let mut env = Env::new(task, &EnvConfig::default(), 11).unwrap();
    let obs = env.observe();
    let mut local = load_policy_dir(policy, Device::Cpu).unwrap();
    local.reset(0, &info, 7).unwrap();
    local.reset(1, &info, 8).unwrap();
    let mut expected = |slot: usize| {
        let input = PolicyInput {
            slot,
            observation: &obs,
            instruction: &info.instruction,
            task: &info,
            step: 0,
            privileged: env.scene(),
        };
        let chunk = local.act(&input).unwrap();
        chunk.iter().flat_map(|a| a.to_array()).collect::<Vec<f32>>()
    };
    let want_a1 = expected(0);
    let want_b1 = expected(1);
    let want_a2 = expected(0);

    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let mut client = PolicyClient::connect(&cred, DEFAULT_POLICY_MESSAGE_BYTES).await.unwrap();
        let described = client.info().await.unwrap();
        let keys: Vec<(&str, u32, u32, u32)> = described
            .image_keys
            .iter()
            .map(|s| (s.key.as_str(), s.height, s.width, s.channels))
            .collect();
        assert_eq!(keys, [(TOP_IMAGE, 64, 64, 3), (WRIST_IMAGE, 64, 64, 3)]);
        assert_eq!((described.state_dim, described.action_dim, described.chunk_size), (4, 3, 10));
        assert_eq!(described.n_action_steps, steps);

        let request = |session: &str| InferRequest {
            session: session.to_owned(),
            // The wrist first: the server must match images by key, not by position.
            images: vec![image(WRIST_IMAGE, &obs.wrist), image(TOP_IMAGE, &obs.top)],
            state: obs.state.clone(),
            instruction: info.instruction.clone(),
        };
        let err = client.infer(request("a")).await.unwrap_err();
        assert_eq!(err.code(), Some(Code::InvalidArgument), "infer before reset: {err}");

        client.reset("a", 7).await.unwrap();
        client.reset("b", 8).await.unwrap();
        // Interleaved sessions each follow their own seeded noise, as slots 0 and 1 above.
        for (session, want) in [("a", &want_a1), ("b", &want_b1), ("a", &want_a2)] {
            let got = client.infer(request(session)).await.unwrap();
            assert_eq!((got.steps, got.action_dim), (steps, 3));
            assert_eq!(got.actions.len(), 3 * steps as usize);
            assert!(got.actions.iter().all(|v| v.is_finite()), "{:?}", got.actions);
            let diff = got
                .actions
                .iter()
                .zip(want.iter())
                .map(|(g, w)| (g - w).abs())
                .fold(0.0f32, f32::max);
            assert!(
                diff <= 1e-5,
                "session {session}: max diff {diff}: {:?} vs {want:?}",
                got.actions
            );
        }
        assert_ne!(want_a1, want_b1, "different seeds must give different chunks");

        let mut small = request("a");
        small.images[1] = Image {
            key: TOP_IMAGE.to_owned(),
            height: 32,
            width: 32,
            channels: 3,
            data: vec![0u8; 32 * 32 * 3].into(),
        };
        let err = client.infer(small).await.unwrap_err();
        assert_eq!(err.code(), Some(Code::InvalidArgument), "{err}");
        assert!(err.to_string().contains("32x32x3"), "{err}");

        let mut wrong = cred.clone();
        wrong.token = "00".repeat(32);
        let mut intruder =
            PolicyClient::connect(&wrong, DEFAULT_POLICY_MESSAGE_BYTES).await.unwrap();
        let err = intruder.info().await.unwrap_err();
        assert_eq!(err.code(), Some(Code::Unauthenticated), "{err}");
        let err = intruder.infer(request("a")).await.unwrap_err();
        assert_eq!(err.code(), Some(Code::Unauthenticated), "{err}");
    });
}

/// `covla credentials rotate` and `revoke` against a running `covla serve`: the new token
/// starts working and the old one stops within the reload interval, without a restart.
#[test]
fn rotated_and_revoked_tokens_take_effect_while_serving() {
    let dir = tempdir("serve-rotate");
    let policy = policy_dir(&dir);
    let (ca, cert, key) = common::pki(&dir);
    let (cred_path, reg) = common::issue_serve_credential(&dir, &ca);
    let (_server, port) = serve_tls(&policy, &cert, &key, &reg);
    let url = format!("https://127.0.0.1:{port}");
    let load = |p: &Path| {
        let mut c = ClientCredential::load(p).unwrap();
        c.server_url = url.clone();
        c
    };
    let old = load(&cred_path);
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    let accepted = |c: &ClientCredential| {
        rt.block_on(async {
            let mut client = PolicyClient::connect(c, DEFAULT_POLICY_MESSAGE_BYTES).await.unwrap();
            match client.info().await {
                Ok(_) => true,
                Err(e) if e.code() == Some(Code::Unauthenticated) => false,
                Err(e) => panic!("{e}"),
            }
        })
    };
    let eventually = |what: &str, ok: &dyn Fn() -> bool| {
        let t0 = std::time::Instant::now();
        while !ok() {
            assert!(t0.elapsed() < Duration::from_secs(20), "{what} after {:?}", t0.elapsed());
            std::thread::sleep(Duration::from_millis(200));
        }
    };
    assert!(accepted(&old));

    let rotated = dir.join("sim-rotated.toml");
    let out = covla(&[
        "credentials",
        "rotate",
        "--client-id",
        "sim",
        "--server-url",
        &url,
        "--ca-cert",
        ca.to_str().unwrap(),
        "--out",
        rotated.to_str().unwrap(),
        "--registry",
        reg.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let new = load(&rotated);
    assert_ne!(new.token, old.token);
    eventually("the rotated token is not accepted", &|| accepted(&new));
    assert!(!accepted(&old), "the old token still works after the rotation");

    let out = covla(&["credentials", "revoke", "--client-id", "sim", "--registry", s(&reg)]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    eventually("the revoked token still works", &|| !accepted(&new));
    let out = covla(&["credentials", "revoke", "--client-id", "sim", "--registry", s(&reg)]);
    assert!(!out.status.success(), "revoking twice succeeded");
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The connection flood of `covla-cli/tests/deploy_flood.rs` against `covla serve` under
/// `ulimit -n 1024`: 1,100 connections that finish TLS and HTTP/2 and send nothing. The cap is
/// lowered to leave descriptors for the registry, the idle connections are closed after the
/// auth timeout, a real caller is then served, and a credential issued and revoked during the
/// flood takes effect both times.
#[cfg(target_os = "linux")]
#[test]
fn a_flood_of_idle_tls_connections_at_ulimit_1024_does_not_stop_serving() {
    let dir = tempdir("serve-flood");
    let policy = policy_dir(&dir);
    let (ca, cert, key) = common::pki(&dir);
    let (cred_path, reg) = common::issue_serve_credential(&dir, &ca);
    let command = common::covla_with_nofile(
        1024,
        &["serve", "--policy", s(&policy), "--port", "0", "--tls-cert", s(&cert)]
            .into_iter()
            .chain(["--tls-key", s(&key), "--registry", s(&reg)])
            .collect::<Vec<_>>(),
    );
    let (_server, port) = start_command(command);
    let url = format!("https://127.0.0.1:{port}");
    // This process holds the flood's sockets: 1,100, or as many as its own limit leaves room
    // for (still more than the server's cap of 768).
    let nofile = covla_net::fdlimit::raise_nofile();
    let n =
        nofile.map_or(1100, |l| usize::try_from(l).unwrap_or(1100).saturating_sub(150).min(1100));
    assert!(n > 800, "the test needs about 1,000 descriptors, has {nofile:?}");
    let rt = tokio::runtime::Runtime::new().unwrap();
    let flood = common::idle_tls_flood(&rt, &url, &ca, n);
    let t0 = std::time::Instant::now();
    assert!(flood.len() >= 500 && flood.len() < n, "{} flood connections", flood.len());
    let load = |p: &Path| {
        let mut c = ClientCredential::load(p).unwrap();
        c.server_url = url.clone();
        c
    };
    // During the flood the operator issues a second caller's credential.
    let other = dir.join("other.toml");
    let out = covla(&[
        "credentials",
        "issue",
        "--client-id",
        "other",
        "--server-url",
        &url,
        "--ca-cert",
        s(&ca),
        "--out",
        s(&other),
        "--registry",
        s(&reg),
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let accepted = |c: &ClientCredential| {
        rt.block_on(async {
            let Ok(Ok(mut client)) = tokio::time::timeout(
                Duration::from_secs(5),
                PolicyClient::connect(c, DEFAULT_POLICY_MESSAGE_BYTES),
            )
            .await
            else {
                return None;
            };
            match client.info().await {
                Ok(_) => Some(true),
                Err(e) if e.code() == Some(Code::Unauthenticated) => Some(false),
                Err(_) => None,
            }
        })
    };
    let eventually = |what: &str, want: bool, c: &ClientCredential| {
        while accepted(c) != Some(want) {
            assert!(t0.elapsed() < Duration::from_secs(90), "{what} after {:?}", t0.elapsed());
            std::thread::sleep(Duration::from_millis(500));
        }
    };
    // Served once the idle connections are closed, the flood's channels still held here.
    eventually("the caller is still kept out", true, &load(&cred_path));
    eventually("the credential issued during the flood is refused", true, &load(&other));
    let out = covla(&["credentials", "revoke", "--client-id", "other", "--registry", s(&reg)]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    eventually("the revoked credential still works", false, &load(&other));
    println!("served {:?} after the flood began", t0.elapsed());
    drop(flood);
}
