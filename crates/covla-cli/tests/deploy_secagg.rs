//! Secure aggregation deployed: `covla server` and three `covla client` processes on loopback
//! over TLS run the keys, shares, masked-input and unmasking phases as hub tasks. The server
//! learns only the sum, which is exact in the fixed-point ring, so the deployed model is the
//! simulation's bit for bit, even when a round is lost and retried; a client lost after the
//! shares is recovered from the others' shares.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use common::{
    Proc, ServerFiles, assert_same_tensors, covla, credential_for_port, issue_credentials,
    participants, pki, s, server_flags, start_server, tempdir, tensors,
};

const RUN: &str = "co_vla_secagg";
/// Distributed DP without noise (clipping only): deterministic, so the deployment must give
/// the simulation's model.
const DP: &str = "co_vla_secagg_clip";
/// Distributed DP with noise: each deployed client draws its share from the OS.
const DP_NOISE: &str = "co_vla_secagg_dp";
/// FedAvg's sample-weighted mean through the protocol (the three sites hold 34, 28 and 29
/// frames).
const FEDAVG: &str = "fedavg_secagg";
/// FlexLoRA through the protocol: the clients mask their dense products s·B·A, whose
/// weighted sum the server's SVD needs (an experiment of its own, with LoRA adapters).
const FLEXLORA: &str = "flexlora_secagg";

/// The smoke preset for three deployed clients writing into `out_dir`, then `rest` (the
/// model section and the runs).
fn write_smoke(path: &Path, out_dir: &Path, rest: &str) {
    let head = format!(
        "preset = \"tabletop-smoke\"\nout_dir = {:?}\n\n[eval]\nepisodes_per_task = 0\n\n\
         [runtime]\ndevices = [\"cpu\"]\ncheckpoint_every = 1\n\n\
         [data]\nloader_workers = 0\n\n[federation]\nround_deadline_s = 300\nmin_clients = 2\n\n",
        s(out_dir)
    );
    std::fs::write(path, head + rest).unwrap();
}

/// The LoRA experiment of [`FLEXLORA`], in the same output folder and on the same data.
fn write_lora_experiment(path: &Path, out_dir: &Path) {
    write_smoke(
        path,
        out_dir,
        &format!(
            "[model]\nlora = {{ rank = 4, alpha = 8.0, targets = \"all_linear\" }}\n\n\
             [[runs]]\nlabel = \"{FLEXLORA}\"\nstrategy = {{ name = \"flexlora\", lora_alpha = 8.0 }}\n\
             secagg = {{ range = 1.0 }}\n"
        ),
    );
}

fn write_experiment(path: &Path, out_dir: &Path) {
    write_smoke(
        path,
        out_dir,
        &format!(
            "[[runs]]\nlabel = \"{RUN}\"\nstrategy = {{ name = \"co_vla\", rho = 0.01, alpha = 1.8 }}\n\
             secagg = {{ range = 1.0 }}\n\n\
             [[runs]]\nlabel = \"{DP}\"\nstrategy = {{ name = \"co_vla\", rho = 0.01, alpha = 1.8 }}\n\
             secagg = {{ range = 1.0 }}\nprivacy = {{ clip_norm = 0.05, noise_multiplier = 0.0 }}\n\n\
             [[runs]]\nlabel = \"{DP_NOISE}\"\nstrategy = {{ name = \"co_vla\", rho = 0.01, alpha = 1.8 }}\n\
             secagg = {{ range = 1.0 }}\nprivacy = {{ clip_norm = 0.05, noise_multiplier = 0.5 }}\n\n\
             [[runs]]\nlabel = \"{FEDAVG}\"\nstrategy = {{ name = \"fedavg\" }}\n\
             secagg = {{ range = 1.0 }}\n"
        ),
    );
}

#[derive(Clone)]
struct Setup {
    dir: PathBuf,
    exp: PathBuf,
    reg: PathBuf,
    cert: PathBuf,
    key: PathBuf,
    data: PathBuf,
}

