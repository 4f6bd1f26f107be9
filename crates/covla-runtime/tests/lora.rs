//! LoRA and SoRA fine-tuning end to end on the smoke preset's shape (3 clients, 2 rounds of 2
//! steps), starting from a policy that a quick centralized smoke run trains first: Co-VLA's
//! lora and sora modes, FLoRA and FlexLoRA run, only adapters (and FLoRA's merged base, on the
//! way down) travel, the base stays frozen, the merged policy is saved with its PEFT adapter,
//! resumption is bit-exact, and bad combinations are refused.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use common::{quiet, tmp};

use covla_params::{ParamSet, Role};
use covla_policies::lora::LoraModel;
use covla_policies::nn::Device;
use covla_runtime::config::RunConfig;
use covla_runtime::experiment::{federated_init, prepare};
use covla_runtime::{ExperimentConfig, RunOptions, RunSummary, run_experiment};

/// The demonstrations and the trained policy every test starts from, made once per binary
/// (tests run on parallel threads; the data must not be recorded twice at once).
fn base() -> &'static (PathBuf, PathBuf) {
    static BASE: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    BASE.get_or_init(|| {
        let data = tmp("lora-data");
        let out = tmp("lora-base");
        let mut c = ExperimentConfig::preset("tabletop-smoke").unwrap();
        c.out_dir = Some(out.clone());
        c.data.path = Some(data.clone());
        c.eval.episodes_per_task = 0;
        c.runs.retain(|r| r.label() == "centralized");
        let s = run_experiment(&c, &RunOptions::default(), &mut quiet()).unwrap();
        (data, s.runs[0].policy_dir.clone())
    })
}

/// The smoke preset fine-tuning `init` with rank-4 adapters (SoRA gates where used), with
/// these `[[runs]]`.
fn lora_text(out: &Path, data: &Path, init: &Path, extra: &str, runs: &str) -> String {
    format!(
        "preset = \"tabletop-smoke\"\nout_dir = {out:?}\n[data]\npath = {data:?}\n\
         [eval]\nepisodes_per_task = 0\n[model]\ninit = {init:?}\n{extra}\n{runs}"
    )
}

const LORA: &str = "lora = { rank = 4, alpha = 8.0, targets = \"all_linear\", sora = true }";

fn lora_cfg(out: &Path, runs: &str) -> ExperimentConfig {
    let (data, init) = base();
    ExperimentConfig::from_toml(&lora_text(out, data, init, LORA, runs), "test").unwrap()
}

const CO_VLA_LORA: &str = "[[runs]]\nlabel = \"co_vla_lora\"\n\
    strategy = { name = \"co_vla\", mode = \"lora\", rho = 0.01, alpha = 1.8 }\n";
const CO_VLA_SORA: &str = "[[runs]]\nlabel = \"co_vla_sora\"\n\
    strategy = { name = \"co_vla\", mode = \"sora\", rho = 0.01, alpha = 1.8, gate_lambda = 1e-4 }\n";
const FLORA: &str = "[[runs]]\nstrategy = { name = \"flora\", lora_alpha = 8.0 }\n";
const FLEXLORA: &str = "[[runs]]\nstrategy = { name = \"flexlora\", lora_alpha = 8.0 }\n";

fn run<'a>(s: &'a covla_runtime::ExperimentSummary, label: &str) -> &'a RunSummary {
    s.runs.iter().find(|r| r.label == label).unwrap()
}

fn weights(dir: &Path) -> ParamSet {
    weights_file(&dir.join("model.safetensors"))
}

fn max_abs_diff(a: &covla_params::Tensor, b: &covla_params::Tensor) -> f64 {
    a.to_f64_vec().iter().zip(b.to_f64_vec()).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max)
}

