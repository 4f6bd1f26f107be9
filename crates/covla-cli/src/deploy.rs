//! `covla server` and `covla client`: one run of an experiment deployed over covla-net's
//! federation service (the library side is `covla_runtime::deploy`).

use std::io::Write;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, bail};
use covla_net::ClientCredential;
use covla_runtime::ExperimentConfig;
use covla_runtime::deploy::{
    ClientCrash, ClientRunOptions, DeployProgress, ServerRunOptions, run_client, serve_experiment,
};

/// `covla server` flags.
#[derive(clap::Args)]
pub struct ServerArgs {
    /// Experiment file (TOML).
    #[arg(long)]
    config: PathBuf,
    /// The run (label) to serve.
    #[arg(long)]
    run: String,
    /// Address to listen on (port 0: any free port; the first stdout line names it).
    #[arg(long)]
    bind: SocketAddr,
    #[command(flatten)]
    tls: crate::util::TlsArgs,
    /// Registry of client token hashes; a client's position in it is its federation index.
    #[arg(long)]
    registry: PathBuf,
    /// Continue from the run's checkpoint.
    #[arg(long)]
    resume: bool,
    /// Output folder (default `<out_dir>/deploy`).
    #[arg(long)]
    out: Option<PathBuf>,
    /// LeRobot `meta/stats.json` of the clients' data, to save normalisers with the policy.
    #[arg(long)]
    stats: Option<PathBuf>,
    /// Seconds to wait for every registered client before round 1 (then `min_clients` do).
    #[arg(long, default_value_t = 600.0)]
    join_timeout_s: f64,
    #[command(flatten)]
    model: crate::util::ModelArgs,
}

/// `covla client` flags.
#[derive(clap::Args)]
pub struct ClientArgs {
    /// The client's credential file (from `covla credentials issue`).
    #[arg(long)]
    credentials: PathBuf,
    /// Experiment file (TOML), the same as the server's.
    #[arg(long)]
    config: PathBuf,
    /// The run (label) being served.
    #[arg(long)]
    run: String,
    /// Device this site trains on (`cpu`, `cuda`, `cuda:N`; `runtime.devices`).
    #[arg(long)]
    device: Option<String>,
    /// The federation's `meta/stats.json` (the one given to `covla server --stats`), so every
    /// site normalises alike; default: this site's own dataset's stats.
    #[arg(long)]
    stats: Option<PathBuf>,
    #[command(flatten)]
    model: crate::util::ModelArgs,
    /// The LeRobot dataset this site trains on.
    #[arg(long)]
    data: PathBuf,
    /// Train on this task's episodes only (client split N of the dataset).
    #[arg(long)]
    task: Option<usize>,
    /// Folder for the client's state between rounds (restored on start when present).
    #[arg(long)]
    state: Option<PathBuf>,
    /// Exit after answering this many rounds (a crash test; resumable with --state).
    #[arg(long)]
    stop_after: Option<usize>,
    /// Seconds to keep reconnecting while the server is unreachable (down, restarting), per
    /// outage; 0: exit at the first failure.
    #[arg(long, default_value_t = 60.0)]
    reconnect_s: f64,
    /// Fault injection for tests: on receiving the Nth task, neither train nor upload, and
    /// block (still heartbeating) until killed.
    #[arg(long, hide = true)]
    hang_after_task: Option<usize>,
    /// Fault injection for tests: `POINT:N` stops the process at POINT (trained, saved,
    /// uploaded) of the Nth task.
    #[arg(long, hide = true, value_parser = parse_crash)]
    crash_at: Option<(ClientCrash, usize)>,
    /// Fault injection for tests: spoil every secure-aggregation answer of one phase (`keys`:
    /// one public key advertised twice; `shares`: bytes that do not parse; `unmasking`: an
    /// answer that parses but rebuilds a wrong secret), as a hostile client would.
    #[arg(long, hide = true)]
    garble_secagg: Option<covla_runtime::deploy::Garble>,
}

