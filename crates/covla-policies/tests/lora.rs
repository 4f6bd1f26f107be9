//! The fixture's PEFT adapter (LeRobot's default targets, r = 4, alpha 8, nonzero B): loss,
//! gradients, AdamW step and sampled actions against LeRobot; merge/unmerge; SoRA export.
#![allow(clippy::unwrap_used)] // helpers outside #[test] fns unwrap too

mod common;

use common::*;
use covla_policies::lora::{LoraConfig, LoraModel, LoraTargets};
use covla_policies::train::{AdamW, AdamWConfig, clip_grad_norm};

const TOL: f64 = 1e-6;

fn lora_policy() -> covla_policies::smolvla::SmolVlaPolicy {
    let mut p = policy();
    let modules = p.load_peft_adapter(&fixture().join("lora")).unwrap();
    assert_eq!(modules.len(), 4 * 2 + 5);
    p
}

#[test]
fn peft_adapter_matches_lerobot() {
    let p = lora_policy();
    let inp = read("inputs.safetensors");
    let want = read("lora_outputs.safetensors");
    let batch = batch(&inp);
    let r = p.forward(&batch, Some(&inp["noise_train"]), Some(&inp["time_train"])).unwrap();
    assert_close("lora.suffix_out", &r.outputs.suffix_out, &want["lora.suffix_out"], TOL);
    assert_close("lora.v_t_train", &r.outputs.v_t, &want["lora.v_t_train"], TOL);
    assert_close(
        "lora.losses_elementwise",
        &r.outputs.losses,
        &want["lora.losses_elementwise"],
        TOL,
    );
    assert_close("lora.loss", &r.loss.reshape([1]), &want["lora.loss"], TOL);
    assert_close("lora.loss_per_sample", &r.per_sample, &want["lora.loss_per_sample"], TOL);
    r.loss.backward();
    let params = p.store.trainable();
    assert_eq!(params.len(), 26, "only the LoRA factors train");
    for (name, t) in &params {
        let key = format!(
            "lora.grad.{}",
            name.replace(".lora_A.", ".lora_A.default.").replace(".lora_B.", ".lora_B.default.")
        );
        assert_close(&key, &t.grad(), &want[&key], 1e-5);
    }
    let norm = clip_grad_norm(&params, 10.0).unwrap();
    let wn = want["lora.grad_total_norm_before_clip"].double_value(&[0]);
    assert!((norm - wn).abs() / wn < 1e-6);
    AdamW::new(AdamWConfig::from_smolvla(&p.config)).step(&params, 1e-4).unwrap();
    for (name, t) in &params {
        let key = format!(
            "lora.after_step.{}",
            name.replace(".lora_A.", ".lora_A.default.").replace(".lora_B.", ".lora_B.default.")
        );
        assert_close(&key, t, &want[&key], 1e-5);
    }
}

#[test]
fn peft_adapter_sampling_matches_lerobot_and_merge_is_equivalent() {
    let mut p = lora_policy();
    let inp = read("inputs.safetensors");
    let want = read("lora_outputs.safetensors");
    let batch = batch(&inp);
    let noise = &inp["noise_sample"];
    let nocache = p.sample_actions(&batch, Some(noise), false).unwrap();
    assert_close(
        "lora.sampled_actions_padded_nocache",
        &nocache,
        &want["lora.sampled_actions_padded_nocache"],
        TOL,
    );
    let cached = p.sample_actions(&batch, Some(noise), true).unwrap();
    assert_close("lora.sampled_actions_padded", &cached, &want["lora.sampled_actions_padded"], TOL);
    let chunk = p.predict_action_chunk(&batch, Some(noise)).unwrap();
    assert_close("lora.predict_action_chunk", &chunk, &want["lora.predict_action_chunk"], TOL);
    let w0 = p.store.get("model.action_in_proj.weight").unwrap().tensor.copy();
    p.merge_lora().unwrap();
    let merged = p.sample_actions(&batch, Some(noise), true).unwrap();
    assert_close("merged vs low-rank", &merged, &cached, 1e-5);
    assert!(!p.store.get("model.action_in_proj.weight").unwrap().tensor.equal(&w0));
    p.unmerge_lora().unwrap();
    let w1 = &p.store.get("model.action_in_proj.weight").unwrap().tensor;
    assert_close("unmerged weight", w1, &w0, 1e-6);
}

