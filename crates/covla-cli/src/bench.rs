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
        /// Repeats (the best is kept).
        #[arg(long, default_value_t = 3)]
        repeats: usize,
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

pub fn run(b: &Bench) -> anyhow::Result<()> {
    match b {
        &Bench::Aggregate { params, clients, threads, repeats } => {
            let r = covla_fed::bench::aggregate(params, clients, threads, repeats)?;
            println!(
                "{} clients x {} f32 parameters, {} threads, best of {repeats}",
                r.clients, r.params, r.threads
            );
            println!("{:<52} {:>10} {:>9} {:>8}", "pass", "GB moved", "GB/s", "vs copy");
            let base = r.rows.first().map(|m| m.gbps()).unwrap_or(f64::NAN);
            for m in &r.rows {
                println!(
                    "{:<52} {:>10.2} {:>9.2} {:>8.2}",
                    m.name,
                    m.bytes as f64 / 1e9,
                    m.gbps(),
                    m.gbps() / base
                );
            }
            Ok(())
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
