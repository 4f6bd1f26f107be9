//! The evaluator's protocol: chunks, batches, errors, reports and recordings.

use covla_tabletop::{
    Action, EnvConfig, EvalConfig, ExpertConfig, ExpertPolicy, Policy, PolicyError, PolicyInput,
    RecordConfig, Suite, TabletopError, TaskInfo, evaluate, evaluate_tasks,
};

fn cfg(episodes: usize) -> EvalConfig {
    EvalConfig { episodes_per_task: episodes, seed: 4, batch_size: 8, ..EvalConfig::default() }
}

#[test]
fn chunked_expert_matches_closed_loop_expert_with_fewer_calls() {
    let tasks = Suite::Goal.tasks();
    let mut one = ExpertPolicy::default();
    let mut five = ExpertPolicy::new(ExpertConfig { chunk: 5, ..ExpertConfig::default() });
    // One environment at a time, so every policy call is one query.
    let serial = EvalConfig { batch_size: 1, ..cfg(5) };
    let c1 = evaluate(&mut one, &[Suite::Goal], &serial).unwrap();
    let c5 = evaluate(&mut five, &[Suite::Goal], &serial).unwrap();
    // Simulating ahead on a copy of the scene is exact, so outcomes match step for step.
    assert_eq!(c1.suites, c5.suites);
    assert_eq!(c1.policy_calls, c1.env_steps);
    assert!(c5.policy_calls * 4 < c1.policy_calls, "{} vs {}", c5.policy_calls, c1.policy_calls);
    // Truncating chunks to 2 actions re-queries more often but still succeeds.
    let trunc = EvalConfig { max_actions_per_chunk: Some(2), ..cfg(5) };
    let r = evaluate_tasks(&mut five, &tasks, &trunc).unwrap();
    assert!(r.iter().all(|t| t.success_rate >= 0.95));
}

/// Checks that batched calls carry distinct slots, then forwards to the expert.
struct BatchSpy {
    inner: ExpertPolicy,
    largest_batch: usize,
}

