//! Helpers the runtime's integration tests share.
#![allow(dead_code)]

use std::path::PathBuf;

/// A fresh (removed) folder named `name` under the test target's temporary folder.
pub fn tmp(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// A progress callback that prints nothing.
pub fn quiet() -> impl FnMut(covla_runtime::Progress) {
    |_p| {}
}
