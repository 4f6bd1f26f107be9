//! Open-loop evaluation (the form of the paper's real-world table): for every frame of the
//! held-out episodes, the policy predicts a chunk from the recorded observation; the error is
//! the mean absolute difference to the recorded actions over every predicted chunk step that
//! exists in the episode (`action_is_pad` false) and every real action dimension, in
//! unnormalised units. Noise is seeded per frame, so a number is reproducible.

use std::path::{Path, PathBuf};

use covla_data::sampler::{SamplerConfig, build_batch};
use covla_policies::nn::{Device, Kind, Tensor};
use covla_policies::smolvla::policy::{ACTION, ACTION_IS_PAD, OBS_TOKEN_MASK, OBS_TOKENS};
use covla_policies::train::batch_from_host;
use covla_policies::vla::load_policy_dir;
use serde::Serialize;

use crate::data::ClientData;
use crate::{Result, RuntimeError};

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct OpenLoopConfig {
    /// Policy folder.
    pub policy: PathBuf,
    /// Datasets (each reported separately).
    pub data: Vec<PathBuf>,
    /// Held-out fraction and seed of the split (the experiment's, so these are the episodes
    /// training never saw).
    pub heldout_fraction: f64,
    /// See `heldout_fraction`.
    pub seed: u64,
    /// Evaluate every `stride`-th frame.
    pub stride: usize,
    /// Frames per forward pass.
    pub batch_size: usize,
    /// Device.
    pub device: Device,
}

/// One dataset's result.
#[derive(Debug, Clone, Serialize)]
pub struct OpenLoopResult {
    /// Dataset folder.
    pub dataset: PathBuf,
    /// Held-out episodes used.
    pub episodes: Vec<usize>,
    /// Frames evaluated.
    pub frames: usize,
    /// Mean absolute action error (unnormalised).
    pub mae: f64,
    /// Mean absolute error per action dimension.
    pub mae_per_dim: Vec<f64>,
}

/// Runs the evaluation on every dataset.
pub fn evaluate(cfg: &OpenLoopConfig) -> Result<Vec<OpenLoopResult>> {
    let parts = load_policy_dir(&cfg.policy, cfg.device)?;
    let policy = parts.policy;
    let procs = parts.processors.ok_or_else(|| {
        RuntimeError::Config(format!(
            "{}: no saved processors, so actions cannot be unnormalised",
            cfg.policy.display()
        ))
    })?;
    let action_dim = policy.action_dim()?;
    let mut out = Vec::new();
    for ds_path in &cfg.data {
        let data = ClientData::open(
            ds_path,
            policy.chunk_size().max(0) as usize,
            cfg.heldout_fraction,
            cfg.seed,
            None,
        )?;
        let mut episodes: Vec<usize> =
            data.clients.iter().flat_map(|c| c.heldout.iter().copied()).collect();
        episodes.sort_unstable();
        if episodes.is_empty() {
            return Err(RuntimeError::Config(format!(
                "{}: no held-out episodes (held-out fraction {})",
                ds_path.display(),
                cfg.heldout_fraction
            )));
        }
        let frames: Vec<usize> =
            covla_data::sampler::frames_of_episodes(&data.datasets[0], &episodes)?
                .into_iter()
                .step_by(cfg.stride.max(1))
                .collect();
        let sc = SamplerConfig { shuffle: false, num_workers: 0, ..SamplerConfig::default() };
        let (mut sum, mut count) = (vec![0.0f64; action_dim], 0.0f64);
        let mut n_frames = 0;
        for chunk in frames.chunks(cfg.batch_size.max(1)) {
            let host = build_batch(&data.datasets[0], chunk, &sc)?;
            let mut batch = batch_from_host(&host, cfg.device)?;
            let gt = batch.remove(ACTION).ok_or_else(|| {
                RuntimeError::Config(format!("{}: no `action`", ds_path.display()))
            })?;
            let pad = batch.remove(ACTION_IS_PAD);
            let tasks: Vec<&str> = host.tasks.iter().map(String::as_str).collect();
            let (ids, mask) = parts.tokenizer.tokenize(&tasks)?;
            batch.insert(OBS_TOKENS.into(), ids.f_to_device(cfg.device.tch())?);
            batch.insert(OBS_TOKEN_MASK.into(), mask.f_to_device(cfg.device.tch())?);
            procs.normalizer.normalize(&mut batch)?;
            parts.steps.apply(&mut batch)?;
            let shape = policy.noise_shape(chunk.len() as i64);
            let per = shape[1] * shape[2];
            let mut noise = Vec::with_capacity(chunk.len() * per as usize);
            for &f in chunk {
                let mut rng = covla_tabletop::rng::SplitMix64::new(
                    covla_tabletop::rng::derive_seed(cfg.seed, &[3, f as u64]),
                );
                noise.extend((0..per).map(|_| rng.normal()));
            }
            let noise =
                Tensor::f_from_slice(&noise)?.f_reshape(shape)?.f_to_device(cfg.device.tch())?;
            let pred = policy.predict_action_chunk(&batch, Some(&noise))?;
            let pred = procs.unnormalizer.unnormalize_action(&pred)?;
            let steps = gt.size()[1].min(pred.size()[1]);
            let pred = pred.f_narrow(1, 0, steps)?.f_narrow(2, 0, action_dim as i64)?;
            let gt = gt.f_narrow(1, 0, steps)?.f_to_kind(Kind::Float)?;
            let err = pred.f_sub(&gt)?.f_abs()?.f_to_kind(Kind::Double)?;
            let valid = match &pad {
                Some(p) => p.f_narrow(1, 0, steps)?.f_logical_not()?.f_to_kind(Kind::Double)?,
                None => err.f_select(2, 0)?.f_ones_like()?,
            };
            let per_dim = err
                .f_mul(&valid.f_unsqueeze(-1)?)?
                .f_sum_dim_intlist([0i64, 1].as_slice(), false, Kind::Double)?
                .f_to_device(tch::Device::Cpu)?;
            let per_dim: Vec<f64> = Vec::<f64>::try_from(per_dim)?;
            for (s, v) in sum.iter_mut().zip(per_dim) {
                *s += v;
            }
            count += valid.f_sum(Kind::Double)?.f_double_value(&[])?;
            n_frames += chunk.len();
        }
        let mae_per_dim: Vec<f64> = sum.iter().map(|s| s / count.max(1.0)).collect();
        let mae = mae_per_dim.iter().sum::<f64>() / mae_per_dim.len().max(1) as f64;
        out.push(OpenLoopResult {
            dataset: ds_path.clone(),
            episodes,
            frames: n_frames,
            mae,
            mae_per_dim,
        });
    }
    Ok(out)
}

/// Relative error in percent against a reference run's results (matched by dataset).
pub fn relative_percent(
    results: &[OpenLoopResult],
    reference: &[OpenLoopResult],
) -> Vec<Option<f64>> {
    results
        .iter()
        .map(|r| {
            reference
                .iter()
                .find(|x| x.dataset == r.dataset)
                .filter(|x| x.mae > 0.0)
                .map(|x| 100.0 * r.mae / x.mae)
        })
        .collect()
}

/// Whether `p` looks like a policy folder.
pub fn is_policy_dir(p: &Path) -> bool {
    p.join("config.json").is_file() && p.join("model.safetensors").is_file()
}
