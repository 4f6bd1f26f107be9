//! The LocalTrainer implementation: exchanged tensors, loading, the proximal term, loss scale.
#![allow(clippy::unwrap_used)] // helpers outside #[test] fns unwrap too

mod common;

use common::*;
use covla_fed::{LocalJob, LocalTrainer, Prox};
use covla_policies::train::{InMemoryBatches, SmolVlaTrainer, TrainSettings};

fn trainer() -> SmolVlaTrainer<InMemoryBatches> {
    let p = policy();
    let inp = read("inputs.safetensors");
    let mut settings = TrainSettings::smolvla(&p.config, 100);
    settings.schedule = None;
    settings.adamw.lr = 1e-3;
    SmolVlaTrainer::new(p, InMemoryBatches::new(vec![batch(&inp)], 2), settings)
}

#[test]
fn exchanged_params_are_the_trainable_checkpoint_tensors() {
    let t = trainer();
    let x = t.params().unwrap();
    assert_eq!(x.len(), 47);
    assert_eq!(x.numel(), 191_562);
    assert!(
        x.names().all(|n| n.starts_with("model.vlm_with_expert.lm_expert.") || !n.contains("vlm"))
    );
    assert_eq!(t.num_samples(), 2);
}

#[test]
fn proximal_term_pulls_towards_the_centre() {
    let mut free = trainer();
    let x0 = free.params().unwrap();
    nn_seed(7);
    let r = free.train(&LocalJob { steps: 3, loss_scale: 1.0, prox: None }).unwrap();
    assert!(r.mean_loss.is_finite() && r.mean_loss > 0.0);
    let d_free = free.params().unwrap().distance(&x0).unwrap();
    assert!(d_free > 0.0);

    let mut held = trainer();
    nn_seed(7);
    held.train(&LocalJob { steps: 3, loss_scale: 1.0, prox: Some(Prox { rho: 1e4, center: &x0 }) })
        .unwrap();
    let d_held = held.params().unwrap().distance(&x0).unwrap();
    // AdamW normalises step sizes, so the proximal pull shows as a smaller, not a zero, move.
    assert!(d_held < d_free, "prox {d_held} vs free {d_free}");

    // load() puts the exchanged tensors back exactly.
    held.load(&x0).unwrap();
    assert_eq!(held.params().unwrap().distance(&x0).unwrap(), 0.0);
    held.reset_optimizer();
}

fn nn_seed(s: u64) {
    covla_policies::nn::manual_seed(s);
}
