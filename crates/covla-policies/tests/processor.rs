//! The saved normaliser/unnormaliser of the fixture's processor pipeline against LeRobot 0.6.1
//! (`tests/data/processor/gen_golden.py` wrote the expected tensors with LeRobot's steps).
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeMap;

use common::*;
use covla_policies::processor::{NormMode, Normalizer, PolicyProcessors, Stats};
use covla_policies::smolvla::Batch;
use tch::Tensor;

fn golden() -> BTreeMap<String, Tensor> {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/processor/golden.safetensors");
    Tensor::read_safetensors(p).unwrap().into_iter().collect()
}

fn exact(name: &str, got: &Tensor, want: &Tensor) {
    assert_eq!(got.size(), want.size(), "{name}: shape");
    assert!(got.equal(want), "{name}: max |diff| {}", (got - want).abs().max().double_value(&[]));
}

#[test]
fn fixture_pipeline_normalises_and_unnormalises_like_lerobot() {
    let g = golden();
    let p = PolicyProcessors::load(&fixture().join("processor")).unwrap();
    assert_eq!(p.normalizer.mode("STATE"), NormMode::MeanStd);
    assert_eq!(p.normalizer.mode("VISUAL"), NormMode::Identity);
    assert_eq!(p.normalizer.stats("observation.images.top").unwrap()["mean"].size(), [3, 1, 1]);
    let image = Tensor::rand([2, 3, 4, 4], (tch::Kind::Float, tch::Device::Cpu));
    let mut batch = Batch::new();
    batch.insert("observation.state".into(), g["in.state"].shallow_clone());
    batch.insert("action".into(), g["in.action"].shallow_clone());
    batch.insert("observation.images.top".into(), image.shallow_clone());
    p.normalizer.normalize(&mut batch).unwrap();
    exact("pre.state", &batch["observation.state"], &g["pre.state"]);
    exact("pre.action", &batch["action"], &g["pre.action"]);
    exact("pre.image (IDENTITY)", &batch["observation.images.top"], &image);
    exact(
        "post.action",
        &p.unnormalizer.unnormalize_action(&g["in.action"]).unwrap(),
        &g["post.action"],
    );
    // The two directions invert each other (up to rounding).
    let back = p.unnormalizer.unnormalize_action(&g["pre.action"]).unwrap();
    assert_close("round trip", &back, &g["in.action"], 1e-6);
}

#[test]
fn min_max_and_quantile_modes_match_lerobot() {
    let g = golden();
    let mut n = Normalizer::from_pipeline(
        &fixture().join("processor/policy_preprocessor.json"),
        "normalizer_processor",
    )
    .unwrap();
    n.norm_map = vec![("STATE".into(), NormMode::MinMax)];
    let s = &g["in.state"];
    exact(
        "minmax.state",
        &n.transform(s, "observation.state", "STATE", false).unwrap(),
        &g["minmax.state"],
    );
    exact(
        "minmax.state_inv",
        &n.transform(s, "observation.state", "STATE", true).unwrap(),
        &g["minmax.state_inv"],
    );

    let mut stats = Stats::new();
    for stat in ["min", "max", "q01", "q99", "q10", "q90"] {
        stats
            .entry("action".into())
            .or_default()
            .insert(stat.into(), g[&format!("stats.action.{stat}")].shallow_clone());
    }
    let features = n.features.clone();
    let mut u = Normalizer::new(features, vec![], 1e-8, stats).unwrap();
    for (mode, name) in [
        (NormMode::MinMax, "MIN_MAX"),
        (NormMode::Quantiles, "QUANTILES"),
        (NormMode::Quantile10, "QUANTILE10"),
    ] {
        u.norm_map = vec![("ACTION".into(), mode)];
        let a = &g["in.action"];
        exact(
            &format!("{name} inverse"),
            &u.unnormalize_action(a).unwrap(),
            &g[&format!("{name}.action_inv")],
        );
        exact(
            &format!("{name} forward"),
            &u.transform(a, "action", "ACTION", false).unwrap(),
            &g[&format!("{name}.action_fwd")],
        );
    }
    // A mode whose stats are absent is an error naming them; unmapped types stay unchanged.
    u.norm_map = vec![("ACTION".into(), NormMode::MeanStd)];
    let err = u.unnormalize_action(&g["in.action"]).unwrap_err();
    assert!(err.to_string().contains("`mean`"), "{err}");
    u.norm_map.clear();
    exact("identity", &u.unnormalize_action(&g["in.action"]).unwrap(), &g["in.action"]);
}

#[test]
fn missing_step_or_file_is_an_error() {
    let err = Normalizer::from_pipeline(
        &fixture().join("processor/policy_postprocessor.json"),
        "normalizer_processor",
    )
    .unwrap_err();
    assert!(err.to_string().contains("no `normalizer_processor` step"), "{err}");
    assert!(PolicyProcessors::load(&fixture().join("policy")).is_err());
}

#[test]
fn full_pipeline_tokenizer_step_is_read() {
    use covla_policies::processor::TokenizerStep;
    use covla_policies::tokenizer::PadTo;
    let dir =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/processor/full_pipeline");
    let step =
        TokenizerStep::from_pipeline(&dir.join("policy_preprocessor.json")).unwrap().unwrap();
    assert_eq!(
        step,
        TokenizerStep {
            tokenizer_name: Some("org/tiny-vlm".into()),
            max_length: 11,
            padding: PadTo::Longest
        }
    );
    // The normaliser is step 5 here; its file name comes from `state_file`.
    let n =
        Normalizer::from_pipeline(&dir.join("policy_preprocessor.json"), "normalizer_processor")
            .unwrap();
    assert_eq!(n.stats("observation.state").unwrap()["std"].size(), [4]);
    // The fixture's pipeline has no tokenizer step.
    assert_eq!(
        TokenizerStep::from_pipeline(&fixture().join("processor/policy_preprocessor.json"))
            .unwrap(),
        None
    );
}
