//! X-VLA parity with LeRobot 0.6.1 on every golden case under `tests/data/xvla/`
//! (scripts/goldens/regenerate.py xvla): prepared inputs, VLM features, the transformer's
//! prediction, every loss term, the generated chunk step by step, and the gradient of every
//! trainable tensor. Then a trained covla X-VLA folder through the runner, against LeRobot's
//! own saved processors on the same raw observation (tests/data/xvla_pipeline, made by
//! `regenerate.py xvla-pipeline`): the tokenizer step (no newline rule, padded to 64), image
//! to float, ImageNet normalisation, domain id, the state normaliser, then sampling from the
//! given x1 and the action unnormaliser.
#![allow(clippy::unwrap_used)]

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use common::assert_close;
use covla_policies::nn::Device;
use covla_policies::runner::{PolicyRunner, RawImage, RawQuery};
use covla_policies::smolvla::Batch;
use covla_policies::vla::{VlaPolicy, load_policy_dir};
use covla_policies::xvla::XVlaPolicy;
use tch::{Kind, Tensor};

const TOL: f64 = 1e-5;

fn cases() -> Vec<PathBuf> {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/xvla");
    let mut v: Vec<PathBuf> = std::fs::read_dir(&root)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.join("outputs.safetensors").exists())
        .collect();
    v.sort();
    assert!(v.len() >= 6, "expected the golden cases under {}", root.display());
    v
}

fn read(p: &Path) -> BTreeMap<String, Tensor> {
    Tensor::read_safetensors(p).unwrap().into_iter().collect()
}

const EXPLICIT: [&str; 3] = ["t_train", "noise_train", "x1_generate"];

fn batch(inputs: &BTreeMap<String, Tensor>) -> Batch {
    inputs
        .iter()
        .filter(|(k, _)| !EXPLICIT.contains(&k.as_str()) && k.as_str() != "t_rand_train")
        .map(|(k, v)| (k.clone(), v.shallow_clone()))
        .collect()
}

fn check_case(dir: &Path) {
    let name = dir.file_name().unwrap().to_string_lossy().to_string();
    println!("== {name}");
    let p = XVlaPolicy::load(&dir.join("policy"), Device::Cpu).unwrap();
    let inp = read(&dir.join("inputs.safetensors"));
    let out = read(&dir.join("outputs.safetensors"));
    let b = batch(&inp);
    let c = |what: &str, got: &Tensor| {
        if let Some(want) = out.get(what) {
            assert_close(&format!("{name}/{what}"), got, want, TOL);
        }
    };

    let (images, mask) = p.prepare_images(&b).unwrap();
    c("prep_image_input", &images);
    assert!(mask.to_kind(Kind::Uint8).equal(&out["prep_image_mask"]), "{name}: image mask");
    let inputs = p.model_inputs(&b).unwrap();
    if out.contains_key("prep_domain_id") {
        assert!(inputs.domain_id.equal(&out["prep_domain_id"]), "{name}: domain ids");
    }
    c("prep_proprio", &inputs.proprio);
    c("prep_action_targets", &p.prepare_action_targets(&b).unwrap());

    // Loss and gradients, in eval mode (dropout off) as the goldens were made.
    let r = p.forward(&b, Some(&inp["t_train"]), Some(&inp["noise_train"]), false).unwrap();
    c("image_features", &r.vlm.image_features);
    c("vlm_features", &r.vlm.vlm_features);
    c("aux_visual_inputs", &r.vlm.aux_visual_inputs);
    c("proprio_m", &r.proprio_m);
    c("action_noisy_m", &r.action_noisy_m);
    c("pred_action", &r.pred_action);
    for (term, v) in &r.terms {
        let key = format!("loss_{term}");
        assert!(out.contains_key(&key), "{name}: covla has a loss term `{term}` LeRobot lacks");
        c(&key, &v.reshape([1]));
    }
    let n_terms = out.keys().filter(|k| k.starts_with("loss_")).count();
    assert_eq!(n_terms, r.terms.len(), "{name}: number of loss terms");
    c("loss", &r.loss.reshape([1]));
    r.loss.backward();
    let mut n_grads = 0;
    for (k, want) in &out {
        let Some(param) = k.strip_prefix("grad.") else { continue };
        // The tied token table is one parameter under either name.
        let param = if param == "model.vlm.language_model.shared.weight" {
            "model.vlm.language_model.encoder.embed_tokens.weight"
        } else {
            param
        };
        let var = p.store.get(param).unwrap_or_else(|| panic!("{name}: no variable `{param}`"));
        assert!(var.trainable, "{name}: `{param}` has a LeRobot gradient but is frozen here");
        let g = var.tensor.grad();
        assert!(g.defined(), "{name}: `{param}` got no gradient");
        if param.ends_with(".self_attn.k_proj.bias") {
            // Softmax ignores a shift shared by every key, so this gradient is zero but for
            // rounding on both sides: compare its size with the key weight's gradient.
            let w = p.store.get(&param.replace(".bias", ".weight")).unwrap().tensor.grad();
            let scale = w.norm().double_value(&[]);
            for (side, v) in [("covla", &g), ("LeRobot", want)] {
                let n = v.norm().double_value(&[]);
                assert!(
                    n <= 1e-5 * scale,
                    "{name}: {side} {param} gradient {n:.3e} vs {scale:.3e}"
                );
            }
        } else {
            assert_close(&format!("{name}/grad {param}"), &g, want, TOL);
        }
        n_grads += 1;
    }
    if n_grads > 0 {
        let trainable = p.store.iter().filter(|(_, v)| v.trainable).count();
        assert_eq!(n_grads, trainable, "{name}: every trainable tensor has a golden gradient");
    }

    // Generation step by step with LeRobot's x1.
    let mut steps = Vec::new();
    let generated = p
        .generate_actions_with(&b, Some(&inp["x1_generate"]), |i, t, x_t, pred| {
            steps.push((i, t.shallow_clone(), x_t.shallow_clone(), pred.shallow_clone()))
        })
        .unwrap();
    for (i, t, x_t, pred) in &steps {
        c(&format!("gen_t_step{i}"), t);
        c(&format!("gen_x_t_step{i}"), x_t);
        c(&format!("gen_pred_step{i}"), pred);
    }
    c("generated_actions", &generated);
}

