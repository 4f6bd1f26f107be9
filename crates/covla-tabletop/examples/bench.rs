//! Prints environment steps per second (both cameras rendered, one core) per resolution.
//! Usage: `cargo run --release -p covla-tabletop --example bench [SECONDS]`.

use covla_tabletop::TabletopError;
use covla_tabletop::bench;

fn main() -> Result<(), TabletopError> {
    let seconds = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(2.0);
    for res in [32, 64, 128, 256] {
        let r = bench::run(res, seconds)?;
        println!(
            "{res:>3}x{res:<3} {:>9.0} steps/s ({} steps in {:.2} s, top + wrist camera)",
            r.steps_per_second, r.steps, r.seconds
        );
    }
    Ok(())
}
