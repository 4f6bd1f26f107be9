//! Saves README frames: top and wrist views of a few tasks at the start, mid-grasp and at the
//! goal (64x64 per camera, what policies see), a 128x128 close-up, and the first frame of one
//! episode as each built-in robot sees it (top | wrist per robot, resampled to 96 px).
//! Usage: `cargo run -p covla-tabletop --example render [DIR] [UPSCALE]` (default
//! `docs/images`, 1). The PNGs are uncompressed, so the committed ones are kept at native size.

use std::path::PathBuf;

use covla_tabletop::image_io::write_png;
use covla_tabletop::{
    EnvConfig, ExpertConfig, ExpertPolicy, Image, Suite, TabletopError, run_episode,
};

/// Upscales by an integer factor (nearest neighbour) so that 64x64 frames are visible.
fn upscale(img: &Image, k: usize) -> Result<Image, TabletopError> {
    let (w, h) = (img.width() * k, img.height() * k);
    let mut data = Vec::with_capacity(w * h * 3);
    for y in 0..h {
        for x in 0..w {
            data.extend(img.pixel(x / k, y / k).unwrap_or([0, 0, 0]));
        }
    }
    Image::from_raw(w, h, data)
}

/// Nearest-neighbour resample of a square image to `side` pixels.
fn resample(img: &Image, side: usize) -> Result<Image, TabletopError> {
    let n = img.width();
    let mut data = Vec::with_capacity(side * side * 3);
    for y in 0..side {
        for x in 0..side {
            data.extend(img.pixel(x * n / side, y * n / side).unwrap_or([0, 0, 0]));
        }
    }
    Image::from_raw(side, side, data)
}

fn main() -> Result<(), TabletopError> {
    let dir = PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| "docs/images".into()));
    let k = std::env::args().nth(2).and_then(|s| s.parse().ok()).unwrap_or(1usize).max(1);
    std::fs::create_dir_all(&dir)
        .map_err(|source| TabletopError::Io { path: dir.clone(), source })?;
    let mut expert = ExpertPolicy::new(ExpertConfig::default());
    let shots =
        [(Suite::Spatial, 0usize, "tabletop_spatial_00"), (Suite::Long, 5, "tabletop_long_05")];
    for (suite, index, name) in shots {
        let task = suite.task(index)?;
        let rec = run_episode(&mut expert, &task, &EnvConfig::default(), 7, true)?;
        // Start, the step after the first grasp, and the final frame.
        let grasp = rec.states.iter().position(|s| s[3] > 0.5).unwrap_or(0);
        let picks = [0, grasp + 2, rec.observations.len() - 1];
        let mut row: Option<Image> = None;
        for &i in &picks {
            let Some(obs) = rec.observations.get(i) else { continue };
            let pair = obs.top.hstack(&obs.wrist)?;
            row = Some(match row {
                None => pair,
                Some(r) => r.hstack(&pair)?,
            });
        }
        if let Some(row) = row {
            let path = dir.join(format!("{name}.png"));
            write_png(&path, &upscale(&row, k)?)?;
            println!("{} ({}): {}", path.display(), task.instruction(), rec.success);
        }
    }
    let task = Suite::Goal.task(5)?;
    let hi = EnvConfig { resolution: 128, ..EnvConfig::default() };
    let rec = run_episode(&mut expert, &task, &hi, 3, true)?;
    let grasp = rec.states.iter().position(|s| s[3] > 0.5).unwrap_or(0);
    if let Some(obs) = rec.observations.get(grasp + 3) {
        let path = dir.join("tabletop_goal_05_128.png");
        write_png(&path, &upscale(&obs.top.hstack(&obs.wrist)?, k)?)?;
        println!("{} ({})", path.display(), task.instruction());
    }
    let task = Suite::Spatial.task(0)?;
    let mut row: Option<Image> = None;
    for name in covla_tabletop::embodiment::BUILTIN {
        let env = covla_tabletop::embodiment::builtin(name)?;
        let mut robot = ExpertPolicy::new(ExpertConfig::default()).for_robot(env.embodiment);
        let rec = run_episode(&mut robot, &task, &env, 7, true)?;
        let Some(obs) = rec.observations.first() else { continue };
        let pair = resample(&obs.top, 96)?.hstack(&resample(&obs.wrist, 96)?)?;
        row = Some(match row {
            None => pair,
            Some(r) => r.hstack(&pair)?,
        });
    }
    if let Some(row) = row {
        let path = dir.join("tabletop_robots.png");
        write_png(&path, &upscale(&row, k)?)?;
        println!("{} ({})", path.display(), covla_tabletop::embodiment::BUILTIN.join(", "));
    }
    Ok(())
}
