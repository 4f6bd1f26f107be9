use std::path::PathBuf;

use anyhow::{Context, bail};
use covla_tabletop::eval::{EvalConfig, RecordConfig, evaluate};
use covla_tabletop::{EnvConfig, Suite};

use crate::util::write_atomic;

/// `covla eval ...`.
#[derive(clap::Subcommand)]
pub enum Eval {
    /// Success rate on the built-in tabletop benchmark, per task and per suite.
    ClosedLoop(ClosedLoop),
    /// Mean absolute action error on held-out episodes of LeRobot datasets.
    OpenLoop(OpenLoop),
}

/// Flags of `covla eval open-loop`.
#[derive(clap::Args)]
pub struct OpenLoop {
    /// A trained policy folder.
    #[arg(long)]
    policy: PathBuf,
    /// LeRobot dataset folders (each reported on its own); repeat or comma-separate.
    #[arg(long, value_delimiter = ',', required = true)]
    data: Vec<PathBuf>,
    /// A reference policy folder: errors are also given relative to it, in percent.
    #[arg(long)]
    reference: Option<PathBuf>,
    /// Held-out fraction of each task's episodes (the experiment's `data.heldout_fraction`).
    #[arg(long, default_value_t = 0.1)]
    heldout_fraction: f64,
    /// Seed of the held-out split and of the sampling noise (the experiment's seed).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Evaluate every N-th frame.
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// Frames per forward pass.
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Device: cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Also write the results as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

fn open_loop(a: &OpenLoop) -> anyhow::Result<()> {
    use covla_runtime::openloop::{OpenLoopConfig, evaluate, relative_percent};
    let device = covla_policies::nn::Device::parse(&a.device)
        .with_context(|| format!("--device `{}` is not cpu, cuda or cuda:N", a.device))?;
    let cfg = |policy: &PathBuf| OpenLoopConfig {
        policy: policy.clone(),
        data: a.data.clone(),
        heldout_fraction: a.heldout_fraction,
        seed: a.seed,
        stride: a.stride,
        batch_size: a.batch,
        device,
    };
    let results = evaluate(&cfg(&a.policy))?;
    let rel = match &a.reference {
        Some(r) => relative_percent(&results, &evaluate(&cfg(r))?),
        None => vec![None; results.len()],
    };
    let rows: Vec<Vec<String>> = results
        .iter()
        .zip(&rel)
        .map(|(r, p)| {
            vec![
                r.dataset.display().to_string(),
                r.episodes.len().to_string(),
                r.frames.to_string(),
                format!("{:.5}", r.mae),
                p.map_or("-".into(), |p| format!("{p:.1}")),
            ]
        })
        .collect();
    println!(
        "{}",
        covla_report::text_table(
            &["dataset", "episodes", "frames", "MAE", "% of reference"],
            &rows
        )
    );
    if let Some(path) = &a.json {
        let json = serde_json::to_string_pretty(&results).context("serialising the results")?;
        write_atomic(path, json.as_bytes())?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

/// Flags of `covla eval closed-loop`.
#[derive(clap::Args)]
pub struct ClosedLoop {
    /// `expert`, `random`, or a trained policy folder.
    #[arg(long)]
    policy: String,
    /// Suites, comma-separated: spatial, object, goal, long (or `all`).
    #[arg(long, default_value = "spatial")]
    suite: String,
    /// Episodes per task (LIBERO uses 50).
    #[arg(long, default_value_t = 50)]
    episodes_per_task: usize,
    /// Seed of the initial states.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Camera resolution (32 to 256).
    #[arg(long, default_value_t = 64)]
    resolution: usize,
    /// A built-in robot (canonical, opposite, wide-fast, side-small): its cameras, action
    /// frame, control rate and image size (replacing --resolution).
    #[arg(long)]
    robot: Option<String>,
    /// Episodes run in lock step (the policy's batch size).
    #[arg(long, default_value_t = 16)]
    batch: usize,
    /// Threads stepping and rendering environments.
    #[arg(long, default_value_t = 1)]
    threads: usize,
    /// Save GIFs of the first N episodes of each task into this folder.
    #[arg(long)]
    gif_dir: Option<PathBuf>,
    /// Episodes per task to record with --gif-dir.
    #[arg(long, default_value_t = 1)]
    gif_episodes: usize,
    /// Also write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Device of a trained policy: cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    device: String,
}

pub fn run(e: &Eval) -> anyhow::Result<()> {
    let a = match e {
        Eval::ClosedLoop(a) => a,
        Eval::OpenLoop(o) => return open_loop(o),
    };
    let suites: Vec<Suite> = if a.suite == "all" {
        Suite::ALL.to_vec()
    } else {
        a.suite
            .split(',')
            .map(|s| s.trim().parse::<Suite>().map_err(anyhow::Error::from))
            .collect::<anyhow::Result<_>>()?
    };
    let env = match &a.robot {
        Some(name) => covla_tabletop::embodiment::builtin(name)?,
        None => EnvConfig { resolution: a.resolution, ..EnvConfig::default() },
    };
    let mut policy: Box<dyn covla_tabletop::Policy> =
        match covla_tabletop::policy::builtin_on(&a.policy, env.embodiment) {
            Ok(p) => p,
            Err(_) if std::path::Path::new(&a.policy).is_dir() => {
                let device = covla_policies::nn::Device::parse(&a.device).with_context(|| {
                    format!("--device `{}` is not cpu, cuda or cuda:N", a.device)
                })?;
                Box::new(
                    covla_policies::tabletop::load_policy_dir(
                        std::path::Path::new(&a.policy),
                        device,
                    )
                    .with_context(|| format!("loading the policy folder {}", a.policy))?,
                )
            }
            Err(e) => {
                bail!(
                    "{e}; --policy takes a trained policy folder or one of: {}",
                    covla_tabletop::policy::BUILTIN_POLICIES.join(", ")
                )
            }
        };
    let config = EvalConfig {
        episodes_per_task: a.episodes_per_task,
        seed: a.seed,
        batch_size: a.batch,
        threads: a.threads,
        max_actions_per_chunk: None,
        env,
        record: a
            .gif_dir
            .as_ref()
            .map(|dir| RecordConfig { dir: dir.clone(), episodes_per_task: a.gif_episodes }),
    };
    let report = evaluate(policy.as_mut(), &suites, &config)?;
    println!("{report}");
    if let Some(path) = &a.json {
        let json = serde_json::to_string_pretty(&report).context("serialising the report")?;
        write_atomic(path, json.as_bytes())?;
        println!("wrote {}", path.display());
    }
    Ok(())
}
