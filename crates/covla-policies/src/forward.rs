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

/// X-VLA's explicit time (B,) in the golden inputs.
pub const XVLA_T_TRAIN: &str = "t_train";
/// X-VLA's explicit training noise (B, chunk, dim_action).
pub const XVLA_NOISE_TRAIN: &str = "noise_train";
/// X-VLA's explicit sampling start x1 (B, chunk, dim_action).
pub const XVLA_X1: &str = "x1_generate";

/// Runs one X-VLA batch (LeRobot's keys, images already ImageNet-normalised, plus
/// [`XVLA_T_TRAIN`], [`XVLA_NOISE_TRAIN`], [`XVLA_X1`]) in eval mode without gradients and
/// returns the golden fixture's names: `loss` (1,), `loss_<term>` (1,) per term,
/// `pred_action`, `generated_actions`, `vlm_features`, `aux_visual_inputs`, `image_features`.
pub fn xvla_forward_outputs(
    policy: &crate::xvla::XVlaPolicy,
    inputs: &BTreeMap<String, Tensor>,
) -> Result<Vec<(String, Tensor)>> {
    let get = |k: &str| {
        inputs.get(k).ok_or_else(|| PolicyError::Input(format!("the inputs have no `{k}`")))
    };
    let (t, noise, x1) = (get(XVLA_T_TRAIN)?, get(XVLA_NOISE_TRAIN)?, get(XVLA_X1)?);
    let batch: Batch = inputs
        .iter()
        .filter(|(k, _)| ![XVLA_T_TRAIN, XVLA_NOISE_TRAIN, XVLA_X1].contains(&k.as_str()))
        .map(|(k, v)| (k.clone(), v.shallow_clone()))
        .collect();
    let _g = tch::no_grad_guard();
    let r = policy.forward(&batch, Some(t), Some(noise), false)?;
    let generated = policy.predict_action_chunk(&batch, Some(x1))?;
    let mut outs = vec![("loss".to_string(), r.loss.f_reshape([1])?)];
    for (name, v) in r.terms {
        outs.push((format!("loss_{name}"), v.f_reshape([1])?));
    }
    outs.push(("pred_action".into(), r.pred_action));
    outs.push(("generated_actions".into(), generated));
    outs.push(("vlm_features".into(), r.vlm.vlm_features));
    outs.push(("aux_visual_inputs".into(), r.vlm.aux_visual_inputs));
    outs.push(("image_features".into(), r.vlm.image_features));
    outs.into_iter().map(|(n, t)| Ok((n, t.f_contiguous()?))).collect()
}
