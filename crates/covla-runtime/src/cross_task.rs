//! The paper's motivating figure: how a policy fine-tuned on one task does on the others.
//!
//! Starting from the experiment's initial policy (after its pretraining stage, if any), one
//! copy is fine-tuned on each client's data alone, centralized on that client, and every copy
//! is evaluated on every client's evaluation batch (the fixed batch and noise seed of the
//! global loss). Row i, column j: the loss on task j of the policy fine-tuned on task i.
//! Large off-diagonal losses are the heterogeneity federated training has to reconcile.

use std::path::PathBuf;

use crate::config::{ExperimentConfig, RunConfig};
use crate::experiment::{
    PRETRAINED_LABEL, RunOptions, client_probes, data_source, global_losses, prepare,
    train_settings, with_pretrained_init,
};
use covla_policies::train::VlaTrainer;
use covla_policies::write_atomic;

use crate::node::SourceSlot;
use crate::{Progress, Result, RuntimeError};

/// The matrix and where it was written.
#[derive(Debug, Clone, serde::Serialize)]
pub struct CrossTask {
    /// Task (client) labels, for rows and columns alike.
    pub tasks: Vec<String>,
    /// `loss[i][j]`: fine-tuned on task i, evaluated on task j.
    pub loss: Vec<Vec<f64>>,
    /// The initial policy's loss on each task (the row before fine-tuning).
    pub initial: Vec<f64>,
    /// Local steps of each fine-tuning.
    pub steps: usize,
    /// `<out>/cross_task`, holding `matrix.json`, `matrix.md`, `cross_task.png` and `.svg`.
    pub dir: PathBuf,
}

/// Builds the matrix for `cfg`, fine-tuning each copy for `steps` steps.
pub fn run(
    cfg: &ExperimentConfig,
    steps: usize,
    progress: &mut dyn FnMut(Progress),
) -> Result<CrossTask> {
    if steps == 0 {
        return Err(RuntimeError::Config("the cross-task matrix needs at least 1 step".into()));
    }
    covla_policies::nn::set_num_threads(cfg.runtime.threads.max(1));
    let staged = with_pretrained_init(cfg, &RunOptions::default(), progress)?;
    let cfg = staged.as_ref();
    let prep = prepare(cfg, progress)?;
    let run = RunConfig::centralized(Some(PRETRAINED_LABEL.to_owned()));
    let device = prep.devices.first().copied().unwrap_or_default();
    let host_norm = prep.data.host_normalizer(&prep.model.host_modes()?)?;
    let n = prep.data.clients.len();
    let probes = client_probes(cfg, &prep, &host_norm, device)?;
    let initial = global_losses(&prep.model.initial_policy(cfg, &run, device)?, &probes)?;
    let mut loss = Vec::new();
    for i in 0..n {
        progress(Progress::Phase(format!(
            "cross-task: fine-tuning on {} ({}/{n}), {steps} steps",
            prep.data.clients[i].label,
            i + 1
        )));
        let src = data_source(cfg, &prep, &host_norm, Some(i), device)?;
        let settings = train_settings(cfg, steps, cfg.seed);
        let policy = prep.model.initial_policy(cfg, &run, device)?;
        let mut trainer = VlaTrainer::new(policy, SourceSlot(Some(src)), settings);
        for _ in 0..steps {
            trainer.train_step(1.0, None)?;
        }
        loss.push(global_losses(&trainer.policy, &probes)?);
    }
    let tasks: Vec<String> = prep.data.clients.iter().map(|c| c.label.clone()).collect();
    let dir = cfg.out_dir().join("cross_task");
    std::fs::create_dir_all(&dir).map_err(|e| RuntimeError::io(&dir, e))?;
    let out = CrossTask { tasks, loss, initial, steps, dir: dir.clone() };
    write(&out)?;
    Ok(out)
}

/// Short column names: `t0`, `t1`, ... (the task strings are sentences).
fn short(i: usize) -> String {
    format!("t{i}")
}

impl CrossTask {
    /// The matrix as a table: the header (`first` then `t0`, `t1`, ...) and one row per
    /// fine-tuned copy, losses to three decimals.
    pub fn table(&self, first: &str) -> (Vec<String>, Vec<Vec<String>>) {
        let mut headers = vec![first.to_owned()];
        headers.extend((0..self.tasks.len()).map(short));
        let row = |name: String, values: &[f64]| {
            let mut r = vec![name];
            r.extend(values.iter().map(|v| format!("{v:.3}")));
            r
        };
        let rows = self.loss.iter().enumerate().map(|(i, l)| row(short(i), l)).collect();
        (headers, rows)
    }
}

fn write(m: &CrossTask) -> Result<()> {
    let report = |e: covla_report::ReportError| RuntimeError::Report(e.to_string());
    let cols: Vec<String> = (0..m.tasks.len()).map(short).collect();
    covla_report::heatmap::Heatmap {
        title: format!("Loss after fine-tuning on one task alone ({} steps)", m.steps),
        row_label: "fine-tuned on".into(),
        col_label: "evaluated on".into(),
        rows: cols.clone(),
        cols,
        values: m.loss.clone(),
    }
    .save(&m.dir.join("cross_task.png"), &m.dir.join("cross_task.svg"))
    .map_err(report)?;
    let json = serde_json::to_string_pretty(m).map_err(|e| RuntimeError::Report(e.to_string()))?;
    write_atomic(&m.dir.join("matrix.json"), json.as_bytes())?;
    let (headers, mut rows) = m.table("fine-tuned on \\ evaluated on");
    let mut initial = vec!["(initial policy)".to_owned()];
    initial.extend(m.initial.iter().map(|v| format!("{v:.3}")));
    rows.insert(0, initial);
    let mut md = format!(
        "# Cross-task loss\n\nEach row: the initial policy fine-tuned for {} steps on one \
         task's data alone; each column: its loss on a task's evaluation batch.\n\n",
        m.steps
    );
    let header_refs: Vec<&str> = headers.iter().map(String::as_str).collect();
    md.push_str(&covla_report::markdown_table(&header_refs, &rows));
    md.push_str("\n\nTasks:\n\n");
    for (i, t) in m.tasks.iter().enumerate() {
        md.push_str(&format!("- {}: {t}\n", short(i)));
    }
    md.push_str("\n![cross-task loss](cross_task.png)\n");
    Ok(write_atomic(&m.dir.join("matrix.md"), md.as_bytes())?)
}