/// The rounds' logged values (one JSON object a line).
fn rounds(metrics: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(metrics)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// The most bytes `server` held through Rust's allocator, from the line it ends with.
fn peak_heap(server: &Proc) -> f64 {
    // The server has exited; its last lines may still be on their way through the reader.
    let until = std::time::Instant::now() + Duration::from_secs(5);
    let out = loop {
        let out = server.output();
        if out.contains("peak heap ") || std::time::Instant::now() > until {
            break out;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let tail = out.split("peak heap ").nth(1).unwrap_or_else(|| panic!("no peak heap in:\n{out}"));
    tail.split(' ').next().unwrap().parse().unwrap()
}

/// A server and three clients; the clients in `crash` exit after training their first
/// round (before its masked input) and are started again on their state folders. Returns
/// the server's run folder.
fn deploy(ctx: &Setup, tag: &str, crash: &[usize]) -> PathBuf {
    deploy_run(ctx, tag, RUN, 3, crash)
}

/// `covla server` of `run` for test `tag` (`bind`: where; `resume`: from its checkpoint).
fn server_args(ctx: &Setup, tag: &str, run: &str, bind: &str, resume: bool) -> Vec<String> {
    let out = ctx.dir.join(tag);
    let files = ServerFiles { exp: &ctx.exp, cert: &ctx.cert, key: &ctx.key, registry: &ctx.reg };
    let mut a: Vec<String> =
        server_flags(&files, run, bind, &out, "300").into_iter().map(str::to_owned).collect();
    if resume {
        a.push("--resume".into());
    }
    a
}

/// `covla client` `i` of `run` for test `tag`, against the server on `port`.
fn client_args(ctx: &Setup, tag: &str, run: &str, port: u16, i: usize) -> Vec<String> {
    let cred = credential_for_port(&ctx.dir, tag, i, port);
    let state = ctx.dir.join(format!("{tag}-state-{i}"));
    [
        "client",
        "--credentials",
        s(&cred),
        "--config",
        s(&ctx.exp),
        "--run",
        run,
        "--data",
        s(&ctx.data),
        "--task",
        &i.to_string(),
        "--state",
        s(&state),
        "--reconnect-s",
        "60",
    ]
    .iter()
    .map(|a| (*a).to_owned())
    .collect()
}

fn spawn(name: &str, a: &[String]) -> Proc {
    Proc::spawn(name, &a.iter().map(String::as_str).collect::<Vec<_>>())
}

/// `start_server` with owned flags.
fn start(flags: &[String]) -> (Proc, u16) {
    start_server(&flags.iter().map(String::as_str).collect::<Vec<_>>())
}

/// Waits for every client (each within `limit`), then for the server to finish the run.
fn finish(clients: &mut [Proc], server: &mut Proc, limit: Duration) {
    for (i, c) in clients.iter_mut().enumerate() {
        assert!(c.wait_for(limit), "client {i} failed:\n{}", c.output());
    }
    assert!(server.wait_for(Duration::from_secs(120)), "the server failed:\n{}", server.output());
}

/// [`RUN`] with three clients, client `hostile` spoiling its secure-aggregation answers of
/// one phase (`--garble-secagg PHASE`); returns the run folder and the server's output.
fn deploy_hostile(ctx: &Setup, tag: &str, hostile: usize, phase: &str) -> (PathBuf, String) {
    let (mut server, port) = start(&server_args(ctx, tag, RUN, "127.0.0.1:0", false));
    let mut clients: Vec<Proc> = (0..3)
        .map(|i| {
            let mut a = client_args(ctx, tag, RUN, port, i);
            if i == hostile {
                a.extend(["--garble-secagg".to_owned(), phase.to_owned()]);
            }
            spawn(&format!("client {i}"), &a)
        })
        .collect();
    finish(&mut clients, &mut server, Duration::from_secs(600));
    (ctx.dir.join(tag).join("runs").join(RUN), server.output())
}

/// [`deploy`] of run `run` with `n` clients.
fn deploy_run(ctx: &Setup, tag: &str, run: &str, n: usize, crash: &[usize]) -> PathBuf {
    let out = ctx.dir.join(tag);
    let sargs = server_args(ctx, tag, run, "127.0.0.1:0", false);
    let (mut server, port) = start(&sargs);
    let args = |i: usize| client_args(ctx, tag, run, port, i);
    let mut clients: Vec<Proc> = (0..n)
        .map(|i| {
            let mut a = args(i);
            if crash.contains(&i) {
                a.extend(["--crash-at".to_owned(), "trained:1".to_owned()]);
            }
            spawn(&format!("client {i}"), &a)
        })
        .collect();
    let limit = Duration::from_secs(600);
    for &i in crash {
        assert!(!clients[i].wait_for(limit), "client {i} did not crash:\n{}", clients[i].output());
        clients[i] = spawn(&format!("client {i} again"), &args(i));
    }
    finish(&mut clients, &mut server, limit);
    for &i in crash {
        assert!(
            clients[i].printed("no session open"),
            "restarted client {i} did not refuse the session it lost:\n{}",
            clients[i].output()
        );
    }
    // The server's heap count saw at least one whole upload held at once.
    let log = rounds(&out.join("runs").join(run).join("metrics.jsonl"));
    let one = log.iter().map(|r| r["bytes_up"].as_f64().unwrap()).fold(0.0, f64::max) / n as f64;
    let heap = peak_heap(&server);
    assert!(heap >= one, "peak heap {heap} B below one upload of {one} B");
    out.join("runs").join(run)
}

#[test]
fn deployed_secure_aggregation_equals_the_simulation_and_survives_dropouts() {
    let dir = tempdir("deploy-secagg");
    let sim_out = dir.join("sim");
    let exp = dir.join("exp.toml");
    write_experiment(&exp, &sim_out);
    let out = covla(&["simulate", "--config", s(&exp)]);
    assert!(out.status.success(), "simulate: {}", String::from_utf8_lossy(&out.stderr));
    let want = tensors(&sim_out.join("runs").join(RUN).join("policy/model.safetensors"));
    let (ca, cert, key) = pki(&dir);
    let reg = issue_credentials(&dir, &ca, 3);
    let data = sim_out.join("data").join("spatial");
    let ctx = Setup { dir: dir.to_path_buf(), exp, reg, cert, key, data };

    // Two of three clients lost before their masked inputs: one survivor is below the
    // threshold of two, so round 1 fails and is tried again with fresh keys once they are
    // back; each starts the retry from the state the server holds, so the model is the
    // simulation's.
    let run = deploy(&ctx, "retry", &[1, 2]);
    assert_same_tensors(&run.join("policy/model.safetensors"), &want);
    let log = rounds(&run.join("metrics.jsonl"));
    assert_eq!(log.len(), 2);
    assert_eq!(log[0]["secagg_attempts"], 2.0, "{:?}", log[0]);
    assert_eq!(log[0]["participants"], 3.0);
    assert_eq!(log[1]["secagg_attempts"], 1.0);
    for phase in ["keys", "shares", "train", "unmask", "server"] {
        let t = log[1][format!("time_secagg_{phase}_s")].as_f64().unwrap();
        assert!(t.is_finite() && t >= 0.0, "{phase}: {t}");
    }

    // One client lost after the shares: its pair masks are rebuilt from the two survivors'
    // shares and round 1 aggregates their mean; it is back for round 2.
    // A hostile client whose shares never parse: every round's first attempt fails on it, and
    // it is left out of the second, which the two others aggregate. Before, it was asked again
    // in every attempt, the round failed after four, and the server exited.
    let (run, log) = deploy_hostile(&ctx, "hostile", 2, "shares");
    assert!(log.contains("bad shares; excluded"), "{log}");
    let log = rounds(&run.join("metrics.jsonl"));
    assert_eq!(log.len(), 2, "{log:?}");
    for r in &log {
        assert_eq!(r["secagg_attempts"], 2.0, "{r:?}");
        assert_eq!(r["secagg_clients"], 2.0, "{r:?}");
        assert_eq!(r["participants"], 2.0, "{r:?}");
    }

    // A hostile client whose unmasking answers parse but rebuild a wrong secret: with three
    // answers and a threshold of two, the server finds the one without which the others
    // rebuild every secret, excludes its sender and keeps that sum, so every round
    // aggregates all three inputs in one attempt and the model is the simulation's.
    // A hostile client advertising a public key twice (what replaying another's key looks
    // like to the server): every client that shares a key leaves the round, and the others
    // aggregate in the first attempt. Before, the session was refused in every attempt.
    let (run, log) = deploy_hostile(&ctx, "hostile-keys", 1, "keys");
    assert!(log.contains("advertised twice; excluded"), "{log}");
    for r in &rounds(&run.join("metrics.jsonl")) {
        assert_eq!(r["secagg_attempts"], 1.0, "{r:?}");
        assert_eq!(r["participants"], 2.0, "{r:?}");
    }

    let (run, log) = deploy_hostile(&ctx, "hostile-unmask", 0, "unmasking");
    assert!(log.contains("rebuilds no committed secret; excluded"), "{log}");
    assert_same_tensors(&run.join("policy/model.safetensors"), &want);
    for r in &rounds(&run.join("metrics.jsonl")) {
        assert_eq!(r["secagg_attempts"], 1.0, "{r:?}");
        assert_eq!(r["participants"], 3.0, "{r:?}");
    }

    let run = deploy(&ctx, "dropout", &[2]);
    let log = rounds(&run.join("metrics.jsonl"));
    assert_eq!(log[0]["secagg_attempts"], 1.0, "{:?}", log[0]);
    assert_eq!(log[0]["secagg_dropped"], 1.0);
    assert_eq!(log[0]["participants"], 2.0);
    assert_eq!(log[1]["participants"], 3.0);
    assert_eq!(log[1]["secagg_dropped"], 0.0);
    for (name, _, shape, bytes) in tensors(&run.join("policy/model.safetensors")) {
        let n: usize = shape.iter().product();
        let finite = match bytes.len() / n.max(1) {
            4 => {
                bytes.chunks_exact(4).all(|b| f32::from_le_bytes(b.try_into().unwrap()).is_finite())
            }
            2 => bytes.chunks_exact(2).all(|b| {
                f32::from_bits(u32::from(u16::from_le_bytes([b[0], b[1]])) << 16).is_finite()
            }),
            w => panic!("{name}: {w}-byte elements"),
        };
        assert!(finite, "{name} is not finite");
    }

    // The server killed during round 2 and resumed from its checkpoint: the clients reconnect
    // and the round's phases start again with fresh keys; still the simulation's model.
    let tag = "resume";
    let sargs = server_args(&ctx, tag, RUN, "127.0.0.1:0", false);
    let (mut server, port) = start(&sargs);
    let mut clients: Vec<Proc> = (0..3)
        .map(|i| spawn(&format!("client {i}"), &client_args(&ctx, tag, RUN, port, i)))
        .collect();
    let run_dir = ctx.dir.join(tag).join("runs").join(RUN);
    let metrics = run_dir.join("metrics.jsonl");
    let until = std::time::Instant::now() + Duration::from_secs(300);
    while !run_dir.join("checkpoint/CURRENT").is_file() {
        assert!(
            std::time::Instant::now() < until,
            "round 1 never checkpointed:\n{}",
            server.output()
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    server.kill();
    let bind = format!("127.0.0.1:{port}");
    let sargs = server_args(&ctx, tag, RUN, &bind, true);
    let (mut server, _) = start(&sargs);
    finish(&mut clients, &mut server, Duration::from_secs(600));
    assert!(clients.iter().all(|c| c.printed("reconnecting")), "no client saw the outage");
    assert!(server.printed("resumed after round 1"), "{}", server.output());
    assert_eq!(participants(&metrics).len(), 2);
    assert_same_tensors(
        &ctx.dir.join(tag).join("runs").join(RUN).join("policy/model.safetensors"),
        &want,
    );

    // FedAvg's weighted mean: each client weighs its own difference by its sample count.
    let run = deploy_run(&ctx, "fedavg", FEDAVG, 3, &[]);
    assert_same_tensors(
        &run.join("policy/model.safetensors"),
        &tensors(&sim_out.join("runs").join(FEDAVG).join("policy/model.safetensors")),
    );

    // FlexLoRA: the clients mask their dense products, and the server's SVD runs on their
    // decoded weighted mean.
    let lora_exp = dir.join("exp-lora.toml");
    write_lora_experiment(&lora_exp, &sim_out);
    let out = covla(&["simulate", "--config", s(&lora_exp)]);
    assert!(out.status.success(), "simulate: {}", String::from_utf8_lossy(&out.stderr));
    let lora_ctx = Setup { exp: lora_exp, ..ctx.clone() };
    let run = deploy_run(&lora_ctx, "flexlora", FLEXLORA, 3, &[]);
    assert_same_tensors(
        &run.join("policy/model.safetensors"),
        &tensors(&sim_out.join("runs").join(FLEXLORA).join("policy/model.safetensors")),
    );
    let log = rounds(&run.join("metrics.jsonl"));
    assert!(log.iter().all(|r| r["svd_energy_kept"].as_f64().unwrap() > 0.0), "{log:?}");

    // Distributed DP: the clients clip (and noise) their own differences before masking.
    let run = deploy_run(&ctx, "clip", DP, 3, &[]);
    assert_same_tensors(
        &run.join("policy/model.safetensors"),
        &tensors(&sim_out.join("runs").join(DP).join("policy/model.safetensors")),
    );
    let log = rounds(&run.join("metrics.jsonl"));
    // What the server must not learn of one client travels no more: its update norm, its
    // clipping and its training loss (the simulation logs the first two from inside the
    // protocol, where no server stands between).
    for r in &log {
        let m = r.as_object().unwrap();
        for k in m.keys() {
            assert!(
                !k.starts_with("dp_clipped")
                    && !k.starts_with("dp_mean")
                    && !k.ends_with("train_loss"),
                "{k} reached the server under distributed DP: {r}"
            );
        }
    }
    let releases: Vec<f64> = log.iter().map(|r| r["dp_releases"].as_f64().unwrap()).collect();
    assert_eq!(releases, [1.0, 2.0], "one noised release per attempt");
    let sim_log = rounds(&sim_out.join("runs").join(DP).join("metrics.jsonl"));
    assert!(sim_log.iter().all(|r| r["dp_clipped_fraction"] == 1.0), "{sim_log:?}");
    let run = deploy_run(&ctx, "dp", DP_NOISE, 3, &[]);
    let log = rounds(&run.join("metrics.jsonl"));
    let eps: Vec<f64> = log.iter().map(|r| r["dp_epsilon"].as_f64().unwrap()).collect();
    assert!(eps[0] > 0.0 && eps[1] > eps[0] && eps[1].is_finite(), "{eps:?}");
    let sim_eps: Vec<f64> = rounds(&sim_out.join("runs").join(DP_NOISE).join("metrics.jsonl"))
        .iter()
        .map(|r| r["dp_epsilon"].as_f64().unwrap())
        .collect();
    assert_eq!(eps, sim_eps, "the deployment accounts as the simulation does");
    // Each client's noise is its own secret: not the simulation's seeded draw.
    let noisy = tensors(&run.join("policy/model.safetensors"));
    let seeded = tensors(&sim_out.join("runs").join(DP_NOISE).join("policy/model.safetensors"));
    assert!(noisy.iter().zip(&seeded).any(|(a, b)| a.3 != b.3), "deployed noise is the seeded one");

    // A retried round releases two noised sums, and both are charged: two clients killed
    // after training in round 1 leave one masked input, below the threshold; the retry is a
    // second release. Round 1 then accounts for two releases (the simulation's epsilon after
    // two rounds), round 2 for three.
    let run = deploy_run(&ctx, "dp-retry", DP_NOISE, 3, &[1, 2]);
    let log = rounds(&run.join("metrics.jsonl"));
    let releases: Vec<f64> = log.iter().map(|r| r["dp_releases"].as_f64().unwrap()).collect();
    assert_eq!(releases, [2.0, 3.0], "{log:?}");
    let eps: Vec<f64> = log.iter().map(|r| r["dp_epsilon"].as_f64().unwrap()).collect();
    assert_eq!(eps[0], sim_eps[1], "a retried round must be charged twice");
    assert!(eps[1] > sim_eps[1], "{eps:?}");
}

/// Median of `v`.
fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The README's measurement of what secure aggregation adds to a deployed round: the main
/// job's model and data (tiny SmolVLA, ten spatial clients of 20 demonstrations, batch 16, 10
/// local steps) without its pretraining stage, four rounds plain and four under SecAgg, one
/// process per client on this machine.
#[test]
#[ignore = "a measurement (eleven processes, minutes): cargo test -p covla-cli --test deploy_secagg -- --ignored --nocapture"]
fn secure_aggregation_overhead_per_deployed_round() {
    let dir = tempdir("secagg-overhead");
    let sim_out = dir.join("sim");
    let exp = dir.join("exp.toml");
    std::fs::write(
        &exp,
        format!(
            "name = \"secagg-overhead\"\nout_dir = {:?}\n\n\
             [data]\nsource = \"tabletop\"\nsuite = \"spatial\"\nepisodes_per_task = 20\n\
             resolution = 64\nheldout_fraction = 0.1\nloader_workers = 0\n\n[model]\npreset = \"tiny\"\n\n\
             [train]\nbatch_size = 16\nlr = 1e-3\n\n[eval]\nepisodes_per_task = 0\n\n\
             [runtime]\ndevices = [\"cpu\"]\nthreads = 1\n\n\
             [federation]\nrounds = 4\nlocal_steps = 10\nmin_clients = 10\nround_deadline_s = 600\n\n\
             [[runs]]\nlabel = \"plain\"\nstrategy = {{ name = \"co_vla\", rho = 0.1, alpha = 1.8 }}\n\n\
             [[runs]]\nlabel = \"secagg\"\nstrategy = {{ name = \"co_vla\", rho = 0.1, alpha = 1.8 }}\n\
             secagg = {{ range = 1.0 }}\n",
            s(&sim_out)
        ),
    )
    .unwrap();
    let out = covla(&["simulate", "--config", s(&exp)]);
    assert!(out.status.success(), "simulate: {}", String::from_utf8_lossy(&out.stderr));
    let (ca, cert, key) = pki(&dir);
    let reg = issue_credentials(&dir, &ca, 10);
    let data = sim_out.join("data").join("spatial");
    let ctx = Setup { dir: dir.to_path_buf(), exp, reg, cert, key, data };
    let mut seconds = Vec::new();
    for run in ["plain", "secagg"] {
        let folder = deploy_run(&ctx, run, run, 10, &[]);
        let log = rounds(&folder.join("metrics.jsonl"));
        let wall: Vec<f64> = log.iter().map(|r| r["wall_s"].as_f64().unwrap()).collect();
        // Round 1 includes the clients' first model load: the later rounds are the steady state.
        let per_round: Vec<f64> = wall.windows(2).map(|w| w[1] - w[0]).collect();
        let m = median(per_round.clone());
        println!("{run}: seconds per round after the first {per_round:.3?}, median {m:.3}");
        if run == "secagg" {
            for phase in ["keys", "shares", "train", "unmask", "server"] {
                let key = format!("time_secagg_{phase}_s");
                let t = median(log[1..].iter().map(|r| r[&key].as_f64().unwrap()).collect());
                println!("  {key}: median {t:.4}");
            }
        }
        seconds.push(m);
    }
    println!(
        "secure aggregation / plain, seconds per round: {:.3} / {:.3} = {:.3}",
        seconds[1],
        seconds[0],
        seconds[1] / seconds[0]
    );
}

/// The server's own peak memory with 10, 30 and 50 clients (issue 15's server row): Co-VLA
/// and FedAvg on the tiny SmolVLA, every client training on the pooled demonstrations, two
/// rounds each. The growth per client (the least-squares slope) over one upload's size says
/// how many copies of an upload the server holds per client: Co-VLA keeps each client's
/// contribution x̂_i + u_i between rounds (its state), FedAvg nothing. Peak RSS is too noisy
/// for one 1.38 MiB upload a client; the server's own peak heap count is exact.
#[test]
#[ignore = "a measurement (up to 51 processes, minutes): cargo test -p covla-cli --test deploy_secagg -- --ignored --nocapture server_peak"]
fn server_peak_memory_at_10_30_and_50_clients() {
    let dir = tempdir("server-rss");
    let data = dir.join("data");
    let o = covla(&[
        "sim",
        "record",
        "--suite",
        "spatial",
        "--episodes-per-task",
        "2",
        "--out",
        s(&data),
    ]);
    assert!(o.status.success(), "record: {}", String::from_utf8_lossy(&o.stderr));
    let (ca, cert, key) = pki(&dir);
    for (label, strategy) in [
        ("co_vla", "{ name = \"co_vla\", rho = 0.1, alpha = 1.8 }"),
        ("fedavg", "{ name = \"fedavg\" }"),
    ] {
        let mut peaks = Vec::new();
        for n in [10usize, 30, 50] {
            let tag = format!("{label}-n{n}");
            let sub = dir.join(&tag);
            std::fs::create_dir_all(&sub).unwrap();
            let exp = sub.join("exp.toml");
            std::fs::write(
                &exp,
                format!(
                    "preset = \"tabletop-smoke\"\nout_dir = {:?}\n\n[eval]\nepisodes_per_task = 0\n\n\
                     [runtime]\ndevices = [\"cpu\"]\nthreads = 1\n\n[data]\nloader_workers = 0\n\n\
                     [federation]\nrounds = 2\nlocal_steps = 1\nmin_clients = {n}\nround_deadline_s = 600\n\n\
                     [[runs]]\nlabel = \"{label}\"\nstrategy = {strategy}\n",
                    s(&sub.join("out"))
                ),
            )
            .unwrap();
            let reg = issue_credentials(&sub, &ca, n);
            let ctx = Setup {
                dir: sub.clone(),
                exp,
                reg,
                cert: cert.clone(),
                key: key.clone(),
                data: data.clone(),
            };
            let sargs = server_args(&ctx, &tag, label, "127.0.0.1:0", false);
            let (mut server, port) = start(&sargs);
            let mut clients: Vec<Proc> = (0..n)
                .map(|i| {
                    let mut a = client_args(&ctx, &tag, label, port, i);
                    // Every client on the pooled demonstrations (the suite has ten tasks).
                    let k = a.iter().position(|x| x == "--task").unwrap();
                    a.drain(k..k + 2);
                    spawn(&format!("client {i}"), &a)
                })
                .collect();
            let mut peak = 0u64;
            let until = std::time::Instant::now() + Duration::from_secs(1200);
            while clients.iter_mut().any(Proc::running) {
                assert!(std::time::Instant::now() < until, "{n} clients did not finish");
                peak = peak.max(server.peak_rss_kib().unwrap_or(0));
                std::thread::sleep(Duration::from_millis(100));
            }
            peak = peak.max(server.peak_rss_kib().unwrap_or(0));
            finish(&mut clients, &mut server, Duration::from_secs(10));
            let log = rounds(&sub.join(&tag).join(format!("runs/{label}/metrics.jsonl")));
            let up = log[0]["bytes_up"].as_f64().unwrap() / n as f64;
            let heap = peak_heap(&server);
            println!(
                "{label}, {n} clients: server peak RSS {:.1} MiB, peak heap {:.1} MiB; one upload {:.2} MiB",
                peak as f64 / 1024.0,
                heap / 1048576.0,
                up / 1048576.0
            );
            peaks.push((n, peak as f64 * 1024.0, up, heap));
        }
        // Least-squares slopes over the client count, of peak RSS and of the peak heap.
        let slope = |y: fn(&(usize, f64, f64, f64)) -> f64| {
            let k = peaks.len() as f64;
            let mx = peaks.iter().map(|p| p.0 as f64).sum::<f64>() / k;
            let my = peaks.iter().map(y).sum::<f64>() / k;
            let sxy: f64 = peaks.iter().map(|p| (p.0 as f64 - mx) * (y(p) - my)).sum();
            let sxx: f64 = peaks.iter().map(|p| (p.0 as f64 - mx).powi(2)).sum();
            sxy / sxx
        };
        let up = peaks[0].2;
        let (rss, heap) = (slope(|p| p.1), slope(|p| p.3));
        println!(
            "{label}: growth per client: RSS {:.2} MiB = {:.2} uploads; heap {:.2} MiB = {:.2} uploads",
            rss / 1048576.0,
            rss / up,
            heap / 1048576.0,
            heap / up
        );
    }
}
