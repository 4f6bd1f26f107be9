//! Local training: AdamW as PyTorch's single-tensor implementation computes it, gradient-norm
//! clipping as `clip_grad_norm_`, LeRobot's cosine schedule with warmup, and the
//! [`covla_fed::LocalTrainer`] that federated strategies drive.

use std::collections::HashMap;

use covla_fed::{LocalJob, LocalReport, LocalTrainer, TrainError};
use covla_params::ParamSet;

use covla_params::Role;

use crate::nn::{Kind, Tensor, paramset_tensor, tensor_from_param};
use crate::smolvla::{Batch, SmolVlaConfig, SmolVlaPolicy};
use crate::{PolicyError, Result};

/// AdamW hyper-parameters (LeRobot's `AdamWConfig`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamWConfig {
    /// Peak learning rate.
    pub lr: f64,
    /// (beta1, beta2).
    pub betas: (f64, f64),
    /// Denominator epsilon.
    pub eps: f64,
    /// Decoupled weight decay.
    pub weight_decay: f64,
    /// Max total gradient norm (≤ 0: no clipping).
    pub grad_clip_norm: f64,
}

impl AdamWConfig {
    /// SmolVLA's preset from its config (lr 1e-4, betas 0.9/0.95, eps 1e-8, wd 1e-10, clip 10).
    pub fn from_smolvla(c: &SmolVlaConfig) -> Self {
        Self {
            lr: c.optimizer_lr,
            betas: c.optimizer_betas,
            eps: c.optimizer_eps,
            weight_decay: c.optimizer_weight_decay,
            grad_clip_norm: c.optimizer_grad_clip_norm,
        }
    }
}

struct Moments {
    exp_avg: Tensor,
    exp_avg_sq: Tensor,
    step: u64,
}

/// AdamW's state on the host: first and second moments (named as the variables) and the
/// per-variable step counts.
#[derive(Debug, Clone)]
pub struct ExportedMoments {
    /// First moments.
    pub exp_avg: ParamSet,
    /// Second moments.
    pub exp_avg_sq: ParamSet,
    /// Steps taken per variable.
    pub steps: Vec<(String, u64)>,
}

/// AdamW with per-variable state keyed by name (so state survives re-loading values).
pub struct AdamW {
    /// Hyper-parameters.
    pub config: AdamWConfig,
    state: HashMap<String, Moments>,
}

impl std::fmt::Debug for AdamW {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AdamW")
            .field("config", &self.config)
            .field("tensors", &self.state.len())
            .finish()
    }
}

impl AdamW {
    /// Fresh optimiser.
    pub fn new(config: AdamWConfig) -> Self {
        Self { config, state: HashMap::new() }
    }

    /// Forgets the moments and step counts.
    pub fn reset(&mut self) {
        self.state.clear();
    }

    /// The moments as host parameter sets (first and second, same names as the variables)
    /// and the per-variable step counts.
    pub fn export(&self) -> Result<ExportedMoments> {
        let mut names: Vec<&String> = self.state.keys().collect();
        names.sort();
        let (mut avg, mut sq, mut steps) = (ParamSet::new(), ParamSet::new(), Vec::new());
        for n in names {
            let m = &self.state[n];
            avg.push(n.clone(), paramset_tensor(n, &m.exp_avg, Role::Frozen)?)?;
            sq.push(n.clone(), paramset_tensor(n, &m.exp_avg_sq, Role::Frozen)?)?;
            steps.push((n.clone(), m.step));
        }
        Ok(ExportedMoments { exp_avg: avg, exp_avg_sq: sq, steps })
    }

    /// Replaces the state with [`AdamW::export`] output, tensors moved to `device`.
    pub fn import(
        &mut self,
        avg: &ParamSet,
        sq: &ParamSet,
        steps: &[(String, u64)],
        device: crate::nn::Device,
    ) -> Result<()> {
        self.state.clear();
        for (n, step) in steps {
            let (a, s) = match (avg.get(n), sq.get(n)) {
                (Some(a), Some(s)) => (a, s),
                _ => {
                    return Err(PolicyError::Input(format!(
                        "optimiser state for `{n}` lacks its moments"
                    )));
                }
            };
            self.state.insert(
                n.clone(),
                Moments {
                    exp_avg: tensor_from_param(a, device)?,
                    exp_avg_sq: tensor_from_param(s, device)?,
                    step: *step,
                },
            );
        }
        Ok(())
    }

