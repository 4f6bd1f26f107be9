//! Faults in a deployment on loopback over TLS: a server killed and resumed from its
//! checkpoint (the clients reconnect, repeat the round it lost, and the result is still
//! bit-identical to `covla simulate`'s), a client killed mid-round (the run goes on
//! without it and takes it back when it returns with its state), and clients killed at each
//! step of a round (still bit-identical: each restarts from the state the server holds).
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, OnceLock};
use std::time::{Duration, Instant};

use common::{
    Proc, ServerFiles, assert_same_tensors, covla, credential_for_port, issue_credentials,
    participants, pki, s, server_flags, start_server, tempdir, tensors, write_experiment,
};

/// The four tests share one recording of the demonstrations and one PKI, and run one at a
/// time: each is four processes on a small machine, and the second has a short deadline.
static SERIAL: Mutex<()> = Mutex::new(());

struct Fixture {
    dir: PathBuf,
    /// The simulated run (3 rounds), the reference of the restart test.
    exp: PathBuf,
    sim_model: PathBuf,
    data: PathBuf,
    reg: PathBuf,
    cert: PathBuf,
    key: PathBuf,
}

/// Called at the end of each passing test: the last one removes the shared folder (a failed
/// test leaves it for a look).
fn done(f: &Fixture) {
    static PASSED: AtomicUsize = AtomicUsize::new(0);
    if PASSED.fetch_add(1, Ordering::SeqCst) + 1 == 4 {
        let _ = std::fs::remove_dir_all(&f.dir);
    }
}

const ROUNDS_3: &str = "rounds = 3\nround_deadline_s = 300";

fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        // Shared by the tests; `done` removes it after the last one passes.
        let dir = tempdir("deploy-faults").keep();
        let sim_out = dir.join("sim");
        let exp = dir.join("exp.toml");
        write_experiment(&exp, &sim_out, ROUNDS_3);
        let out = covla(&["simulate", "--config", s(&exp)]);
        assert!(out.status.success(), "simulate: {}", String::from_utf8_lossy(&out.stderr));
        let (ca, cert, key) = pki(&dir);
        let reg = issue_credentials(&dir, &ca, 3);
        Fixture {
            sim_model: sim_out.join("runs/co_vla/policy/model.safetensors"),
            data: sim_out.join("data").join("spatial"),
            dir,
            exp,
            reg,
            cert,
            key,
        }
    })
}

fn server_args<'a>(f: &'a Fixture, exp: &'a Path, bind: &'a str, out: &'a Path) -> Vec<&'a str> {
    let files = ServerFiles { exp, cert: &f.cert, key: &f.key, registry: &f.reg };
    server_flags(&files, "co_vla", bind, out, "120")
}

/// `covla client` for site `i` (`--task i`, as simulated client i) with its state folder.
fn client_args(f: &Fixture, exp: &Path, cred: &Path, i: usize, state: &Path) -> Vec<String> {
    [
        "client",
        "--credentials",
        s(cred),
        "--config",
        s(exp),
        "--run",
        "co_vla",
        "--data",
        s(&f.data),
        "--task",
        &i.to_string(),
        "--state",
        s(state),
        "--reconnect-s",
        "60",
    ]
    .iter()
    .map(|a| (*a).to_owned())
    .collect()
}

/// `client_args` of site `i` of the test `tag` (its own credential for the server's port and
/// its own state folder).
fn site_args(f: &Fixture, exp: &Path, tag: &str, port: u16, i: usize) -> Vec<String> {
    let cred = credential_for_port(&f.dir, tag, i, port);
    client_args(f, exp, &cred, i, &f.dir.join(format!("{tag}-state-{i}")))
}

fn spawn(name: &str, args: &[String]) -> Proc {
    Proc::spawn(name, &args.iter().map(String::as_str).collect::<Vec<_>>())
}

/// Sites 0, 1 and 2 with `args`, site 2 holding its round-2 task (`--hang-after-task 2`).
fn three_sites_one_holding_round_2(args: &dyn Fn(usize) -> Vec<String>) -> [Proc; 3] {
    let mut held = args(2);
    held.extend(["--hang-after-task".to_owned(), "2".to_owned()]);
    [spawn("client 0", &args(0)), spawn("client 1", &args(1)), spawn("client 2", &held)]
}

