//! The experiment's report: a markdown page with the results table and the plots, and the
//! plots themselves (PNG + SVG) from the runs' JSONL metrics.

use std::path::{Path, PathBuf};

use covla_report::{markdown_table, metric_chart, read_jsonl};

use crate::config::ExperimentConfig;
use covla_policies::write_atomic;

use crate::experiment::RunSummary;
use crate::{Result, RuntimeError};

/// Rows of the results table (shared by the report and the terminal).
pub fn table_rows(
    runs: &[RunSummary],
    random: Option<f64>,
) -> (Vec<&'static str>, Vec<Vec<String>>) {
    let mut headers = vec![
        "run",
        "strategy",
        "rounds",
        "plateau",
        "final loss",
        "success % [95% CI]",
        "MB up",
        "train s",
    ];
    // Privacy spent, when a run has it: ε over the whole run at its δ.
    let private = runs.iter().any(|r| r.metrics.contains_key("dp_epsilon"));
    if private {
        headers.push("ε (δ)");
    }
    let mut rows: Vec<Vec<String>> = runs
        .iter()
        .map(|r| {
            vec![
                r.label.clone(),
                r.strategy.clone(),
                r.rounds.to_string(),
                r.metrics.get("plateau_round").map_or("-".into(), |k| format!("{k:.0}")),
                format!("{:.4}", r.final_loss),
                r.success_rate.map_or("-".into(), |s| success_cell(s, r.successes, r.episodes)),
                format!("{:.1}", r.bytes_up as f64 / 1e6),
                format!("{:.0}", r.train_seconds),
            ]
            .into_iter()
            .chain(private.then(|| {
                match (r.metrics.get("dp_epsilon"), r.metrics.get("dp_delta")) {
                    (Some(e), Some(d)) if e.is_finite() => format!("{e:.2} ({d:.0e})"),
                    (Some(_), Some(d)) => format!("∞ ({d:.0e})"),
                    _ => "-".into(),
                }
            }))
            .collect()
        })
        .collect();
    if let Some(s) = random {
        rows.push(vec![
            "random".into(),
            "-".into(),
            "-".into(),
            "-".into(),
            "-".into(),
            format!("{:.1}", 100.0 * s),
            "-".into(),
            "-".into(),
        ]);
        if private {
            rows.iter_mut().last().into_iter().for_each(|row| row.push("-".into()));
        }
    }
    (headers, rows)
}

/// The paper's plateau rule: the global loss changed by less than this fraction of itself.
pub const PLATEAU_TOLERANCE: f64 = 0.05;

/// The first round (from 1) whose global loss differs from the previous round's by less
/// than `tol` of the previous value (the paper's "rounds to plateau"); None if none does.
pub fn plateau_round(losses: &[f64], tol: f64) -> Option<usize> {
    losses
        .windows(2)
        .position(|w| {
            w[0].is_finite() && w[1].is_finite() && (w[1] - w[0]).abs() < tol * w[0].abs()
        })
        .map(|i| i + 2)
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
    // A row without rounds (the pretrained policy as it is) has no curve.
    for r in runs.iter().filter(|r| r.rounds > 0) {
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
        let mut chart = metric_chart(&records, metric, title, log);
        if metric == "global_loss" {
            // Each run's plateau (the table's rule) as a dot on its curve.
            for s in &mut chart.series {
                let ys: Vec<f64> = s.points.iter().map(|p| p.1).collect();
                if let Some(x) = plateau_round(&ys, PLATEAU_TOLERANCE)
                    .and_then(|k| s.points.get(k - 1).map(|p| p.0))
                {
                    s.marker = Some(x);
                    s.label = format!("{} (plateau: round {x})", s.label);
                }
            }
        }
        let report = |e: covla_report::ReportError| RuntimeError::Report(e.to_string());
        chart.save_png(&plots.join(format!("{metric}.png")), 900, 560).map_err(report)?;
        chart.save_svg(&plots.join(format!("{metric}.svg")), 900, 560).map_err(report)?;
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
    if runs.iter().any(|r| r.strategy == "centralized") {
        use crate::config::Budget;
        md.push_str(&format!(
            "Centralized budget: {}.\n\n",
            match (cfg.train.centralized_steps, cfg.train.budget) {
                (Some(s), _) => format!("{s} steps (`train.centralized_steps`)"),
                (None, Budget::EqualSamples) =>
                    "equal samples (rounds x local steps x clients)".to_owned(),
                (None, Budget::EqualDepth) =>
                    "equal sequential depth (rounds x local steps)".to_owned(),
            }
        ));
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_plateau_is_the_first_round_changing_less_than_the_tolerance() {
        // Changes: -50%, -20%, -4% (round 4 plateaus), -1%.
        let l = [2.0, 1.0, 0.8, 0.768, 0.76];
        assert_eq!(plateau_round(&l, 0.05), Some(4));
        assert_eq!(plateau_round(&l, 0.001), None);
        assert_eq!(plateau_round(&[1.0], 0.05), None);
        assert_eq!(plateau_round(&[1.0, f64::NAN, 1.0], 0.05), None);
    }
}
