//! `covla policy` run as a binary on the tiny SmolVLA fixture of covla-policies.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::tempdir;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::Command;

use tch::{Kind, Tensor};

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../covla-policies/tests/data/smolvla_tiny")
}

fn covla(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_covla")).args(args).output().unwrap();
    assert!(out.status.success(), "covla {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

fn read(path: &std::path::Path) -> BTreeMap<String, Tensor> {
    Tensor::read_safetensors(path).unwrap().into_iter().collect()
}

fn rel_l2(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size());
    let (a, b) = (a.to_kind(Kind::Double), b.to_kind(Kind::Double));
    (&a - &b).norm().double_value(&[]) / b.norm().double_value(&[]).max(f64::MIN_POSITIVE)
}

const NAMES: [&str; 6] = [
    "loss",
    "loss_per_sample",
    "losses_elementwise",
    "v_t_train",
    "sampled_actions_padded",
    "predict_action_chunk",
];

fn forward_matches(adapter: bool, reference: &str, prefix: &str) {
    let dir = tempdir(&format!("policy-forward-{adapter}"));
    let out = dir.join(format!("out_{adapter}.safetensors"));
    let f = fixture();
    let (policy, inputs, lora) = (f.join("policy"), f.join("inputs.safetensors"), f.join("lora"));
    let mut args = vec![
        "policy",
        "forward",
        "--policy",
        policy.to_str().unwrap(),
        "--inputs",
        inputs.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    if adapter {
        args.extend(["--adapter", lora.to_str().unwrap()]);
    }
    covla(&args);
    let got = read(&out);
    let want = read(&f.join(reference));
    for n in NAMES {
        let e = rel_l2(&got[n], &want[&format!("{prefix}{n}")]);
        println!("{prefix}{n}: rel L2 {e:.3e}");
        assert!(e <= 1e-6, "{prefix}{n}: rel L2 {e:.3e}");
    }
}

#[test]
fn forward_matches_lerobot() {
    forward_matches(false, "outputs.safetensors", "");
}

#[test]
fn forward_with_adapter_matches_lerobot() {
    forward_matches(true, "lora_outputs.safetensors", "lora.");
}

#[test]
fn info_json_has_lerobot_counts() {
    let f = fixture();
    let (policy, lora) = (f.join("policy"), f.join("lora"));
    let text = covla(&[
        "policy",
        "info",
        policy.to_str().unwrap(),
        "--adapter",
        lora.to_str().unwrap(),
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["base_total"], 406442);
    let mode = |m: &str| {
        v["modes"].as_array().unwrap().iter().find(|x| x["mode"] == m).unwrap()["trainable"]
            .as_u64()
            .unwrap()
    };
    assert_eq!(mode("expert_only"), 191562);
    assert_eq!(mode("lora"), 4672);
    let plain = covla(&["policy", "info", policy.to_str().unwrap()]);
    assert!(plain.contains("expert_only") && plain.contains("191562"), "{plain}");
}

#[test]
fn bench_runs_on_the_tiny_config() {
    let base = tempdir("policy-bench");
    let work = base.join("bench");
    let out = covla(&[
        "policy",
        "bench",
        "--config",
        "tiny",
        "--steps",
        "2",
        "--warmup",
        "0",
        "--threads",
        "1",
        "--work-dir",
        work.to_str().unwrap(),
    ]);
    let row = out.lines().find(|l| l.starts_with("tiny")).expect("a tiny row");
    let cols: Vec<&str> = row.split_whitespace().collect();
    // config, batch, params, trainable, step ms, RSS MiB: the counts are LeRobot's.
    assert_eq!(&cols[..4], ["tiny", "8", "406442", "191562"], "{out}");
    assert!(cols[4].parse::<f64>().unwrap() > 0.0, "{out}");
    assert!(work.join("tiny/batch.safetensors").is_file());
}

#[test]
fn bench_without_a_work_dir_removes_its_temporary_folder() {
    let base = tempdir("policy-bench-tmpdir");
    let tmp = base.join("tmpdir");
    std::fs::create_dir_all(&tmp).unwrap();
    let args = ["policy", "bench", "--config", "tiny", "--steps", "1", "--warmup", "0"];
    let out = Command::new(env!("CARGO_BIN_EXE_covla"))
        .args(args)
        .args(["--threads", "1"])
        .env("TMPDIR", &tmp)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stdout).lines().any(|l| l.starts_with("tiny")));
    let left: Vec<_> = std::fs::read_dir(&tmp)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("covla-"))
        .collect();
    assert!(left.is_empty(), "left behind in TMPDIR: {left:?}");
}

#[test]
fn bench_rounds_times_fedavg_against_co_vla_and_lora_against_sora_on_the_tiny_config() {
    let base = tempdir("policy-bench-rounds");
    let work = base.join("bench-rounds");
    let bench = |extra: &[&str]| {
        let mut args = vec!["policy", "bench-rounds", "--config", "tiny", "--steps", "2"];
        args.extend(["--pairs", "2", "--work-dir", work.to_str().unwrap()]);
        args.extend(extra);
        covla(&args)
    };
    let out = bench(&[]);
    for strategy in ["fedavg", "co_vla"] {
        let row = out.lines().find(|l| l.starts_with(strategy)).expect("a row per strategy");
        let ms: f64 = row.split_whitespace().nth(1).unwrap().parse().unwrap();
        assert!(ms > 0.0, "{out}");
    }
    // Co-VLA's proximal term is timed where it runs; FedAvg has none, so its share is > 0.
    let prox = out.lines().find(|l| l.contains("the prox term")).expect("a prox line");
    let pct: f64 = prox.split(": ").nth(1).unwrap().split('%').next().unwrap().parse().unwrap();
    assert!(pct > 0.0, "{out}");
    // `--sora`: Co-VLA's SoRA mode against its LoRA mode, each on its own adapters (SoRA's
    // with one gate per rank, so it trains more parameters).
    let out = bench(&["--sora"]);
    for mode in ["lora", "sora"] {
        assert!(out.lines().any(|l| l.starts_with(&format!("{mode} "))), "{mode}: {out}");
    }
    let head = out.lines().find(|l| l.contains("trainable parameters")).expect("a header");
    let count = |mode: &str| -> u64 {
        let before = head.split(&format!(" {mode}")).next().unwrap();
        before.rsplit(' ').next().unwrap().parse().unwrap()
    };
    assert!(count("sora") > count("lora"), "{head}");
    assert!(out.lines().any(|l| l.starts_with("sora over lora, round")), "{out}");
}

#[test]
fn bench_net_moves_a_payload_over_tls() {
    let out = covla(&["bench", "net", "--mib", "2", "--repeats", "1"]);
    for what in ["plain TCP socket copy", "pull: task over TLS gRPC", "push: upload over TLS gRPC"]
    {
        assert!(out.lines().any(|l| l.starts_with(what)), "{what}: {out}");
    }
    assert!(out.lines().any(|l| l.starts_with("machine load (1-min average): ")), "{out}");
}