fn wait_until(what: &str, limit: Duration, mut done: impl FnMut() -> bool) {
    let until = Instant::now() + limit;
    while !done() {
        assert!(Instant::now() < until, "{what}: not within {limit:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The server is SIGKILLed after round 1 is checkpointed and while round 2 is half done (two
/// clients uploaded it, the third holds its task). Restarted with `--resume`, it asks for
/// round 2 again: the two clients, which survived the outage, must start it again from their
/// state after round 1; the third is restarted on its state folder. The final model must
/// still be the simulation's, bit for bit.
#[test]
fn server_killed_and_resumed_equals_the_simulation() {
    let _one = SERIAL.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let f = fixture();
    let tag = "restart";
    let out = f.dir.join(tag);
    let run_dir = out.join("runs/co_vla");
    let (mut server, port) = start_server(&server_args(f, &f.exp, "127.0.0.1:0", &out));
    let args = |i: usize| site_args(f, &f.exp, tag, port, i);
    let mut clients = three_sites_one_holding_round_2(&args);
    let limit = Duration::from_secs(120);
    clients[2].wait_line("fault injection: holding the task of round 2", limit);
    clients[0].wait_line("round 2: uploaded", limit);
    clients[1].wait_line("round 2: uploaded", limit);
    server.kill();
    // Round 1 was logged and checkpointed, round 2 not (client 2 never answered it).
    assert_eq!(participants(&run_dir.join("metrics.jsonl")), vec![(1, 3.0)]);
    clients[2].kill();

    let bind = format!("127.0.0.1:{port}");
    let mut resumed = server_args(f, &f.exp, &bind, &out);
    resumed.push("--resume");
    let (mut server, _) = start_server(&resumed);
    // The server resumes once every client has joined it again.
    clients[2] = spawn("client 2 again", &args(2));
    for (i, c) in clients.iter_mut().enumerate() {
        assert!(c.wait_for(limit), "client {i} failed:\n{}", c.output());
    }
    assert!(server.wait_for(limit), "the resumed server failed:\n{}", server.output());
    assert!(server.printed("resumed after round 1"), "the server did not resume");
    for (i, c) in clients.iter().take(2).enumerate() {
        assert!(c.printed("lost the server"), "client {i} saw no outage");
        assert!(
            c.printed("round 2 again") && c.printed("state after round 1"),
            "client {i} did not start round 2 again from its state after round 1"
        );
    }
    assert!(clients[2].printed("states after rounds [0, 1] restored"), "client 2's state");
    assert_eq!(participants(&run_dir.join("metrics.jsonl")), vec![(1, 3.0), (2, 3.0), (3, 3.0)]);
    assert_same_tensors(&run_dir.join("policy/model.safetensors"), &tensors(&f.sim_model));
    let _ = std::fs::remove_dir_all(&out);
    done(f);
}

/// `min_clients = 2` and a short deadline; client 2 is SIGKILLed while it holds its round-2
/// task. Round 2 closes at the deadline with two uploads (Co-VLA keeps client 2's stale
/// contribution), and client 2, started again on its state folder, rejoins with its state
/// after round 1 and answers the later rounds.
#[test]
fn client_killed_mid_round_rejoins_later() {
    let _one = SERIAL.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let f = fixture();
    let tag = "dropout";
    let out = f.dir.join(tag);
    let run_dir = out.join("runs/co_vla");
    let exp = f.dir.join("dropout.toml");
    write_experiment(&exp, &out, "rounds = 4\nmin_clients = 2\nround_deadline_s = 8");
    let (mut server, port) = start_server(&server_args(f, &exp, "127.0.0.1:0", &out));
    let args = |i: usize| site_args(f, &exp, tag, port, i);
    let mut clients = three_sites_one_holding_round_2(&args);
    let limit = Duration::from_secs(120);
    clients[2].wait_line("fault injection: holding the task of round 2", limit);
    clients[2].kill();
    let metrics = run_dir.join("metrics.jsonl");
    wait_until("round 2 logged", limit, || participants(&metrics).len() >= 2);
    clients[2] = spawn("client 2 again", &args(2));
    for (i, c) in clients.iter_mut().enumerate() {
        assert!(c.wait_for(limit), "client {i} failed:\n{}", c.output());
    }
    assert!(server.wait_for(limit), "the server failed:\n{}", server.output());

    let got = participants(&metrics);
    let rounds: Vec<u64> = got.iter().map(|r| r.0).collect();
    assert_eq!(rounds, vec![1, 2, 3, 4], "{got:?}");
    assert_eq!(got[0].1, 3.0, "{got:?}");
    assert_eq!(got[1].1, 2.0, "round 2 went on without the killed client: {got:?}");
    assert_eq!(got[3].1, 3.0, "the restarted client answered the last round: {got:?}");
    // The server's log (covla-net's tracing on stderr) names the client it went on without.
    assert!(
        server.output().lines().any(|l| l.contains("round closed without") && l.contains("site-2")),
        "no warning about site-2's missing upload"
    );
    assert!(clients[2].printed("states after rounds [0, 1] restored"), "client 2's state");
    assert!(clients[2].printed("round 4: uploaded"), "client 2 did not answer round 4");
    for (name, _, shape, bytes) in tensors(&run_dir.join("policy/model.safetensors")) {
        let n: usize = shape.iter().product();
        let values: Vec<f32> = match bytes.len() / n.max(1) {
            4 => bytes.chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect(),
            2 => bytes
                .chunks_exact(2)
                .map(|b| f32::from_bits(u32::from(u16::from_le_bytes([b[0], b[1]])) << 16))
                .collect(),
            w => panic!("{name}: {w}-byte elements"),
        };
        assert!(values.iter().all(|v| v.is_finite()), "{name} is not finite");
    }
    let _ = std::fs::remove_dir_all(&out);
    done(f);
}

/// Each client is stopped once at a different point of a round, the way a kill would stop
/// it, and started again on its state folder: client 0 right after the server accepted its
/// round-1 upload (before this fix it had not yet saved the state that upload came from, so
/// it redid round 2 from its state before round 1 while the server held its round-1
/// contribution), client 1 after saving its round-2 state but before uploading it, client 2
/// after training round 3 but before saving anything. Each task names the round whose state
/// the server holds from the client, so every restarted client starts from exactly that
/// state: the final model is the uninterrupted simulation's, bit for bit.
#[test]
fn clients_killed_at_every_step_of_a_round_agree_with_the_server() {
    let _one = SERIAL.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let f = fixture();
    let tag = "crash";
    let out = f.dir.join(tag);
    let run_dir = out.join("runs/co_vla");
    let (mut server, port) = start_server(&server_args(f, &f.exp, "127.0.0.1:0", &out));
    let args = |i: usize| site_args(f, &f.exp, tag, port, i);
    let points = ["uploaded:1", "saved:2", "trained:3"];
    let mut clients: Vec<Proc> = (0..3)
        .map(|i| {
            let mut a = args(i);
            a.extend(["--crash-at".to_owned(), points[i].to_owned()]);
            spawn(&format!("client {i}"), &a)
        })
        .collect();
    let limit = Duration::from_secs(180);
    for (i, c) in clients.iter_mut().enumerate() {
        assert!(!c.wait_for(limit), "client {i} did not crash:\n{}", c.output());
        assert!(c.printed("fault injection: crashing"), "client {i}");
        *c = spawn(&format!("client {i} again"), &args(i));
    }
    for (i, c) in clients.iter_mut().enumerate() {
        assert!(c.wait_for(limit), "client {i} failed:\n{}", c.output());
    }
    assert!(server.wait_for(limit), "the server failed:\n{}", server.output());
    assert!(clients[0].printed("states after rounds [0, 1] restored"), "client 0's state");
    assert!(
        clients[1].printed("round 2 again") && clients[1].printed("state after round 1"),
        "client 1 did not drop its never-uploaded round-2 state:\n{}",
        clients[1].output()
    );
    assert_eq!(participants(&run_dir.join("metrics.jsonl")), vec![(1, 3.0), (2, 3.0), (3, 3.0)]);
    assert_same_tensors(&run_dir.join("policy/model.safetensors"), &tensors(&f.sim_model));
    let _ = std::fs::remove_dir_all(&out);
    done(f);
}

/// A client revoked mid-run: the server retires its slot at the next round, so its last
/// contribution leaves Co-VLA's stale mean and the checkpoints (before, it stayed in the mean
/// for the rest of the run). Client 2 holds its round-2 task and is revoked meanwhile; round 2
/// closes at the deadline without it, and round 3 starts with the retirement logged.
#[test]
fn a_client_revoked_mid_run_is_retired_from_the_mean() {
    let _one = SERIAL.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let f = fixture();
    let tag = "revoke";
    let out = f.dir.join(tag);
    // A copy of the registry: the other tests keep site-2.
    let reg = f.dir.join("revoke-registry.toml");
    std::fs::copy(&f.reg, &reg).unwrap();
    let exp = f.dir.join("revoke.toml");
    write_experiment(&exp, &out, "rounds = 3\nmin_clients = 2\nround_deadline_s = 6");
    let files = ServerFiles { exp: &exp, cert: &f.cert, key: &f.key, registry: &reg };
    let (mut server, port) =
        start_server(&server_flags(&files, "co_vla", "127.0.0.1:0", &out, "120"));
    let args = |i: usize| site_args(f, &exp, tag, port, i);
    let mut clients = three_sites_one_holding_round_2(&args);
    let limit = Duration::from_secs(120);
    clients[2].wait_line("fault injection: holding the task of round 2", limit);
    let o = covla(&["credentials", "revoke", "--client-id", "site-2", "--registry", s(&reg)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for (i, c) in clients.iter_mut().take(2).enumerate() {
        assert!(c.wait_for(limit), "client {i} failed:\n{}", c.output());
    }
    assert!(server.wait_for(limit), "the server failed:\n{}", server.output());
    assert!(
        server.printed("site-2 was revoked; its contribution leaves the model from round 3"),
        "the revoked client was not retired:\n{}",
        server.output()
    );
    let got = participants(&out.join("runs/co_vla/metrics.jsonl"));
    assert_eq!(got, vec![(1, 3.0), (2, 2.0), (3, 2.0)], "{got:?}");
    clients[2].kill();
    let _ = std::fs::remove_dir_all(&out);
    done(f);
}
