//! X-VLA through the same run driver as SmolVLA, on the smoke preset's shape (3 clients, 2
//! rounds of 2 steps) with the tiny X-VLA: full-model Co-VLA, FedAvg and centralized runs with
//! closed-loop evaluation and bit-exact resumption, then LoRA/SoRA fine-tuning of the trained
//! X-VLA folder (`model.init`) with Co-VLA's lora and sora modes, FLoRA and FlexLoRA.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use common::{quiet, tmp};

use covla_policies::lora::LoraModel;
use covla_policies::nn::Device;
use covla_policies::vla::{VlaPolicy, load_policy_dir};
use covla_runtime::{ExperimentConfig, RunOptions, run_experiment};

fn smoke_text(out: &Path, data: &Path, model: &str, runs: &str) -> String {
    format!(
        "preset = \"tabletop-smoke\"\nout_dir = {out:?}\n[data]\npath = {data:?}\n\
         [model]\n{model}\n{runs}"
    )
}

fn model_bytes(dir: &Path) -> Vec<u8> {
    std::fs::read(dir.join("model.safetensors")).unwrap()
}

/// The tiny X-VLA with one embodiment (domain) per client.
const FULL_MODEL: &str = "preset = \"xvla-tiny\"\nclient_domain_ids = [0, 1, 2]";

/// The full-model experiment, run once per binary; its data and centralized policy are the
/// LoRA test's start.
fn full() -> &'static (PathBuf, covla_runtime::ExperimentSummary) {
    static FULL: OnceLock<(PathBuf, covla_runtime::ExperimentSummary)> = OnceLock::new();
    FULL.get_or_init(|| {
        let data = tmp("xvla-data");
        let out = tmp("xvla-full");
        let text = smoke_text(&out, &data, FULL_MODEL, "");
        let cfg = ExperimentConfig::from_toml(&text, "test").unwrap();
        let s = run_experiment(&cfg, &RunOptions::default(), &mut quiet()).unwrap();
        (data, s)
    })
}

#[test]
fn every_full_model_run_trains_saves_and_evaluates_an_xvla() {
    let (data, s) = full();
    assert_eq!(s.runs.len(), 3);
    for r in &s.runs {
        assert_eq!(r.rounds, 2, "{}", r.label);
        assert!(r.final_loss.is_finite() && r.final_loss > 0.0, "{}", r.label);
        assert!(r.success_rate.is_some(), "{}: not evaluated closed-loop", r.label);
        let loaded = load_policy_dir(&r.policy_dir, Device::Cpu).unwrap();
        let VlaPolicy::XVla(p) = &loaded.policy else { panic!("{}: not an X-VLA", r.label) };
        assert_eq!(p.config.image_features().len(), 2);
        assert!(loaded.processors.is_some(), "{}: no processors", r.label);
        assert!(r.policy_dir.join("tokenizer/tokenizer.json").is_file());
        // The evaluation reopened from the folder gives the run's own result.
        let mut again =
            covla_policies::tabletop::load_policy_dir(&r.policy_dir, Device::Cpu).unwrap();
        let cfg = ExperimentConfig::from_toml(
            &smoke_text(&tmp("xvla-eval"), data, "preset = \"xvla-tiny\"", ""),
            "test",
        )
        .unwrap();
        let rep = covla_runtime::experiment::closed_loop(&cfg, &mut again).unwrap();
        assert_eq!(Some(rep.success_rate), r.success_rate, "{}", r.label);
    }
    // Training moved the weights away from the shared start, differently per strategy.
    let dirs: Vec<Vec<u8>> = s.runs.iter().map(|r| model_bytes(&r.policy_dir)).collect();
    assert!(dirs[0] != dirs[1] && dirs[1] != dirs[2]);
    // Each client trained its own domain's row of the per-domain action encoder (a domain
    // no batch names gets no gradient and moves only by the 1e-10 weight decay).
    let cfg =
        ExperimentConfig::from_toml(&smoke_text(&tmp("xvla-init"), data, FULL_MODEL, ""), "test")
            .unwrap();
    let prep = covla_runtime::experiment::prepare(&cfg, &mut |_| {}).unwrap();
    let init = prep.model.initial_policy(&cfg, &cfg.runs[0], Device::Cpu).unwrap();
    let row_moves = |p: &VlaPolicy| -> Vec<f64> {
        let key = "model.transformer.action_encoder.fc.weight";
        let a = init.store().to_paramset(|n, _| n == key).unwrap();
        let b = p.store().to_paramset(|n, _| n == key).unwrap();
        let (a, b) = (a.get(key).unwrap(), b.get(key).unwrap());
        let width = a.shape()[1];
        let (a, b) = (a.data().to_f64_vec(), b.data().to_f64_vec());
        (0..a.len() / width)
            .map(|r| (r * width..(r + 1) * width).map(|i| (a[i] - b[i]).abs()).fold(0.0, f64::max))
            .collect()
    };
    // FedAvg's model moves only where some client's gradient does (Co-VLA's proximal term
    // moves every row).
    let fedavg = s.runs.iter().find(|r| r.label == "fedavg").unwrap();
    let trained = load_policy_dir(&fedavg.policy_dir, Device::Cpu).unwrap().policy;
    let moves = row_moves(&trained);
    assert!(moves.iter().all(|m| *m > 1e-6), "a client's domain row did not train: {moves:?}");
}

