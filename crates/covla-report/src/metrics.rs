//! Per-round metrics of a training run as JSON Lines: one object per line,
//! `{"run":"co_vla","round":3,"step":120,"wall_s":41.5,"loss":0.25,...}`, non-finite values as
//! `null`. Each line is flushed as it is written, so a crash loses at most the line in flight;
//! [`MetricsLog::resume`] then cuts the file back to the last checkpointed round.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// Keys every line carries; a metric may not reuse them.
pub const RESERVED_KEYS: [&str; 4] = ["run", "round", "step", "wall_s"];

/// Errors while writing or reading a metrics log.
#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    /// A file operation failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A line is not a valid record.
    #[error("{path}:{line}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// A metric is named like one of the fixed fields.
    #[error("metric name `{0}` is reserved (run, round, step and wall_s are fixed fields)")]
    ReservedKey(String),
}

/// One round's metrics.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    /// Run name, e.g. "co_vla" or "fedavg".
    pub run: String,
    /// Federated round.
    pub round: u64,
    /// Optimizer steps so far.
    pub step: u64,
    /// Seconds since the run started.
    pub wall_s: f64,
    /// Metric values by name (NaN where the log holds null).
    pub values: BTreeMap<String, f64>,
}

impl Record {
    /// A value by name, including the fixed numeric fields `round`, `step` and `wall_s`.
    pub fn get(&self, key: &str) -> Option<f64> {
        match key {
            // Rounds and steps are far below 2^53, so the conversion is exact in practice.
            "round" => Some(self.round as f64),
            "step" => Some(self.step as f64),
            "wall_s" => Some(self.wall_s),
            _ => self.values.get(key).copied(),
        }
    }

    /// The record as one JSON line (without the newline).
    pub fn to_json_line(&self) -> Result<String, MetricsError> {
        if let Some(k) = self.values.keys().find(|k| RESERVED_KEYS.contains(&k.as_str())) {
            return Err(MetricsError::ReservedKey(k.clone()));
        }
        // Written by hand rather than through a serde_json map so the fixed fields come first.
        let mut line = format!(
            "{{\"run\":{},\"round\":{},\"step\":{},\"wall_s\":{}",
            json_string(&self.run),
            self.round,
            self.step,
            json_number(self.wall_s)
        );
        for (k, v) in &self.values {
            line.push(',');
            line.push_str(&json_string(k));
            line.push(':');
            line.push_str(&json_number(*v));
        }
        line.push('}');
        Ok(line)
    }

    /// Parses one JSON line; the error message names the offending field.
    pub fn from_json_line(line: &str) -> Result<Self, String> {
        let value: serde_json::Value = serde_json::from_str(line).map_err(|e| e.to_string())?;
        let serde_json::Value::Object(map) = value else {
            return Err("expected a JSON object".into());
        };
        let int = |key: &str| {
            map.get(key)
                .ok_or_else(|| format!("missing `{key}`"))?
                .as_u64()
                .ok_or_else(|| format!("`{key}` is not a non-negative integer"))
        };
        let run = map
            .get("run")
            .ok_or("missing `run`")?
            .as_str()
            .ok_or("`run` is not a string")?
            .to_string();
        let (round, step) = (int("round")?, int("step")?);
        let wall_s = number(map.get("wall_s").ok_or("missing `wall_s`")?, "wall_s")?;
        let mut values = BTreeMap::new();
        for (k, v) in &map {
            if !RESERVED_KEYS.contains(&k.as_str()) {
                values.insert(k.clone(), number(v, k)?);
            }
        }
        Ok(Self { run, round, step, wall_s, values })
    }
}

fn number(v: &serde_json::Value, key: &str) -> Result<f64, String> {
    match v {
        serde_json::Value::Null => Ok(f64::NAN),
        serde_json::Value::Number(n) => n.as_f64().ok_or_else(|| format!("`{key}` is not an f64")),
        _ => Err(format!("`{key}` is neither a number nor null")),
    }
}

fn json_string(s: &str) -> String {
    // Serialising a &str cannot fail; the fallback only keeps this function total.
    serde_json::to_string(s).unwrap_or_else(|_| "\"\"".into())
}

fn json_number(v: f64) -> String {
    if v.is_finite() {
        // serde_json prints the shortest string that round-trips.
        serde_json::Number::from_f64(v).map_or_else(|| "null".into(), |n| n.to_string())
    } else {
        "null".into()
    }
}

/// Appends records to a JSONL file, one flushed line per record.
#[derive(Debug)]
pub struct MetricsLog {
    path: PathBuf,
    out: BufWriter<File>,
}

impl MetricsLog {
    /// Starts an empty log at `path` (creating parent directories, replacing any old file).
    pub fn create(path: &Path) -> Result<Self, MetricsError> {
        create_parent(path)?;
        let file = File::create(path).map_err(|source| io(path, source))?;
        Ok(Self { path: path.to_path_buf(), out: BufWriter::new(file) })
    }

