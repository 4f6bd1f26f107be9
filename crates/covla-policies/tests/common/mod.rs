//! Shared helpers: the tiny SmolVLA fixture (copied from LeRobot 0.6.1's generator output).
#![allow(dead_code, clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::path::PathBuf;

use covla_policies::nn::Device;
use covla_policies::smolvla::{Batch, SmolVlaPolicy, VlmConfig};
use tch::{Kind, Tensor};

pub fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/smolvla_tiny")
}

pub fn read(name: &str) -> BTreeMap<String, Tensor> {
    Tensor::read_safetensors(fixture().join(name)).unwrap().into_iter().collect()
}

pub fn vlm_config() -> VlmConfig {
    VlmConfig::from_file(&fixture().join("vlm_config.json")).unwrap()
}

pub fn policy() -> SmolVlaPolicy {
    SmolVlaPolicy::load(&fixture().join("policy"), vlm_config(), Device::Cpu).unwrap()
}

/// The batch LeRobot's forward saw (without the explicit noise/time tensors).
pub fn batch(inputs: &BTreeMap<String, Tensor>) -> Batch {
    inputs
        .iter()
        .filter(|(k, _)| !["noise_train", "time_train", "noise_sample"].contains(&k.as_str()))
        .map(|(k, v)| (k.clone(), v.shallow_clone()))
        .collect()
}

/// ‖a − b‖ / ‖b‖ in f64 (0 when both are zero).
pub fn rel_l2(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size(), "shapes differ");
    let a = a.to_kind(Kind::Double);
    let b = b.to_kind(Kind::Double);
    let num = (&a - &b).norm().double_value(&[]);
    let den = b.norm().double_value(&[]);
    if den == 0.0 { num } else { num / den }
}

pub fn assert_close(name: &str, got: &Tensor, want: &Tensor, tol: f64) -> f64 {
    let e = rel_l2(got, want);
    println!("{name}: rel L2 {e:.3e}");
    assert!(e <= tol, "{name}: relative L2 error {e:.3e} > {tol:.0e}");
    e
}
