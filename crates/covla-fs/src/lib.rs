//! Crash-safe writes: the one way covla puts a file or a folder in place.
//!
//! A file is written under a temporary name beside its destination (unique to the process and
//! the call, so concurrent writers never share one), fsynced, renamed over the destination,
//! and then the folder holding it is fsynced. Without that last fsync the rename itself may not
//! survive a power loss: the folder's entry can still name the old file (or nothing) after a
//! reboot although the data blocks were durable, which is how a client could lose the state
//! of a round whose upload the server already holds. Readers see the old file or the new one,
//! never half of either; on any error the temporary file is removed and the old file stays.
//!
//! Folders are put in place the same way ([`replace_dir`]): built beside the destination, every
//! file and folder in it fsynced, renamed, the parent fsynced.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

static NEXT: AtomicU64 = AtomicU64::new(0);

/// A sibling of `path` that no other writer (process or call) uses: `.NAME.tmp-PID-N.EXT`
/// (the extension kept last, for writers that choose a format by it).
pub fn temp_sibling(path: &Path) -> PathBuf {
    let name = path.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default();
    let n = NEXT.fetch_add(1, Ordering::Relaxed);
    let pid = std::process::id();
    let tmp = match path.extension().map(|e| e.to_string_lossy()) {
        Some(ext) => format!(".{name}.tmp-{pid}-{n}.{ext}"),
        None => format!(".{name}.tmp-{pid}-{n}"),
    };
    parent_of(path).join(tmp)
}

/// The folder holding `path` (`.` for a bare file name).
pub fn parent_of(path: &Path) -> &Path {
    path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."))
}

/// fsync of a folder, so that the renames and creations in it are durable.
pub fn sync_dir(dir: &Path) -> std::io::Result<()> {
    std::fs::File::open(dir)?.sync_all()
}

/// How [`write_with`] creates the file.
#[derive(Debug, Clone, Copy, Default)]
pub struct Options {
    /// Unix permission bits of the new file (`0o600` for secrets); `None`: the umask's default.
    pub mode: Option<u32>,
}

impl Options {
    /// Readable and writable by the owner alone, whatever the umask (tokens, keys).
    pub const PRIVATE: Self = Self { mode: Some(0o600) };
}

/// Writes `path` atomically from `bytes`.
pub fn write(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_with(path, Options::default(), |w| w.write_all(bytes))
}

/// Writes `path` atomically from `bytes`, readable by the owner alone.
pub fn write_private(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_with(path, Options::PRIVATE, |w| w.write_all(bytes))
}

/// Writes `path` atomically through `fill`, which streams into a buffered writer; an error
/// from `fill` (of any type convertible from I/O errors) leaves the old file in place.
pub fn write_with<E: From<std::io::Error>>(
    path: &Path,
    options: Options,
    fill: impl FnOnce(&mut dyn Write) -> Result<(), E>,
) -> Result<(), E> {
    let tmp = temp_sibling(path);
    let written = (|| -> Result<(), E> {
        let file = create(&tmp, options)?;
        let mut w = std::io::BufWriter::with_capacity(1 << 20, file);
        fill(&mut w)?;
        let file = w.into_inner().map_err(|e| e.into_error())?;
        file.sync_all()?;
        Ok(())
    })();
    commit(&tmp, path, written)
}

/// Puts `path` in place from a file that `fill` writes by name (for libraries that only
/// write to a path): `fill` gets a fresh temporary sibling with the same extension, which is
/// then fsynced, renamed over `path`, and the folder fsynced.
pub fn write_via<E: From<std::io::Error>>(
    path: &Path,
    fill: impl FnOnce(&Path) -> Result<(), E>,
) -> Result<(), E> {
    let tmp = temp_sibling(path);
    let written = fill(&tmp).and_then(|()| Ok(std::fs::File::open(&tmp)?.sync_all()?));
    commit(&tmp, path, written)
}

