//! A training run's reporting end to end: log rounds to JSONL and TensorBoard, crash, resume from
//! a checkpoint, then read everything back into a table and a plot.
#![allow(clippy::unwrap_used)]

use std::collections::BTreeMap;
use std::path::PathBuf;

use covla_report::{
    EventWriter, MetricsLog, Record, markdown_table, plot_metric, read_events, read_jsonl,
};

fn record(run: &str, round: u64) -> Record {
    // Closed forms, so the values read back can be checked independently of the writer.
    let loss = 2.0 * 0.5f64.powf(round as f64);
    let values = BTreeMap::from([("loss".to_string(), loss), ("lr".to_string(), 1e-4)]);
    Record { run: run.into(), round, step: round * 8, wall_s: round as f64 * 0.5, values }
}

#[test]
fn crash_resume_and_report() {
    // Kept under target/tmp so the event files can be opened in TensorBoard by hand.
    let root = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("covla-report-run-log");
    let _ = std::fs::remove_dir_all(&root);
    let mut all = Vec::new();
    for run in ["co_vla", "fedavg"] {
        let jsonl = root.join(run).join("metrics.jsonl");
        let mut log = MetricsLog::create(&jsonl).unwrap();
        let mut tb = EventWriter::create(&root.join("tb").join(run)).unwrap();
        for round in 1..=6 {
            let r = record(run, round);
            log.log(&r).unwrap();
            let pairs: Vec<(&str, f64)> = r.values.iter().map(|(k, v)| (k.as_str(), *v)).collect();
            tb.add_scalars(r.round, &pairs).unwrap();
        }
        tb.flush().unwrap();
        drop(log);
        // The last checkpoint was round 4: rounds 5 and 6 are redone after the resume.
        let mut log = MetricsLog::resume(&jsonl, 4).unwrap();
        for round in 5..=8 {
            log.log(&record(run, round)).unwrap();
        }
        let back = read_jsonl(&jsonl).unwrap();
        assert_eq!(back.iter().map(|r| r.round).collect::<Vec<_>>(), (1..=8).collect::<Vec<_>>());
        assert_eq!(back[6], record(run, 7));

        let events = read_events(tb.path()).unwrap();
        let losses: Vec<(i64, f32)> =
            events.iter().filter(|e| e.tag == "loss").map(|e| (e.step, e.value)).collect();
        let want: Vec<(i64, f32)> =
            (1..=6).map(|r| (r, (2.0 * 0.5f64.powi(r as i32)) as f32)).collect();
        assert_eq!(losses, want);
        all.extend(back);
    }

    let rows: Vec<Vec<String>> = all
        .iter()
        .filter(|r| r.round == 8)
        .map(|r| vec![r.run.clone(), r.step.to_string(), format!("{:.4}", r.values["loss"])])
        .collect();
    let table = markdown_table(&["run", "step", "loss"], &rows);
    assert_eq!(
        table,
        "| run    | step |   loss |\n| ------ | ---: | -----: |\n\
         | co_vla |   64 | 0.0078 |\n| fedavg |   64 | 0.0078 |\n"
    );

    let (png, svg) = (root.join("loss.png"), root.join("loss.svg"));
    plot_metric(&all, "loss", "training loss", true, &png, &svg).unwrap();
    assert!(std::fs::read_to_string(&svg).unwrap().contains("fedavg"));
}
