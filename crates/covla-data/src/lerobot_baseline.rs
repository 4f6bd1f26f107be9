//! LeRobot's own loader on the same files, timed in the same run, for `covla bench data`.
//!
//! LeRobot is Python, so this runs a short script under a Python interpreter that has
//! `lerobot` installed: `LeRobotDataset` + `torch.utils.data.DataLoader` (batch 8, shuffled,
//! the given workers) and, for the SmolVLA transform, SmolVLA's own batch preprocessing
//! (bilinear resize with padding to the target size, then [-1, 1]) applied to each batch, as
//! SmolVLA's `prepare_images` does. It prints frames per second on its last line.

use std::path::Path;
use std::process::Command;

use crate::error::{DataError, Result};

const SCRIPT: &str = r#"
import sys, time, warnings
warnings.filterwarnings("ignore")
import torch
import torch.nn.functional as F
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.smolvla.modeling_smolvla import resize_with_pad

root, workers, size = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
torch.set_num_threads(max(1, workers))
ds = LeRobotDataset("covla/bench", root=root)
keys = ds.meta.camera_keys
loader = torch.utils.data.DataLoader(ds, batch_size=8, shuffle=True, num_workers=workers,
                                     generator=torch.Generator().manual_seed(0))
start = time.perf_counter()
n = 0
for batch in loader:
    if size > 0:
        for k in keys:
            img = resize_with_pad(batch[k], size, size, pad_value=0)
            batch[k] = img * 2.0 - 1.0
    n += batch["index"].shape[0]
elapsed = time.perf_counter() - start
print("FPS", n / elapsed, n)
"#;

/// Frames per second of LeRobot's loader over every frame of the dataset at `root`, with
/// SmolVLA's resize-with-pad to `size` (0: no transform), using `python`.
pub fn lerobot_loader_fps(python: &Path, root: &Path, workers: usize, size: usize) -> Result<f64> {
    let shown = python.display().to_string();
    let out = Command::new(python)
        .arg("-c")
        .arg(SCRIPT)
        .arg(root)
        .arg(workers.to_string())
        .arg(size.to_string())
        .output()
        .map_err(|e| DataError::MissingProgram {
            path: root.to_path_buf(),
            program: shown.clone(),
            purpose: "timing LeRobot's loader".into(),
            hint: format!("pass a Python with lerobot 0.6.1 installed ({e})"),
        })?;
    let stdout = String::from_utf8_lossy(&out.stdout);
    let line = stdout.lines().rev().find(|l| l.starts_with("FPS "));
    match (out.status.success(), line) {
        (true, Some(l)) => {
            l.split_whitespace().nth(1).and_then(|v| v.parse().ok()).ok_or_else(|| {
                DataError::InvalidArgument(format!("unreadable LeRobot output: {l}"))
            })
        }
        _ => {
            let err = String::from_utf8_lossy(&out.stderr);
            let tail: Vec<&str> = err.lines().rev().take(5).collect();
            Err(DataError::InvalidArgument(format!(
                "LeRobot's loader failed under {shown} on {}: {}",
                root.display(),
                tail.into_iter().rev().collect::<Vec<_>>().join(" | ")
            )))
        }
    }
}
