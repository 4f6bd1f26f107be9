//! `cargo bench -p covla-data --bench pipeline`: frames/s of the data pipeline on synthetic PNG
//! and AV1 datasets at 64x64 and 512x512, each against its decode-only baseline of the same run.
//! `COVLA_BENCH_FRAMES` (default 200) and `COVLA_BENCH_WORKERS` (default 2) change the sizes.
#![allow(clippy::print_stderr)]

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn main() -> Result<(), covla_data::DataError> {
    let frames = env_usize("COVLA_BENCH_FRAMES", 200);
    let workers = env_usize("COVLA_BENCH_WORKERS", 2);
    let scratch = std::env::temp_dir().join(format!("covla-bench-{}", std::process::id()));
    let fixture =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/lerobot_v30_video");
    let results = covla_data::bench::run(&scratch, Some(&fixture), frames, workers)?;
    print!("{}", covla_data::bench::format_table(&results));
    println!(
        "({} cores; LeRobot's own loader was not measured: it is not installed here)",
        std::thread::available_parallelism().map_or(1, |n| n.get())
    );
    let _ = std::fs::remove_dir_all(&scratch);
    Ok(())
}