/// Renames the written, fsynced `tmp` over `path` and fsyncs the folder; on an error (the
/// write's or the rename's) removes `tmp` and leaves `path` as it was.
fn commit<E: From<std::io::Error>>(
    tmp: &Path,
    path: &Path,
    written: Result<(), E>,
) -> Result<(), E> {
    let renamed = written.and_then(|()| Ok(std::fs::rename(tmp, path)?));
    if renamed.is_err() {
        let _ = std::fs::remove_file(tmp);
        return renamed;
    }
    sync_dir(parent_of(path)).map_err(E::from)
}

fn create(path: &Path, options: Options) -> std::io::Result<std::fs::File> {
    let mut o = std::fs::OpenOptions::new();
    o.write(true).create_new(true);
    #[cfg(unix)]
    if let Some(mode) = options.mode {
        use std::os::unix::fs::OpenOptionsExt;
        o.mode(mode);
    }
    let file = o.open(path)?;
    // The mode passed to open is masked by the umask; set it exactly.
    #[cfg(unix)]
    if let Some(mode) = options.mode {
        use std::os::unix::fs::PermissionsExt;
        file.set_permissions(std::fs::Permissions::from_mode(mode))?;
    }
    Ok(file)
}

/// fsyncs every file and folder under `dir` (not following links), then `dir` itself.
pub fn sync_tree(dir: &Path) -> std::io::Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let entry = entry?;
        let ty = entry.file_type()?;
        if ty.is_dir() {
            sync_tree(&entry.path())?;
        } else if ty.is_file() {
            std::fs::File::open(entry.path())?.sync_all()?;
        }
    }
    sync_dir(dir)
}

/// Puts the folder `built` (complete, beside `dest`) in place of `dest`: its tree fsynced,
/// an existing `dest` moved aside and removed after the rename, the parent fsynced. A crash
/// leaves `dest` as it was, the new folder, or (between the two renames) the old one under
/// `aside`'s name and no `dest`, which [`replace_dir`]'s next call cleans up.
pub fn replace_dir(built: &Path, dest: &Path) -> std::io::Result<()> {
    sync_tree(built)?;
    let aside = temp_sibling(dest);
    let had = dest.exists();
    if had {
        std::fs::rename(dest, &aside)?;
    }
    if let Err(e) = std::fs::rename(built, dest) {
        if had {
            let _ = std::fs::rename(&aside, dest);
        }
        return Err(e);
    }
    sync_dir(parent_of(dest))?;
    if had {
        std::fs::remove_dir_all(&aside)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("covla-fs-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn a_failed_write_leaves_the_old_file_and_no_temporary() {
        let d = scratch("fail");
        let p = d.join("f.txt");
        write(&p, b"old").unwrap();
        let r: std::io::Result<()> = write_with(&p, Options::default(), |w| {
            w.write_all(b"half")?;
            Err(std::io::Error::other("disk full"))
        });
        assert!(r.is_err());
        assert_eq!(std::fs::read(&p).unwrap(), b"old");
        let names: Vec<_> =
            std::fs::read_dir(&d).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, ["f.txt"], "the temporary file must be removed");
        write(&p, b"new").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"new");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[cfg(unix)]
    #[test]
    fn private_files_are_0600_whatever_the_umask_and_the_old_mode() {
        use std::os::unix::fs::PermissionsExt;
        let d = scratch("mode");
        let p = d.join("token.toml");
        std::fs::write(&p, b"old").unwrap();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o644)).unwrap();
        write_private(&p, b"secret").unwrap();
        let mode = std::fs::metadata(&p).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn replace_dir_swaps_a_whole_folder() {
        let d = scratch("dir");
        let dest = d.join("policy");
        std::fs::create_dir_all(&dest).unwrap();
        std::fs::write(dest.join("old.txt"), b"1").unwrap();
        let built = d.join("policy.building");
        std::fs::create_dir_all(built.join("sub")).unwrap();
        std::fs::write(built.join("sub/new.txt"), b"2").unwrap();
        replace_dir(&built, &dest).unwrap();
        assert!(!dest.join("old.txt").exists());
        assert_eq!(std::fs::read(dest.join("sub/new.txt")).unwrap(), b"2");
        let names: Vec<_> =
            std::fs::read_dir(&d).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(names, ["policy"]);
        std::fs::remove_dir_all(&d).unwrap();
    }
}