fn parse_crash(s: &str) -> Result<(ClientCrash, usize), String> {
    let (point, n) = s.split_once(':').ok_or_else(|| format!("{s:?}: expected POINT:N"))?;
    let n = n.parse().map_err(|_| format!("{s:?}: N must be a task count"))?;
    Ok((point.parse()?, n))
}

fn report(p: DeployProgress) {
    // Progress is best-effort: a closed stream must not stop training.
    match p {
        DeployProgress::Listening(addr) => {
            let mut out = std::io::stdout().lock();
            let _ = writeln!(out, "covla server: listening on {addr}");
            let _ = out.flush();
        }
        DeployProgress::Phase(s) => {
            let _ = writeln!(std::io::stderr().lock(), "==> {s}");
        }
        DeployProgress::Round { round, rounds, used, rejected, seconds } => {
            let dropped: Vec<String> =
                rejected.iter().map(|(c, why)| format!("client {c}: {why}")).collect();
            let _ = writeln!(
                std::io::stderr().lock(),
                "round {round}/{rounds}: {used} upload(s), {seconds:.1}s{}",
                if dropped.is_empty() {
                    String::new()
                } else {
                    format!("; dropped {}", dropped.join("; "))
                }
            );
        }
    }
}

/// Runs `covla server`.
pub fn server(a: &ServerArgs) -> anyhow::Result<()> {
    let mut cfg = ExperimentConfig::from_file(&a.config)?;
    a.model.apply(&mut cfg)?;
    let security = a.tls.security(a.bind.ip())?;
    if !(a.join_timeout_s.is_finite() && a.join_timeout_s >= 0.0) {
        bail!("--join-timeout-s must be a non-negative number of seconds");
    }
    let opts = ServerRunOptions {
        bind: a.bind,
        security,
        registry: a.registry.clone(),
        resume: a.resume,
        out_dir: a.out.clone(),
        stats: a.stats.clone(),
        join_timeout: Duration::from_secs_f64(a.join_timeout_s),
    };
    let s = serve_experiment(&cfg, &a.run, &opts, &mut report)
        .with_context(|| format!("serving run `{}` of `{}`", a.run, cfg.name))?;
    println!(
        "covla server: {} rounds of `{}` done ({:.0} s, {} B down, {} B up, peak heap {} B); \
         policy {}{}",
        s.rounds,
        s.label,
        s.train_seconds,
        s.bytes_down,
        s.bytes_up,
        crate::heap::peak_bytes(),
        s.policy_dir.display(),
        if s.with_processors { "" } else { " (weights only)" }
    );
    Ok(())
}

/// Runs `covla client`.
pub fn client(a: &ClientArgs) -> anyhow::Result<()> {
    let mut cfg = ExperimentConfig::from_file(&a.config)?;
    a.model.apply(&mut cfg)?;
    if let Some(d) = &a.device {
        cfg.runtime.devices = vec![d.clone()];
    }
    let credential = ClientCredential::load(&a.credentials)?;
    if !(a.reconnect_s.is_finite() && a.reconnect_s >= 0.0) {
        bail!("--reconnect-s must be a non-negative number of seconds");
    }
    let opts = ClientRunOptions {
        data_dir: a.data.clone(),
        task: a.task,
        state_dir: a.state.clone(),
        stop_after: a.stop_after,
        reconnect: Duration::from_secs_f64(a.reconnect_s),
        hang_after_task: a.hang_after_task,
        crash_at: a.crash_at,
        garble: a.garble_secagg,
        stats: a.stats.clone(),
    };
    let s = run_client(&cfg, &a.run, &credential, &opts, &mut report)
        .with_context(|| format!("client {} of run `{}`", credential.client_id, a.run))?;
    println!(
        "covla client: {} as index {}: {} round(s){}",
        credential.client_id,
        s.index.map_or_else(|| "-".to_owned(), |i| i.to_string()),
        s.rounds,
        if s.stopped { ", stopped by the server" } else { ", stopped early (--stop-after)" }
    );
    Ok(())
}
