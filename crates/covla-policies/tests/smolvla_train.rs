//! Gradients and one AdamW step against LeRobot 0.6.1 (train_step.safetensors).
#![allow(clippy::unwrap_used)] // helpers outside #[test] fns unwrap too

mod common;

use common::*;
use covla_policies::train::{AdamW, AdamWConfig, clip_grad_norm};

#[test]
fn gradients_and_adamw_step_match_lerobot() {
    let p = policy();
    let inp = read("inputs.safetensors");
    let want = read("train_step.safetensors");
    let batch = batch(&inp);
    let names = p.store.trainable_names();
    let n_ref = want.keys().filter(|k| k.starts_with("grad.")).count();
    assert_eq!(names.len(), n_ref, "trainable tensor count");
    assert_eq!(p.store.trainable().iter().map(|(_, t)| t.numel()).sum::<usize>(), 191_562);
    let out = p.forward(&batch, Some(&inp["noise_train"]), Some(&inp["time_train"])).unwrap();
    out.loss.backward();
    let mut worst = 0.0f64;
    for (name, t) in p.store.trainable() {
        let g = t.grad();
        assert!(g.defined(), "{name} got no gradient");
        assert!(g.abs().sum(tch::Kind::Double).double_value(&[]) > 0.0, "{name}: zero gradient");
        worst = worst.max(assert_close(
            &format!("grad.{name}"),
            &g,
            &want[&format!("grad.{name}")],
            1e-5,
        ));
    }
    println!("worst gradient rel L2 {worst:.3e}");
    let params = p.store.trainable();
    let norm = clip_grad_norm(&params, 10.0).unwrap();
    let want_norm = want["grad_total_norm_before_clip"].double_value(&[0]);
    assert!((norm - want_norm).abs() / want_norm < 1e-6, "grad norm {norm} vs {want_norm}");
    let mut opt = AdamW::new(AdamWConfig::from_smolvla(&p.config));
    opt.step(&params, 1e-4).unwrap();
    for (name, t) in &params {
        assert_close(&format!("after_step.{name}"), t, &want[&format!("after_step.{name}")], 1e-5);
    }
}

/// The optimiser alone: fed LeRobot's own gradients, clipping + AdamW must reproduce its
/// update (after − before) almost exactly, the first-step update being ≈ lr·sign(g).
#[test]
fn adamw_on_reference_gradients_reproduces_the_update() {
    let p = policy();
    let inp = read("inputs.safetensors");
    let want = read("train_step.safetensors");
    let out = p.forward(&batch(&inp), Some(&inp["noise_train"]), Some(&inp["time_train"])).unwrap();
    out.loss.backward();
    let params = p.store.trainable();
    let before: Vec<_> = params.iter().map(|(_, t)| t.detach().copy()).collect();
    tch::no_grad(|| {
        for (name, t) in &params {
            t.grad().copy_(&want[&format!("grad.{name}")]);
        }
    });
    let norm = clip_grad_norm(&params, 10.0).unwrap();
    let want_norm = want["grad_total_norm_before_clip"].double_value(&[0]);
    assert!((norm - want_norm).abs() / want_norm < 1e-7, "grad norm {norm} vs {want_norm}");
    AdamW::new(AdamWConfig::from_smolvla(&p.config)).step(&params, 1e-4).unwrap();
    let mut worst = 0.0f64;
    for ((name, t), b) in params.iter().zip(&before) {
        let w = &want[&format!("after_step.{name}")];
        worst = worst.max(assert_close(&format!("delta.{name}"), &(*t - b), &(w - b), 1e-6));
    }
    println!("worst update rel L2 {worst:.3e}");
}

/// Training runs images and language as a prefill (outside autograd when the VLM is frozen):
/// its velocity and every gradient equal those of the joint pass, with the VLM frozen
/// (LeRobot's default) and trained (full model, where the prefill must keep its graph).
#[test]
fn prefill_split_training_pass_matches_the_joint_pass() {
    use covla_policies::smolvla::TrainMode;
    for mode in [TrainMode::Config, TrainMode::FullModel] {
        let mut p = policy();
        p.set_train_mode(mode);
        let frozen_vlm = mode == TrainMode::Config;
        let inp = read("inputs.safetensors");
        let batch = batch(&inp);
        let (noise, time) = (&inp["noise_train"], &inp["time_train"]);
        let obs = p.observation(&batch).unwrap();
        let actions = p.prepare_action(&batch).unwrap();

        let split = p.model.forward_train(&obs, &actions, noise, time, frozen_vlm).unwrap().v_t;
        split.square().mean(tch::Kind::Float).backward();
        let split_grads: Vec<(String, tch::Tensor)> =
            p.store.trainable().iter().map(|(n, t)| (n.to_string(), t.grad().copy())).collect();
        p.store.zero_grad();

        let prefix = p.model.embed_prefix(&obs).unwrap();
        let te = time.unsqueeze(1).unsqueeze(2);
        let x_t = &te * noise + (1.0 - &te) * &actions;
        let joint = p.model.velocity_nocache(&prefix, &x_t, time).unwrap();
        assert_close(&format!("{mode:?} v_t"), &split, &joint, 1e-6);
        joint.square().mean(tch::Kind::Float).backward();
        let mut vlm_grads = 0;
        for (name, g) in &split_grads {
            let want = p.store.get(name).unwrap().tensor.grad();
            assert!(
                g.abs().sum(tch::Kind::Double).double_value(&[]) > 0.0,
                "{name}: zero gradient"
            );
            assert_close(&format!("{mode:?} grad.{name}"), g, &want, 1e-5);
            vlm_grads += usize::from(name.contains(".text_model.layers."));
        }
        assert_eq!(vlm_grads > 0, !frozen_vlm, "{mode:?}: VLM layers trained");
    }
}
