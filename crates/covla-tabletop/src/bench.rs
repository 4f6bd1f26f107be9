//! Environment throughput: steps per second with both cameras rendered.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::TabletopError;
use crate::env::{Env, EnvConfig};
use crate::rng::SplitMix64;
use crate::scene::Action;
use crate::suites::Suite;

/// Result of [`run`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BenchReport {
    /// Camera side length in pixels.
    pub resolution: usize,
    /// Steps taken (each renders the top and the wrist camera).
    pub steps: u64,
    /// Seconds measured.
    pub seconds: f64,
    /// `steps / seconds`.
    pub steps_per_second: f64,
}

/// Steps random actions through the goal-suite tasks (resetting when an episode ends) on the
/// calling thread for about `seconds`, rendering both cameras every step.
pub fn run(resolution: usize, seconds: f64) -> Result<BenchReport, TabletopError> {
    let config = EnvConfig { resolution, ..EnvConfig::default() };
    let tasks = Suite::Goal.tasks();
    let mut rng = SplitMix64::new(0);
    let mut envs =
        tasks.into_iter().map(|t| Env::new(t, &config, 0)).collect::<Result<Vec<_>, _>>()?;
    let start = Instant::now();
    let mut steps = 0u64;
    let mut checksum = 0u64;
    while steps == 0 || start.elapsed().as_secs_f64() < seconds {
        // Check the clock every 256 steps, not every step.
        for _ in 0..256 {
            let k = (steps % envs.len() as u64) as usize;
            let env = &mut envs[k];
            if env.is_done() {
                env.reset(rng.next_u64());
            }
            let a =
                Action::new(rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0));
            let out = env.step(&a)?;
            // Consume the frames so that rendering cannot be optimised away.
            checksum = checksum.wrapping_add(u64::from(out.observation.wrist.data()[0]));
            steps += 1;
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    std::hint::black_box(checksum);
    Ok(BenchReport { resolution, steps, seconds, steps_per_second: steps as f64 / seconds })
}

/// Environment steps per second (both cameras rendered) at `resolution`, measured for about
/// `seconds` on one core.
pub fn steps_per_second(resolution: usize, seconds: f64) -> Result<f64, TabletopError> {
    Ok(run(resolution, seconds)?.steps_per_second)
}

#[cfg(test)]
mod tests {
    #[test]
    fn bench_runs_and_rejects_bad_resolution() {
        let r = super::run(32, 0.01).unwrap();
        assert!(r.steps >= 256 && r.steps_per_second > 0.0);
        assert!(super::steps_per_second(8, 0.01).is_err());
    }
}
