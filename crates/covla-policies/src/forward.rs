//! One batch through a policy with explicit noise and time, every result by the name LeRobot's
//! golden files use (what `covla policy forward` writes).

use std::collections::BTreeMap;

use crate::nn::Tensor;
use crate::smolvla::{Batch, SmolVlaPolicy};
use crate::{PolicyError, Result};

/// Flow-matching noise of the training forward, (B, chunk, max_action_dim).
pub const NOISE_TRAIN: &str = "noise_train";
/// Flow-matching time of the training forward, (B,).
pub const TIME_TRAIN: &str = "time_train";
/// Initial x_1 of sampling, (B, chunk, max_action_dim).
pub const NOISE_SAMPLE: &str = "noise_sample";

/// Runs `inputs` (a batch with LeRobot's keys plus [`NOISE_TRAIN`], [`TIME_TRAIN`] and
/// [`NOISE_SAMPLE`]) through `policy` without gradients and returns `loss` (1,),
/// `loss_per_sample` (B,), `losses_elementwise`, `v_t_train`, `sampled_actions_padded` (the
/// config's cache setting) and `predict_action_chunk`.
pub fn forward_outputs(
    policy: &SmolVlaPolicy,
    inputs: &BTreeMap<String, Tensor>,
) -> Result<Vec<(String, Tensor)>> {
    let get = |k: &str| {
        inputs.get(k).ok_or_else(|| PolicyError::Input(format!("the inputs have no `{k}`")))
    };
    let (noise_train, time_train, noise_sample) =
        (get(NOISE_TRAIN)?, get(TIME_TRAIN)?, get(NOISE_SAMPLE)?);
    let batch: Batch = inputs
        .iter()
        .filter(|(k, _)| ![NOISE_TRAIN, TIME_TRAIN, NOISE_SAMPLE].contains(&k.as_str()))
        .map(|(k, v)| (k.clone(), v.shallow_clone()))
        .collect();
    let _g = tch::no_grad_guard();
    let r = policy.forward(&batch, Some(noise_train), Some(time_train))?;
    let sampled = policy.sample_actions(&batch, Some(noise_sample), policy.config.use_cache)?;
    let chunk = sampled.f_narrow(2, 0, policy.config.action_dim()? as i64)?;
    let outs = [
        ("loss", r.loss.f_reshape([1])?),
        ("loss_per_sample", r.per_sample),
        ("losses_elementwise", r.outputs.losses),
        ("v_t_train", r.outputs.v_t),
        ("sampled_actions_padded", sampled),
        ("predict_action_chunk", chunk),
    ];
    // Contiguous copies: safetensors stores dense row-major data only.
    outs.into_iter().map(|(n, t)| Ok((n.to_string(), t.f_contiguous()?))).collect()
}
