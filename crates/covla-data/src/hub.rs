//! Resolving a dataset argument: a folder, or a repo id under LeRobot's cache root.

use std::path::{Path, PathBuf};

use crate::error::{DataError, Result};

/// LeRobot's cache root: `$HF_LEROBOT_HOME`, else `$HF_HOME/lerobot`, else `~/.cache/huggingface/lerobot`.
pub fn lerobot_home() -> PathBuf {
    if let Some(p) = std::env::var_os("HF_LEROBOT_HOME").filter(|p| !p.is_empty()) {
        return PathBuf::from(p);
    }
    let hf_home = std::env::var_os("HF_HOME")
        .filter(|p| !p.is_empty())
        .map(PathBuf::from)
        .unwrap_or_else(|| {
            let base = std::env::var_os("XDG_CACHE_HOME")
                .filter(|p| !p.is_empty())
                .map(PathBuf::from)
                .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache")))
                .unwrap_or_else(|| PathBuf::from(".cache"));
            base.join("huggingface")
        });
    hf_home.join("lerobot")
}

/// A folder that exists is used as is; otherwise `spec` is taken as a repo id (`owner/name`) and
/// looked up under [`lerobot_home`], as `LeRobotDataset(repo_id)` does. Nothing is downloaded.
pub fn resolve_dataset(spec: &str) -> Result<PathBuf> {
    let p = Path::new(spec);
    if p.is_dir() {
        return Ok(p.to_path_buf());
    }
    let looks_like_repo =
        spec.split('/').count() == 2 && !spec.starts_with('/') && !spec.starts_with('.');
    if looks_like_repo {
        let root = lerobot_home().join(spec);
        if root.is_dir() {
            return Ok(root);
        }
        return Err(DataError::MissingFile {
            path: root,
            what: format!(
                "dataset `{spec}`: not a folder, and not in the LeRobot cache (set HF_LEROBOT_HOME, \
                 or download it with `huggingface-cli download --repo-type dataset {spec} --local-dir <dir>`)"
            ),
        });
    }
    Err(DataError::MissingFile { path: p.to_path_buf(), what: "dataset folder".into() })
}
