//! The scripted expert solves every task; a random policy almost never does.

use covla_tabletop::{
    EvalConfig, ExpertConfig, ExpertPolicy, RandomPolicy, Suite, evaluate, evaluate_tasks,
};

fn config(episodes: usize, seed: u64) -> EvalConfig {
    EvalConfig { episodes_per_task: episodes, seed, batch_size: 25, ..EvalConfig::default() }
}

#[test]
fn expert_succeeds_on_at_least_95_percent_of_every_task() {
    let mut expert = ExpertPolicy::new(ExpertConfig::default());
    let report = evaluate(&mut expert, &Suite::ALL, &config(50, 11)).unwrap();
    for suite in &report.suites {
        for t in &suite.tasks {
            println!("{} {:.2} {:.1} {}", t.task_id, t.success_rate, t.mean_steps, t.instruction);
            assert_eq!(t.episodes, 50);
            assert!(t.success_rate >= 0.95, "{}: {}", t.task_id, t.success_rate);
        }
    }
    assert_eq!(report.suites.len(), 4);
    assert!(report.env_steps > 0 && report.policy_calls > 0);
}

#[test]
fn noisier_expert_is_still_reliable_and_actually_noisy() {
    // Noise must change trajectories (demos are diverse) without breaking the expert.
    let mut a = ExpertPolicy::new(ExpertConfig { noise_std: 0.3, ..ExpertConfig::default() });
    let tasks = Suite::Long.tasks();
    let reports = evaluate_tasks(&mut a, &tasks, &config(20, 3)).unwrap();
    for t in &reports {
        assert!(t.success_rate >= 0.95, "{}: {}", t.task_id, t.success_rate);
    }
    let quiet = ExpertConfig { noise_std: 0.0, point_jitter: 0.0, chunk: 1 };
    let mut q = ExpertPolicy::new(quiet);
    let task = &tasks[0];
    let env = covla_tabletop::EnvConfig::default();
    let r1 = covla_tabletop::run_episode(&mut q, task, &env, 5, false).unwrap();
    let r2 = covla_tabletop::run_episode(&mut a, task, &env, 5, false).unwrap();
    assert!(r1.success && r2.success);
    assert_ne!(r1.actions, r2.actions);
}

#[test]
fn random_policy_stays_near_zero() {
    let mut random = RandomPolicy::new();
    // Random actions do not look at images; small cameras keep the test quick.
    let small = covla_tabletop::EnvConfig { resolution: 32, ..Default::default() };
    let report =
        evaluate(&mut random, &Suite::ALL, &EvalConfig { env: small, ..config(50, 5) }).unwrap();
    for suite in &report.suites {
        println!("{} random {:.3}", suite.suite, suite.success_rate);
        assert!(suite.success_rate <= 0.05, "{}: {}", suite.suite, suite.success_rate);
        for t in &suite.tasks {
            assert!(t.success_rate <= 0.12, "{}: {}", t.task_id, t.success_rate);
        }
    }
}