#[test]
fn every_golden_case_matches_lerobot() {
    for dir in cases() {
        check_case(&dir);
    }
}

#[test]
fn parameter_count_matches_lerobot() {
    for dir in cases() {
        let meta: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).unwrap()).unwrap();
        let p = XVlaPolicy::load(&dir.join("policy"), Device::Cpu).unwrap();
        let trainable: usize = p.store.trainable().iter().map(|(_, t)| t.numel()).sum();
        assert_eq!(p.num_parameters() as u64, meta["n_params"].as_u64().unwrap(), "{dir:?}");
        assert_eq!(trainable as u64, meta["n_trainable"].as_u64().unwrap(), "{dir:?}");
    }
}

/// The vendored (Microsoft remote-code) Florence-2 layout loads to the same weights and outputs.
#[test]
fn vendored_florence_checkpoint_is_remapped() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/xvla");
    let cfg = std::fs::read_to_string(root.join("vendored/policy/config.json")).unwrap();
    assert!(cfg.contains("dim_embed") && cfg.contains("florence2_language"));
    let keys: Vec<String> =
        Tensor::read_safetensors(root.join("vendored/policy/model.safetensors"))
            .unwrap()
            .into_iter()
            .map(|(k, _)| k)
            .collect();
    assert!(keys.iter().any(|k| k == "model.vlm.image_projection"));
    assert!(keys.iter().any(|k| k.starts_with("model.vlm.language_model.model.")));
    let old = XVlaPolicy::load(&root.join("vendored/policy"), Device::Cpu).unwrap();
    let new = XVlaPolicy::load(&root.join("ee6d/policy"), Device::Cpu).unwrap();
    let (a, b) = (old.state_dict().unwrap(), new.state_dict().unwrap());
    assert_eq!(a.len(), b.len());
    assert_eq!(a.distance(&b).unwrap(), 0.0);
    let inp = read(&root.join("ee6d/inputs.safetensors"));
    let out = read(&root.join("ee6d/outputs.safetensors"));
    let r = tch::no_grad(|| {
        old.forward(&batch(&inp), Some(&inp["t_train"]), Some(&inp["noise_train"]), false).unwrap()
    });
    assert_close("vendored/loss", &r.loss.reshape([1]), &out["loss"], TOL);
    assert_close("vendored/pred_action", &r.pred_action, &out["pred_action"], TOL);
}

/// Saving writes what LeRobot's `save_pretrained` writes: the same keys (the tied embedding
/// once) and bytes, and a config that loads back to the same policy.
#[test]
fn save_round_trips_lerobot_files() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/xvla");
    for case in ["ee6d", "joint_hetero", "auto_noproprio"] {
        let p = XVlaPolicy::load(&root.join(case).join("policy"), Device::Cpu).unwrap();
        let dir =
            std::env::temp_dir().join(format!("covla-xvla-save-{case}-{}", std::process::id()));
        p.save(&dir).unwrap();
        let orig = std::fs::read(root.join(case).join("policy/model.safetensors")).unwrap();
        let ours = std::fs::read(dir.join("model.safetensors")).unwrap();
        let keys = |b: &[u8]| -> Vec<String> {
            let n = u64::from_le_bytes(b[..8].try_into().unwrap()) as usize;
            let h: serde_json::Value = serde_json::from_slice(&b[8..8 + n]).unwrap();
            let mut k: Vec<String> =
                h.as_object().unwrap().keys().filter(|k| *k != "__metadata__").cloned().collect();
            k.sort();
            k
        };
        assert_eq!(keys(&ours), keys(&orig), "{case}: keys");
        let q = XVlaPolicy::load(&dir, Device::Cpu).unwrap();
        assert_eq!(q.config, p.config, "{case}: config round trip");
        assert_eq!(q.state_dict().unwrap().distance(&p.state_dict().unwrap()).unwrap(), 0.0);
        let _ = std::fs::remove_dir_all(&dir);
    }
}

