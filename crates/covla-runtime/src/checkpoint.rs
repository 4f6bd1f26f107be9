//! Run checkpoints: the server's strategy state and every client's state (strategy halves,
//! local parameters, optimiser moments, data position), one safetensors file each, plus a
//! small JSON of counters.
//!
//! A checkpoint folder holds generations (`round-000012-<unique>/`) and a pointer file (`CURRENT`)
//! naming the one in force. A save writes the new generation under a temporary name, fsyncs
//! every file and the folder, renames it into place, then replaces `CURRENT` atomically (a
//! temporary file, fsync, rename, fsync of the folder) and only then deletes older
//! generations. A crash or a full disk at any step leaves `CURRENT` naming a complete
//! generation: the previous one or the new one. [`probe`] refuses a folder that holds state
//! but no valid pointer, so `--resume` never silently starts over.

use std::collections::BTreeMap;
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
    /// A deployment's record of each client's last aggregated upload (client index to hub
    /// round), so that a resumed server still tells each client which of its states to start
    /// from; empty in a simulation.
    pub client_rounds: BTreeMap<usize, u64>,
    /// A deployment's noised sums released under distributed DP so far (the accountant's
    /// count, retried attempts included); 0 in a simulation.
    pub dp_releases: u64,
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
    #[serde(default)]
    client_rounds: BTreeMap<usize, u64>,
    #[serde(default)]
    dp_releases: u64,
}

const META: &str = "checkpoint.json";
const CURRENT: &str = "CURRENT";

#[cfg(test)]
thread_local! {
    /// The save step at which a test makes [`save`] fail, as a crash or a full disk there would.
    static FAIL_AT: std::cell::Cell<Option<&'static str>> = const { std::cell::Cell::new(None) };
}

/// Fails the save at `step` when a test armed it (compiled only into tests).
fn failpoint(step: &'static str) -> Result<()> {
    #[cfg(test)]
    if FAIL_AT.with(|f| f.get()) == Some(step) {
        return Err(RuntimeError::Checkpoint(format!(
            "failpoint `{step}`: No space left on device"
        )));
    }
    let _ = step;
    Ok(())
}

/// What a checkpoint folder holds.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Found {
    /// No folder, or an empty one: a fresh start.
    Nothing,
    /// A complete generation (the folder `CURRENT` names), or a checkpoint of the format
    /// before generations (the folder itself).
    Checkpoint(PathBuf),
}

/// Looks at `dir`: nothing, a checkpoint, or an error when it holds state without a valid
/// pointer (a crash of a covla older than the pointer file, or files put there by hand) so
/// that a resumed run never starts over silently.
pub fn probe(dir: &Path) -> Result<Found> {
    if !dir.exists() {
        return Ok(Found::Nothing);
    }
    let ptr = dir.join(CURRENT);
    if ptr.is_file() {
        let name = std::fs::read_to_string(&ptr).map_err(|e| RuntimeError::io(&ptr, e))?;
        let name = name.trim();
        let valid = name.starts_with("round-")
            && name.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-');
        let gen_dir = dir.join(name);
        if !valid || !gen_dir.join(META).is_file() {
            return Err(RuntimeError::Checkpoint(format!(
                "{} names `{name}`, which is not a complete checkpoint in {}; move the folder \
                 away to start the run over",
                ptr.display(),
                dir.display()
            )));
        }
        return Ok(Found::Checkpoint(gen_dir));
    }
    if dir.join(META).is_file() {
        // The format before generations; the next save moves it into one.
        return Ok(Found::Checkpoint(dir.to_path_buf()));
    }
    let entries = std::fs::read_dir(dir).map_err(|e| RuntimeError::io(dir, e))?;
    // A save's temporary (`.{name}.partial-{pid}`) is never a checkpoint: a process killed
    // while writing its first one leaves only that, and the run starts over. Anything else
    // without a pointer (a renamed generation) may be complete, so it is refused.
    let leftovers: Vec<String> = entries
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| !(n.starts_with('.') && n.contains(".partial-")))
        .collect();
    if leftovers.is_empty() {
        return Ok(Found::Nothing);
    }
    Err(RuntimeError::Checkpoint(format!(
        "{} holds {} (e.g. `{}`) but no {CURRENT}: partial checkpoint state, not resumed; move \
         the folder away to start the run over",
        dir.display(),
        if leftovers.len() == 1 {
            "1 entry".to_owned()
        } else {
            format!("{} entries", leftovers.len())
        },
        leftovers[0]
    )))
}

