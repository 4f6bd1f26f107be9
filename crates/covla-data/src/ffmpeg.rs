//! The `ffmpeg` program as an external decoder: H.264 / HEVC (any codec FFmpeg knows) to rgb24
//! through a pipe. AV1 needs no external program (see [`crate::video`]).
//!
//! The program is looked up on `PATH` when it is needed, so a build never depends on it; a
//! missing program is a [`DataError::MissingProgram`] naming the file that needed it.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};

use crate::error::{DataError, Result};
use crate::video::RgbFrame;

/// Name of the program searched on `PATH`.
pub const PROGRAM: &str = "ffmpeg";

/// The `ffmpeg` executable on `PATH`, if there is one.
pub fn find() -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    std::env::split_paths(&path).map(|d| d.join(PROGRAM)).find(|p| is_executable(p))
}

fn is_executable(p: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        p.metadata().map(|m| m.is_file() && m.permissions().mode() & 0o111 != 0).unwrap_or(false)
    }
    #[cfg(not(unix))]
    {
        p.is_file()
    }
}

/// The executable, or the error that names `file` and what it needed ffmpeg for.
pub fn require(file: &Path, purpose: &str) -> Result<PathBuf> {
    find().ok_or_else(|| DataError::MissingProgram {
        path: file.to_path_buf(),
        program: PROGRAM.into(),
        purpose: purpose.into(),
        hint: "install FFmpeg (e.g. `apt-get install ffmpeg`) so that `ffmpeg` is on PATH".into(),
    })
}

/// Decodes display frames `first..first + count` (all remaining frames when `count` is None) of
/// the first video stream of `path` to `width x height` RGB, in presentation order.
///
/// `first_pts_s` is the presentation time of frame `first` relative to the first frame; FFmpeg
/// seeks to the keyframe before it and drops earlier frames (`-ss` before `-i` is exact when
/// transcoding). Frames are passed through one to one (`-vsync passthrough`): no frame is
/// duplicated or dropped to fit a constant rate.
pub fn decode_range(
    path: &Path,
    width: usize,
    height: usize,
    first_pts_s: f64,
    frame_duration_s: f64,
    count: Option<usize>,
) -> Result<Vec<RgbFrame>> {
    let exe = require(path, "decoding this (non-AV1) video")?;
    let mut cmd = Command::new(&exe);
    cmd.args(["-hide_banner", "-nostdin", "-loglevel", "error"]);
    if first_pts_s > 0.0 {
        // A quarter frame early, so that rounding never drops the wanted frame; the frame before
        // it lies a whole frame earlier and is still dropped.
        let ss = (first_pts_s - 0.25 * frame_duration_s).max(0.0);
        cmd.arg("-ss").arg(format!("{ss:.6}"));
    }
    cmd.arg("-i").arg(path);
    cmd.args(["-map", "0:v:0", "-an", "-sn", "-vsync", "passthrough"]);
    if let Some(n) = count {
        cmd.arg("-frames:v").arg(n.to_string());
    }
    cmd.args(["-f", "rawvideo", "-pix_fmt", "rgb24", "pipe:1"]);
    let out = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .output()
        .map_err(|e| DataError::video(path, format!("cannot run {}: {e}", exe.display())))?;
    if !out.status.success() {
        return Err(DataError::video(
            path,
            format!(
                "ffmpeg failed ({}): {}",
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            ),
        ));
    }
    let frame_bytes = width * height * 3;
    if frame_bytes == 0 || !out.stdout.len().is_multiple_of(frame_bytes) {
        return Err(DataError::video(
            path,
            format!(
                "ffmpeg returned {} bytes, not a whole number of {width}x{height} RGB frames",
                out.stdout.len()
            ),
        ));
    }
    Ok(out
        .stdout
        .chunks_exact(frame_bytes)
        .map(|c| RgbFrame { width, height, data: c.to_vec() })
        .collect())
}

/// Decodes every frame of the first video stream of `path`, in presentation order.
pub fn decode_all(path: &Path, width: usize, height: usize) -> Result<Vec<RgbFrame>> {
    decode_range(path, width, height, 0.0, 0.0, None)
}
