//! `covla simulate` and `covla train`: experiments from TOML (or an embedded preset) run in
//! one process; progress on stderr, the results table on stdout.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;
use covla_runtime::config::PRESETS;
use covla_runtime::{ExperimentConfig, Progress, RunOptions, run_experiment};

/// Flags shared by `simulate` and `train`.
#[derive(clap::Args)]
pub struct Args {
    /// Experiment file (TOML). Without it, `--preset` (default: the main job).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Embedded preset, when no --config is given; `list` prints them.
    #[arg(long, default_value = "tabletop-spatial")]
    preset: String,
    /// Output folder (overrides the file's `out_dir`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Continue each run from its last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Only these runs (labels, comma-separated).
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// Stop each run after this many rounds (it stays resumable with --resume).
    #[arg(long)]
    stop_after_rounds: Option<usize>,
    /// Override the master seed.
    #[arg(long, conflicts_with = "seeds")]
    seed: Option<u64>,
    /// Run the experiment once per seed (`seed-<s>/` each) and pool the results: loss mean
    /// and spread, success over every episode with its 95% interval (`seeds.md`).
    #[arg(long, value_delimiter = ',')]
    seeds: Vec<u64>,
    /// Instead of the runs: the cross-task loss matrix (the initial policy fine-tuned this
    /// many steps on each task alone, evaluated on every task), as a heat map and a table
    /// in `<out>/cross_task/`.
    #[arg(long, value_name = "STEPS", conflicts_with = "seeds")]
    cross_task: Option<usize>,
    /// Train on this LeRobot dataset folder (`data.source = "lerobot"`, `data.path`).
    #[arg(long)]
    data: Option<PathBuf>,
    #[command(flatten)]
    model: crate::util::ModelArgs,
    /// Devices the clients train on, e.g. `cuda`, `cuda:0,cuda:1`, `cpu`, `auto`
    /// (`runtime.devices`).
    #[arg(long, value_delimiter = ',')]
    device: Vec<String>,
}

fn load(a: &Args) -> anyhow::Result<Option<ExperimentConfig>> {
    if a.config.is_none() && a.preset == "list" {
        for (name, _, about) in PRESETS {
            println!("{name:18} {about}");
        }
        return Ok(None);
    }
    let mut cfg = match &a.config {
        Some(p) => ExperimentConfig::from_file(p)?,
        None => ExperimentConfig::preset(&a.preset)?,
    };
    if let Some(o) = &a.out {
        cfg.out_dir = Some(o.clone());
    }
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    if let Some(d) = &a.data {
        cfg.data.source = covla_runtime::config::DataSource::Lerobot;
        cfg.data.path = Some(d.clone());
        cfg.eval.episodes_per_task = 0;
    }
    a.model.apply(&mut cfg)?;
    if !a.device.is_empty() {
        cfg.runtime.devices = a.device.clone();
    }
    cfg.validate("the command line")?;
    Ok(Some(cfg))
}

fn progress(p: Progress) {
    let mut err = std::io::stderr().lock();
    // Progress is best-effort: a closed stderr must not stop training.
    let _ = match p {
        Progress::Phase(s) => writeln!(err, "==> {s}"),
        Progress::Round { run, round, rounds, loss, seconds } => {
            let w = 24;
            let filled = round * w / rounds.max(1);
            writeln!(
                err,
                "{run:>12} [{}{}] round {round:>3}/{rounds}  loss {loss:.4}  {seconds:.1}s",
                "#".repeat(filled),
                ".".repeat(w - filled)
            )
        }
    };
}

fn run_cfg(cfg: &ExperimentConfig, a: &Args) -> anyhow::Result<()> {
    let opts = RunOptions {
        resume: a.resume,
        only: a.only.clone(),
        stop_after_rounds: a.stop_after_rounds,
    };
    let t = std::time::Instant::now();
    if let Some(steps) = a.cross_task {
        let m = covla_runtime::cross_task::run(cfg, steps, &mut progress)
            .with_context(|| format!("cross-task matrix of `{}`", cfg.name))?;
        let (headers, rows) = m.table("fine-tuned on");
        let header_refs: Vec<&str> = headers.iter().map(String::as_str).collect();
        println!("{}", covla_report::text_table(&header_refs, &rows));
        println!(
            "cross-task matrix: {}  (heat map cross_task.png, matrix.json; {:.0} s)",
            m.dir.join("matrix.md").display(),
            t.elapsed().as_secs_f64()
        );
        return Ok(());
    }
    if !a.seeds.is_empty() {
        let summary = covla_runtime::seeds::run_seeds(cfg, &a.seeds, &opts, &mut progress)
            .with_context(|| format!("experiment `{}` over seeds {:?}", cfg.name, a.seeds))?;
        println!("{}", covla_runtime::seeds::text(&summary));
        println!(
            "report: {}  (one full experiment per seed under {}/seed-<s>; {:.0} s)",
            summary.report_path.display(),
            summary.out_dir.display(),
            t.elapsed().as_secs_f64()
        );
        return Ok(());
    }
    let summary = run_experiment(cfg, &opts, &mut progress)
        .with_context(|| format!("experiment `{}`", cfg.name))?;
    let (headers, rows) = covla_runtime::report::table_rows(&summary.runs, summary.random_success);
    println!("{}", covla_report::text_table(&headers, &rows));
    println!(
        "report: {}  (plots, metrics.jsonl, tensorboard/ and policies under {}; {:.0} s)",
        summary.report_path.display(),
        summary.out_dir.display(),
        t.elapsed().as_secs_f64()
    );
    Ok(())
}

/// `covla simulate`: every run of the experiment.
pub fn simulate(a: &Args) -> anyhow::Result<()> {
    match load(a)? {
        Some(cfg) => run_cfg(&cfg, a),
        None => Ok(()),
    }
}

/// `covla train`: the experiment's centralized run only (added when the file has none), on the
/// pooled data of every client.
pub fn train(a: &Args) -> anyhow::Result<()> {
    let Some(mut cfg) = load(a)? else { return Ok(()) };
    cfg.runs.retain(|r| matches!(r.strategy, covla_fed::StrategyConfig::Centralized));
    if cfg.runs.is_empty() {
        cfg.runs.push(covla_runtime::config::RunConfig::centralized(None));
    }
    run_cfg(&cfg, a)
}