    /// One update of every variable that has a gradient, at learning rate `lr`. The op
    /// sequence is `torch.optim.adamw`'s single-tensor path, so results agree bit for bit.
    pub fn step(&mut self, params: &[(&str, &Tensor)], lr: f64) -> Result<()> {
        self.step_grouped(params, lr, |_| (1.0, 1.0))
    }

    /// [`AdamW::step`] with parameter groups: `group(name)` gives the (learning-rate, weight-
    /// decay) factors of a variable's group, as a `torch.optim.AdamW` built from groups whose
    /// learning rates one scheduler scales alike.
    pub fn step_grouped(
        &mut self,
        params: &[(&str, &Tensor)],
        base_lr: f64,
        group: impl Fn(&str) -> (f64, f64),
    ) -> Result<()> {
        let (b1, b2) = self.config.betas;
        let eps = self.config.eps;
        let _g = tch::no_grad_guard();
        for (name, p) in params {
            let (lr_f, wd_f) = group(name);
            let (lr, wd) = (base_lr * lr_f, self.config.weight_decay * wd_f);
            let grad = p.grad();
            if !grad.defined() {
                continue;
            }
            if !self.state.contains_key(*name) {
                let fresh =
                    Moments { exp_avg: p.f_zeros_like()?, exp_avg_sq: p.f_zeros_like()?, step: 0 };
                self.state.insert(name.to_string(), fresh);
            }
            let Some(m) = self.state.get_mut(*name) else { continue };
            m.step += 1;
            let mut p = p.shallow_clone();
            if wd != 0.0 {
                let _ = p.f_mul_scalar_(1.0 - lr * wd)?;
            }
            let _ = m.exp_avg.f_lerp_(&grad, 1.0 - b1)?;
            let _ = m.exp_avg_sq.f_mul_scalar_(b2)?;
            // addcmul_(g, g, value=v) computes self + (v·g)·g: pre-scaling one factor keeps it exact.
            let _ = m.exp_avg_sq.f_addcmul_(&grad.f_mul_scalar(1.0 - b2)?, &grad)?;
            let step = m.step as f64;
            let bc1 = 1.0 - b1.powf(step);
            let bc2 = 1.0 - b2.powf(step);
            let step_size = lr / bc1;
            // One temporary, divided and shifted in place (PyTorch's op order).
            let mut denom = m.exp_avg_sq.f_sqrt()?;
            let _ = denom.f_div_scalar_(bc2.sqrt())?;
            let _ = denom.f_add_scalar_(eps)?;
            let _ = p.f_addcdiv_(&m.exp_avg.f_mul_scalar(-step_size)?, &denom)?;
        }
        Ok(())
    }
}

/// `clip_grad_norm_`: scales every gradient by min(1, max_norm / (‖g‖ + 1e-6)); returns ‖g‖.
pub fn clip_grad_norm(params: &[(&str, &Tensor)], max_norm: f64) -> Result<f64> {
    let _g = tch::no_grad_guard();
    let grads: Vec<Tensor> = params.iter().map(|(_, p)| p.grad()).filter(|g| g.defined()).collect();
    if grads.is_empty() {
        return Ok(0.0);
    }
    let norms = grads.iter().map(|g| g.f_norm()).collect::<std::result::Result<Vec<_>, _>>()?;
    let total = Tensor::f_stack(&norms, 0)?.f_norm()?;
    if max_norm > 0.0 {
        let coef =
            total.f_add_scalar(1e-6)?.f_reciprocal()?.f_mul_scalar(max_norm)?.f_clamp_max(1.0)?;
        for mut g in grads {
            let _ = g.f_mul_(&coef.f_to_kind(g.kind())?)?;
        }
    }
    Ok(total.f_double_value(&[])?)
}

/// LeRobot's `CosineDecayWithWarmupSchedulerConfig`, as a factor-free learning rate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CosineWarmup {
    /// Peak learning rate.
    pub peak_lr: f64,
    /// Final learning rate.
    pub decay_lr: f64,
    /// Warmup steps (after auto-scaling).
    pub warmup_steps: usize,
    /// Decay steps (after auto-scaling).
    pub decay_steps: usize,
}

