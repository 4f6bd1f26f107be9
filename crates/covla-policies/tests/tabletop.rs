//! The tiny tabletop SmolVLA as a `covla_tabletop::Policy`: closed-loop episodes end to end
//! through `covla_tabletop::eval`, deterministic for a seed, chunks of n_action_steps.
#![allow(clippy::unwrap_used)]

use covla_policies::nn::Device;
use covla_policies::processor::{NormMode, Normalizer, PolicyProcessors, Stats};
use covla_policies::smolvla::Feature;
use covla_policies::tabletop::{TabletopVla, tiny_tabletop_policy};
use covla_tabletop::{
    Action, EnvConfig, EvalConfig, Policy, PolicyInput, Suite, TaskInfo, evaluate, evaluate_tasks,
};
use tch::Tensor;

/// Delegates to the real policy and records every chunk it returns.
struct Recording<P> {
    inner: P,
    chunks: Vec<Vec<Action>>,
    batch_sizes: Vec<usize>,
}

impl<P: Policy> Policy for Recording<P> {
    fn name(&self) -> String {
        self.inner.name()
    }
    fn reset(
        &mut self,
        s: usize,
        t: &TaskInfo,
        seed: u64,
    ) -> Result<(), covla_tabletop::PolicyError> {
        self.inner.reset(s, t, seed)
    }
    fn act(&mut self, i: &PolicyInput<'_>) -> Result<Vec<Action>, covla_tabletop::PolicyError> {
        self.inner.act(i)
    }
    fn act_batch(
        &mut self,
        i: &[PolicyInput<'_>],
    ) -> Result<Vec<Vec<Action>>, covla_tabletop::PolicyError> {
        let out = self.inner.act_batch(i)?;
        self.batch_sizes.push(i.len());
        self.chunks.extend(out.iter().cloned());
        Ok(out)
    }
}

fn eval_config(batch_size: usize) -> EvalConfig {
    EvalConfig {
        episodes_per_task: 1,
        seed: 3,
        batch_size,
        threads: 1,
        max_actions_per_chunk: None,
        env: EnvConfig::default(),
        record: None,
    }
}

fn policy(seed: u64) -> Recording<TabletopVla> {
    // Tests run in parallel threads; one intra-op thread each avoids oversubscribing 2 cores.
    covla_policies::nn::set_num_threads(1);
    let (p, tok) =
        tiny_tabletop_policy(EnvConfig::default().resolution, seed, Device::Cpu).unwrap();
    Recording {
        inner: TabletopVla::new(p, tok).unwrap(),
        chunks: Vec::new(),
        batch_sizes: Vec::new(),
    }
}

#[test]
fn closed_loop_episodes_run_and_are_deterministic() {
    let tasks: Vec<_> = Suite::Goal.tasks().into_iter().take(4).collect();
    let mut a = policy(11);
    let ra = evaluate_tasks(&mut a, &tasks, &eval_config(4)).unwrap();
    assert_eq!(ra.len(), 4);
    assert!(ra.iter().all(|t| t.episodes == 1));
    // Every chunk is n_action_steps (5) long; the first call batches all four slots.
    assert!(
        a.chunks.iter().all(|c| c.len() == 5),
        "{:?}",
        a.chunks.iter().map(Vec::len).collect::<Vec<_>>()
    );
    assert_eq!(a.batch_sizes[0], 4);
    assert!(
        a.chunks
            .iter()
            .flatten()
            .all(|x| x.dx.is_finite() && x.dy.is_finite() && x.grip.is_finite())
    );
    // 40 steps per single-placement episode, 5 actions per chunk.
    assert_eq!(a.chunks.len(), 4 * 40 / 5);

    let mut b = policy(11);
    let rb = evaluate_tasks(&mut b, &tasks, &eval_config(4)).unwrap();
    assert_eq!(ra, rb);
    assert_eq!(a.chunks, b.chunks);

    // Another weight seed gives other actions.
    let mut c = policy(12);
    evaluate_tasks(&mut c, &tasks, &eval_config(4)).unwrap();
    assert_ne!(a.chunks, c.chunks);
}

#[test]
fn full_suite_evaluation_runs_through_evaluate() {
    let mut p = policy(5);
    let report = evaluate(&mut p, &[Suite::Spatial], &eval_config(10)).unwrap();
    assert_eq!(report.policy, "smolvla");
    assert_eq!(report.suites[0].tasks.len(), 10);
    assert_eq!(report.env_steps, 10 * 40);
    assert!((0.0..=1.0).contains(&report.success_rate));
    assert_eq!(report.policy_calls, 40 / 5);
}

#[test]
fn unnormaliser_and_normaliser_are_applied() {
    let (pol, tok) = tiny_tabletop_policy(EnvConfig::default().resolution, 1, Device::Cpu).unwrap();
    // std 0: every unnormalised action is exactly the mean, whatever the model predicts.
    let mean = Tensor::from_slice(&[0.25f32, -0.5, 0.75]);
    let mut stats = Stats::new();
    let a = stats.entry("action".into()).or_default();
    a.insert("mean".into(), mean);
    a.insert("std".into(), Tensor::zeros([3], (tch::Kind::Float, tch::Device::Cpu)));
    let mut s = stats.entry("observation.state".into()).or_default();
    s.insert("mean".into(), Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0]));
    s = stats.entry("observation.state".into()).or_default();
    s.insert("std".into(), Tensor::from_slice(&[2.0f32, 2.0, 2.0, 2.0]));
    let features = vec![
        ("observation.state".to_string(), Feature { kind: "STATE".into(), shape: vec![4] }),
        ("action".to_string(), Feature { kind: "ACTION".into(), shape: vec![3] }),
    ];
    let map =
        vec![("STATE".to_string(), NormMode::MeanStd), ("ACTION".to_string(), NormMode::MeanStd)];
    let mut stats2 = Stats::new();
    for (k, v) in &stats {
        stats2.insert(k.clone(), v.iter().map(|(n, t)| (n.clone(), t.copy())).collect());
    }
    let pre = Normalizer::new(features.clone(), map.clone(), 1e-8, stats).unwrap();
    let post = Normalizer::new(features, map, 1e-8, stats2).unwrap();
    let mut p = TabletopVla::new(pol, tok).unwrap().with_processors(PolicyProcessors {
        normalizer: pre,
        tokenizer: None,
        unnormalizer: post,
    });
    let task = Suite::Goal.task(0).unwrap();
    let mut env = covla_tabletop::Env::new(task.clone(), &EnvConfig::default(), 0).unwrap();
    let obs = env.observe();
    p.reset(0, task.info(), 0).unwrap();
    let input = PolicyInput {
        slot: 0,
        observation: &obs,
        instruction: task.instruction(),
        task: task.info(),
        step: 0,
        privileged: env.scene(),
    };
    let batch = p.batch(&[input]).unwrap();
    let st = Vec::<f32>::try_from(batch["observation.state"].flatten(0, -1)).unwrap();
    for (i, (&got, &raw)) in st.iter().zip(&obs.state).enumerate() {
        let want = (raw - (i as f32 + 1.0)) / (2.0 + 1e-8);
        assert_eq!(got, want, "state {i}");
    }
    let img = &batch["observation.images.top"];
    assert_eq!(img.size(), [1, 3, 64, 64]);
    // CHW in [0, 1]: pixel (x=5, y=7) channel 1 is byte / 255.
    let px = obs.top.pixel(5, 7).unwrap();
    assert_eq!(img.double_value(&[0, 1, 7, 5]) as f32, f32::from(px[1]) / 255.0);
    let chunk = p.act(&input).unwrap();
    assert_eq!(chunk.len(), 5);
    assert!(chunk.iter().all(|a| *a == Action::new(0.25, -0.5, 0.75)), "{chunk:?}");
    // A slot that was never reset has no noise generator.
    let other = PolicyInput { slot: 3, ..input };
    assert!(p.act(&other).is_err());
}

