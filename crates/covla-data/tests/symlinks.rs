//! Symbolic links inside a dataset: a link out of the folder is refused with the file named;
//! links that stay inside, and the Hugging Face cache's snapshot-to-blob links, are followed.
#![cfg(unix)]
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use covla_data::LeRobotDataset;

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/lerobot_v30_video")
}

fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dest = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_tree(&e.path(), &dest);
        } else {
            std::fs::copy(e.path(), &dest).unwrap();
        }
    }
}

fn scratch(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("covla-symlinks-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

const DATA: &str = "data/chunk-000/file-000.parquet";

#[test]
fn a_link_out_of_the_dataset_is_refused_with_the_file_named() {
    let d = scratch("out");
    let ds = d.join("ds");
    copy_tree(&fixture(), &ds);
    // The parquet moved outside the dataset and linked back in: readable, but not the
    // dataset's own file.
    let elsewhere = d.join("elsewhere.parquet");
    std::fs::rename(ds.join(DATA), &elsewhere).unwrap();
    std::os::unix::fs::symlink(&elsewhere, ds.join(DATA)).unwrap();
    let e = LeRobotDataset::open(&ds).unwrap_err().to_string();
    assert!(e.contains("file-000.parquet") && e.contains("outside the dataset"), "{e}");

    // The same for a metadata file.
    std::fs::remove_file(ds.join(DATA)).unwrap();
    std::fs::rename(&elsewhere, ds.join(DATA)).unwrap();
    let info = ds.join("meta/info.json");
    std::fs::rename(&info, d.join("info.json")).unwrap();
    std::os::unix::fs::symlink(d.join("info.json"), &info).unwrap();
    let e = LeRobotDataset::open(&ds).unwrap_err().to_string();
    assert!(e.contains("meta/info.json") && e.contains("outside the dataset"), "{e}");
    std::fs::remove_dir_all(&d).unwrap();
}

#[test]
fn links_inside_the_dataset_and_into_the_hub_caches_blobs_are_followed() {
    let d = scratch("in");
    let ds = d.join("ds");
    copy_tree(&fixture(), &ds);
    let want = LeRobotDataset::open(&ds).unwrap().len();
    // A link that stays inside the folder.
    std::fs::create_dir_all(ds.join("store")).unwrap();
    std::fs::rename(ds.join(DATA), ds.join("store/real.parquet")).unwrap();
    std::os::unix::fs::symlink("../../store/real.parquet", ds.join(DATA)).unwrap();
    assert_eq!(LeRobotDataset::open(&ds).unwrap().len(), want);

    // The hub cache's layout: every file of a snapshot links into the repository's blobs.
    let repo = d.join("hub/datasets--lab--demo");
    let snap = repo.join("snapshots/0123abcd");
    copy_tree(&fixture(), &snap);
    std::fs::create_dir_all(repo.join("blobs")).unwrap();
    for rel in [DATA, "meta/info.json"] {
        let blob = repo.join("blobs").join(rel.replace('/', "_"));
        std::fs::rename(snap.join(rel), &blob).unwrap();
        std::os::unix::fs::symlink(&blob, snap.join(rel)).unwrap();
    }
    assert_eq!(LeRobotDataset::open(&snap).unwrap().len(), want);
    std::fs::remove_dir_all(&d).unwrap();
}
