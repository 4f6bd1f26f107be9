use std::fmt::Write as _;
use std::path::PathBuf;

use anyhow::Context;
use covla_fed::convex::{Comparison, compare};
use covla_report::{LineChart, Series};

use crate::util::write_atomic;

/// Flags of `covla convex`.
#[derive(clap::Args)]
pub struct Args {
    /// Clients (each with its own quadratic).
    #[arg(long, default_value_t = 10)]
    clients: usize,
    /// Dimension of x.
    #[arg(long, default_value_t = 50)]
    dim: usize,
    /// Communication rounds.
    #[arg(long, default_value_t = 200)]
    rounds: usize,
    /// Local gradient steps per round (K).
    #[arg(long, default_value_t = 10)]
    local_steps: usize,
    /// ADMM penalty rho (also FedProx's mu); of the order of the curvature (0.2 to 8 here).
    #[arg(long, default_value_t = 1.0)]
    rho: f64,
    /// Over-relaxation alpha.
    #[arg(long, default_value_t = 1.8)]
    alpha: f64,
    /// Fraction of clients per round.
    #[arg(long, default_value_t = 1.0)]
    participation: f64,
    /// Seed of the problem and of participation.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output folder for the plot and the CSV.
    #[arg(long, default_value = "runs/convex")]
    out: PathBuf,
}

pub fn run(a: &Args) -> anyhow::Result<()> {
    let c = Comparison {
        clients: a.clients,
        dim: a.dim,
        rounds: a.rounds,
        local_steps: a.local_steps,
        rho: a.rho,
        alpha: a.alpha,
        participation: a.participation,
        seed: a.seed,
    };
    let curves = compare(&c)?;
    println!(
        "Relative distance to the centralized optimum, ‖z − x*‖/‖x*‖ ({} clients, d = {}, K = {}, \
         {:.0}% participation)",
        a.clients,
        a.dim,
        a.local_steps,
        a.participation * 100.0
    );
    let marks: Vec<usize> = [1, 10, 50, 100, 200, 500, 1000, 2000, 5000]
        .into_iter()
        .filter(|&r| r < a.rounds)
        .chain([a.rounds])
        .collect();
    let mut table = format!("{:<28}", "round");
    for r in &marks {
        let _ = write!(table, "{r:>11}");
    }
    println!("{table}");
    for curve in &curves {
        let mut line = format!("{:<28}", curve.label);
        for &r in &marks {
            let _ = write!(line, "{:>11.3e}", curve.distance[r - 1]);
        }
        println!("{line}");
    }

    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut csv = String::from("round");
    for c in &curves {
        let _ = write!(csv, ",{}", c.label.replace(',', ";"));
    }
    csv.push('\n');
    for r in 0..a.rounds {
        let _ = write!(csv, "{}", r + 1);
        for c in &curves {
            let _ = write!(csv, ",{:e}", c.distance[r]);
        }
        csv.push('\n');
    }
    let csv_path = a.out.join("convex.csv");
    write_atomic(&csv_path, csv.as_bytes())?;
    let chart = LineChart {
        title: format!("Distance to the centralized optimum ({} heterogeneous clients)", a.clients),
        x_label: "round".into(),
        y_label: "‖z − x*‖ / ‖x*‖".into(),
        log_y: true,
        series: curves
            .iter()
            .map(|c| Series {
                label: c.label.clone(),
                points: c.distance.iter().enumerate().map(|(i, d)| ((i + 1) as f64, *d)).collect(),
                marker: None,
            })
            .collect(),
    };
    let png = a.out.join("convex.png");
    chart.save_png(&png, 960, 600)?;
    chart.save_svg(&a.out.join("convex.svg"), 960, 600)?;
    println!("wrote {}, {} and convex.svg", png.display(), csv_path.display());
    Ok(())
}
