/// `covla bench ...`.
#[derive(clap::Subcommand)]
pub enum Bench {
    /// Federated aggregation and ADMM arithmetic bandwidth vs a plain memory copy.
    Aggregate {
        /// f32 parameters per client.
        #[arg(long, default_value_t = 100_000_000)]
        params: usize,
        /// Clients.
        #[arg(long, default_value_t = 10)]
        clients: usize,
        /// Threads (0: one per core).
        #[arg(long, default_value_t = 0)]
        threads: usize,
        /// Repeats (baseline and passes interleaved; medians reported).
        #[arg(long, default_value_t = 9)]
        repeats: usize,
    },
    /// One secure-aggregation round (keys and shares, masking, the server's unmasking) against
    /// the plain sum of the same vectors, timed in the same repeat.
    Secagg {
        /// f32 parameters per client.
        #[arg(long, default_value_t = 1_000_000)]
        params: usize,
        /// Clients.
        #[arg(long, default_value_t = 10)]
        clients: usize,
        /// Shamir threshold t (at most clients - t may drop out).
        #[arg(long, default_value_t = 6)]
        threshold: usize,
        /// Clients that drop out after the shares (their masks are rebuilt by the server).
        #[arg(long, default_value_t = 1)]
        dropped: usize,
        /// SecAgg+ neighbourhood degree (default: every pair).
        #[arg(long)]
        degree: Option<usize>,
        /// Repeats (medians reported).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
    },
    /// Parameter streaming over TLS loopback: a set pulled as a task and pushed as an upload
    /// by the real federation client and server, against a plain TCP socket copy timed in
    /// the same repeat.
    Net {
        /// Payload size in MiB (400 MiB: a 100M-parameter f32 set).
        #[arg(long, default_value_t = 400)]
        mib: usize,
        /// Timed repeats (socket, pull and push interleaved; one untimed repeat first).
        #[arg(long, default_value_t = 5)]
        repeats: usize,
        /// zstd level for tasks and uploads (default: uncompressed).
        #[arg(long)]
        zstd: Option<i32>,
    },
    /// Data pipeline (decode + SmolVLA transform + batch) frames/s, against LeRobot's own
    /// loader on the same files when a Python with lerobot is given.
    Data {
        /// Frames per synthetic dataset.
        #[arg(long, default_value_t = 200)]
        frames: usize,
        /// Loader workers (covla threads; LeRobot DataLoader workers).
        #[arg(long, default_value_t = 2)]
        workers: usize,
        /// A Python interpreter with lerobot 0.6.1 installed, for the LeRobot baseline.
        #[arg(long)]
        lerobot_python: Option<std::path::PathBuf>,
        /// Resize target of the SmolVLA transform (SmolVLA uses 512).
        #[arg(long, default_value_t = 512)]
        resize: usize,
    },
    /// Tabletop environment steps per second with both cameras rendered, on one core.
    Tabletop {
        /// Camera resolutions to measure.
        #[arg(long, value_delimiter = ',', default_values_t = vec![32, 64, 128, 256])]
        resolution: Vec<usize>,
        /// Seconds per resolution.
        #[arg(long, default_value_t = 1.0)]
        seconds: f64,
    },
}

/// A benchmark's working folder: the one the user named (kept), or a fresh temporary one that
/// is removed when this is dropped, whether the benchmark succeeded or not (a full-size
/// policy bench writes gigabytes of weights there).
pub(crate) struct WorkDir {
    path: std::path::PathBuf,
    remove: bool,
}

impl WorkDir {
    /// `given`, or `<temp>/<prefix>-<pid>`.
    pub(crate) fn new(given: Option<&std::path::Path>, prefix: &str) -> Self {
        match given {
            Some(p) => Self { path: p.to_path_buf(), remove: false },
            None => Self {
                path: std::env::temp_dir().join(format!("{prefix}-{}", std::process::id())),
                remove: true,
            },
        }
    }

    /// The folder.
    pub(crate) fn path(&self) -> &std::path::Path {
        &self.path
    }
}

impl Drop for WorkDir {
    fn drop(&mut self) {
        if self.remove {
            let _ = std::fs::remove_dir_all(&self.path);
        }
    }
}

/// The 1-minute load average (`/proc/loadavg`), or `?`: every benchmark prints it before and
/// after, since a ratio on a shared machine means little without it.
pub(crate) fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next().map(str::to_string))
        .unwrap_or_else(|| "?".into())
}

pub fn run(b: &Bench) -> anyhow::Result<()> {
    let before = load_average();
    let out = run_one(b);
    if out.is_ok() {
        println!("machine load (1-min average): {before} before, {} after", load_average());
    }
    out
}

