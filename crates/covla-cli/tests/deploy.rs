//! `covla server` and three `covla client` processes on loopback over TLS: the deployed run's
//! global model must be bit-identical to `covla simulate`'s for the same experiment, since
//! both run the same protocol code on the same data, seeds and aggregation order; for the tiny
//! SmolVLA (full model) and for the tiny X-VLA fine-tuned with SoRA.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use common::{
    Proc, ServerFiles, assert_same_tensors, covla, credential_for_port, issue_credentials, pki, s,
    server_flags, start_server, tempdir, tensors, write_experiment,
};

#[test]
fn deployed_run_equals_the_simulation() {
    let dir = tempdir("deploy");
    let sim_out = dir.join("sim");
    let exp = dir.join("exp.toml");
    write_experiment(&exp, &sim_out, "round_deadline_s = 300");
    let out = covla(&["simulate", "--config", exp.to_str().unwrap()]);
    assert!(out.status.success(), "simulate: {}", String::from_utf8_lossy(&out.stderr));
    let data = sim_out.join("data").join("spatial");
    let want = tensors(&sim_out.join("runs/co_vla/policy/model.safetensors"));

    let (ca, cert, key) = pki(&dir);
    let reg = issue_credentials(&dir, &ca, 3);
    let stats = data.join("meta/stats.json");
    let ctx =
        Setup { dir: dir.to_path_buf(), exp, reg, cert, key, data, stats, run: "co_vla".into() };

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
}

/// Central DP deployed: the server's noise comes from the OS, so a site that knows exp.toml
/// (every site does) cannot regenerate it. Two deployments of the same config give two
/// different global models, and neither is the simulation's seeded one; before, the deployed
/// server drew from `privacy.seed ^ seed` and all three were the same.
#[test]
fn deployed_central_dp_noise_cannot_be_regenerated_from_the_config() {
    let dir = tempdir("deploy-dp");
    let sim_out = dir.join("sim");
    let exp = dir.join("exp.toml");
    write_experiment(&exp, &sim_out, "round_deadline_s = 300");
    let text = std::fs::read_to_string(&exp).unwrap();
    let text = text.replace(
        "alpha = 1.8 }\n",
        "alpha = 1.8 }\nprivacy = { clip_norm = 1.0, noise_multiplier = 0.5, seed = 7 }\n",
    );
    assert!(text.contains("privacy"), "{text}");
    std::fs::write(&exp, text).unwrap();
    let out = covla(&["simulate", "--config", exp.to_str().unwrap()]);
    assert!(out.status.success(), "simulate: {}", String::from_utf8_lossy(&out.stderr));
    let data = sim_out.join("data").join("spatial");
    let seeded = tensors(&sim_out.join("runs/co_vla+dp/policy/model.safetensors"));
    let (ca, cert, key) = pki(&dir);
    let reg = issue_credentials(&dir, &ca, 3);
    let stats = data.join("meta/stats.json");
    let ctx =
        Setup { dir: dir.to_path_buf(), exp, reg, cert, key, data, stats, run: "co_vla+dp".into() };
    let a = tensors(&deploy(&ctx, "dp-a", false).join("policy/model.safetensors"));
    let b = tensors(&deploy(&ctx, "dp-b", false).join("policy/model.safetensors"));
    let values = |t: &[(String, String, Vec<usize>, Vec<u8>)]| -> Vec<Vec<u8>> {
        t.iter().map(|(_, _, _, v)| v.clone()).collect()
    };
    assert_eq!(a.len(), seeded.len());
    assert_ne!(values(&a), values(&b), "two deployments drew the same noise");
    assert_ne!(values(&a), values(&seeded), "the deployed noise is the config's seeded stream");
}

