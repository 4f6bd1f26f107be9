//! Same seed: same initial state, frames and trajectory; results independent of batching.

use covla_tabletop::{
    Action, Env, EnvConfig, EvalConfig, ExpertConfig, ExpertPolicy, RandomPolicy, Suite, evaluate,
    run_episode,
};

fn frame_bytes(rec: &covla_tabletop::EpisodeRecord) -> Vec<u8> {
    let mut out = Vec::new();
    for o in &rec.observations {
        out.extend_from_slice(o.top.data());
        out.extend_from_slice(o.wrist.data());
        out.extend(o.state.iter().flat_map(|v| v.to_le_bytes()));
    }
    out.extend(rec.actions.iter().flat_map(|a| a.to_array()).flat_map(f32::to_le_bytes));
    out
}

#[test]
fn same_seed_same_frames_and_trajectory() {
    for suite in Suite::ALL {
        let task = suite.task(4).unwrap();
        let env = EnvConfig::default();
        let mut p1 = ExpertPolicy::new(ExpertConfig::default());
        let mut p2 = ExpertPolicy::new(ExpertConfig::default());
        let a = run_episode(&mut p1, &task, &env, 77, true).unwrap();
        let b = run_episode(&mut p2, &task, &env, 77, true).unwrap();
        assert!(a.success);
        assert_eq!(a.observations.len(), a.actions.len() + 1);
        assert_eq!(a.states.len(), a.actions.len() + 1);
        assert_eq!(frame_bytes(&a), frame_bytes(&b));
        let c = run_episode(&mut p2, &task, &env, 78, true).unwrap();
        assert_ne!(frame_bytes(&a), frame_bytes(&c), "{suite}: seed must matter");
    }
}

#[test]
fn reset_reproduces_a_fresh_environment() {
    let task = Suite::Goal.task(2).unwrap();
    let cfg = EnvConfig { resolution: 48, ..EnvConfig::default() };
    let mut fresh = Env::new(task.clone(), &cfg, 5).unwrap();
    let mut reused = Env::new(task, &cfg, 99).unwrap();
    for _ in 0..7 {
        reused.step(&Action::new(0.3, 0.9, 1.0)).unwrap();
    }
    let o1 = fresh.observe();
    let o2 = reused.reset(5);
    assert_eq!(o1, o2);
    assert_eq!(fresh.scene(), reused.scene());
    for i in 0..10 {
        let a = Action::new(0.1 * i as f32 - 0.5, 1.0, if i > 5 { 1.0 } else { -1.0 });
        assert_eq!(fresh.step(&a).unwrap(), reused.step(&a).unwrap());
    }
}

#[test]
fn results_do_not_depend_on_batch_size_or_threads() {
    let base =
        EvalConfig { episodes_per_task: 6, seed: 21, batch_size: 1, ..EvalConfig::default() };
    let other = EvalConfig { batch_size: 7, threads: 2, ..base.clone() };
    for (a, b) in [
        (
            evaluate(&mut RandomPolicy::new(), &[Suite::Spatial], &base).unwrap(),
            evaluate(&mut RandomPolicy::new(), &[Suite::Spatial], &other).unwrap(),
        ),
        (
            evaluate(&mut ExpertPolicy::default(), &[Suite::Long], &base).unwrap(),
            evaluate(&mut ExpertPolicy::default(), &[Suite::Long], &other).unwrap(),
        ),
    ] {
        assert_eq!(a.suites, b.suites);
        assert_eq!(a.env_steps, b.env_steps);
        assert!(a.policy_calls > b.policy_calls, "batching means fewer calls");
    }
}