impl CosineWarmup {
    /// SmolVLA's preset, auto-scaled as LeRobot does when training is shorter than the decay.
    pub fn from_smolvla(c: &SmolVlaConfig, num_training_steps: usize) -> Self {
        Self::auto_scaled(
            c.optimizer_lr,
            c.scheduler_decay_lr,
            c.scheduler_warmup_steps,
            c.scheduler_decay_steps,
            num_training_steps,
        )
    }

    /// LeRobot's `CosineDecayWithWarmupSchedulerConfig.build`: when training is shorter than
    /// the decay, warmup and decay shrink by the same factor.
    pub fn auto_scaled(
        peak_lr: f64,
        decay_lr: f64,
        warmup_steps: usize,
        decay_steps: usize,
        num_training_steps: usize,
    ) -> Self {
        let (mut w, mut d) = (warmup_steps, decay_steps);
        if num_training_steps < d {
            let scale = num_training_steps as f64 / d as f64;
            w = (w as f64 * scale) as usize;
            d = num_training_steps;
        }
        Self { peak_lr, decay_lr, warmup_steps: w, decay_steps: d }
    }

    /// Learning rate at optimiser step `step` (0-based).
    pub fn lr(&self, step: usize) -> f64 {
        let factor = if step < self.warmup_steps {
            let w = self.warmup_steps as f64;
            if step == 0 {
                1.0 / (w + 1.0)
            } else {
                let frac = 1.0 - step as f64 / w;
                (1.0 / (w + 1.0) - 1.0) * frac + 1.0
            }
        } else {
            let d = self.decay_steps.max(1) as f64;
            let s = step.min(self.decay_steps) as f64;
            let cosine = 0.5 * (1.0 + (std::f64::consts::PI * s / d).cos());
            let alpha = self.decay_lr / self.peak_lr;
            (1.0 - alpha) * cosine + alpha
        };
        self.peak_lr * factor
    }
}

/// Where a trainer gets its batches (already on the policy's device or on the host).
pub trait BatchSource {
    /// The next training batch.
    fn next_batch(&mut self) -> Result<Batch>;
    /// Training samples behind this source.
    fn num_samples(&self) -> u64;
}

/// Settings of local training beyond the optimiser.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrainSettings {
    /// Optimiser.
    pub adamw: AdamWConfig,
    /// Learning-rate schedule (None: constant `adamw.lr`).
    pub schedule: Option<CosineWarmup>,
    /// Micro-batches per optimiser step.
    pub grad_accumulation: usize,
    /// Draw each step's flow-matching noise and time on the host from this seed and the step
    /// number (so training is reproducible across processes, resumptions and devices);
    /// `None` draws them from libtorch's global generator, as LeRobot does.
    pub noise_seed: Option<u64>,
}

impl TrainSettings {
    /// LeRobot's SmolVLA preset with the cosine schedule for `total_steps` steps.
    pub fn smolvla(c: &SmolVlaConfig, total_steps: usize) -> Self {
        Self {
            adamw: AdamWConfig::from_smolvla(c),
            schedule: Some(CosineWarmup::from_smolvla(c, total_steps)),
            grad_accumulation: 1,
            noise_seed: None,
        }
    }
}

/// What local training needs of a policy: its variables, a training loss, and the optimiser
/// group of each variable.
pub trait TrainablePolicy {
    /// The variables.
    fn store(&self) -> &crate::nn::ParamStore;
    /// The variables, mutably.
    fn store_mut(&mut self) -> &mut crate::nn::ParamStore;
    /// The training loss of one batch (train mode). With `rng`, every random draw of the step
    /// comes from it (reproducible across processes, resumptions and devices); without, from
    /// libtorch's generator, as LeRobot draws them.
    fn training_loss(&self, batch: &Batch, rng: Option<&mut SplitMix64>) -> Result<Tensor>;
    /// (learning-rate, weight-decay) factors of the optimiser group of variable `name`.
    fn optim_group(&self, _name: &str) -> (f64, f64) {
        (1.0, 1.0)
    }
}

use covla_tabletop::rng::SplitMix64;

impl TrainablePolicy for SmolVlaPolicy {
    fn store(&self) -> &crate::nn::ParamStore {
        &self.store
    }