#[test]
fn deployed_xvla_sora_run_equals_the_simulation() {
    let dir = tempdir("deploy-xvla");
    let sim_out = dir.join("sim");
    let exp = dir.join("exp.toml");
    std::fs::write(
        &exp,
        format!(
            "preset = \"tabletop-smoke\"\nout_dir = {:?}\n\n[eval]\nepisodes_per_task = 0\n\n\
             [runtime]\ndevices = [\"cpu\"]\ncheckpoint_every = 1\n\n\
             [data]\nloader_workers = 0\n\n[federation]\nround_deadline_s = 300\n\n\
             [model]\npreset = \"xvla-tiny\"\n\
             lora = {{ rank = 4, alpha = 8.0, targets = \"all_linear\", sora = true }}\n\n\
             [[runs]]\nlabel = \"co_vla_sora\"\nstrategy = {{ name = \"co_vla\", mode = \"sora\", \
             rho = 0.1, alpha = 1.8, gate_lambda = 1e-2 }}\n",
            s(&sim_out)
        ),
    )
    .unwrap();
    let out = covla(&["simulate", "--config", s(&exp)]);
    assert!(out.status.success(), "simulate: {}", String::from_utf8_lossy(&out.stderr));
    let data = sim_out.join("data").join("spatial");
    let sim_run = sim_out.join("runs/co_vla_sora");
    let (ca, cert, key) = pki(&dir);
    let reg = issue_credentials(&dir, &ca, 3);
    let stats = data.join("meta/stats.json");
    let ctx = Setup {
        dir: dir.to_path_buf(),
        exp,
        reg,
        cert,
        key,
        data,
        stats,
        run: "co_vla_sora".into(),
    };
    let deployed = deploy(&ctx, "deploy", true);
    // The merged X-VLA and its pruned PEFT adapter, both as the simulation wrote them.
    assert_same_tensors(
        &deployed.join("policy/model.safetensors"),
        &tensors(&sim_run.join("policy/model.safetensors")),
    );
    assert_same_tensors(
        &deployed.join("adapter/adapter_model.safetensors"),
        &tensors(&sim_run.join("adapter/adapter_model.safetensors")),
    );
    assert!(deployed.join("policy/tokenizer/tokenizer.json").is_file());
    // The deployed folder evaluates closed-loop like any policy folder.
    let o = covla(&[
        "eval",
        "closed-loop",
        "--policy",
        s(&deployed.join("policy")),
        "--suite",
        "spatial",
        "--episodes-per-task",
        "1",
        "--resolution",
        "64",
    ]);
    assert!(o.status.success(), "eval: {}", String::from_utf8_lossy(&o.stderr));
}

struct Setup {
    dir: PathBuf,
    exp: PathBuf,
    reg: PathBuf,
    cert: PathBuf,
    key: PathBuf,
    data: PathBuf,
    stats: PathBuf,
    /// The experiment's run to deploy.
    run: String,
}

/// A server and three clients (`--task i`, as simulated client i); with `crash_first`,
/// client 0 exits after round 1 and is started again on the same state folder. Returns the
/// server's run folder.
fn deploy(ctx: &Setup, tag: &str, crash_first: bool) -> PathBuf {
    let out = ctx.dir.join(tag);
    let files = ServerFiles { exp: &ctx.exp, cert: &ctx.cert, key: &ctx.key, registry: &ctx.reg };
    let mut flags = server_flags(&files, &ctx.run, "127.0.0.1:0", &out, "300");
    flags.extend(["--stats", s(&ctx.stats)]);
    let (mut server, port) = start_server(&flags);
    let paths: Vec<PathBuf> = (0..3).map(|i| credential_for_port(&ctx.dir, tag, i, port)).collect();
    let state = |i: usize| ctx.dir.join(format!("{tag}-state-{i}"));
    let task = ["0", "1", "2"];
    let client_args = |i: usize| {
        vec![
            "client".to_owned(),
            "--credentials".to_owned(),
            s(&paths[i]).to_owned(),
            "--config".to_owned(),
            s(&ctx.exp).to_owned(),
            "--run".to_owned(),
            ctx.run.clone(),
            "--data".to_owned(),
            s(&ctx.data).to_owned(),
            "--task".to_owned(),
            task[i].to_owned(),
            "--state".to_owned(),
            s(&state(i)).to_owned(),
        ]
    };
    let start = |name: &str, args: &[String]| {
        Proc::spawn(name, &args.iter().map(String::as_str).collect::<Vec<_>>())
    };

    if !crash_first {
        // A token the registry does not know: refused at Join, and the run is not disturbed.
        let mut args = client_args(0);
        let intruder = ctx.dir.join("intruder.toml");
        let mut c = covla_net::ClientCredential::load(Path::new(&args[2])).unwrap();
        c.token = "00".repeat(32);
        c.save(&intruder).unwrap();
        args[2] = s(&intruder).to_owned();
        let o = covla(&args.iter().map(String::as_str).collect::<Vec<_>>());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "a client with an unknown token was accepted");
        assert!(err.contains("invalid credentials"), "{err}");
        // The server's log (covla-net's tracing, on the binary's stderr) names the refusal.
        server.wait_line("refused: unknown credentials", Duration::from_secs(10));
    }

    let mut clients = Vec::new();
    if crash_first {
        let mut args = client_args(0);
        args.extend(["--stop-after".to_owned(), "1".to_owned()]);
        clients.push(start("client 0", &args));
    } else {
        clients.push(start("client 0", &client_args(0)));
    }
    clients.push(start("client 1", &client_args(1)));
    clients.push(start("client 2", &client_args(2)));
    if crash_first {
        assert!(clients[0].wait_for(Duration::from_secs(600)), "client 0 (first life) failed");
        assert!(state(0).join("client_state.safetensors").is_file(), "no state after round 1");
        clients[0] = start("client 0 again", &client_args(0));
    }
    for (i, c) in clients.iter_mut().enumerate() {
        assert!(c.wait_for(Duration::from_secs(600)), "client {i} failed");
    }
    assert!(server.wait_for(Duration::from_secs(120)), "the server failed");
    for i in 0..3 {
        assert!(state(i).join("client_state.safetensors").is_file());
    }
    out.join("runs").join(&ctx.run)
}