#[test]
fn adapters_start_from_the_seed_with_zero_b_and_the_roles_strategies_need() {
    let (_, init_dir) = base();
    let out = tmp("lora-init");
    let cfg = lora_cfg(&out, &format!("{CO_VLA_SORA}{FLORA}"));
    let prep = prepare(&cfg, &mut quiet()).unwrap();
    let make = |r: &RunConfig| prep.model.initial_policy(&cfg, r, Device::Cpu);
    let sora = make(&cfg.runs[0]).unwrap();
    // Another model drawn from libtorch's generator in between must not change the adapters.
    covla_policies::nn::manual_seed(12345);
    let _other = make(&cfg.runs[1]).unwrap();
    let again = make(&cfg.runs[0]).unwrap();
    let (a, b) = (sora.adapter_params().unwrap(), again.adapter_params().unwrap());
    assert!(!a.is_empty());
    assert_eq!(a, b, "the adapters' initialisation is not a function of the seed");
    let (params, server) = federated_init(&sora, &cfg.runs[0]).unwrap();
    let mut roles = std::collections::BTreeSet::new();
    for (n, t) in params.iter() {
        roles.insert(format!("{:?}", t.role()));
        let v = t.to_f64_vec();
        match t.role() {
            Role::LoraA => {
                let bound = 1.0 / (t.shape()[1] as f64).sqrt();
                assert!(v.iter().all(|x| x.abs() <= bound) && v.iter().any(|x| *x != 0.0), "{n}");
            }
            Role::LoraB => assert!(v.iter().all(|x| *x == 0.0), "{n}: B must start at zero"),
            Role::SoraGate => assert!(v.iter().all(|x| *x == 1.0), "{n}"),
            r => panic!("{n} travels with role {r:?}"),
        }
    }
    assert_eq!(roles.len(), 3, "{roles:?}");
    assert_eq!(server, params, "Co-VLA's server starts from what clients exchange");
    // Plain LoRA for the other runs of the experiment, and FLoRA's server gets the bases.
    let flora = make(&cfg.runs[1]).unwrap();
    let (fp, fs) = federated_init(&flora, &cfg.runs[1]).unwrap();
    assert!(fp.iter().all(|(_, t)| matches!(t.role(), Role::LoraA | Role::LoraB)));
    let mods = covla_fed::lora::modules(&fp).unwrap();
    assert_eq!(fs.len(), fp.len() + mods.len());
    // The base is the init folder's, bit for bit.
    let init = weights(init_dir);
    for m in &mods {
        let t = fs.get(&m.base()).unwrap();
        assert_eq!(t.role(), Role::Frozen);
        assert_eq!(t.to_f64_vec(), init.get(&m.base()).unwrap().to_f64_vec(), "{}", m.base());
    }
}

#[test]
fn lora_strategies_run_and_exchange_only_adapters() {
    let (data, _) = base();
    let out = tmp("lora-all");
    let cfg = lora_cfg(&out, &format!("{CO_VLA_LORA}{CO_VLA_SORA}{FLORA}{FLEXLORA}"));
    let s = run_experiment(&cfg, &RunOptions::default(), &mut quiet()).unwrap();
    // The same federation training the whole model.
    let full_out = tmp("lora-full");
    let mut full = ExperimentConfig::preset("tabletop-smoke").unwrap();
    full.out_dir = Some(full_out);
    full.data.path = Some(data.clone());
    full.eval.episodes_per_task = 0;
    full.runs.retain(|r| r.label() == "co_vla");
    let f = run_experiment(&full, &RunOptions::default(), &mut quiet()).unwrap();
    let full_up = f.runs[0].bytes_up as f64;
    for r in &s.runs {
        assert_eq!(r.rounds, 2, "{}", r.label);
        assert!(r.final_loss.is_finite() && r.final_loss > 0.0, "{}", r.label);
        let ratio = r.bytes_up as f64 / full_up;
        eprintln!(
            "{}: up {} down {} (full up {full_up}): {ratio:.3}",
            r.label, r.bytes_up, r.bytes_down
        );
        assert!(ratio < 0.2, "{}: uploads are {ratio:.3} of the full model's", r.label);
        assert!(r.policy_dir.join("model.safetensors").is_file());
    }
    // FLoRA broadcasts the merged dense base: more down than up; the others send adapters.
    let fl = run(&s, "flora");
    assert!(fl.bytes_down > 2 * fl.bytes_up, "{} vs {}", fl.bytes_down, fl.bytes_up);
    for l in ["co_vla_lora", "co_vla_sora", "flexlora"] {
        let r = run(&s, l);
        assert!((r.bytes_down as f64) < 0.5 * f.runs[0].bytes_down as f64, "{l}");
        assert!(out.join("runs").join(l).join("adapter").join("adapter_config.json").is_file());
    }
    // SoRA reports its kept ranks: 4 per adapted layer before pruning.
    let so = run(&s, "co_vla_sora");
    let total = so.metrics["sora_rank_total"];
    let kept = so.metrics["sora_kept_rank_total"];
    let prep = prepare(&cfg, &mut quiet()).unwrap();
    let p = prep.model.initial_policy(&cfg, &cfg.runs[1], Device::Cpu).unwrap();
    let n_mods =
        covla_fed::lora::modules(&federated_init(&p, &cfg.runs[1]).unwrap().0).unwrap().len();
    assert_eq!(total, (4 * n_mods) as f64);
    assert!(kept <= total && kept >= 0.0);
    // The parameters kept weigh each layer's ranks by its size: every rank kept is all of them.
    let params = so.metrics["sora_kept_param_fraction"];
    assert!((0.0..=1.0).contains(&params), "{params}");
    assert_eq!(params == 1.0, kept == total, "{params} with {kept} of {total} ranks");
    assert!(
        so.metrics["sora_adapter_params_total"] > so.metrics["sora_adapter_params_kept"]
            || kept == total
    );
    // The saved adapter's size is reported, as the compact adapter's for SoRA.
    for l in ["co_vla_lora", "co_vla_sora", "flexlora"] {
        let file = out.join("runs").join(l).join("adapter/adapter_model.safetensors");
        let bytes = std::fs::metadata(&file).unwrap().len() as f64;
        assert_eq!(run(&s, l).metrics["adapter_bytes"], bytes, "{l}");
    }
    // Only SoRA reports ranks.
    assert!(!run(&s, "co_vla_lora").metrics.keys().any(|k| k.starts_with("sora_")));
}