    fn store_mut(&mut self) -> &mut crate::nn::ParamStore {
        &mut self.store
    }

    /// Noise (B, chunk, max_action_dim) ~ N(0, 1) then time (B,) ~ Beta(1.5, 1)·0.999 + 0.001
    /// (inverse CDF U^(2/3), as [`SmolVlaPolicy::sample_time`]) from `rng`.
    fn training_loss(&self, batch: &Batch, rng: Option<&mut SplitMix64>) -> Result<Tensor> {
        let Some(rng) = rng else { return Ok(self.forward(batch, None, None)?.loss) };
        let b = self.prepare_action(batch)?.size()[0];
        let c = &self.config;
        let n = (b * c.chunk_size * c.max_action_dim) as usize;
        let noise: Vec<f32> = (0..n).map(|_| rng.normal()).collect();
        let time: Vec<f32> =
            (0..b).map(|_| rng.next_f32().powf(1.0 / 1.5) * 0.999 + 0.001).collect();
        let dev = self.store.device().tch();
        let noise = Tensor::f_from_slice(&noise)?
            .f_reshape([b, c.chunk_size, c.max_action_dim])?
            .f_to_device(dev)?;
        let time = Tensor::f_from_slice(&time)?.f_to_device(dev)?;
        Ok(self.forward(batch, Some(&noise), Some(&time))?.loss)
    }
}

impl TrainablePolicy for crate::xvla::XVlaPolicy {
    fn store(&self) -> &crate::nn::ParamStore {
        &self.store
    }

    fn store_mut(&mut self) -> &mut crate::nn::ParamStore {
        &mut self.store
    }

    /// LeRobot's draws in its order, from `rng`: one uniform for the stratified times, the
    /// noise (B, chunk, dim_action), then a seed for libtorch's generator, which the dropout
    /// masks of this step draw from (under [`crate::nn::global_generator_lock`], so steps on
    /// other threads do not interleave; their forwards run one at a time).
    fn training_loss(&self, batch: &Batch, rng: Option<&mut SplitMix64>) -> Result<Tensor> {
        match rng {
            Some(rng) => self.drawn_loss(batch, rng, true),
            None => Ok(self.forward(batch, None, None, true)?.loss),
        }
    }

    /// `XVLAAdamWConfig`: names containing "vlm" at 0.1× learning rate and weight decay (the
    /// policy's `vlm_proj` too), "soft_prompt" at the soft-prompt scale, the rest at 1×.
    fn optim_group(&self, name: &str) -> (f64, f64) {
        let n = name.to_lowercase();
        if n.contains("vlm") {
            (0.1, 0.1)
        } else if n.contains("soft_prompt") {
            let c = &self.config;
            (
                c.optimizer_soft_prompt_warmup_lr_scale.unwrap_or(c.optimizer_soft_prompt_lr_scale),
                1.0,
            )
        } else {
            (1.0, 1.0)
        }
    }
}

impl crate::xvla::XVlaPolicy {
    /// The loss with LeRobot's draws in its order from `rng` (see
    /// [`TrainablePolicy::training_loss`]); `train` switches dropout on.
    pub fn drawn_loss(&self, batch: &Batch, rng: &mut SplitMix64, train: bool) -> Result<Tensor> {
        let targets = self.prepare_action_targets(batch)?;
        let s = targets.size();
        let dev = self.store.device().tch();
        let u = Tensor::f_from_slice(&[rng.next_f32()])?.f_to_device(dev)?;
        let t = Self::stratified_time(&u, s[0])?;
        let noise: Vec<f32> = (0..targets.numel()).map(|_| rng.normal()).collect();
        let noise = Tensor::f_from_slice(&noise)?.f_reshape(&s)?.f_to_device(dev)?;
        let dropout_seed = rng.next_u64() >> 1;
        if !train {
            return Ok(self.forward(batch, Some(&t), Some(&noise), false)?.loss);
        }
        // Dropout draws happen in the forward only (backward replays the saved masks).
        let _g = crate::nn::global_generator_lock();
        crate::nn::manual_seed(dropout_seed);
        Ok(self.forward(batch, Some(&t), Some(&noise), true)?.loss)
    }
}