/// The task the golden was made with (`xvla-pipeline --task`).
const TASK: &str = "put the red block in the bowl";

fn pipeline_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/xvla_pipeline")
}

fn pipeline_golden() -> BTreeMap<String, Tensor> {
    Tensor::read_safetensors(pipeline_dir().join("pipeline.safetensors"))
        .unwrap()
        .into_iter()
        .collect()
}

fn pipeline_runner() -> PolicyRunner {
    let loaded = load_policy_dir(&pipeline_dir().join("policy"), Device::Cpu).unwrap();
    assert!(matches!(loaded.policy, VlaPolicy::XVla(_)));
    PolicyRunner::new(loaded.policy, loaded.tokenizer)
        .unwrap()
        .with_processors(loaded.processors.unwrap())
        .with_steps(loaded.steps)
}

/// One camera image of one observation: key, height, width, HWC bytes.
type Camera = (String, i64, i64, Vec<u8>);

#[test]
fn raw_observations_are_processed_and_acted_on_as_lerobot_does() {
    let g = pipeline_golden();
    let runner = pipeline_runner();
    let cams = runner.policy.image_features();
    let b = g["raw.observation.state"].size()[0] as usize;
    let mut images: Vec<Vec<Camera>> = vec![Vec::new(); b];
    for key in &cams {
        let t = &g[&format!("raw.{key}")];
        let [_, h, w, _] = t.size()[..] else { panic!("{key}: not BHWC") };
        for (i, per) in images.iter_mut().enumerate() {
            let bytes = Vec::<u8>::try_from(t.get(i as i64).flatten(0, -1)).unwrap();
            per.push((key.clone(), h, w, bytes));
        }
    }
    let raw: Vec<Vec<RawImage<'_>>> = images
        .iter()
        .map(|per| {
            per.iter()
                .map(|(k, h, w, d)| RawImage {
                    key: k,
                    height: *h as usize,
                    width: *w as usize,
                    data: d,
                })
                .collect()
        })
        .collect();
    let states: Vec<Vec<f32>> = (0..b)
        .map(|i| Vec::<f32>::try_from(g["raw.observation.state"].get(i as i64)).unwrap())
        .collect();
    let queries: Vec<RawQuery<'_>> = (0..b)
        .map(|i| RawQuery { slot: i, images: &raw[i], state: &states[i], instruction: TASK })
        .collect();
    let batch = runner.batch_raw(&queries).unwrap();
    let mut compared = 0;
    for (key, want) in &g {
        let Some(name) = key.strip_prefix("pre.") else { continue };
        let got = batch.get(name).unwrap_or_else(|| panic!("covla's batch lacks `{name}`"));
        if want.kind() == Kind::Float {
            assert_close(name, got, want, 1e-6);
        } else {
            let got = got.to_kind(Kind::Int64);
            assert_eq!(got, want.to_kind(Kind::Int64), "`{name}` differs");
        }
        compared += 1;
    }
    assert_eq!(compared, cams.len() + 4, "tokens, mask, state, domain id and every camera");
    let chunk = runner.policy.predict_action_chunk(&batch, Some(&g["x1"])).unwrap();
    let actions = runner.unnormalizer.as_ref().unwrap().unnormalize_action(&chunk).unwrap();
    assert_close("actions", &actions, &g["actions"], 1e-5);
}

#[test]
fn the_folder_names_its_own_tokenizer_and_xvla_steps() {
    let r = pipeline_runner();
    assert_eq!(r.steps, covla_policies::processor::ModelSteps::XVla { domain_id: 0 });
    assert_eq!(r.tokenizer.max_length(), 64);
    // X-VLA has no newline step: the same task tokenises to the same ids with or without it
    // only if the rule is off ("\n" is a word of the tabletop vocabulary).
    let (a, _) = r.tokenizer.tokenize(&[TASK]).unwrap();
    let (b, _) = r.tokenizer.tokenize(&[&format!("{TASK}\n")]).unwrap();
    assert_ne!(a, b);
}
