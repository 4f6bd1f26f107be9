//! Hub ids (`lerobot/smolvla_base`) resolved through the Hugging Face cache layout on disk:
//! `{cache}/models--{org}--{name}/refs/{revision}` holds a commit hash and
//! `{cache}/models--{org}--{name}/snapshots/{hash}/` the files of that commit. The cache is
//! `$HF_HUB_CACHE`, else `$HF_HOME/hub`, else `$XDG_CACHE_HOME/huggingface/hub`, else
//! `~/.cache/huggingface/hub` (what `huggingface_hub` uses). With the `hub-download` feature,
//! missing files are downloaded into that cache with the `hf-hub` crate.

use std::path::{Path, PathBuf};

use crate::{PolicyError, Result};

/// The default Hugging Face hub cache folder from the environment.
pub fn default_cache_dir() -> Option<PathBuf> {
    let var = |k: &str| std::env::var_os(k).filter(|v| !v.is_empty()).map(PathBuf::from);
    if let Some(p) = var("HF_HUB_CACHE") {
        return Some(p);
    }
    if let Some(p) = var("HF_HOME") {
        return Some(p.join("hub"));
    }
    if let Some(p) = var("XDG_CACHE_HOME") {
        return Some(p.join("huggingface").join("hub"));
    }
    var("HOME").map(|h| h.join(".cache").join("huggingface").join("hub"))
}

/// A hub cache folder (the `hub/` directory holding `models--*` folders).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct HubCache {
    /// The folder.
    pub dir: PathBuf,
}

fn is_commit_hash(s: &str) -> bool {
    s.len() == 40 && s.bytes().all(|b| b.is_ascii_hexdigit())
}

impl HubCache {
    /// The cache at `dir`.
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        Self { dir: dir.into() }
    }

    /// The cache the environment names (see the module docs).
    pub fn from_env() -> Result<Self> {
        default_cache_dir().map(Self::new).ok_or_else(|| PolicyError::Hub {
            repo_id: String::new(),
            message: "no cache folder: set HF_HOME or HF_HUB_CACHE".into(),
        })
    }

    /// `models--{org}--{name}` for `org/name`.
    pub fn repo_dir(&self, repo_id: &str) -> Result<PathBuf> {
        let parts: Vec<&str> = repo_id.split('/').collect();
        if parts.is_empty() || parts.len() > 2 || parts.iter().any(|p| p.is_empty() || *p == "..") {
            return Err(PolicyError::Hub {
                repo_id: repo_id.into(),
                message: "not of the form `org/name`".into(),
            });
        }
        Ok(self.dir.join(format!("models--{}", parts.join("--"))))
    }

    /// The snapshot folder of `revision` (a branch or tag under `refs/`, or a commit hash).
    pub fn snapshot(&self, repo_id: &str, revision: &str) -> Result<PathBuf> {
        let repo = self.repo_dir(repo_id)?;
        let miss = |m: String| PolicyError::Hub { repo_id: repo_id.into(), message: m };
        let ref_path = repo.join("refs").join(revision);
        let commit = if ref_path.is_file() {
            std::fs::read_to_string(&ref_path)
                .map_err(|e| PolicyError::io(&ref_path, e))?
                .trim()
                .to_owned()
        } else if is_commit_hash(revision) {
            revision.to_owned()
        } else {
            return Err(miss(format!(
                "revision `{revision}` not in the cache ({} is missing)",
                ref_path.display()
            )));
        };
        let snap = repo.join("snapshots").join(&commit);
        if !snap.is_dir() {
            return Err(miss(format!("snapshot {} is missing", snap.display())));
        }
        Ok(snap)
    }

    /// One file of a cached snapshot. The `.no_exist` markers `huggingface_hub` leaves for
    /// files the hub does not have are reported as such.
    pub fn file(&self, repo_id: &str, revision: &str, filename: &str) -> Result<PathBuf> {
        let snap = self.snapshot(repo_id, revision)?;
        let path = snap.join(filename);
        if path.is_file() {
            return Ok(path);
        }
        let commit = snap.file_name().map(|c| c.to_string_lossy().into_owned()).unwrap_or_default();
        let marker = self.repo_dir(repo_id)?.join(".no_exist").join(commit).join(filename);
        let message = if marker.exists() {
            format!("the hub has no `{filename}` in this revision (cached .no_exist marker)")
        } else {
            format!("`{filename}` is not in the cached snapshot {}", snap.display())
        };
        Err(PolicyError::Hub { repo_id: repo_id.into(), message })
    }
}

/// A local folder as is, otherwise a hub id's `main` snapshot in the cache (downloading
/// `files` first with the `hub-download` feature when they are missing).
pub fn resolve_dir(id_or_path: &str, cache: &HubCache, files: &[&str]) -> Result<PathBuf> {
    let p = Path::new(id_or_path);
    if p.is_dir() {
        return Ok(p.to_path_buf());
    }
    let first = files.first().copied().unwrap_or("config.json");
    resolve_file(id_or_path, cache, first)?;
    for f in files.iter().skip(1) {
        resolve_file(id_or_path, cache, f)?;
    }
    cache.snapshot(id_or_path, "main")
}

/// One file of a local folder or of a hub id's `main` snapshot (downloaded with the
/// `hub-download` feature when missing from the cache).
pub fn resolve_file(id_or_path: &str, cache: &HubCache, filename: &str) -> Result<PathBuf> {
    let p = Path::new(id_or_path);
    if p.is_dir() {
        let f = p.join(filename);
        return if f.is_file() {
            Ok(f)
        } else {
            Err(PolicyError::io(&f, std::io::Error::from(std::io::ErrorKind::NotFound)))
        };
    }
    match cache.file(id_or_path, "main", filename) {
        Ok(f) => Ok(f),
        Err(e) => download(id_or_path, cache, filename).map_err(|_| e),
    }
}

#[cfg(feature = "hub-download")]
fn download(repo_id: &str, cache: &HubCache, filename: &str) -> Result<PathBuf> {
    let api = hf_hub::api::sync::ApiBuilder::new()
        .with_cache_dir(cache.dir.clone())
        .with_progress(false)
        .build()
        .map_err(|e| PolicyError::Hub { repo_id: repo_id.into(), message: e.to_string() })?;
    api.model(repo_id.to_owned())
        .get(filename)
        .map_err(|e| PolicyError::Hub { repo_id: repo_id.into(), message: e.to_string() })
}

#[cfg(not(feature = "hub-download"))]
fn download(repo_id: &str, _cache: &HubCache, filename: &str) -> Result<PathBuf> {
    Err(PolicyError::Hub {
        repo_id: repo_id.into(),
        message: format!("`{filename}` is not cached and covla was built without `hub-download`"),
    })
}