#[test]
fn co_vla_lora_keeps_the_base_and_saves_merged_policy_and_adapter() {
    let (_, init_dir) = base();
    let out = tmp("lora-merge");
    let cfg = lora_cfg(&out, CO_VLA_LORA);
    let s = run_experiment(&cfg, &RunOptions::default(), &mut quiet()).unwrap();
    let saved = weights(&s.runs[0].policy_dir);
    let init = weights(init_dir);
    // Independently: the init policy plus the saved PEFT adapter, merged by hand.
    let adapter_dir = out.join("runs/co_vla_lora/adapter");
    let cfgj: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(adapter_dir.join("adapter_config.json")).unwrap(),
    )
    .unwrap();
    let scale = cfgj["lora_alpha"].as_f64().unwrap() / cfgj["r"].as_f64().unwrap();
    assert_eq!(scale, 2.0);
    let ad = weights_file(&adapter_dir.join("adapter_model.safetensors"));
    let mut adapted = 0;
    let mut moved = 0.0f64;
    for (n, w0) in init.iter() {
        let w = saved.get(n).unwrap_or_else(|| panic!("saved policy lacks {n}"));
        let key = n.strip_suffix(".weight").unwrap_or(n);
        let a = ad.get(&format!("base_model.model.{key}.lora_A.weight"));
        let b = ad.get(&format!("base_model.model.{key}.lora_B.weight"));
        match (a, b) {
            (Some(a), Some(b)) => {
                adapted += 1;
                let (r, k) = (a.shape()[0], a.shape()[1]);
                let d = b.shape()[0];
                let (av, bv, wv, w0v) =
                    (a.to_f64_vec(), b.to_f64_vec(), w.to_f64_vec(), w0.to_f64_vec());
                for i in 0..d {
                    for j in 0..k {
                        let delta: f64 = (0..r).map(|q| bv[i * r + q] * av[q * k + j]).sum();
                        let want = w0v[i * k + j] + scale * delta;
                        assert!((wv[i * k + j] - want).abs() < 1e-5, "{n}[{i},{j}]");
                        moved = moved.max((wv[i * k + j] - w0v[i * k + j]).abs());
                    }
                }
            }
            _ => assert_eq!(max_abs_diff(w, w0), 0.0, "{n} is not adapted but changed"),
        }
    }
    assert!(adapted > 10, "{adapted} adapted layers");
    assert!(moved > 1e-6, "the merged policy equals init");
    // The clients' local state holds adapters only: the base never left init.
    let ck =
        covla_runtime::checkpoint::load(&out.join("runs/co_vla_lora/checkpoint"), "co_vla_lora", 3)
            .unwrap();
    for c in &ck.clients {
        let p = c.sets.get("params").unwrap();
        assert!(p.names().all(|n| n.contains(".lora_")), "a client holds a base weight");
    }
}

