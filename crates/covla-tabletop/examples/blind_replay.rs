//! How much do the tasks need vision? Replays the expert's actions from one seed open loop in
//! episodes of other seeds and prints the success rate per suite. A policy that ignores the
//! cameras can do about this well; the gap to 100% is what perception must buy.
//! Usage: `cargo run --release -p covla-tabletop --example blind_replay`.

use covla_tabletop::{
    Env, EnvConfig, ExpertConfig, ExpertPolicy, Suite, TabletopError, run_episode,
};

fn main() -> Result<(), TabletopError> {
    let cfg = EnvConfig { resolution: 32, ..EnvConfig::default() };
    let quiet = ExpertConfig { noise_std: 0.0, point_jitter: 0.0, chunk: 1 };
    for suite in Suite::ALL {
        let (mut ok, mut n) = (0usize, 0usize);
        for task in suite.tasks() {
            let demo = run_episode(&mut ExpertPolicy::new(quiet), &task, &cfg, 0, false)?;
            let mut env = Env::new(task.clone(), &cfg, 0)?;
            for seed in 1..=100 {
                env.reset(seed);
                for a in &demo.actions {
                    if env.is_done() {
                        break;
                    }
                    env.step(a)?;
                }
                ok += usize::from(env.is_success());
                n += 1;
            }
        }
        println!("{suite:<8} open-loop replay of one demo: {:.1}%", 100.0 * ok as f64 / n as f64);
    }
    Ok(())
}