/// Whether `dir` holds a complete checkpoint.
pub fn exists(dir: &Path) -> bool {
    matches!(probe(dir), Ok(Found::Checkpoint(_)))
}

/// For `--resume`: true with a checkpoint to continue from, false for a fresh start, and an
/// error for partial state (see [`probe`]), or for a run that logged rounds past its first
/// checkpoint (`every` rounds) but has no checkpoint, which starting over would truncate.
pub fn resumable(dir: &Path, metrics: &Path, every: usize) -> Result<bool> {
    match probe(dir)? {
        Found::Checkpoint(_) => Ok(true),
        Found::Nothing => {
            let logged = std::fs::metadata(metrics).map(|m| m.len() > 0).unwrap_or(false);
            // A run checkpointed every `every` rounds that logged no later round was killed
            // before its first checkpoint (the log is written first): nothing to lose, it starts
            // over. A longer log without a checkpoint means the checkpoint went missing.
            let before_first = || {
                covla_report::read_jsonl(metrics)
                    .is_ok_and(|rows| rows.iter().all(|r| r.round <= every.max(1) as u64))
            };
            if logged && !before_first() {
                return Err(RuntimeError::Checkpoint(format!(
                    "{} has logged rounds but {} holds no checkpoint: not starting the run over; \
                     move both away to start afresh",
                    metrics.display(),
                    dir.display()
                )));
            }
            Ok(false)
        }
    }
}

fn write_state(path: &Path, s: &StrategyState) -> Result<()> {
    let (set, meta) = s.flatten()?;
    st::save(&set, &meta, path)?;
    sync_file(path)
}

fn read_state(path: &Path) -> Result<StrategyState> {
    let (set, meta) =
        st::load(path).map_err(|e| RuntimeError::Checkpoint(format!("{}: {e}", path.display())))?;
    Ok(StrategyState::unflatten(&set, &meta)?)
}

fn sync_file(path: &Path) -> Result<()> {
    std::fs::File::open(path).and_then(|f| f.sync_all()).map_err(|e| RuntimeError::io(path, e))
}

/// fsync of a folder, so the renames in it are durable.
fn sync_dir(dir: &Path) -> Result<()> {
    covla_fs::sync_dir(dir).map_err(|e| RuntimeError::io(dir, e))
}

/// A generation's folder name: the round, then a suffix unique to this save (a run may save
/// the same round twice, and the generation in force is never overwritten).
fn generation(round: usize) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    format!("round-{round:06}-{nanos:x}{:x}", std::process::id())
}

/// Writes `ck` as the checkpoint in `dir` (replacing any previous one). On an error the
/// previous checkpoint stays in force, and the error says so.
pub fn save(dir: &Path, ck: &Checkpoint) -> Result<()> {
    let previous = match probe(dir) {
        Ok(Found::Checkpoint(p)) => Some(p),
        _ => None,
    };
    save_generation(dir, ck).map_err(|e| {
        let kept = match &previous {
            Some(p) => format!("the previous checkpoint {} stays valid", p.display()),
            None => "no earlier checkpoint exists".to_owned(),
        };
        RuntimeError::Checkpoint(format!(
            "checkpoint of round {} not written ({kept}): {e}",
            ck.round
        ))
    })
}

