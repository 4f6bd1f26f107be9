//! The experiment's report: a markdown page with the results table and the plots, and the
//! plots themselves (PNG + SVG) from the runs' JSONL metrics.

use std::path::{Path, PathBuf};

use covla_report::{markdown_table, plot_metric, read_jsonl};

use crate::config::ExperimentConfig;
use covla_policies::write_atomic;

use crate::experiment::RunSummary;
use crate::{Result, RuntimeError};

/// Rows of the results table (shared by the report and the terminal).
pub fn table_rows(
    runs: &[RunSummary],
    random: Option<f64>,
) -> (Vec<&'static str>, Vec<Vec<String>>) {
    let headers =
        vec!["run", "strategy", "rounds", "final loss", "success % [95% CI]", "MB up", "train s"];
    let mut rows: Vec<Vec<String>> = runs
        .iter()
        .map(|r| {
            vec![
                r.label.clone(),
                r.strategy.clone(),
                r.rounds.to_string(),
                format!("{:.4}", r.final_loss),
                r.success_rate.map_or("-".into(), |s| success_cell(s, r.successes, r.episodes)),
                format!("{:.1}", r.bytes_up as f64 / 1e6),
                format!("{:.0}", r.train_seconds),
            ]
        })
        .collect();
    if let Some(s) = random {
        rows.push(vec![
            "random".into(),
            "-".into(),
            "-".into(),
            "-".into(),
            format!("{:.1}", 100.0 * s),
            "-".into(),
            "-".into(),
        ]);
    }
    (headers, rows)
}

/// A success rate with its Wilson 95% interval over the episodes behind it.
pub fn success_cell(rate: f64, successes: usize, episodes: usize) -> String {
    if episodes == 0 {
        return format!("{:.1}", 100.0 * rate);
    }
    let (lo, hi) =
        covla_report::stats::wilson(successes as u64, episodes as u64, covla_report::stats::Z95);
    format!("{:.1} [{:.1}, {:.1}]", 100.0 * rate, 100.0 * lo, 100.0 * hi)
}

/// Writes `report.md` and the plots into `out`; returns the report's path.
pub fn write_report(
    cfg: &ExperimentConfig,
    out: &Path,
    runs: &[RunSummary],
    random: Option<f64>,
) -> Result<PathBuf> {
    let mut records = Vec::new();
    for r in runs {
        let p = out.join("runs").join(&r.label).join("metrics.jsonl");
        records.extend(read_jsonl(&p).map_err(|e| RuntimeError::Report(e.to_string()))?);
    }
    let plots = out.join("plots");
    std::fs::create_dir_all(&plots).map_err(|e| RuntimeError::io(&plots, e))?;
    let mut images = Vec::new();
    for (metric, title, log) in [
        ("global_loss", "Flow-matching loss of the global model on the clients' data", true),
        ("dual_residual", "Co-VLA dual residual rho*sqrt(N)*||z(k+1) - z(k)||", true),
        ("mean_consensus_gap", "Co-VLA consensus gap mean ||x_i - z||", true),
    ] {
        if !records.iter().any(|r| r.values.get(metric).is_some_and(|v| v.is_finite() && *v > 0.0))
        {
            continue;
        }
        let png = plots.join(format!("{metric}.png"));
        plot_metric(&records, metric, title, log, &png, &plots.join(format!("{metric}.svg")))
            .map_err(|e| RuntimeError::Report(e.to_string()))?;
        images.push(metric);
    }
    let (headers, rows) = table_rows(runs, random);
    let mut md = format!("# {}\n\n", cfg.name);
    md.push_str(&format!(
        "Data: {} ({} clients, {} episodes per task), {} rounds x {} local steps, batch {}, seed {}.\n\n",
        match cfg.data.source {
            crate::config::DataSource::Tabletop => format!("tabletop {} suite", cfg.data.suite.name()),
            crate::config::DataSource::Lerobot => "LeRobot dataset".into(),
        },
        cfg.data.clients.map_or("all".into(), |c| c.to_string()),
        cfg.data.episodes_per_task,
        cfg.federation.rounds,
        cfg.federation.local_steps,
        cfg.train.batch_size,
        cfg.seed
    ));
    if cfg.eval.episodes_per_task > 0 {
        md.push_str(&format!(
            "Closed-loop success: {} episodes per task, evaluation seed {}.\n\n",
            cfg.eval.episodes_per_task, cfg.eval.seed
        ));
    }
    md.push_str(&markdown_table(&headers, &rows));
    md.push('\n');
    for m in images {
        md.push_str(&format!("\n![{m}](plots/{m}.png)\n"));
    }
    let tasks: Vec<&str> =
        runs.iter().flat_map(|r| r.task_success.iter().map(|(t, _)| t.as_str())).collect();
    if !tasks.is_empty() {
        let mut ids: Vec<&str> = tasks.clone();
        ids.sort_unstable();
        ids.dedup();
        let mut h = vec!["task"];
        h.extend(runs.iter().map(|r| r.label.as_str()));
        let rows: Vec<Vec<String>> = ids
            .iter()
            .map(|id| {
                let mut row = vec![(*id).to_string()];
                for r in runs {
                    row.push(
                        r.task_success
                            .iter()
                            .find(|(t, _)| t == id)
                            .map_or("-".into(), |(_, s)| format!("{:.0}", 100.0 * s)),
                    );
                }
                row
            })
            .collect();
        md.push_str("\n## Success per task (%)\n\n");
        md.push_str(&markdown_table(&h, &rows));
    }
    let path = out.join("report.md");
    write_atomic(&path, md.as_bytes())?;
    Ok(path)
}
