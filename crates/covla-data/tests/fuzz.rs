//! Bounded fuzzing of every file a dataset hands covla (info.json, stats.json, the episodes
//! and data parquet files, the MP4 videos): the corpus is the fixture datasets in
//! `tests/data`, mutated by overwriting, inserting, deleting and truncating bytes. Opening the
//! mutated dataset and reading a frame must return `Ok` or an error, never panic, hang or
//! allocate what the file merely declares. Few cases, so that CI stays fast; raise
//! `PROPTEST_CASES` for a longer run.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use covla_data::LeRobotDataset;
use proptest::prelude::*;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(name)
}

fn config() -> ProptestConfig {
    let cases = std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(24);
    ProptestConfig { cases, failure_persistence: None, ..ProptestConfig::default() }
}

/// One byte-level edit: overwrite, insert or delete at a position (a fraction of the length),
/// or truncate there.
#[derive(Debug, Clone)]
enum Edit {
    Set(f64, u8),
    Insert(f64, Vec<u8>),
    Delete(f64, usize),
    Truncate(f64),
}

fn edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        4 => (0.0..1.0f64, any::<u8>()).prop_map(|(p, b)| Edit::Set(p, b)),
        1 => (0.0..1.0f64, proptest::collection::vec(any::<u8>(), 1..16))
            .prop_map(|(p, b)| Edit::Insert(p, b)),
        1 => (0.0..1.0f64, 1usize..64).prop_map(|(p, n)| Edit::Delete(p, n)),
        1 => (0.0..1.0f64).prop_map(Edit::Truncate),
    ]
}

fn apply(bytes: &mut Vec<u8>, edits: &[Edit]) {
    for e in edits {
        let at = |p: f64, len: usize| ((p * len as f64) as usize).min(len);
        match e {
            Edit::Set(p, b) if !bytes.is_empty() => {
                let i = at(*p, bytes.len() - 1);
                bytes[i] = *b;
            }
            Edit::Set(..) => {}
            Edit::Insert(p, b) => {
                let i = at(*p, bytes.len());
                bytes.splice(i..i, b.iter().copied());
            }
            Edit::Delete(p, n) => {
                let i = at(*p, bytes.len());
                let j = (i + n).min(bytes.len());
                bytes.drain(i..j);
            }
            Edit::Truncate(p) => {
                let i = at(*p, bytes.len());
                bytes.truncate(i);
            }
        }
    }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &to.join(e.file_name()));
        } else {
            std::fs::copy(&p, to.join(e.file_name())).unwrap();
        }
    }
}

/// A fresh copy of fixture `name` with `file` (relative) mutated by `edits`.
fn mutated(name: &str, file: &str, edits: &[Edit]) -> PathBuf {
    use std::sync::atomic::{AtomicUsize, Ordering};
    static N: AtomicUsize = AtomicUsize::new(0);
    let dir = std::env::temp_dir().join(format!(
        "covla-fuzz-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    copy_dir(&fixture(name), &dir);
    let path = dir.join(file);
    let mut bytes = std::fs::read(&path).unwrap();
    apply(&mut bytes, edits);
    std::fs::write(&path, bytes).unwrap();
    dir
}

/// Opens the dataset and reads its first and last frames; any error is fine, a panic is not.
fn exercise(dir: &Path) {
    if let Ok(ds) = LeRobotDataset::open(dir) {
        for i in [0, ds.len().saturating_sub(1)] {
            let _ = ds.get(i);
        }
    }
    let _ = std::fs::remove_dir_all(dir);
}

const VIDEO: &str = "lerobot_v30_video";
const IMAGE: &str = "lerobot_v30_image";

/// The first video file of fixture `name`, in sorted order.
fn one_video(name: &str) -> String {
    let first = |dir: &Path| {
        let mut v: Vec<PathBuf> =
            std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
        v.sort();
        v.remove(0)
    };
    let root = fixture(name);
    let file = first(&first(&first(&root.join("videos"))));
    file.strip_prefix(&root).unwrap().display().to_string()
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn mutated_info_json(edits in proptest::collection::vec(edit(), 1..6)) {
        exercise(&mutated(VIDEO, "meta/info.json", &edits));
    }

    #[test]
    fn mutated_stats_json(edits in proptest::collection::vec(edit(), 1..6)) {
        exercise(&mutated(IMAGE, "meta/stats.json", &edits));
    }

    #[test]
    fn mutated_episodes_parquet(edits in proptest::collection::vec(edit(), 1..4)) {
        exercise(&mutated(VIDEO, "meta/episodes/chunk-000/file-000.parquet", &edits));
    }

    #[test]
    fn mutated_data_parquet(edits in proptest::collection::vec(edit(), 1..4)) {
        exercise(&mutated(IMAGE, "data/chunk-000/file-000.parquet", &edits));
    }

    #[test]
    fn mutated_mp4(edits in proptest::collection::vec(edit(), 1..6)) {
        exercise(&mutated(VIDEO, &one_video(VIDEO), &edits));
    }
}

/// The input the fuzzer found: a moov child box whose size field is wrecked, on which the
/// MP4 demuxer looped forever. It is now refused with the box named, at once.
#[test]
fn the_mp4_that_hung_the_demuxer_is_refused() {
    let edits = vec![
        Edit::Set(0.5305308622354441, 110),
        Edit::Delete(0.46406179277805065, 13),
        Edit::Insert(0.05046536859304245, vec![153, 54, 224]),
        Edit::Delete(0.0073790442545924794, 48),
    ];
    let dir = mutated(VIDEO, &one_video(VIDEO), &edits);
    let (tx, rx) = std::sync::mpsc::channel();
    let d = dir.clone();
    // On a thread, so that a regression fails the test instead of hanging it.
    std::thread::spawn(move || {
        let ds = LeRobotDataset::open(&d).unwrap();
        let _ = tx.send(ds.get(0).map(|_| ()).map_err(|e| e.to_string()));
    });
    let got = rx.recv_timeout(std::time::Duration::from_secs(20)).expect("the demuxer hangs");
    let e = got.unwrap_err();
    assert!(e.contains("malformed MP4") && e.contains("file-000.mp4"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The crafted file of the trust-boundary review: `stsz` patched to one constant sample size
/// and 2^32 − 1 samples. Opening a dataset with it and reading a frame aborted the process
/// ("memory allocation of 3758096384 bytes failed") inside the demuxer; it is now an error
/// naming the box and the file.
#[test]
fn the_mp4_whose_stsz_asked_for_256_gib_is_refused() {
    let dir = mutated(VIDEO, &one_video(VIDEO), &[]);
    let path = dir.join(one_video(VIDEO));
    let mut bytes = std::fs::read(&path).unwrap();
    let at = bytes.windows(4).position(|w| w == b"stsz").unwrap() + 4;
    bytes[at + 4..at + 8].copy_from_slice(&100u32.to_be_bytes());
    bytes[at + 8..at + 12].copy_from_slice(&u32::MAX.to_be_bytes());
    std::fs::write(&path, bytes).unwrap();
    let ds = LeRobotDataset::open(&dir).unwrap();
    let e = ds.get(0).map(|_| ()).unwrap_err().to_string();
    assert!(e.contains("`stsz`") && e.contains("file-000.mp4"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}