#[test]
fn adapter_load_reports_missing_keys() {
    let tmp = std::env::temp_dir().join(format!("covla-lora-missing-{}", std::process::id()));
    std::fs::create_dir_all(&tmp).unwrap();
    std::fs::copy(fixture().join("lora/adapter_config.json"), tmp.join("adapter_config.json"))
        .unwrap();
    let all = read("lora/adapter_model.safetensors");
    let kept: Vec<(String, tch::Tensor)> =
        all.into_iter().filter(|(k, _)| !k.contains("action_out_proj.lora_B")).collect();
    tch::Tensor::write_safetensors(&kept, tmp.join("adapter_model.safetensors")).unwrap();
    let err = policy().load_peft_adapter(&tmp).unwrap_err().to_string();
    assert!(
        err.contains("missing key `base_model.model.model.action_out_proj.lora_B.weight`"),
        "{err}"
    );
    std::fs::remove_dir_all(&tmp).unwrap();
}

#[test]
fn targets_match_lerobot_counts() {
    let mut p = policy();
    assert_eq!(p.add_lora(&LoraConfig::new(2, LoraTargets::LeRobotDefault)).unwrap().len(), 13);
    let mut p = policy();
    let n = p.add_lora(&LoraConfig::new(2, LoraTargets::ExpertAndProjections)).unwrap().len();
    assert_eq!(n, 4 * 7 + 5);
    let mut p = policy();
    let n = p.add_lora(&LoraConfig::new(2, LoraTargets::AllLinear)).unwrap();
    // vision 2 layers × 6, connector 1, text 4 × 7, expert 4 × 7, 5 projections; no lm_head.
    assert_eq!(n.len(), 12 + 1 + 28 + 28 + 5);
    assert!(!n.iter().any(|m| m.contains("lm_head")));
}

#[test]
fn sora_pruned_export_keeps_outputs() {
    let mut p = policy();
    let mut cfg = LoraConfig::new(4, LoraTargets::LeRobotDefault);
    cfg.sora = true;
    cfg.lora_alpha = 8.0;
    p.add_lora(&cfg).unwrap();
    let inp = read("inputs.safetensors");
    let batch = batch(&inp);
    // Random B and gates with some exact zeros, as a SoRA server leaves them.
    tch::no_grad(|| {
        for (n, param) in p.store.iter() {
            let mut t = param.tensor.shallow_clone();
            if n.ends_with("lora_B.weight") {
                t.copy_(&(tch::Tensor::randn(t.size(), (t.kind(), t.device())) * 0.1));
            }
            if n.ends_with("lora_gate") {
                assert_eq!(t.kind(), tch::Kind::Float);
                let g = tch::Tensor::from_slice(&[0.5f32, 0.0, 1.5, 0.0]);
                t.copy_(&g);
            }
        }
    });
    let before = p.sample_actions(&batch, Some(&inp["noise_sample"]), true).unwrap();
    let dir = std::env::temp_dir().join(format!("covla-sora-{}", std::process::id()));
    p.save_peft_adapter(&dir, "policy").unwrap();
    let cfg_text = std::fs::read_to_string(dir.join("adapter_config.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&cfg_text).unwrap();
    assert_eq!(v["r"], 2);
    let mut q = policy();
    q.load_peft_adapter(&dir).unwrap();
    assert_eq!(q.store.get("model.action_in_proj.lora_A.weight").unwrap().tensor.size(), [2, 10]);
    let after = q.sample_actions(&batch, Some(&inp["noise_sample"]), true).unwrap();
    assert_close("pruned export", &after, &before, 1e-5);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn peft_adapter_weights_round_trip_bit_identical() {
    let mut p = lora_policy();
    let dir = std::env::temp_dir().join(format!("covla-lora-rt-{}", std::process::id()));
    p.save_peft_adapter(&dir, "policy").unwrap();
    let a = std::fs::read(fixture().join("lora/adapter_model.safetensors")).unwrap();
    let b = std::fs::read(dir.join("adapter_model.safetensors")).unwrap();
    assert!(a == b, "adapter_model.safetensors differs after a round trip");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("adapter_config.json")).unwrap())
            .unwrap();
    assert_eq!(v["r"], 4);
    assert_eq!(v["lora_alpha"], 8.0);
    std::fs::remove_dir_all(&dir).unwrap();
}
