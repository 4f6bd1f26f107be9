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
    let Eval::ClosedLoop(a) = e;
    let suites: Vec<Suite> = if a.suite == "all" {
        Suite::ALL.to_vec()
    } else {
        a.suite
            .split(',')
            .map(|s| s.trim().parse::<Suite>().map_err(anyhow::Error::from))
            .collect::<anyhow::Result<_>>()?
    };
    let mut policy: Box<dyn covla_tabletop::Policy> =
        match covla_tabletop::policy::builtin(&a.policy) {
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
        env: EnvConfig { resolution: a.resolution, ..EnvConfig::default() },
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
