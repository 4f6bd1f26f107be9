//! `covla server` and three `covla client` processes on loopback over TLS: the deployed run's
//! global model must be bit-identical to `covla simulate`'s for the same experiment, since
//! both run the same protocol code on the same data, seeds and aggregation order.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::io::BufRead;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use covla_net::ClientCredential;

fn tempdir(tag: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("covla-cli-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn covla(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_covla")).args(args).output().unwrap()
}

/// Kills a child process however the test ends.
struct ChildGuard(Child, &'static str);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

impl ChildGuard {
    /// Waits for the process to exit (at most `limit`); its success.
    fn wait_for(&mut self, limit: Duration) -> bool {
        let until = Instant::now() + limit;
        loop {
            if let Some(status) = self.0.try_wait().unwrap() {
                return status.success();
            }
            assert!(Instant::now() < until, "{} did not exit within {limit:?}", self.1);
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

/// A throwaway CA and a server certificate for 127.0.0.1 / localhost: (ca, cert, key) paths.
fn pki(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, Issuer, KeyPair};
    let ca_key = KeyPair::generate().unwrap();
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params.distinguished_name.push(DnType::CommonName, "covla deploy test CA");
    let ca_cert = ca_params.self_signed(&ca_key).unwrap();
    let issuer = Issuer::new(ca_params, ca_key);
    let key = KeyPair::generate().unwrap();
    let params =
        CertificateParams::new(vec!["localhost".to_owned(), "127.0.0.1".to_owned()]).unwrap();
    let cert = params.signed_by(&key, &issuer).unwrap();
    let paths = (dir.join("ca.pem"), dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&paths.0, ca_cert.pem()).unwrap();
    std::fs::write(&paths.1, cert.pem()).unwrap();
    std::fs::write(&paths.2, key.serialize_pem()).unwrap();
    paths
}

/// Starts `covla server` and waits for its "listening on ADDR" line; returns the port.
fn start_server(args: &[&str]) -> (ChildGuard, u16) {
    let mut child = Command::new(env!("CARGO_BIN_EXE_covla"))
        .arg("server")
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let stdout = child.stdout.take().unwrap();
    let guard = ChildGuard(child, "covla server");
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
            .expect("covla server did not report listening (exited or too slow)");
        if let Some(addr) = line.strip_prefix("covla server: listening on ") {
            let port = addr.trim().rsplit(':').next().unwrap().parse().unwrap();
            return (guard, port);
        }
    }
}

fn start_client(args: &[&str]) -> ChildGuard {
    let child = Command::new(env!("CARGO_BIN_EXE_covla"))
        .arg("client")
        .args(args)
        .stdout(Stdio::inherit())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    ChildGuard(child, "covla client")
}

/// Every tensor of a safetensors file: name -> (dtype, shape, bytes).
fn tensors(path: &Path) -> Vec<(String, String, Vec<usize>, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut out: Vec<_> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, format!("{:?}", v.dtype()), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

#[test]
fn deployed_run_equals_the_simulation() {
    let dir = tempdir("deploy");
    let sim_out = dir.join("sim");
    let exp = dir.join("exp.toml");
    std::fs::write(
        &exp,
        format!(
            "preset = \"tabletop-smoke\"\nout_dir = {:?}\n\n[eval]\nepisodes_per_task = 0\n\n\
             [runtime]\ndevices = [\"cpu\"]\n\n[data]\nloader_workers = 0\n\n\
             [federation]\nround_deadline_s = 300\n\n\
             [[runs]]\nstrategy = {{ name = \"co_vla\", rho = 0.01, alpha = 1.8 }}\n",
            sim_out.to_str().unwrap()
        ),
    )
    .unwrap();
    let out = covla(&["simulate", "--config", exp.to_str().unwrap()]);
    assert!(out.status.success(), "simulate: {}", String::from_utf8_lossy(&out.stderr));
    let data = sim_out.join("data").join("spatial");
    let want = tensors(&sim_out.join("runs/co_vla/policy/model.safetensors"));

    let (ca, cert, key) = pki(&dir);
    let reg = dir.join("registry.toml");
    for i in 0..3 {
        let out = covla(&[
            "credentials",
            "issue",
            "--client-id",
            &format!("site-{i}"),
            "--server-url",
            "https://127.0.0.1:1",
            "--ca-cert",
            ca.to_str().unwrap(),
            "--out",
            dir.join(format!("site-{i}.issued.toml")).to_str().unwrap(),
            "--registry",
            reg.to_str().unwrap(),
        ]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    let stats = data.join("meta/stats.json");
    let ctx = Setup { dir: dir.clone(), exp, reg, cert, key, data, stats };

    // A plain run, with an intruder refused on the way.
    let deployed = deploy(&ctx, "deploy", false);
    assert_same_tensors(&deployed.join("policy/model.safetensors"), &want);
    // The normalisers came from --stats, as the simulation's from the dataset.
    for f in std::fs::read_dir(sim_out.join("runs/co_vla/policy")).unwrap() {
        let name = f.unwrap().file_name();
        assert!(
            deployed.join("policy").join(&name).exists(),
            "{name:?} missing from the deployed policy"
        );
    }
    let log = std::fs::read_to_string(deployed.join("metrics.jsonl")).unwrap();
    assert_eq!(log.lines().count(), 2, "{log}");

    // Client 0 leaves after round 1 and comes back with its --state: its duals, optimiser
    // moments and data position survive, so the result is still the simulation's.
    let rejoined = deploy(&ctx, "rejoin", true);
    assert_same_tensors(&rejoined.join("policy/model.safetensors"), &want);
    std::fs::remove_dir_all(&dir).unwrap();
}

struct Setup {
    dir: PathBuf,
    exp: PathBuf,
    reg: PathBuf,
    cert: PathBuf,
    key: PathBuf,
    data: PathBuf,
    stats: PathBuf,
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn assert_same_tensors(path: &Path, want: &[(String, String, Vec<usize>, Vec<u8>)]) {
    let got = tensors(path);
    assert_eq!(got.len(), want.len(), "different tensor sets");
    let mut differing = Vec::new();
    for (g, w) in got.iter().zip(want) {
        assert_eq!((&g.0, &g.1, &g.2), (&w.0, &w.1, &w.2), "names, dtypes or shapes differ");
        if g.3 != w.3 {
            differing.push(g.0.clone());
        }
    }
    assert!(
        differing.is_empty(),
        "{}: {} tensors differ from the simulation: {differing:?}",
        path.display(),
        differing.len()
    );
}

/// A server and three clients (`--task i`, as simulated client i); with `crash_first`,
/// client 0 exits after round 1 and is started again on the same state folder. Returns the
/// server's run folder.
fn deploy(ctx: &Setup, tag: &str, crash_first: bool) -> PathBuf {
    let out = ctx.dir.join(tag);
    let (mut server, port) = start_server(&[
        "--config",
        s(&ctx.exp),
        "--run",
        "co_vla",
        "--bind",
        "127.0.0.1:0",
        "--tls-cert",
        s(&ctx.cert),
        "--tls-key",
        s(&ctx.key),
        "--registry",
        s(&ctx.reg),
        "--out",
        s(&out),
        "--stats",
        s(&ctx.stats),
        "--join-timeout-s",
        "300",
    ]);
    // The issued credentials name a placeholder port; point them at the real one.
    let cred = |i: usize| {
        let mut c = ClientCredential::load(&ctx.dir.join(format!("site-{i}.issued.toml"))).unwrap();
        c.server_url = format!("https://127.0.0.1:{port}");
        c
    };
    let paths: Vec<PathBuf> = (0..3)
        .map(|i| {
            let p = ctx.dir.join(format!("{tag}-site-{i}.toml"));
            cred(i).save(&p).unwrap();
            p
        })
        .collect();
    let state = |i: usize| ctx.dir.join(format!("{tag}-state-{i}"));
    let task = ["0", "1", "2"];
    let client_args = |i: usize| {
        vec![
            "--credentials".to_owned(),
            s(&paths[i]).to_owned(),
            "--config".to_owned(),
            s(&ctx.exp).to_owned(),
            "--run".to_owned(),
            "co_vla".to_owned(),
            "--data".to_owned(),
            s(&ctx.data).to_owned(),
            "--task".to_owned(),
            task[i].to_owned(),
            "--state".to_owned(),
            s(&state(i)).to_owned(),
        ]
    };
    let start =
        |args: &[String]| start_client(&args.iter().map(String::as_str).collect::<Vec<_>>());

    if !crash_first {
        // A token the registry does not know: refused at Join, and the run is not disturbed.
        let mut intruder = cred(0);
        intruder.token = "00".repeat(32);
        let intruder_path = ctx.dir.join("intruder.toml");
        intruder.save(&intruder_path).unwrap();
        let mut args = vec!["client".to_owned()];
        args.extend(client_args(0));
        args[2] = s(&intruder_path).to_owned();
        let o = covla(&args.iter().map(String::as_str).collect::<Vec<_>>());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "a client with an unknown token was accepted");
        assert!(err.contains("invalid credentials"), "{err}");
    }

    let mut clients = Vec::new();
    if crash_first {
        let mut args = client_args(0);
        args.extend(["--stop-after".to_owned(), "1".to_owned()]);
        clients.push(start(&args));
    } else {
        clients.push(start(&client_args(0)));
    }
    clients.push(start(&client_args(1)));
    clients.push(start(&client_args(2)));
    if crash_first {
        assert!(clients[0].wait_for(Duration::from_secs(600)), "client 0 (first life) failed");
        assert!(state(0).join("client_state.safetensors").is_file(), "no state after round 1");
        clients[0] = start(&client_args(0));
    }
    for (i, c) in clients.iter_mut().enumerate() {
        assert!(c.wait_for(Duration::from_secs(600)), "client {i} failed");
    }
    assert!(server.wait_for(Duration::from_secs(120)), "the server failed");
    for i in 0..3 {
        assert!(state(i).join("client_state.safetensors").is_file());
    }
    out.join("runs/co_vla")
}
