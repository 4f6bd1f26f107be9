//! Federated fine-tuning from a pretrained SmolVLA folder of the published smolvla_base
//! architecture (every width, one layer per tower, random weights) on a real LeRobot v3.0
//! dataset with AV1 video: features mapped through a rename map, a missing camera as an empty
//! camera, only the trainable expert travelling, the frozen VLM untouched, and the saved folder
//! in LeRobot's format.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use covla_policies::smolvla::presets::{PresetFeatures, smolvla_base};
use covla_runtime::{ExperimentConfig, RunOptions, run_experiment};

fn tmp(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn dataset() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../covla-data/tests/data/lerobot_v30_video")
}

/// The random-weight folder (written once per test binary).
fn base() -> &'static (PathBuf, (usize, usize)) {
    static BASE: OnceLock<(PathBuf, (usize, usize))> = OnceLock::new();
    BASE.get_or_init(|| {
        let dir = tmp("pretrained-base");
        let (c, v) = smolvla_base(&PresetFeatures::smolvla_base(), Some(1)).unwrap();
        let counts = covla_policies::pretrained::init_random_folder(&dir, c, v, 5).unwrap();
        (dir, counts)
    })
}

fn experiment(out: &Path, init: &Path, runs: &str) -> ExperimentConfig {
    let text = format!(
        "name = \"pretrained\"\nout_dir = {out:?}\n\
         [data]\nsource = \"lerobot\"\npath = {:?}\nheldout_fraction = 0.0\nloader_workers = 0\n\
         [model]\ninit = {init:?}\n\
         rename_map = {{ \"observation.images.front\" = \"observation.images.camera1\", \
         \"observation.images.wrist\" = \"observation.images.camera2\" }}\n\
         [train]\nbatch_size = 2\nwarmup_steps = 1\n[federation]\nrounds = 1\nlocal_steps = 2\n\
         [eval]\nepisodes_per_task = 0\nrandom_baseline = false\n\
         [runtime]\ndevices = [\"cpu\"]\nthreads = 2\n{runs}",
        dataset()
    );
    ExperimentConfig::from_toml(&text, "test").unwrap()
}

fn weights(dir: &Path) -> covla_params::ParamSet {
    covla_params::st::load(&dir.join("model.safetensors")).unwrap().0
}

#[test]
fn co_vla_fine_tunes_a_full_width_smolvla_base_folder_on_a_lerobot_dataset() {
    let (init, (total, trainable)) = base();
    let out = tmp("pretrained-covla");
    let cfg = experiment(&out, init, "[[runs]]\nstrategy = { name = \"co_vla\", rho = 0.1 }\n");
    let s = run_experiment(&cfg, &RunOptions::default(), &mut |_| {}).unwrap();
    let r = &s.runs[0];
    assert!(r.final_loss.is_finite() && r.final_loss > 0.0, "{}", r.final_loss);
    // Two clients (one per task); only the expert and the projections travel, in f32.
    let payload = 2 * 4 * *trainable as u64;
    assert!(
        r.bytes_up >= payload && r.bytes_up < payload + payload / 50,
        "{} vs {payload}",
        r.bytes_up
    );
    assert!(*trainable < total / 5, "{trainable} of {total} train");

    // The saved folder: LeRobot's format, the dataset's features under the policy's keys.
    let cfg_json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(r.policy_dir.join("config.json")).unwrap())
            .unwrap();
    assert_eq!(cfg_json["type"], "smolvla");
    let feats = &cfg_json["input_features"];
    assert_eq!(feats["observation.images.camera1"]["shape"], serde_json::json!([3, 48, 64]));
    assert_eq!(feats["observation.images.camera2"]["shape"], serde_json::json!([3, 32, 32]));
    assert_eq!(feats["observation.state"]["shape"], serde_json::json!([6]));
    assert_eq!(cfg_json["output_features"]["action"]["shape"], serde_json::json!([5]));
    // camera3 is not in the dataset: it stays, as an empty camera.
    assert_eq!(cfg_json["empty_cameras"], 1);
    let pre: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(r.policy_dir.join("policy_preprocessor.json")).unwrap(),
    )
    .unwrap();
    let tok_step = pre["steps"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["registry_name"] == "tokenizer_processor")
        .unwrap();
    let tok_name = tok_step["config"]["tokenizer_name"].as_str().unwrap();
    assert!(Path::new(tok_name).is_absolute(), "{tok_name}");
    assert!(Path::new(tok_name).join("tokenizer.json").is_file());
    // Normaliser stats under the policy's keys.
    let norm = pre["steps"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["registry_name"] == "normalizer_processor")
        .unwrap();
    let stats =
        covla_params::st::load(&r.policy_dir.join(norm["state_file"].as_str().unwrap())).unwrap().0;
    assert!(stats.get("observation.state.mean").is_some() && stats.get("action.std").is_some());

    // The frozen VLM is the init's bit for bit; the expert moved.
    let (a, b) = (weights(init), weights(&r.policy_dir));
    let mut moved = 0;
    for (n, t) in a.iter() {
        let u = b.get(n).unwrap_or_else(|| panic!("{n} missing from the saved policy"));
        if n.contains(".vlm.") {
            assert_eq!(t, u, "frozen {n} changed");
        } else if t != u {
            moved += 1;
        }
    }
    assert!(moved > 10, "only {moved} expert tensors moved");

    // The folder opens in covla again with no extra files or flags.
    let p =
        covla_policies::pretrained::load_policy_dir(&r.policy_dir, covla_policies::nn::Device::Cpu)
            .unwrap();
    assert_eq!(p.policy.config.empty_cameras, 1);
    assert!(p.processors.is_some());
}

