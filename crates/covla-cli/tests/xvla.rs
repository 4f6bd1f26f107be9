//! `covla policy` on X-VLA folders, run as a binary: forward on every golden case of
//! covla-policies (LeRobot 0.6.1's numbers), info, and init of a folder that loads back.
#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use common::tempdir;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use tch::{Kind, Tensor};

fn goldens() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../covla-policies/tests/data/xvla")
}

fn covla(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_covla")).args(args).output().unwrap();
    assert!(out.status.success(), "covla {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

fn read(path: &Path) -> BTreeMap<String, Tensor> {
    Tensor::read_safetensors(path).unwrap().into_iter().collect()
}

fn rel_l2(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size());
    let (a, b) = (a.to_kind(Kind::Double), b.to_kind(Kind::Double));
    (&a - &b).norm().double_value(&[]) / b.norm().double_value(&[]).max(f64::MIN_POSITIVE)
}

#[test]
fn forward_matches_lerobot_on_every_case() {
    let tmp = tempdir("xvla-forward");
    for case in ["ee6d", "joint_hetero", "auto_noproprio", "so101", "agibot_ee6d", "franka_joint7"]
    {
        let dir = goldens().join(case);
        let out = tmp.join(format!("{case}.safetensors"));
        let (p, i) = (dir.join("policy"), dir.join("inputs.safetensors"));
        covla(&[
            "policy",
            "forward",
            "--policy",
            p.to_str().unwrap(),
            "--inputs",
            i.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        let got = read(&out);
        let want = read(&dir.join("outputs.safetensors"));
        let mut names: Vec<&String> = got.keys().collect();
        names.sort();
        assert!(names.iter().any(|n| n.starts_with("loss_")), "{case}: no loss terms");
        for n in names {
            let e = rel_l2(&got[n], &want[n]);
            println!("{case}/{n}: rel L2 {e:.3e}");
            assert!(e <= 1e-5, "{case}/{n}: rel L2 {e:.3e}");
        }
    }
}

#[test]
fn info_reports_groups_and_modes() {
    let p = goldens().join("ee6d/policy");
    let v: serde_json::Value = serde_json::from_str(&covla(&[
        "policy",
        "info",
        p.to_str().unwrap(),
        "--json",
        "--lora-rank",
        "8",
    ]))
    .unwrap();
    assert_eq!(v["base_total"], 96124, "LeRobot's n_params of the fixture");
    let mode = |m: &str| {
        v["modes"].as_array().unwrap().iter().find(|x| x["mode"] == m).unwrap()["trainable"]
            .as_u64()
            .unwrap()
    };
    assert_eq!(mode("config"), 96124);
    assert!(mode("lora") > 0 && mode("lora_heads") > mode("lora"));
    assert!(mode("frozen_vlm") < mode("config"));
}

#[test]
fn init_writes_a_folder_that_loads_and_runs() {
    let tmp = tempdir("xvla-init");
    let dir = tmp.join("tiny");
    let text = covla(&[
        "policy",
        "init",
        "--like",
        "xvla_tiny",
        "--out",
        dir.to_str().unwrap(),
        "--seed",
        "5",
    ]);
    assert!(text.contains("parameters"), "{text}");
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    assert_eq!(cfg["type"], "xvla");
    assert_eq!(cfg["action_mode"], "auto");
    let p = covla_policies::xvla::XVlaPolicy::load(&dir, covla_policies::nn::Device::Cpu).unwrap();
    // The same seed draws the same weights.
    let again = tmp.join("again");
    covla(&[
        "policy",
        "init",
        "--like",
        "xvla_tiny",
        "--out",
        again.to_str().unwrap(),
        "--seed",
        "5",
    ]);
    let q =
        covla_policies::xvla::XVlaPolicy::load(&again, covla_policies::nn::Device::Cpu).unwrap();
    assert_eq!(p.state_dict().unwrap().distance(&q.state_dict().unwrap()).unwrap(), 0.0);
    // An existing folder is kept without --force.
    let out = Command::new(env!("CARGO_BIN_EXE_covla"))
        .args(["policy", "init", "--like", "xvla_tiny", "--out", dir.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(!out.status.success());
}
