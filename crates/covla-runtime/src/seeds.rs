//! One experiment over several seeds: every run once per seed, each seed in its own folder
//! (`seed-<s>/`, a complete experiment with its report), then per run the final loss's mean
//! and spread over seeds and the closed-loop success pooled over every episode of every seed
//! with its Wilson 95% interval. A difference in success is called out only where the
//! intervals separate.
//!
//! Seed `s` sets the master seed (the tabletop demonstrations, recorded per seed; initial
//! weights; training noise; client sampling) and shifts the evaluation seed by `s`, so the pooled episodes start from
//! distinct initial states; within one seed every run meets the same episodes.

use std::path::PathBuf;

use covla_report::stats::{Z95, mean_sd, separated, wilson};
use covla_report::{markdown_table, text_table};
use serde::Serialize;

use crate::config::ExperimentConfig;
use crate::experiment::{ExperimentSummary, Progress, RunOptions, run_experiment};
use crate::{Result, RuntimeError};
use covla_policies::write_atomic;

/// One run's results over every seed.
#[derive(Debug, Clone, Serialize)]
pub struct SeedRun {
    /// Run label.
    pub label: String,
    /// Strategy name.
    pub strategy: String,
    /// Final loss per seed, in seed order.
    pub losses: Vec<f64>,
    /// Mean of `losses`.
    pub loss_mean: f64,
    /// Sample standard deviation of `losses`.
    pub loss_sd: f64,
    /// Closed-loop episodes over every seed (0 without evaluation).
    pub episodes: usize,
    /// Of which succeeded.
    pub successes: usize,
    /// Pooled success rate (None without evaluation).
    pub success: Option<f64>,
    /// Wilson 95% interval of `success`.
    pub success_ci: Option<(f64, f64)>,
    /// Whether the interval separates from the first run's (None for the first run or
    /// without evaluation).
    pub separated_from_first: Option<bool>,
}

/// The experiment's outcome over every seed.
#[derive(Debug, Clone, Serialize)]
pub struct SeedsSummary {
    /// Experiment name.
    pub name: String,
    /// Seeds run.
    pub seeds: Vec<u64>,
    /// The folder holding `seed-<s>/`, `seeds.md` and `seeds.json`.
    pub out_dir: PathBuf,
    /// Per run.
    pub runs: Vec<SeedRun>,
    /// `seeds.md`.
    pub report_path: PathBuf,
}

/// Runs `cfg` once per seed and pools the results (see the module docs).
pub fn run_seeds(
    cfg: &ExperimentConfig,
    seeds: &[u64],
    opts: &RunOptions,
    progress: &mut dyn FnMut(Progress),
) -> Result<SeedsSummary> {
    let mut unique = seeds.to_vec();
    unique.sort_unstable();
    unique.dedup();
    if seeds.is_empty() || unique.len() != seeds.len() {
        return Err(RuntimeError::Config(format!("seeds {seeds:?}: give distinct seeds")));
    }
    let out = cfg.out_dir();
    let mut per_seed: Vec<ExperimentSummary> = Vec::new();
    for (k, &s) in seeds.iter().enumerate() {
        progress(Progress::Phase(format!("seed {s} ({} of {})", k + 1, seeds.len())));
        let mut c = cfg.clone();
        c.seed = s;
        c.eval.seed = cfg.eval.seed.wrapping_add(s);
        c.out_dir = Some(out.join(format!("seed-{s}")));
        if c.data.source == crate::config::DataSource::Tabletop {
            // The seed decides the demonstrations too: each seed records its own.
            c.data.path = None;
        }
        per_seed.push(run_experiment(&c, opts, progress)?);
    }
    let runs = pool(&per_seed)?;
    let summary = SeedsSummary {
        name: cfg.name.clone(),
        seeds: seeds.to_vec(),
        out_dir: out.clone(),
        report_path: out.join("seeds.md"),
        runs,
    };
    let md = format!(
        "# {} over seeds {:?}\n\nFinal loss: mean ± sample sd over seeds. Success: pooled over \
         every closed-loop episode of every seed, with its Wilson 95% interval; `separates` \
         compares that interval with the first run's. Each seed's full report is in \
         `seed-<s>/report.md`.\n\n{}",
        summary.name,
        summary.seeds,
        markdown(&summary)
    );
    write_atomic(&summary.report_path, md.as_bytes())?;
    let json =
        serde_json::to_string_pretty(&summary).map_err(|e| RuntimeError::Report(e.to_string()))?;
    write_atomic(&out.join("seeds.json"), json.as_bytes())?;
    Ok(summary)
}

fn pool(per_seed: &[ExperimentSummary]) -> Result<Vec<SeedRun>> {
    let Some(first) = per_seed.first() else { return Ok(Vec::new()) };
    let mut runs: Vec<SeedRun> = Vec::new();
    for r in &first.runs {
        let mut losses = Vec::new();
        let (mut episodes, mut successes, mut evaluated) = (0, 0, false);
        for s in per_seed {
            let Some(x) = s.runs.iter().find(|x| x.label == r.label) else {
                return Err(RuntimeError::Report(format!("run `{}` missing in a seed", r.label)));
            };
            losses.push(x.final_loss);
            episodes += x.episodes;
            successes += x.successes;
            evaluated |= x.success_rate.is_some();
        }
        let (loss_mean, loss_sd) = mean_sd(&losses);
        let (success, success_ci) = if evaluated && episodes > 0 {
            let ci = wilson(successes as u64, episodes as u64, Z95);
            (Some(successes as f64 / episodes as f64), Some(ci))
        } else {
            (None, None)
        };
        runs.push(SeedRun {
            label: r.label.clone(),
            strategy: r.strategy.clone(),
            losses,
            loss_mean,
            loss_sd,
            episodes,
            successes,
            success,
            success_ci,
            separated_from_first: None,
        });
    }
    let reference = runs.first().and_then(|r| r.success_ci);
    for r in runs.iter_mut().skip(1) {
        r.separated_from_first = reference.zip(r.success_ci).map(|(a, b)| separated(a, b));
    }
    Ok(runs)
}

/// Rows of the pooled table (shared by `seeds.md` and the terminal).
pub fn table_rows(s: &SeedsSummary) -> (Vec<String>, Vec<Vec<String>>) {
    let first = s.runs.first().map_or("-", |r| r.label.as_str());
    let headers = vec![
        "run".to_owned(),
        "strategy".to_owned(),
        "final loss (mean ± sd)".to_owned(),
        "success % [95% CI]".to_owned(),
        "episodes".to_owned(),
        format!("vs {first}"),
    ];
    let rows = s
        .runs
        .iter()
        .map(|r| {
            vec![
                r.label.clone(),
                r.strategy.clone(),
                format!("{:.4} ± {:.4}", r.loss_mean, r.loss_sd),
                r.success.map_or("-".into(), |p| {
                    crate::report::success_cell(p, r.successes, r.episodes)
                }),
                r.episodes.to_string(),
                match r.separated_from_first {
                    Some(true) => "separates".into(),
                    Some(false) => "overlaps".into(),
                    None => "-".into(),
                },
            ]
        })
        .collect();
    (headers, rows)
}

/// The pooled table as aligned text.
pub fn text(s: &SeedsSummary) -> String {
    let (headers, rows) = table_rows(s);
    let h: Vec<&str> = headers.iter().map(String::as_str).collect();
    text_table(&h, &rows)
}

/// The same as markdown.
pub fn markdown(s: &SeedsSummary) -> String {
    let (headers, rows) = table_rows(s);
    let h: Vec<&str> = headers.iter().map(String::as_str).collect();
    markdown_table(&h, &rows)
}
