//! Step times of the tiny tabletop SmolVLA (`covla_policies::tabletop::tiny_tabletop_policy`)
//! on the CPU: forward + backward + AdamW at batch 8 (every variable trainable, as from
//! scratch), and `predict_action_chunk` (10 Euler steps, prefix cache) at batch 16. Inputs
//! are real tabletop observations; training actions are random. Prints medians over REPS.
//!
//! ```text
//! cargo run -p covla-policies --example tabletop_tiny_bench -- [THREADS=2] [REPS=10]
//! ```

use std::process::ExitCode;
use std::time::Instant;

use covla_policies::nn::{self, Device, Kind, Tensor};
use covla_policies::smolvla::policy::{ACTION, ACTION_IS_PAD};
use covla_policies::tabletop::{TabletopVla, tiny_tabletop_policy};
use covla_policies::train::{InMemoryBatches, SmolVlaTrainer, TrainSettings};
use covla_policies::vla::VlaPolicy;
use covla_tabletop::{Env, EnvConfig, Observation, Policy, PolicyInput, Suite};

fn run() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let threads: usize = args.next().map_or(Ok(2), |a| a.parse())?;
    let reps: usize = args.next().map_or(Ok(10), |a| a.parse())?;
    nn::set_num_threads(threads);
    nn::manual_seed(0);
    let env_cfg = EnvConfig::default();
    let (policy, tok) = tiny_tabletop_policy(env_cfg.resolution, 0, Device::Cpu)?;
    let params = policy.store.numel();
    let trainable = policy.store.trainable_numel();
    let mut p = TabletopVla::new(policy, tok)?;

    let tasks: Vec<_> = Suite::ALL.iter().flat_map(|s| s.tasks()).collect();
    let mut envs = Vec::new();
    let mut obs: Vec<Observation> = Vec::new();
    for (i, t) in tasks.iter().cycle().take(16).enumerate() {
        let mut e = Env::new(t.clone(), &env_cfg, i as u64)?;
        obs.push(e.observe());
        envs.push(e);
    }
    let inputs: Vec<PolicyInput<'_>> = (0..16)
        .map(|i| PolicyInput {
            slot: i,
            observation: &obs[i],
            instruction: tasks[i % tasks.len()].instruction(),
            task: tasks[i % tasks.len()].info(),
            step: 0,
            privileged: envs[i].scene(),
        })
        .collect();
    for (i, t) in tasks.iter().cycle().take(16).enumerate() {
        p.reset(i, t.info(), i as u64)?;
    }

    // Prediction at batch 16 (medians: a shared 2-core machine makes means noisy).
    for _ in 0..2 {
        p.act_batch(&inputs)?;
    }
    let predict = median_ms(reps, || {
        p.act_batch(&inputs)?;
        Ok(())
    })?;
    // The model call alone, on a prepared batch (no image conversion or tokenisation).
    let batch16 = p.batch(&inputs)?;
    let noise = Tensor::randn(p.runner.policy.noise_shape(16), (Kind::Float, tch::Device::Cpu));
    let model_only = median_ms(reps, || {
        let _ = p.runner.policy.predict_action_chunk(&batch16, Some(&noise))?;
        Ok(())
    })?;
    let prep = median_ms(reps, || {
        p.batch(&inputs)?;
        Ok(())
    })?;

    // Training at batch 8.
    let mut batch = p.batch(&inputs[..8])?;
    let chunk = p.runner.policy.chunk_size();
    batch.insert(ACTION.into(), Tensor::randn([8, chunk, 3], (Kind::Float, tch::Device::Cpu)));
    batch.insert(ACTION_IS_PAD.into(), Tensor::zeros([8, chunk], (Kind::Bool, tch::Device::Cpu)));
    let VlaPolicy::SmolVla(policy) = p.runner.policy else {
        return Err("the tabletop tiny policy is a SmolVLA".into());
    };
    let mut settings = TrainSettings::smolvla(&policy.config, 1000);
    settings.schedule = None;
    let mut tr = SmolVlaTrainer::new(policy, InMemoryBatches::new(vec![batch], 8), settings);
    for _ in 0..2 {
        tr.train_step(1.0, None)?;
    }
    let mut loss = 0.0;
    let train = median_ms(reps, || {
        loss = tr.train_step(1.0, None)?;
        Ok(())
    })?;
    println!(
        "tiny tabletop SmolVLA: {params} parameters, {trainable} trainable, {threads} threads"
    );
    println!("train step (fwd+bwd+AdamW) batch 8: {:.1} ms (loss {loss:.4})", train);
    println!("act_batch batch 16 (prep + predict): {:.1} ms", predict);
    println!("  predict_action_chunk alone:        {:.1} ms", model_only);
    println!("  batch preparation alone:           {:.1} ms", prep);
    Ok(())
}

/// Median wall time of `reps` calls, in milliseconds.
fn median_ms(
    reps: usize,
    mut f: impl FnMut() -> Result<(), Box<dyn std::error::Error>>,
) -> Result<f64, Box<dyn std::error::Error>> {
    let mut t = Vec::with_capacity(reps);
    for _ in 0..reps.max(1) {
        let t0 = Instant::now();
        f()?;
        t.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    t.sort_by(f64::total_cmp);
    Ok(t[t.len() / 2])
}

// A command-line tool reports its failure on stderr.
#[allow(clippy::print_stderr)]
fn main() -> ExitCode {
    match run() {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