fn run_one(b: &Bench) -> anyhow::Result<()> {
    match b {
        &Bench::Aggregate { params, clients, threads, repeats } => {
            let r = covla_fed::bench::aggregate(params, clients, threads, repeats)?;
            println!(
                "{} clients x {} f32 parameters, {} threads, {} repeats (each times the baseline \
                 and every pass back to back; medians of times and of per-repeat ratios)",
                r.clients, r.params, r.threads, r.repeats
            );
            println!("{:<62} {:>9} {:>8} {:>8}", "pass", "GB moved", "GB/s", "vs copy");
            for m in &r.rows {
                println!(
                    "{:<62} {:>9.2} {:>8.2} {:>8.2}",
                    m.name,
                    m.bytes as f64 / 1e9,
                    m.gbps(),
                    m.ratio
                );
            }
            Ok(())
        }
        &Bench::Net { mib, repeats, zstd } => bench_net(mib, repeats, zstd),
        &Bench::Secagg { params, clients, threshold, dropped, degree, repeats } => {
            let degree = degree.unwrap_or(clients.saturating_sub(1));
            let r =
                covla_secagg::bench::round(params, clients, threshold, degree, dropped, repeats)?;
            println!(
                "{clients} clients ({dropped} dropped after the shares), threshold {threshold}, \
                 degree {degree}, \
                 {params} f32 parameters, {} fractional bits, {repeats} repeats (medians)",
                r.bits
            );
            println!("{:<48} {:>10} {:>10}", "phase", "seconds", "vs plain");
            for (name, s) in [
                ("keys and shares (all clients)", r.setup_s),
                ("encode and mask (one client)", r.mask_s),
                ("server: sum, unmask, decode", r.server_s),
                ("plain sum of the same vectors (baseline)", r.plain_s),
            ] {
                println!("{name:<48} {s:>10.4} {:>10.2}", s / r.plain_s);
            }
            println!("worst |decoded - plain| of the sum: {:.3e}", r.worst_error);
            Ok(())
        }
        Bench::Data { frames, workers, lerobot_python, resize } => {
            bench_data(*frames, *workers, lerobot_python.as_deref(), *resize)
        }
        Bench::Tabletop { resolution, seconds } => {
            println!("{:<12} {:>12} {:>16}", "resolution", "steps/s", "ms per step");
            for &r in resolution {
                let rep = covla_tabletop::bench::run(r, *seconds)?;
                println!(
                    "{:<12} {:>12.0} {:>16.4}",
                    format!("{r}x{r}"),
                    rep.steps_per_second,
                    1e3 / rep.steps_per_second
                );
            }
            Ok(())
        }
    }
}

fn bench_data(
    frames: usize,
    workers: usize,
    python: Option<&std::path::Path>,
    resize: usize,
) -> anyhow::Result<()> {
    use covla_data::bench::{bench_dataset, synthetic_dataset};
    use covla_data::sampler::ImageTransform;
    let work = WorkDir::new(None, "covla-bench-data");
    let scratch = work.path();
    println!(
        "{:<22} {:>12} {:>14} {:>8}   (decode + resize-with-pad to {resize} + [-1, 1] + batch 8, {workers} workers)",
        "dataset", "covla fr/s", "LeRobot fr/s", "ratio"
    );
    for (dtype, name) in [("image", "png"), ("video", "av1")] {
        for size in [64usize, 512] {
            let dir = scratch.join(format!("{name}-{size}"));
            let _ = std::fs::remove_dir_all(&dir);
            synthetic_dataset(&dir, dtype, size, frames)?;
            let ds = std::sync::Arc::new(covla_data::LeRobotDataset::open(&dir)?);
            let ours = bench_dataset(ds, name, ImageTransform::SmolVla { size: resize }, workers)?;
            let theirs = match python {
                Some(py) => Some(covla_data::lerobot_baseline::lerobot_loader_fps(
                    py, &dir, workers, resize,
                )?),
                None => None,
            };
            println!(
                "{:<22} {:>12.1} {:>14} {:>8}",
                format!("{name} {size}x{size}"),
                ours.fps,
                theirs.map_or("-".into(), |t| format!("{t:.1}")),
                theirs.map_or("-".into(), |t| format!("{:.2}", ours.fps / t))
            );
            let _ = std::fs::remove_dir_all(&dir);
        }
    }
    if python.is_none() {
        println!(
            "(LeRobot not measured: pass --lerobot-python PATH to a Python with lerobot 0.6.1)"
        );
    }
    Ok(())
}

fn bench_net(mib: usize, repeats: usize, zstd: Option<i32>) -> anyhow::Result<()> {
    use covla_net::Compression;
    use covla_net::bench::{NetBenchConfig, spread};
    let compression = match zstd {
        None => Compression::None,
        Some(level @ 1..=22) => Compression::Zstd { level },
        Some(l) => anyhow::bail!("--zstd {l}: zstd levels are 1 to 22"),
    };
    anyhow::ensure!(mib > 0 && mib <= 4096, "--mib {mib}: give 1 to 4096");
    anyhow::ensure!(repeats > 0, "--repeats must be at least 1");
    let cfg = NetBenchConfig { bytes: mib << 20, repeats, compression };
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| anyhow::anyhow!("starting the async runtime: {e}"))?;
    let r = runtime.block_on(covla_net::bench::run(cfg))?;
    let gib = r.bytes as f64 / f64::from(1u32 << 30);
    println!(
        "{mib} MiB of f32 weights ({} on the wire), {repeats} repeats, client and server in \
         one process on loopback (medians [min, max])",
        if r.wire_bytes == r.bytes {
            "uncompressed".to_owned()
        } else {
            format!("zstd level {}: {} bytes", zstd.unwrap_or(0), r.wire_bytes)
        }
    );
    println!("{:<36} {:>24} {:>24} {:>22}", "transfer", "seconds", "GiB/s", "vs socket");
    for row in &r.rows {
        let (s, lo, hi) = spread(&row.seconds);
        let (v, vlo, vhi) = spread(&row.vs_socket);
        println!(
            "{:<36} {:>24} {:>24} {:>22}",
            row.name,
            format!("{s:.3} [{lo:.3}, {hi:.3}]"),
            format!("{:.2} [{:.2}, {:.2}]", gib / s, gib / hi, gib / lo),
            format!("{v:.2} [{vlo:.2}, {vhi:.2}]"),
        );
    }
    Ok(())
}