fn save_generation(dir: &Path, ck: &Checkpoint) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| RuntimeError::io(dir, e))?;
    let name = generation(ck.round);
    let tmp = dir.join(format!(".{name}.partial-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| RuntimeError::io(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| RuntimeError::io(&tmp, e))?;
    write_state(&tmp.join("server.safetensors"), &ck.server)?;
    failpoint("server written")?;
    for (i, c) in ck.clients.iter().enumerate() {
        write_state(&tmp.join(format!("client_{i:04}.safetensors")), c)?;
        failpoint("client written")?;
    }
    let meta = Meta {
        format: 1,
        label: ck.label.clone(),
        round: ck.round,
        clients: ck.clients.len(),
        bytes_down: ck.bytes_down,
        bytes_up: ck.bytes_up,
        wall_s: ck.wall_s,
        client_rounds: ck.client_rounds.clone(),
        dp_releases: ck.dp_releases,
    };
    let text =
        serde_json::to_string_pretty(&meta).map_err(|e| RuntimeError::Checkpoint(e.to_string()))?;
    let mp = tmp.join(META);
    std::fs::write(&mp, text).map_err(|e| RuntimeError::io(&mp, e))?;
    sync_file(&mp)?;
    sync_dir(&tmp)?;
    failpoint("generation written")?;
    let gen_dir = dir.join(&name);
    if gen_dir.exists() {
        // Never the generation in force (names are unique per save): a leftover.
        std::fs::remove_dir_all(&gen_dir).map_err(|e| RuntimeError::io(&gen_dir, e))?;
    }
    std::fs::rename(&tmp, &gen_dir).map_err(|e| RuntimeError::io(&gen_dir, e))?;
    sync_dir(dir)?;
    failpoint("generation renamed")?;
    point_at(dir, &name)?;
    remove_stale(dir, &name)
}

/// Replaces `CURRENT` with `name`, atomically and durably.
fn point_at(dir: &Path, name: &str) -> Result<()> {
    let ptr = dir.join(CURRENT);
    covla_fs::write_with(&ptr, covla_fs::Options::default(), |w| {
        w.write_all(name.as_bytes())?;
        failpoint("pointer staged").map_err(std::io::Error::other)
    })
    .map_err(|e| RuntimeError::io(&ptr, e))
}

/// Deletes every generation and leftover but `keep` (best effort: a failure here leaves
/// garbage, never an invalid checkpoint).
fn remove_stale(dir: &Path, keep: &str) -> Result<()> {
    let entries = std::fs::read_dir(dir).map_err(|e| RuntimeError::io(dir, e))?;
    for e in entries.filter_map(|e| e.ok()) {
        let n = e.file_name().to_string_lossy().into_owned();
        if n == keep || n == CURRENT {
            continue;
        }
        let p = e.path();
        let _ = if p.is_dir() { std::fs::remove_dir_all(&p) } else { std::fs::remove_file(&p) };
    }
    Ok(())
}

/// Reads the checkpoint in `dir`, checking it belongs to run `label` with `clients` clients.
pub fn load(dir: &Path, label: &str, clients: usize) -> Result<Checkpoint> {
    let gen_dir = match probe(dir)? {
        Found::Checkpoint(p) => p,
        Found::Nothing => {
            return Err(RuntimeError::Checkpoint(format!("{} holds no checkpoint", dir.display())));
        }
    };
    let mp = gen_dir.join(META);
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
            gen_dir.display(),
            meta.label,
            meta.clients
        )));
    }
    let server = read_state(&gen_dir.join("server.safetensors"))?;
    let clients = (0..clients)
        .map(|i| read_state(&gen_dir.join(format!("client_{i:04}.safetensors"))))
        .collect::<Result<Vec<_>>>()?;
    Ok(Checkpoint {
        label: meta.label,
        round: meta.round,
        server,
        clients,
        bytes_down: meta.bytes_down,
        bytes_up: meta.bytes_up,
        wall_s: meta.wall_s,
        client_rounds: meta.client_rounds,
        dp_releases: meta.dp_releases,
    })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn ck(round: usize) -> Checkpoint {
        let mut server = StrategyState::default();
        server.scalars.insert("round".into(), round as f64);
        let mut set = covla_params::ParamSet::new();
        set.insert(
            "z",
            vec![3],
            covla_params::Role::Full,
            covla_params::Data::F32(vec![round as f32; 3]),
        )
        .unwrap();
        server.sets.insert("z".into(), set);
        let client = StrategyState::default();
        Checkpoint {
            label: "run".into(),
            round,
            server,
            clients: vec![client.clone(), client],
            bytes_down: 1,
            bytes_up: 2,
            wall_s: 3.0,
            client_rounds: BTreeMap::from([(1, 4)]),
            dp_releases: 3,
        }
    }

    fn tmp(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("covla-ck-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn a_failure_at_every_step_of_a_save_leaves_a_complete_checkpoint() {
        const STEPS: [&str; 5] = [
            "server written",
            "client written",
            "generation written",
            "generation renamed",
            "pointer staged",
        ];
        for step in STEPS {
            let dir = tmp("fail");
            save(&dir, &ck(1)).unwrap();
            FAIL_AT.with(|f| f.set(Some(step)));
            let r = save(&dir, &ck(2));
            FAIL_AT.with(|f| f.set(None));
            let round = load(&dir, "run", 2).unwrap().round;
            let e = r.unwrap_err().to_string();
            assert!(e.contains("previous checkpoint") && e.contains("stays valid"), "{e}");
            assert!(e.contains("No space left"), "{e}");
            assert_eq!(round, 1, "{step}: the previous checkpoint is not in force");
            // The next save completes and clears the leftovers.
            save(&dir, &ck(3)).unwrap();
            assert_eq!(load(&dir, "run", 2).unwrap().round, 3);
            let names: Vec<String> = std::fs::read_dir(&dir)
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect();
            assert_eq!(names.len(), 2, "{step}: leftovers {names:?}");
            let _ = std::fs::remove_dir_all(&dir);
        }
    }

    #[test]
    fn partial_state_is_refused_not_started_over() {
        let dir = tmp("partial");
        assert_eq!(probe(&dir).unwrap(), Found::Nothing);
        std::fs::create_dir_all(&dir).unwrap();
        assert_eq!(probe(&dir).unwrap(), Found::Nothing);
        // A generation without a pointer (a crash of the very first save after its rename).
        FAIL_AT.with(|f| f.set(Some("generation renamed")));
        assert!(save(&dir, &ck(1)).unwrap_err().to_string().contains("no earlier checkpoint"));
        FAIL_AT.with(|f| f.set(None));
        let e = probe(&dir).unwrap_err().to_string();
        assert!(e.contains("partial checkpoint state") && e.contains("round-000001-"), "{e}");
        assert!(!exists(&dir));
        // A log of the first round only, with no checkpoint (killed between the round's line
        // and its checkpoint): a fresh start; a longer one is refused.
        let fresh = tmp("log-first");
        std::fs::create_dir_all(&fresh).unwrap();
        let log = fresh.join("metrics.jsonl");
        let line =
            |r: u64| format!("{{\"run\":\"x\",\"round\":{r},\"step\":{r},\"wall_s\":0.5}}\n");
        std::fs::write(&log, line(1)).unwrap();
        assert!(!resumable(&fresh.join("checkpoint"), &log, 1).unwrap());
        std::fs::write(&log, line(1) + &line(2)).unwrap();
        assert!(resumable(&fresh.join("checkpoint"), &log, 1).is_err());
        assert!(!resumable(&fresh.join("checkpoint"), &log, 4).unwrap());
        let _ = std::fs::remove_dir_all(&fresh);
        // Only a temporary of the first save (killed while writing it): nothing to resume.
        let only_tmp = tmp("partial-tmp");
        std::fs::create_dir_all(only_tmp.join(".round-000001-ab.partial-7")).unwrap();
        assert_eq!(probe(&only_tmp).unwrap(), Found::Nothing);
        let _ = std::fs::remove_dir_all(&only_tmp);
        // A pointer naming nothing complete.
        std::fs::write(dir.join(CURRENT), "round-000009").unwrap();
        let e = probe(&dir).unwrap_err().to_string();
        assert!(e.contains("not a complete checkpoint"), "{e}");
        std::fs::write(dir.join(CURRENT), "../../etc").unwrap();
        assert!(probe(&dir).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