impl TrainSettings {
    /// LeRobot's X-VLA preset (`XVLAAdamWConfig`, cosine warmup) for `total_steps` steps.
    pub fn xvla(c: &crate::xvla::XVlaConfig, total_steps: usize) -> Self {
        Self {
            adamw: AdamWConfig {
                lr: c.optimizer_lr,
                betas: c.optimizer_betas,
                eps: c.optimizer_eps,
                weight_decay: c.optimizer_weight_decay,
                grad_clip_norm: c.optimizer_grad_clip_norm,
            },
            schedule: Some(CosineWarmup::auto_scaled(
                c.optimizer_lr,
                c.scheduler_decay_lr,
                c.scheduler_warmup_steps,
                c.scheduler_decay_steps,
                total_steps,
            )),
            grad_accumulation: 1,
            noise_seed: None,
        }
    }
}

/// A SmolVLA client's local solver.
pub type SmolVlaTrainer<S> = Trainer<SmolVlaPolicy, S>;

/// An X-VLA client's local solver.
pub type XVlaTrainer<S> = Trainer<crate::xvla::XVlaPolicy, S>;

/// The local solver of either policy (what the runtime trains).
pub type VlaTrainer<S> = Trainer<crate::vla::VlaPolicy, S>;

/// A federated client's local solver around a policy.
#[derive(Debug)]
pub struct Trainer<P, S> {
    /// The policy being trained.
    pub policy: P,
    /// Batches.
    pub source: S,
    /// Settings.
    pub settings: TrainSettings,
    opt: AdamW,
    step: usize,
    /// Which noise stream of `settings.noise_seed` this trainer draws from (federated clients
    /// sharing one device model each keep their own; part of [`Trainer::trainer_state`]).
    pub noise_stream: u64,
    /// Seconds spent adding proximal gradients, for benchmarks (not state).
    prox_s: f64,
}

impl<P: TrainablePolicy, S: BatchSource> Trainer<P, S> {
    /// A trainer; the policy's trainable variables are what it optimises and exchanges.
    pub fn new(policy: P, source: S, settings: TrainSettings) -> Self {
        let opt = AdamW::new(settings.adamw);
        Self { policy, source, opt, settings, step: 0, noise_stream: 0, prox_s: 0.0 }
    }

    /// Seconds spent so far adding proximal-term gradients (Co-VLA's and FedProx's cost per
    /// step over plain local training).
    pub fn prox_seconds(&self) -> f64 {
        self.prox_s
    }

    /// Optimiser steps taken so far (drives the schedule).
    pub fn global_step(&self) -> usize {
        self.step
    }

    /// One optimiser step on `loss_scale·f + rho/2‖x − c‖²`; returns the unscaled mean loss.
    pub fn train_step(&mut self, loss_scale: f64, prox: Option<&ProxTerm>) -> Result<f64> {
        self.policy.store_mut().zero_grad();
        let accum = self.settings.grad_accumulation.max(1);
        let mut total = 0.0;
        for micro in 0..accum {
            let batch = self.source.next_batch()?;
            let mut rng = self.settings.noise_seed.map(|seed| {
                SplitMix64::new(covla_tabletop::rng::derive_seed(
                    seed,
                    &[self.noise_stream, self.step as u64, micro as u64],
                ))
            });
            let loss = self.policy.training_loss(&batch, rng.as_mut())?;
            total += loss.f_double_value(&[])?;
            loss.f_mul_scalar(loss_scale / accum as f64)?.f_backward()?;
        }
        let params: Vec<(&str, &Tensor)> = self.policy.store().trainable();
        if let Some(prox) = prox {
            // ∇ rho/2‖x − c‖² = rho (x − c), added where backward left the loss gradient: two
            // kernels per variable into a buffer kept for the job, no allocation per step.
            let _g = tch::no_grad_guard();
            let t0 = std::time::Instant::now();
            for (name, p) in &params {
                let Some((c, d)) = prox.centers.get(*name) else { continue };
                let mut g = p.grad();
                if !g.defined() {
                    return Err(PolicyError::Input(format!("`{name}` has no gradient")));
                }
                let _ = p.f_sub_out(d, c)?;
                let _ = g.f_addcmul_(d, &prox.rho)?;
            }
            self.prox_s += t0.elapsed().as_secs_f64();
        }
        if self.settings.adamw.grad_clip_norm > 0.0 {
            clip_grad_norm(&params, self.settings.adamw.grad_clip_norm)?;
        }
        let lr = self.settings.schedule.map_or(self.settings.adamw.lr, |s| s.lr(self.step));
        let policy = &self.policy;
        self.opt.step_grouped(&params, lr, |n| policy.optim_group(n))?;
        self.step += 1;
        Ok(total / accum as f64)
    }
}

