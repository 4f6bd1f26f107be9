//! The v2.1 layout: `meta/tasks.jsonl`, `meta/episodes.jsonl`, `meta/episodes_stats.jsonl`,
//! one data parquet and one mp4 per episode.

use std::collections::BTreeMap;
use std::path::Path;

use serde_json::Value;

use crate::error::{DataError, Result};
use crate::meta::{Episode, EpisodeVideo, Info, Stats, stats_from_json};

fn read_jsonl(path: &Path) -> Result<Vec<Value>> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        if e.kind() == std::io::ErrorKind::NotFound {
            DataError::MissingFile { path: path.to_path_buf(), what: "v2.1 jsonl metadata".into() }
        } else {
            DataError::io(path, e)
        }
    })?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|e| DataError::Json {
                path: path.to_path_buf(),
                reason: format!("line {}: {e}", i + 1),
            })
        })
        .collect()
}

fn field_i64(path: &Path, v: &Value, k: &str, line: usize) -> Result<i64> {
    v.get(k).and_then(Value::as_i64).ok_or_else(|| DataError::Json {
        path: path.to_path_buf(),
        reason: format!("line {}: missing integer `{k}`", line + 1),
    })
}

/// Reads tasks and episodes of a v2.1 dataset; row ranges follow the episode order.
pub fn read_tasks_and_episodes(
    root: &Path,
    info: &Info,
) -> Result<(BTreeMap<i64, String>, Vec<Episode>)> {
    let meta = root.join("meta");
    let tpath = meta.join("tasks.jsonl");
    for name in ["tasks.jsonl", "episodes_stats.jsonl", "episodes.jsonl"] {
        crate::meta::resolve_inside(root, &meta.join(name), &format!("meta/{name}"))?;
    }
    let mut tasks = BTreeMap::new();
    for (i, v) in read_jsonl(&tpath)?.iter().enumerate() {
        let idx = field_i64(&tpath, v, "task_index", i)?;
        let task = v.get("task").and_then(Value::as_str).ok_or_else(|| DataError::Json {
            path: tpath.clone(),
            reason: format!("line {}: missing string `task`", i + 1),
        })?;
        tasks.insert(idx, task.to_string());
    }
    let spath = meta.join("episodes_stats.jsonl");
    let mut ep_stats: BTreeMap<i64, Stats> = BTreeMap::new();
    if spath.is_file() {
        for (i, v) in read_jsonl(&spath)?.iter().enumerate() {
            let idx = field_i64(&spath, v, "episode_index", i)?;
            if let Some(s) = v.get("stats") {
                ep_stats.insert(idx, stats_from_json(&spath, s)?);
            }
        }
    }
    let epath = meta.join("episodes.jsonl");
    let mut rows = Vec::new();
    for (i, v) in read_jsonl(&epath)?.iter().enumerate() {
        let idx = field_i64(&epath, v, "episode_index", i)?;
        let length = field_i64(&epath, v, "length", i)?;
        let ep_tasks = v
            .get("tasks")
            .and_then(Value::as_array)
            .map(|a| a.iter().filter_map(Value::as_str).map(str::to_string).collect())
            .unwrap_or_default();
        rows.push((idx, length, ep_tasks));
    }
    rows.sort_by_key(|r| r.0);
    let chunks = info.chunks_size.max(1) as i64;
    let mut episodes = Vec::with_capacity(rows.len());
    let mut from = 0usize;
    for (idx, length, ep_tasks) in rows {
        let length = usize::try_from(length).map_err(|_| DataError::Json {
            path: epath.clone(),
            reason: format!("episode {idx}: negative length"),
        })?;
        let videos = info
            .video_keys()
            .into_iter()
            .map(|k| {
                (
                    k,
                    EpisodeVideo {
                        chunk_index: idx / chunks,
                        file_index: idx,
                        from_timestamp: 0.0,
                        to_timestamp: length as f64 / info.fps,
                    },
                )
            })
            .collect();
        episodes.push(Episode {
            episode_index: idx,
            tasks: ep_tasks,
            length,
            data_chunk_index: idx / chunks,
            data_file_index: idx,
            dataset_from_index: from,
            dataset_to_index: from + length,
            videos,
            stats: ep_stats.remove(&idx),
        });
        from += length;
    }
    Ok((tasks, episodes))
}