    /// Reopens the log of a run resumed from the checkpoint of `upto_round`.
    ///
    /// Lines with `round <= upto_round` are kept; later ones, written after that checkpoint by a
    /// run that then crashed, are dropped, as is an unterminated last line (a crash mid-write).
    /// The file is rewritten through a temporary sibling and a rename, so a crash during resume
    /// leaves either the old or the new file. A missing file starts an empty log.
    pub fn resume(path: &Path, upto_round: u64) -> Result<Self, MetricsError> {
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Self::create(path),
            Err(source) => return Err(io(path, source)),
        };
        let mut kept = String::with_capacity(text.len());
        let lines: Vec<&str> = text.split_inclusive('\n').collect();
        for (i, raw) in lines.iter().enumerate() {
            let body = raw.trim_end_matches(['\n', '\r']);
            if body.trim().is_empty() {
                continue;
            }
            let record = match Record::from_json_line(body) {
                Ok(r) => r,
                Err(_) if i + 1 == lines.len() && !raw.ends_with('\n') => break,
                Err(message) => return Err(parse(path, i + 1, message)),
            };
            if record.round <= upto_round {
                kept.push_str(body);
                kept.push('\n');
            }
        }
        covla_fs::write(path, kept.as_bytes()).map_err(|source| io(path, source))?;
        let file = OpenOptions::new().append(true).open(path).map_err(|source| io(path, source))?;
        Ok(Self { path: path.to_path_buf(), out: BufWriter::new(file) })
    }

    /// The log file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends one record as a line and flushes it.
    pub fn log(&mut self, record: &Record) -> Result<(), MetricsError> {
        let mut line = record.to_json_line()?;
        line.push('\n');
        let path = &self.path;
        self.out.write_all(line.as_bytes()).map_err(|source| io(path, source))?;
        self.out.flush().map_err(|source| io(path, source))
    }
}

/// Reads every record of a JSONL metrics file (blank lines are skipped).
pub fn read_jsonl(path: &Path) -> Result<Vec<Record>, MetricsError> {
    let text = std::fs::read_to_string(path).map_err(|source| io(path, source))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| Record::from_json_line(l).map_err(|m| parse(path, i + 1, m)))
        .collect()
}

fn io(path: &Path, source: std::io::Error) -> MetricsError {
    MetricsError::Io { path: path.to_path_buf(), source }
}

fn parse(path: &Path, line: usize, message: String) -> MetricsError {
    MetricsError::Parse { path: path.to_path_buf(), line, message }
}

fn create_parent(path: &Path) -> Result<(), MetricsError> {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => {
            std::fs::create_dir_all(p).map_err(|source| io(p, source))
        }
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("covla-metrics-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        dir
    }

    fn rec(round: u64, loss: f64) -> Record {
        Record {
            run: "co_vla".into(),
            round,
            step: round * 10,
            wall_s: 1.5 * round as f64,
            values: [("loss".to_string(), loss), ("acc".to_string(), 0.5)].into(),
        }
    }

    #[test]
    fn line_format_is_exact() {
        let mut r = rec(3, 0.25);
        r.values.insert("bad".into(), f64::INFINITY);
        r.run = "a\"b".into();
        assert_eq!(
            r.to_json_line().unwrap(),
            r#"{"run":"a\"b","round":3,"step":30,"wall_s":4.5,"acc":0.5,"bad":null,"loss":0.25}"#
        );
        r.values.insert("step".into(), 1.0);
        assert!(matches!(r.to_json_line(), Err(MetricsError::ReservedKey(k)) if k == "step"));
    }

    #[test]
    fn writes_reads_and_resumes() {
        let dir = tmp("resume");
        let path = dir.join("sub/metrics.jsonl");
        let mut log = MetricsLog::create(&path).unwrap();
        for r in 1..=5 {
            log.log(&rec(r, 1.0 / r as f64)).unwrap();
        }
        drop(log);
        // Simulate a crash mid-write of round 6.
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(br#"{"run":"co_vla","round":6,"st"#).unwrap();
        drop(f);

        let mut log = MetricsLog::resume(&path, 3).unwrap();
        log.log(&rec(4, f64::NAN)).unwrap();
        drop(log);
        let back = read_jsonl(&path).unwrap();
        assert_eq!(back.iter().map(|r| r.round).collect::<Vec<_>>(), vec![1, 2, 3, 4]);
        assert_eq!(back[1], rec(2, 0.5));
        assert!(back[3].values["loss"].is_nan());
        let leftovers: Vec<_> = std::fs::read_dir(path.parent().unwrap()).unwrap().collect();
        assert_eq!(leftovers.len(), 1, "the temp file must be renamed away");

        let fresh = dir.join("missing.jsonl");
        MetricsLog::resume(&fresh, 7).unwrap();
        assert!(read_jsonl(&fresh).unwrap().is_empty());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn errors_name_file_and_line() {
        let dir = tmp("bad");
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("m.jsonl");
        let good = rec(1, 0.5).to_json_line().unwrap();
        let cases = [
            ("{not json", "m.jsonl:2:"),
            (r#"{"run":"x","round":-1,"step":0,"wall_s":0}"#, "`round` is not a non-negative"),
            (r#"{"run":"x","round":1,"step":0}"#, "missing `wall_s`"),
            (r#"{"run":"x","round":1,"step":0,"wall_s":0,"loss":"a"}"#, "`loss` is neither"),
            ("[1,2]", "expected a JSON object"),
        ];
        for (line, want) in cases {
            std::fs::write(&path, format!("{good}\n{line}\n")).unwrap();
            let err = read_jsonl(&path).unwrap_err();
            let text = err.to_string();
            assert!(matches!(err, MetricsError::Parse { line: 2, .. }), "{text}");
            assert!(text.contains(want) && text.contains("m.jsonl"), "{text}");
            // A malformed line that is not an unterminated tail is an error for resume too.
            assert!(MetricsLog::resume(&path, 10).is_err());
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