impl Policy for BatchSpy {
    fn name(&self) -> String {
        "spy".into()
    }
    fn reset(&mut self, slot: usize, task: &TaskInfo, seed: u64) -> Result<(), PolicyError> {
        self.inner.reset(slot, task, seed)
    }
    fn act(&mut self, input: &PolicyInput<'_>) -> Result<Vec<Action>, PolicyError> {
        self.inner.act(input)
    }
    fn act_batch(&mut self, inputs: &[PolicyInput<'_>]) -> Result<Vec<Vec<Action>>, PolicyError> {
        let mut slots: Vec<usize> = inputs.iter().map(|i| i.slot).collect();
        slots.dedup();
        assert_eq!(slots.len(), inputs.len());
        for i in inputs {
            assert_eq!(i.observation.state.len(), covla_tabletop::STATE_DIM);
            assert_eq!(i.instruction, i.task.instruction);
            assert!(i.step < i.task.max_steps);
        }
        self.largest_batch = self.largest_batch.max(inputs.len());
        inputs.iter().map(|i| self.inner.act(i)).collect()
    }
}

#[test]
fn batched_policies_see_whole_batches() {
    let mut spy = BatchSpy { inner: ExpertPolicy::default(), largest_batch: 0 };
    let r = evaluate(&mut spy, &[Suite::Object], &cfg(3)).unwrap();
    assert_eq!(spy.largest_batch, 8);
    assert_eq!(r.policy, "spy");
    assert!(r.success_rate >= 0.95);
}

/// Misbehaves in a configurable way.
struct Broken(u8);

impl Policy for Broken {
    fn name(&self) -> String {
        "broken".into()
    }
    fn reset(&mut self, _: usize, _: &TaskInfo, _: u64) -> Result<(), PolicyError> {
        Ok(())
    }
    fn act(&mut self, _: &PolicyInput<'_>) -> Result<Vec<Action>, PolicyError> {
        match self.0 {
            0 => Ok(vec![]),
            1 => Ok(vec![Action::new(f32::NAN, 0.0, 0.0)]),
            _ => Err(PolicyError::Message("model exploded".into())),
        }
    }
    fn act_batch(&mut self, inputs: &[PolicyInput<'_>]) -> Result<Vec<Vec<Action>>, PolicyError> {
        if self.0 == 3 {
            return Ok(vec![]);
        }
        inputs.iter().map(|i| self.act(i)).collect()
    }
}

#[test]
fn misbehaving_policies_and_bad_configs_give_clear_errors() {
    let run = |p: &mut dyn Policy, c: &EvalConfig| evaluate(p, &[Suite::Spatial], c);
    assert!(matches!(run(&mut Broken(0), &cfg(1)), Err(TabletopError::EmptyChunk { .. })));
    assert!(matches!(run(&mut Broken(1), &cfg(1)), Err(TabletopError::NonFiniteAction(_))));
    let e = run(&mut Broken(2), &cfg(1)).unwrap_err();
    assert!(e.to_string().contains("model exploded"), "{e}");
    assert!(matches!(run(&mut Broken(3), &cfg(1)), Err(TabletopError::BatchSize { .. })));
    let mut ok = ExpertPolicy::default();
    let bad_res =
        EvalConfig { env: EnvConfig { resolution: 16, ..EnvConfig::default() }, ..cfg(1) };
    assert!(matches!(run(&mut ok, &bad_res), Err(TabletopError::Resolution { got: 16, .. })));
    let bad_batch = EvalConfig { batch_size: 0, ..cfg(1) };
    assert!(matches!(run(&mut ok, &bad_batch), Err(TabletopError::EvalConfig(_))));
    let bad_chunk = EvalConfig { max_actions_per_chunk: Some(0), ..cfg(1) };
    assert!(matches!(run(&mut ok, &bad_chunk), Err(TabletopError::EvalConfig(_))));
    // Zero episodes is not an error: an empty report.
    let r = run(&mut ok, &cfg(0)).unwrap();
    assert_eq!(r.suites[0].tasks[0].episodes, 0);
}

#[test]
fn report_round_trips_through_json() {
    let r =
        evaluate(&mut ExpertPolicy::default(), &[Suite::Spatial, Suite::Goal], &cfg(2)).unwrap();
    let json = serde_json::to_string_pretty(&r).unwrap();
    assert!(json.contains("\"suite\": \"spatial\""));
    assert!(json.contains("spatial_09"));
    let back: covla_tabletop::EvalReport = serde_json::from_str(&json).unwrap();
    assert_eq!(back, r);
    assert_eq!(r.suites.len(), 2);
    assert_eq!(r.suites[1].tasks.len(), 10);
    let text = r.to_string();
    assert!(
        text.contains("goal_03") && text.contains("spatial") && text.contains("100.0%"),
        "{text}"
    );
    let mean: f64 = r.suites[1].tasks.iter().map(|t| t.success_rate).sum::<f64>() / 10.0;
    assert!((r.suites[1].success_rate - mean).abs() < 1e-12);
}

#[test]
fn recording_writes_gifs_of_the_first_episodes() {
    let dir = std::env::temp_dir().join(format!("covla-tabletop-gif-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let config = EvalConfig {
        record: Some(RecordConfig { dir: dir.clone(), episodes_per_task: 1 }),
        env: EnvConfig { resolution: 32, ..EnvConfig::default() },
        ..cfg(2)
    };
    let tasks = vec![Suite::Long.task(0).unwrap(), Suite::Goal.task(1).unwrap()];
    evaluate_tasks(&mut ExpertPolicy::default(), &tasks, &config).unwrap();
    let mut names: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, ["goal_01_ep000_success.gif", "long_00_ep000_success.gif"]);
    let bytes = std::fs::read(dir.join(&names[0])).unwrap();
    assert_eq!(&bytes[..6], b"GIF89a");
    assert_eq!(u16::from_le_bytes([bytes[6], bytes[7]]), 64, "top | wrist side by side");
    std::fs::remove_dir_all(&dir).unwrap();
}
