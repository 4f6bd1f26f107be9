//! Run checkpoints: the server's strategy state and every client's state (strategy halves,
//! local parameters, optimiser moments, data position), one safetensors file each, plus a
//! small JSON of counters. A checkpoint is written into a temporary sibling folder and swapped
//! in by renames, so a crash at any moment leaves the previous checkpoint or the new one.

use std::path::{Path, PathBuf};

use covla_fed::StrategyState;
use covla_params::st;
use serde::{Deserialize, Serialize};

use crate::{Result, RuntimeError};

/// Everything a resumed run needs.
#[derive(Debug, Clone)]
pub struct Checkpoint {
    /// Run label (a checkpoint of another run is refused).
    pub label: String,
    /// Rounds completed.
    pub round: usize,
    /// Server strategy state.
    pub server: StrategyState,
    /// Client states, by index.
    pub clients: Vec<StrategyState>,
    /// Bytes sent so far.
    pub bytes_down: u64,
    /// Bytes received so far.
    pub bytes_up: u64,
    /// Training seconds so far.
    pub wall_s: f64,
}

#[derive(Debug, Serialize, Deserialize)]
struct Meta {
    format: u32,
    label: String,
    round: usize,
    clients: usize,
    bytes_down: u64,
    bytes_up: u64,
    wall_s: f64,
}

const META: &str = "checkpoint.json";

/// Whether `dir` holds a checkpoint.
pub fn exists(dir: &Path) -> bool {
    dir.join(META).is_file()
}

fn write_state(path: &Path, s: &StrategyState) -> Result<()> {
    let (set, meta) = s.flatten()?;
    st::save(&set, &meta, path)?;
    Ok(())
}

fn read_state(path: &Path) -> Result<StrategyState> {
    let (set, meta) =
        st::load(path).map_err(|e| RuntimeError::Checkpoint(format!("{}: {e}", path.display())))?;
    Ok(StrategyState::unflatten(&set, &meta)?)
}

fn sibling(dir: &Path, tag: &str) -> PathBuf {
    let name = dir.file_name().map(|f| f.to_string_lossy().to_string()).unwrap_or_default();
    dir.with_file_name(format!(".{name}.{tag}-{}", std::process::id()))
}

/// Writes `ck` as the checkpoint in `dir` (replacing any previous one).
pub fn save(dir: &Path, ck: &Checkpoint) -> Result<()> {
    let tmp = sibling(dir, "partial");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| RuntimeError::io(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| RuntimeError::io(&tmp, e))?;
    write_state(&tmp.join("server.safetensors"), &ck.server)?;
    for (i, c) in ck.clients.iter().enumerate() {
        write_state(&tmp.join(format!("client_{i:04}.safetensors")), c)?;
    }
    let meta = Meta {
        format: 1,
        label: ck.label.clone(),
        round: ck.round,
        clients: ck.clients.len(),
        bytes_down: ck.bytes_down,
        bytes_up: ck.bytes_up,
        wall_s: ck.wall_s,
    };
    let text =
        serde_json::to_string_pretty(&meta).map_err(|e| RuntimeError::Checkpoint(e.to_string()))?;
    std::fs::write(tmp.join(META), text).map_err(|e| RuntimeError::io(&tmp, e))?;
    if dir.exists() {
        let old = sibling(dir, "old");
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(|e| RuntimeError::io(&old, e))?;
        }
        std::fs::rename(dir, &old).map_err(|e| RuntimeError::io(dir, e))?;
        std::fs::rename(&tmp, dir).map_err(|e| RuntimeError::io(dir, e))?;
        std::fs::remove_dir_all(&old).map_err(|e| RuntimeError::io(&old, e))?;
    } else {
        std::fs::rename(&tmp, dir).map_err(|e| RuntimeError::io(dir, e))?;
    }
    Ok(())
}

/// Reads the checkpoint in `dir`, checking it belongs to run `label` with `clients` clients.
pub fn load(dir: &Path, label: &str, clients: usize) -> Result<Checkpoint> {
    let mp = dir.join(META);
    let text = std::fs::read_to_string(&mp).map_err(|e| RuntimeError::io(&mp, e))?;
    let meta: Meta = serde_json::from_str(&text)
        .map_err(|e| RuntimeError::Checkpoint(format!("{}: {e}", mp.display())))?;
    if meta.format != 1 {
        return Err(RuntimeError::Checkpoint(format!(
            "{}: format {} unknown",
            mp.display(),
            meta.format
        )));
    }
    if meta.label != label || meta.clients != clients {
        return Err(RuntimeError::Checkpoint(format!(
            "{} is run `{}` with {} clients, not `{label}` with {clients}",
            dir.display(),
            meta.label,
            meta.clients
        )));
    }
    let server = read_state(&dir.join("server.safetensors"))?;
    let clients = (0..clients)
        .map(|i| read_state(&dir.join(format!("client_{i:04}.safetensors"))))
        .collect::<Result<Vec<_>>>()?;
    Ok(Checkpoint {
        label: meta.label,
        round: meta.round,
        server,
        clients,
        bytes_down: meta.bytes_down,
        bytes_up: meta.bytes_up,
        wall_s: meta.wall_s,
    })
}