#[test]
fn unmappable_features_and_misfit_checkpoints_are_refused_by_name() {
    let (init, _) = base();
    let out = tmp("pretrained-refused");
    let runs = "[[runs]]\nstrategy = { name = \"fedavg\" }\n";
    let mut cfg = experiment(&out, init, runs);
    cfg.model.rename_map.remove("observation.images.wrist");
    let e = run_experiment(&cfg, &RunOptions::default(), &mut |_| {}).unwrap_err().to_string();
    assert!(e.contains("observation.images.wrist") && e.contains("rename"), "{e}");

    // A folder whose config does not fit its weights: max_state_dim shapes state_proj.
    let bad = tmp("pretrained-misfit");
    std::fs::create_dir_all(&bad).unwrap();
    for f in ["model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"] {
        std::fs::copy(init.join(f), bad.join(f)).unwrap();
    }
    for f in std::fs::read_dir(init).unwrap() {
        let f = f.unwrap();
        let name = f.file_name().to_string_lossy().to_string();
        if name.ends_with("processor.safetensors") {
            std::fs::copy(f.path(), bad.join(&name)).unwrap();
        }
    }
    let vlm = bad.join("vlm");
    std::fs::create_dir_all(&vlm).unwrap();
    for f in ["config.json", "tokenizer.json", "tokenizer_config.json"] {
        std::fs::copy(init.join("vlm").join(f), vlm.join(f)).unwrap();
    }
    let mut c: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(init.join("config.json")).unwrap()).unwrap();
    c["max_state_dim"] = serde_json::json!(16);
    std::fs::write(bad.join("config.json"), c.to_string()).unwrap();
    let cfg = experiment(&out, &bad, runs);
    let e = run_experiment(&cfg, &RunOptions::default(), &mut |_| {}).unwrap_err().to_string();
    assert!(e.contains("model.init") && e.contains("state_proj"), "{e}");

    let cfg = experiment(&out, &out.join("nowhere"), runs);
    let e = run_experiment(&cfg, &RunOptions::default(), &mut |_| {}).unwrap_err().to_string();
    assert!(e.contains("not a policy folder"), "{e}");
}

#[test]
fn lerobot_training_modes_decide_what_trains_and_travels() {
    let (init, (_, expert_only)) = base();
    let out = tmp("pretrained-modes");
    let runs = "[[runs]]\nstrategy = { name = \"fedavg\" }\n";
    let exchanged = |expert: Option<bool>, vision: Option<bool>| {
        let mut cfg = experiment(&out, init, runs);
        cfg.model.train_expert_only = expert;
        cfg.model.freeze_vision_encoder = vision;
        let prep = covla_runtime::experiment::prepare(&cfg, &mut |_| {}).unwrap();
        let p =
            prep.model.initial_policy(&cfg, &cfg.runs[0], covla_policies::nn::Device::Cpu).unwrap();
        let (params, _) = covla_runtime::experiment::federated_init(&p, &cfg.runs[0]).unwrap();
        params.iter().map(|(n, _)| n.to_owned()).collect::<Vec<String>>()
    };
    let count = |names: &[String], part: &str| names.iter().filter(|n| n.contains(part)).count();
    // LeRobot's default: the expert and the projections only.
    let default = exchanged(None, None);
    assert_eq!(count(&default, ".vlm."), 0);
    assert!(count(&default, "lm_expert") > 0);
    let numel: usize = {
        let mut cfg = experiment(&out, init, runs);
        cfg.model.train_expert_only = None;
        let prep = covla_runtime::experiment::prepare(&cfg, &mut |_| {}).unwrap();
        let p =
            prep.model.initial_policy(&cfg, &cfg.runs[0], covla_policies::nn::Device::Cpu).unwrap();
        covla_runtime::experiment::federated_init(&p, &cfg.runs[0])
            .unwrap()
            .0
            .iter()
            .map(|(_, t)| t.numel())
            .sum()
    };
    assert_eq!(numel, *expert_only);
    // The VLM trains too, its vision tower frozen (LeRobot's freeze_vision_encoder default);
    // lm_head, the text norm and the last text layer stay frozen as in LeRobot.
    let full = exchanged(Some(false), None);
    assert!(count(&full, "connector") > 0 && count(&full, "embed_tokens") > 0);
    assert_eq!(count(&full, "vision_model"), 0);
    assert_eq!(count(&full, "lm_head") + count(&full, "text_model.norm"), 0);
    assert_eq!(count(&full, "text_model.layers.0."), 0);
    let with_vision = exchanged(Some(false), Some(false));
    assert!(count(&with_vision, "vision_model") > 0);
}