impl<P: TrainablePolicy, S> Trainer<P, S> {
    /// The trainer's own state (optimiser moments and step counts, the schedule's step) as a
    /// [`covla_fed::StrategyState`]: sets `exp_avg`, `exp_avg_sq`; scalars `step`,
    /// `noise_stream`, `adam_step/{name}`. Parameters are not included (the strategy exchanges those).
    pub fn trainer_state(&self) -> Result<covla_fed::StrategyState> {
        let mut st = covla_fed::StrategyState::default();
        let m = self.opt.export()?;
        st.sets.insert("exp_avg".into(), m.exp_avg);
        st.sets.insert("exp_avg_sq".into(), m.exp_avg_sq);
        for (n, k) in m.steps {
            st.scalars.insert(format!("adam_step/{n}"), k as f64);
        }
        st.scalars.insert("step".into(), self.step as f64);
        st.scalars.insert("noise_stream".into(), self.noise_stream as f64);
        Ok(st)
    }

    /// Restores [`Trainer::trainer_state`] output (an empty state: a fresh optimiser).
    pub fn load_trainer_state(&mut self, st: &covla_fed::StrategyState) -> Result<()> {
        self.step = st.scalars.get("step").copied().unwrap_or(0.0) as usize;
        self.noise_stream = st.scalars.get("noise_stream").copied().unwrap_or(0.0) as u64;
        let empty = ParamSet::new();
        let avg = st.sets.get("exp_avg").unwrap_or(&empty);
        let sq = st.sets.get("exp_avg_sq").unwrap_or(&empty);
        let steps: Vec<(String, u64)> = st
            .scalars
            .iter()
            .filter_map(|(k, v)| k.strip_prefix("adam_step/").map(|n| (n.to_owned(), *v as u64)))
            .collect();
        self.opt.import(avg, sq, &steps, self.policy.store().device())
    }
}

impl<P: TrainablePolicy, S: BatchSource> LocalTrainer for Trainer<P, S> {
    fn load(&mut self, params: &ParamSet) -> std::result::Result<(), TrainError> {
        Ok(self.policy.store_mut().assign_paramset(params)?)
    }

    fn params(&self) -> std::result::Result<ParamSet, TrainError> {
        Ok(self.policy.store().to_paramset(|_, p| p.trainable)?)
    }

    fn train(&mut self, job: &LocalJob<'_>) -> std::result::Result<LocalReport, TrainError> {
        let prox = match &job.prox {
            Some(p) => {
                let mut centers = HashMap::new();
                for (name, t) in p.center.iter() {
                    let Some(var) = self.policy.store().get(name) else {
                        return Err(Box::new(PolicyError::Input(format!(
                            "prox centre has unknown `{name}`"
                        ))));
                    };
                    let kind: Kind = var.tensor.kind();
                    let c = tensor_from_param(t, self.policy.store().device())?.f_to_kind(kind)?;
                    let scratch = c.f_empty_like()?;
                    centers.insert(name.to_string(), (c, scratch));
                }
                let rho = Tensor::f_from_slice(&[p.rho])?
                    .f_to_device(self.policy.store().device().tch())?;
                Some(ProxTerm { rho: rho.f_reshape([] as [i64; 0])?, centers })
            }
            None => None,
        };
        let mut sum = 0.0;
        for _ in 0..job.steps {
            sum += self.train_step(job.loss_scale, prox.as_ref())?;
        }
        Ok(LocalReport {
            steps: job.steps,
            mean_loss: if job.steps > 0 { sum / job.steps as f64 } else { 0.0 },
        })
    }

    fn reset_optimizer(&mut self) {
        self.opt.reset();
    }

    fn num_samples(&self) -> u64 {
        self.source.num_samples()
    }
}