#[test]
fn an_xvla_run_resumes_bit_exactly() {
    let (data, s) = full();
    let out = tmp("xvla-resume");
    let runs = "[eval]\nepisodes_per_task = 0\n";
    let mut cfg =
        ExperimentConfig::from_toml(&smoke_text(&out, data, FULL_MODEL, runs), "test").unwrap();
    cfg.runs.retain(|r| r.label() == "co_vla");
    let stop = RunOptions { stop_after_rounds: Some(1), ..RunOptions::default() };
    assert_eq!(run_experiment(&cfg, &stop, &mut quiet()).unwrap().runs[0].rounds, 1);
    let resume = RunOptions { resume: true, ..RunOptions::default() };
    let r = run_experiment(&cfg, &resume, &mut quiet()).unwrap();
    let want = s.runs.iter().find(|r| r.label == "co_vla").unwrap();
    assert_eq!(r.runs[0].final_loss.to_bits(), want.final_loss.to_bits());
    assert!(model_bytes(&r.runs[0].policy_dir) == model_bytes(&want.policy_dir));
}

#[test]
fn lora_and_sora_fine_tune_a_trained_xvla_folder() {
    let (data, s) = full();
    let init = &s.runs.iter().find(|r| r.label == "centralized").unwrap().policy_dir;
    let out = tmp("xvla-lora");
    let model = format!(
        "init = {init:?}\nlora = {{ rank = 4, alpha = 8.0, targets = \"all_linear\", sora = true }}"
    );
    let runs = "[eval]\nepisodes_per_task = 0\n\
        [[runs]]\nlabel = \"co_vla_lora\"\nstrategy = { name = \"co_vla\", mode = \"lora\", rho = 0.1, alpha = 1.8 }\n\
        [[runs]]\nlabel = \"co_vla_sora\"\nstrategy = { name = \"co_vla\", mode = \"sora\", rho = 0.1, alpha = 1.8, gate_lambda = 1e-2 }\n\
        [[runs]]\nstrategy = { name = \"flora\", lora_alpha = 8.0 }\n\
        [[runs]]\nstrategy = { name = \"flexlora\", lora_alpha = 8.0 }\n";
    let text = format!(
        "preset = \"tabletop-smoke\"\nout_dir = {out:?}\n[data]\npath = {data:?}\n[model]\n{model}\n{runs}"
    );
    let cfg = ExperimentConfig::from_toml(&text, "test").unwrap();
    let base = model_bytes(init);
    let r = run_experiment(&cfg, &RunOptions::default(), &mut quiet()).unwrap();
    assert_eq!(r.runs.len(), 4);
    for run in &r.runs {
        assert!(run.final_loss.is_finite(), "{}", run.label);
        // Only adapters (and soft prompts, action encoder/decoder) travel: far less than the
        // full model's upload.
        let full_up = s.runs.iter().find(|r| r.label == "co_vla").unwrap().bytes_up;
        assert!(run.bytes_up < full_up, "{}: {} >= {full_up}", run.label, run.bytes_up);
        let loaded = load_policy_dir(&run.policy_dir, Device::Cpu).unwrap();
        assert!(matches!(loaded.policy, VlaPolicy::XVla(_)), "{}", run.label);
        // The saved policy is the base with the adapters merged in: plain X-VLA keys, other
        // values.
        assert!(model_bytes(&run.policy_dir) != base, "{}: base unchanged", run.label);
        let adapter = run.policy_dir.parent().unwrap().join("adapter");
        assert_eq!(adapter.join("adapter_config.json").is_file(), run.label != "flora");
    }
    let sora = r.runs.iter().find(|r| r.label == "co_vla_sora").unwrap();
    assert!(sora.metrics.contains_key("sora_kept_fraction"), "{:?}", sora.metrics);
    // Base + PEFT adapter is the trained model: the adapter carries the trained soft prompts
    // and action heads as modules_to_save besides the LoRA factors.
    for label in ["co_vla_lora", "co_vla_sora"] {
        let run = r.runs.iter().find(|r| r.label == label).unwrap();
        let mut rebuilt = covla_policies::xvla::XVlaPolicy::load(init, Device::Cpu).unwrap();
        rebuilt.load_peft_adapter(&run.policy_dir.parent().unwrap().join("adapter")).unwrap();
        rebuilt.merge_lora().unwrap();
        let want = covla_policies::xvla::XVlaPolicy::load(&run.policy_dir, Device::Cpu).unwrap();
        let (a, b) = (rebuilt.state_dict().unwrap(), want.state_dict().unwrap());
        for (name, t) in b.iter() {
            let got = a.get(name).unwrap_or_else(|| panic!("{label}: no `{name}`"));
            let d = got
                .data()
                .to_f64_vec()
                .iter()
                .zip(t.data().to_f64_vec())
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f64::max);
            assert!(d <= 1e-5, "{label}: `{name}` differs by {d}");
        }
    }
}
