//! LeRobot policy folders in and out: bit-identical round trip, bf16, clear errors.
#![allow(clippy::unwrap_used)] // helpers outside #[test] fns unwrap too

mod common;

use common::*;
use covla_policies::nn::Device;
use covla_policies::smolvla::SmolVlaPolicy;

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("covla-ckpt-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn save_round_trip_is_bit_identical() {
    let p = policy();
    let dir = tmp("rt");
    p.save(&dir).unwrap();
    for f in ["config.json", "model.safetensors"] {
        let a = std::fs::read(fixture().join("policy").join(f)).unwrap();
        let b = std::fs::read(dir.join(f)).unwrap();
        assert!(a == b, "{f} differs after a round trip");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bf16_checkpoint_loads_keeps_dtype_and_round_trips() {
    let mut p = policy();
    p.cast_weights(covla_params::DType::BF16).unwrap();
    let dir = tmp("bf16");
    p.save(&dir).unwrap();
    let q = SmolVlaPolicy::load(&dir, vlm_config(), Device::Cpu).unwrap();
    let w = &q.store.get("model.action_in_proj.weight").unwrap().tensor;
    assert_eq!(w.kind(), tch::Kind::BFloat16);
    let dir2 = tmp("bf16b");
    q.save(&dir2).unwrap();
    assert!(
        std::fs::read(dir.join("model.safetensors")).unwrap()
            == std::fs::read(dir2.join("model.safetensors")).unwrap()
    );
    // bf16 forward runs and stays near the f32 loss.
    let inp = read("inputs.safetensors");
    let l = tch::no_grad(|| {
        q.forward(&batch(&inp), Some(&inp["noise_train"]), Some(&inp["time_train"])).unwrap()
    });
    let loss = l.loss.double_value(&[]);
    assert!((loss - 2.0883257389068604).abs() < 0.1, "bf16 loss {loss}");
    std::fs::remove_dir_all(&dir).unwrap();
    std::fs::remove_dir_all(&dir2).unwrap();
}

#[test]
fn wrong_checkpoint_lists_every_problem() {
    let dir = tmp("bad");
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(fixture().join("policy/config.json"), dir.join("config.json")).unwrap();
    let mut t: Vec<(String, tch::Tensor)> = read("policy/model.safetensors").into_iter().collect();
    t.retain(|(k, _)| k != "model.state_proj.bias");
    for (k, v) in t.iter_mut() {
        if k == "model.action_in_proj.weight" {
            *v = tch::Tensor::zeros([3, 3], (tch::Kind::Float, tch::Device::Cpu));
        }
    }
    t.push((
        "model.bogus.weight".into(),
        tch::Tensor::zeros([1], (tch::Kind::Float, tch::Device::Cpu)),
    ));
    tch::Tensor::write_safetensors(&t, dir.join("model.safetensors")).unwrap();
    let err = SmolVlaPolicy::load(&dir, vlm_config(), Device::Cpu).unwrap_err().to_string();
    assert!(err.contains("missing key `model.state_proj.bias`"), "{err}");
    assert!(err.contains("unknown key `model.bogus.weight`"), "{err}");
    assert!(err.contains("`model.action_in_proj.weight` has shape [3, 3]"), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