/// A proximal term `rho/2‖x − c‖²` for [`Trainer::train_step`]: rho as a 0-d tensor (f64, so
/// it scales any variable's kind without rounding rho), and per variable its centre and a
/// scratch buffer of its shape.
#[derive(Debug)]
pub struct ProxTerm {
    /// rho, 0-d.
    pub rho: Tensor,
    /// Variable name -> (centre, scratch).
    pub centers: HashMap<String, (Tensor, Tensor)>,
}

/// A fixed list of batches served round-robin (a client whose data fits in memory).
#[derive(Debug)]
pub struct InMemoryBatches {
    batches: Vec<Batch>,
    next: usize,
    samples: u64,
}

impl InMemoryBatches {
    /// Serves `batches` in order, forever; `samples` is what the client reports.
    pub fn new(batches: Vec<Batch>, samples: u64) -> Self {
        Self { batches, next: 0, samples }
    }
}

impl BatchSource for InMemoryBatches {
    fn next_batch(&mut self) -> Result<Batch> {
        if self.batches.is_empty() {
            return Err(PolicyError::Input("no batches".into()));
        }
        let b = &self.batches[self.next % self.batches.len()];
        self.next += 1;
        Ok(b.iter().map(|(k, v)| (k.clone(), v.shallow_clone())).collect())
    }

    fn num_samples(&self) -> u64 {
        self.samples
    }
}

/// Converts a covla-data batch (row-major f32 arrays) to engine tensors on `device`, with the
/// integer and boolean keys SmolVLA expects restored to int64 / bool.
pub fn batch_from_host(b: &covla_data::sampler::Batch, device: crate::nn::Device) -> Result<Batch> {
    let mut out = Batch::new();
    for (k, (shape, v)) in &b.tensors {
        let shape: Vec<i64> = shape.iter().map(|&d| d as i64).collect();
        let t = Tensor::f_from_slice(v)?.f_reshape(&shape)?;
        let t = if k == crate::smolvla::policy::OBS_TOKENS {
            t.f_to_kind(Kind::Int64)?
        } else if k == crate::smolvla::policy::OBS_TOKEN_MASK
            || k.ends_with("_is_pad")
            || k.ends_with("_padding_mask")
        {
            t.f_ne(0.0)?
        } else {
            t
        };
        out.insert(k.clone(), t.f_to_device(device.tch())?);
    }
    Ok(out)
}

/// Epochs of a covla-data loader, started by `make(epoch)` whenever the previous one ends
/// (e.g. `|e| BatchLoader::new(ds.clone(), &frames, SamplerConfig { epoch: e, ..cfg.clone() })`).
pub struct LoaderSource<F, I> {
    make: F,
    current: Option<I>,
    epoch: u64,
    device: crate::nn::Device,
    samples: u64,
}

impl<F, I> std::fmt::Debug for LoaderSource<F, I> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LoaderSource")
            .field("epoch", &self.epoch)
            .field("samples", &self.samples)
            .finish()
    }
}

impl<F, I, E> LoaderSource<F, I>
where
    F: FnMut(u64) -> std::result::Result<I, E>,
    I: Iterator<Item = std::result::Result<covla_data::sampler::Batch, E>>,
    E: std::fmt::Display,
{
    /// A source over `samples` frames, its tensors moved to `device`.
    pub fn new(make: F, samples: u64, device: crate::nn::Device) -> Self {
        Self { make, current: None, epoch: 0, device, samples }
    }
}

impl<F, I, E> BatchSource for LoaderSource<F, I>
where
    F: FnMut(u64) -> std::result::Result<I, E>,
    I: Iterator<Item = std::result::Result<covla_data::sampler::Batch, E>>,
    E: std::fmt::Display,
{
    fn next_batch(&mut self) -> Result<Batch> {
        for _ in 0..2 {
            if self.current.is_none() {
                let it = (self.make)(self.epoch).map_err(|e| PolicyError::Input(e.to_string()))?;
                self.epoch += 1;
                self.current = Some(it);
            }
            if let Some(it) = &mut self.current {
                match it.next() {
                    Some(b) => {
                        let b = b.map_err(|e| PolicyError::Input(e.to_string()))?;
                        return batch_from_host(&b, self.device);
                    }
                    None => self.current = None,
                }
            }
        }
        Err(PolicyError::Input("the loader yields no batches".into()))
    }

    fn num_samples(&self) -> u64 {
        self.samples
    }
}
