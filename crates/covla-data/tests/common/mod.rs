//! Helpers shared by the integration tests: fixture paths and the fixture READMEs' tables.
#![allow(dead_code, clippy::unwrap_used)]

use std::path::PathBuf;

/// A fixture folder copied under tests/data.
pub fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests").join("data").join(name)
}

/// A scratch directory unique to one test.
pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("covla-data-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Copies a folder recursively.
pub fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = e.path();
        let q = to.join(e.file_name());
        if p.is_dir() {
            copy_dir(&p, &q)
        } else {
            std::fs::copy(&p, &q).unwrap();
        }
    }
}

/// One row of "Expected pixels": index, camera, formula means, decoded means.
#[derive(Debug, Clone)]
pub struct ExpectedMeans {
    pub index: usize,
    pub camera: String,
    pub formula: [f64; 3],
    pub decoded: [f64; 3],
}

fn triple(s: &str) -> [f64; 3] {
    let v: Vec<f64> = s
        .trim()
        .trim_matches(|c| c == '[' || c == ']')
        .split(',')
        .map(|x| x.trim().parse().unwrap())
        .collect();
    [v[0], v[1], v[2]]
}

/// Parses the per-channel means table of a fixture README.
pub fn expected_means(name: &str) -> Vec<ExpectedMeans> {
    let text = std::fs::read_to_string(fixture(name).join("README.md")).unwrap();
    let mut out = Vec::new();
    let mut in_table = false;
    for line in text.lines() {
        if line.starts_with("## Expected pixels") {
            in_table = true;
            continue;
        }
        if in_table && line.starts_with("## ") {
            break;
        }
        if !in_table || !line.starts_with("| ") || line.starts_with("| index") {
            continue;
        }
        let cells: Vec<&str> = line.trim_matches('|').split('|').map(str::trim).collect();
        out.push(ExpectedMeans {
            index: cells[0].parse().unwrap(),
            camera: format!("observation.images.{}", cells[3]),
            formula: triple(cells[4]),
            decoded: triple(cells[5]),
        });
    }
    assert!(out.len() >= 10, "README table not found in {name}");
    out
}

/// The fixtures' image formulas (uint8 RGB, HWC) for camera `front` or `wrist`.
pub fn formula_image(camera: &str, e: usize, f: usize) -> (usize, usize, Vec<u8>) {
    let (h, w) = if camera.ends_with("front") { (48, 64) } else { (32, 32) };
    let mut img = vec![0u8; h * w * 3];
    for y in 0..h {
        for x in 0..w {
            let px = &mut img[(y * w + x) * 3..(y * w + x) * 3 + 3];
            if camera.ends_with("front") {
                px[0] = ((4 * x) % 256) as u8;
                px[1] = ((5 * y) % 256) as u8;
                px[2] = ((20 * f + 60 * e) % 256) as u8;
                let (x0, y0) = ((3 * f) % 56, (2 * f + 4 * e) % 40);
                if (x0..x0 + 8).contains(&x) && (y0..y0 + 8).contains(&y) {
                    px.fill(255);
                }
            } else {
                px[0] = ((8 * x) % 256) as u8;
                px[1] = ((255 - 8 * y as i64).rem_euclid(256)) as u8;
                px[2] = ((15 * f + 90 * e) % 256) as u8;
                let (x0, y0) = ((2 * f) % 26, (f + 3 * e) % 26);
                if (x0..x0 + 6).contains(&x) && (y0..y0 + 6).contains(&y) {
                    px.fill(0);
                }
            }
        }
    }
    (h, w, img)
}

/// Per-channel means of a CHW float tensor.
pub fn channel_means(chw: &[f32], c: usize) -> Vec<f64> {
    let n = chw.len() / c;
    (0..c)
        .map(|ch| chw[ch * n..(ch + 1) * n].iter().map(|&v| f64::from(v)).sum::<f64>() / n as f64)
        .collect()
}
