//! `covla`: the command line. Each subcommand parses its flags and calls into the libraries.

mod bench;
mod convex;
mod credentials;
mod dataset;
mod deploy;
mod eval;
mod heap;
mod policy;
mod serve;
mod sim;
mod simulate;
mod util;

use clap::{Parser, Subcommand};

/// Federated training of vision-language-action policies (Co-VLA and baselines).
#[derive(Parser)]
#[command(name = "covla", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run an experiment: N federated clients in one process, every strategy side by side
    /// (default: the tabletop main job).
    Simulate(simulate::Args),
    /// Centralized training on the pooled data of an experiment's clients.
    Train(simulate::Args),
    /// Co-VLA against FedAvg, FedProx, DiLoCo and centralized training on convex quadratics.
    Convex(convex::Args),
    /// LeRobot datasets: inspect and export frames.
    #[command(subcommand)]
    Dataset(dataset::Dataset),
    /// The built-in tabletop benchmark: record demonstrations.
    #[command(subcommand)]
    Sim(sim::Sim),
    /// Evaluate a policy.
    #[command(subcommand)]
    Eval(eval::Eval),
    /// SmolVLA and X-VLA policies: parameter counts, a forward pass on a saved batch.
    #[command(subcommand)]
    Policy(policy::Policy),
    /// Benchmarks that print their ratio against a baseline measured in the same run.
    #[command(subcommand)]
    Bench(bench::Bench),
    /// Serve a policy folder to a simulator or robot over gRPC (see docs/serving.md).
    Serve(serve::Args),
    /// Bearer-token credentials for `covla serve` and the federation.
    #[command(subcommand)]
    Credentials(credentials::Credentials),
    /// Serve one run of an experiment to federated clients over gRPC.
    Server(deploy::ServerArgs),
    /// Join a served run as a federated client, training on local data.
    Client(deploy::ClientArgs),
}

/// Logs of the libraries (covla-net's refusals, joins, rounds) go to stderr; `RUST_LOG`
/// overrides the default of warnings, plus info lines of every `covla*` target (a directive's
/// target matches by prefix).
fn init_logging() {
    use tracing_subscriber::EnvFilter;
    let filter =
        EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("warn,covla=info"));
    // Fails only when a subscriber is already set, which then keeps logging.
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(false)
        .try_init();
}

// Counted so that `covla server` can report the most memory its rounds held (issue 15's
// server row); the cost is two relaxed atomics per Rust allocation.
#[global_allocator]
static ALLOC: heap::Counting = heap::Counting;

fn main() -> anyhow::Result<()> {
    init_logging();
    match Cli::parse().command {
        Command::Simulate(a) => simulate::simulate(&a),
        Command::Train(a) => simulate::train(&a),
        Command::Convex(a) => convex::run(&a),
        Command::Dataset(d) => dataset::run(&d),
        Command::Eval(e) => eval::run(&e),
        Command::Sim(s) => sim::run(&s),
        Command::Policy(p) => policy::run(&p),
        Command::Bench(b) => bench::run(&b),
        Command::Serve(a) => serve::run(&a),
        Command::Credentials(c) => credentials::run(&c),
        Command::Server(a) => deploy::server(&a),
        Command::Client(a) => deploy::client(&a),
    }
}
