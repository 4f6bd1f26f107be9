//! Small file helpers.

use std::path::Path;

use crate::{PolicyError, Result};

/// Writes `bytes` to `path` through [`covla_fs::write`]: readers never see a half-written
/// file, and the rename survives a power loss.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    covla_fs::write(path, bytes).map_err(|e| PolicyError::io(path, e))
}

/// Builds the folder `dir` through `fill`, which writes into a fresh temporary sibling, then
/// swaps it into place (replacing an existing `dir`), so readers never see a half-written
/// folder and a failed `fill` leaves `dir` as it was.
pub fn write_dir_atomic(dir: &Path, fill: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let parent = dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| PolicyError::io(parent, e))?;
    let name = dir.file_name().map(|f| f.to_string_lossy().to_string()).unwrap_or_default();
    let tmp = parent.join(format!(".{name}.partial-{}", std::process::id()));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| PolicyError::io(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| PolicyError::io(&tmp, e))?;
    if let Err(e) = fill(&tmp) {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    covla_fs::replace_dir(&tmp, dir).map_err(|e| PolicyError::io(dir, e))
}