fn weights_file(path: &Path) -> ParamSet {
    covla_params::st::load(path).unwrap().0
}

#[test]
fn co_vla_lora_resumes_bit_exactly() {
    let a = tmp("lora-res-a");
    let b = tmp("lora-res-b");
    let sa =
        run_experiment(&lora_cfg(&a, CO_VLA_LORA), &RunOptions::default(), &mut quiet()).unwrap();
    let cfg_b = lora_cfg(&b, CO_VLA_LORA);
    let stop = RunOptions { stop_after_rounds: Some(1), ..RunOptions::default() };
    assert_eq!(run_experiment(&cfg_b, &stop, &mut quiet()).unwrap().runs[0].rounds, 1);
    let resume = RunOptions { resume: true, ..RunOptions::default() };
    let sb = run_experiment(&cfg_b, &resume, &mut quiet()).unwrap();
    assert_eq!(sb.runs[0].rounds, 2);
    assert_eq!(sa.runs[0].final_loss.to_bits(), sb.runs[0].final_loss.to_bits());
    for f in ["policy/model.safetensors", "adapter/adapter_model.safetensors"] {
        let read = |o: &Path| std::fs::read(o.join("runs/co_vla_lora").join(f)).unwrap();
        assert!(read(&a) == read(&b), "{f} differs after resuming");
    }
}

#[test]
fn bad_lora_setups_are_refused_with_their_reason() {
    let (data, init) = base();
    let out = tmp("lora-bad");
    let no_gates = LORA.replace("sora = true", "sora = false");
    let e = ExperimentConfig::from_toml(&lora_text(&out, data, init, &no_gates, CO_VLA_SORA), "t")
        .unwrap_err()
        .to_string();
    assert!(e.contains("lora.sora = true") && e.contains("co_vla_sora"), "{e}");
    for runs in [CO_VLA_LORA, FLORA, FLEXLORA] {
        let e = ExperimentConfig::from_toml(&lora_text(&out, data, init, "", runs), "t")
            .unwrap_err()
            .to_string();
        assert!(e.contains("[model.lora]"), "{e}");
    }
    let e = ExperimentConfig::from_toml(
        &lora_text(&out, data, init, LORA, &FLORA.replace("8.0", "16.0")),
        "t",
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("lora_alpha"), "{e}");
    // An init folder of another model config.
    let other = tmp("lora-bad-init");
    std::fs::create_dir_all(&other).unwrap();
    for f in std::fs::read_dir(init).unwrap() {
        let f = f.unwrap();
        if f.file_type().unwrap().is_dir() {
            let d = other.join(f.file_name());
            std::fs::create_dir_all(&d).unwrap();
            for g in std::fs::read_dir(f.path()).unwrap() {
                let g = g.unwrap();
                std::fs::copy(g.path(), d.join(g.file_name())).unwrap();
            }
        } else {
            std::fs::copy(f.path(), other.join(f.file_name())).unwrap();
        }
    }
    let cj = other.join("config.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cj).unwrap()).unwrap();
    // max_action_dim shapes action_in_proj and action_out_proj: the weights no longer fit.
    v["max_action_dim"] = serde_json::json!(v["max_action_dim"].as_i64().unwrap() + 1);
    std::fs::write(&cj, v.to_string()).unwrap();
    let cfg = ExperimentConfig::from_toml(&lora_text(&out, data, &other, LORA, CO_VLA_LORA), "t")
        .unwrap();
    let e = run_experiment(&cfg, &RunOptions::default(), &mut quiet()).unwrap_err().to_string();
    assert!(e.contains("model.init") && e.contains("action_"), "{e}");
    let cfg = ExperimentConfig::from_toml(
        &lora_text(&out, data, &out.join("nowhere"), LORA, CO_VLA_LORA),
        "t",
    )
    .unwrap();
    let e = run_experiment(&cfg, &RunOptions::default(), &mut quiet()).unwrap_err().to_string();
    assert!(e.contains("not a policy folder"), "{e}");
}