#[test]
fn tiny_config_is_small_seeded_and_pytorch_initialised() {
    use covla_policies::nn::Init;
    let res = EnvConfig::default().resolution;
    let (a, tok) = tiny_tabletop_policy(res, 7, Device::Cpu).unwrap();
    let (b, _) = tiny_tabletop_policy(res, 7, Device::Cpu).unwrap();
    let (c, _) = tiny_tabletop_policy(res, 8, Device::Cpu).unwrap();
    let emb = &a
        .store
        .get("model.vlm_with_expert.vlm.model.text_model.embed_tokens.weight")
        .unwrap()
        .tensor;
    assert_eq!(emb.size(), [tok.vocab_size() as i64, 64]);
    assert_eq!(a.model.vlm_with_expert.expert_hidden, 48);
    assert_eq!(a.model.vlm_with_expert.text_model.layers.len(), 4);
    assert_eq!((a.config.chunk_size, a.config.n_action_steps), (10, 5));
    // Everything but what LeRobot always freezes (last VLM layer, final norm, lm_head) trains.
    assert!(a.store.trainable().iter().any(|(n, _)| n.contains(".vision_model.")));
    let mut differs = 0;
    for (n, p) in a.store.iter() {
        let t = &p.tensor;
        assert!(t.equal(&b.store.get(n).unwrap().tensor), "{n}: same seed, other weights");
        if !t.equal(&c.store.get(n).unwrap().tensor) {
            differs += 1;
        }
        let x = t.to_kind(tch::Kind::Double);
        let n_el = t.numel() as f64;
        match p.init {
            Init::Zeros => assert_eq!(x.abs().max().double_value(&[]), 0.0, "{n}"),
            Init::Ones => assert_eq!((x - 1.0).abs().max().double_value(&[]), 0.0, "{n}"),
            Init::Uniform(bound) => {
                assert!(x.abs().max().double_value(&[]) <= bound, "{n}");
                if n_el >= 4096.0 {
                    // U(-b, b) has standard deviation b/√3.
                    let sd = x.std(true).double_value(&[]);
                    assert!((sd / (bound / 3f64.sqrt()) - 1.0).abs() < 0.05, "{n}: sd {sd}");
                }
            }
            Init::Normal(s) => {
                if n_el >= 1024.0 {
                    let sd = x.std(true).double_value(&[]);
                    assert!((sd / s - 1.0).abs() < 0.08, "{n}: sd {sd}");
                }
            }
        }
    }
    assert!(differs > 50, "only {differs} tensors depend on the seed");
}
