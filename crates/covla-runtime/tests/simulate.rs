//! The runtime end to end on the seconds-long smoke preset: determinism, bit-exact resumption
//! after a stop, and bad uploads dropped without touching the strategy's state.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};

use covla_runtime::coordinator::{Coordinator, InMemory, Transport};
use covla_runtime::protocol::{ResultMsg, TaskMsg};
use covla_runtime::{ExperimentConfig, Progress, RunOptions, run_experiment};

fn tmp(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn smoke(out: &Path, data: &Path) -> ExperimentConfig {
    let mut c = ExperimentConfig::preset("tabletop-smoke").unwrap();
    c.out_dir = Some(out.to_path_buf());
    c.data.path = Some(data.to_path_buf());
    c.eval.episodes_per_task = 0;
    c
}

/// The smoke preset writing to `out`, its Co-VLA run alone, without closed-loop evaluation.
fn co_vla_only(out: &Path) -> ExperimentConfig {
    let mut c = ExperimentConfig::preset("tabletop-smoke").unwrap();
    c.out_dir = Some(out.to_path_buf());
    c.eval.episodes_per_task = 0;
    c.runs.retain(|r| r.label() == "co_vla");
    c
}

fn model_bytes(out: &Path, run: &str) -> Vec<u8> {
    std::fs::read(out.join("runs").join(run).join("policy").join("model.safetensors")).unwrap()
}

fn metric_rows(out: &Path, run: &str) -> Vec<(u64, Vec<(String, f64)>)> {
    covla_report::read_jsonl(&out.join("runs").join(run).join("metrics.jsonl"))
        .unwrap()
        .into_iter()
        .map(|r| {
            let v =
                r.values.into_iter().filter(|(k, _)| !k.starts_with("time_")).collect::<Vec<_>>();
            (r.round, v)
        })
        .collect()
}

#[test]
fn resumed_runs_reproduce_the_uninterrupted_run_bit_exactly() {
    let data = tmp("sim-data");
    let a = tmp("sim-a");
    let b = tmp("sim-b");
    let mut quiet = |_p: covla_runtime::Progress| {};
    let cfg_a = smoke(&a, &data);
    let sa = run_experiment(&cfg_a, &RunOptions::default(), &mut quiet).unwrap();
    assert_eq!(sa.runs.len(), 3);
    for r in &sa.runs {
        assert_eq!(r.rounds, 2, "{}", r.label);
        assert!(r.final_loss.is_finite() && r.final_loss > 0.0);
        assert!(r.bytes_up > 0 && r.bytes_down > 0);
    }
    // Stop every run after one round, then resume from the checkpoints.
    let cfg_b = smoke(&b, &data);
    let stop = RunOptions { stop_after_rounds: Some(1), ..RunOptions::default() };
    let sb1 = run_experiment(&cfg_b, &stop, &mut quiet).unwrap();
    assert!(sb1.runs.iter().all(|r| r.rounds == 1));
    let resume = RunOptions { resume: true, ..RunOptions::default() };
    let sb = run_experiment(&cfg_b, &resume, &mut quiet).unwrap();
    for (ra, rb) in sa.runs.iter().zip(&sb.runs) {
        assert_eq!(rb.rounds, 2);
        assert_eq!(ra.final_loss.to_bits(), rb.final_loss.to_bits(), "{}", ra.label);
        assert!(
            model_bytes(&a, &ra.label) == model_bytes(&b, &rb.label),
            "{} model differs",
            ra.label
        );
        assert_eq!(metric_rows(&a, &ra.label), metric_rows(&b, &rb.label), "{}", ra.label);
    }
    // The saved policy folder loads back as a tabletop policy.
    covla_policies::tabletop::load_policy_dir(
        &a.join("runs/co_vla/policy"),
        covla_policies::nn::Device::Cpu,
    )
    .unwrap();
    // A different seed gives a different model (the comparison above can fail).
    let c = tmp("sim-c");
    let mut cfg_c = smoke(&c, &data);
    cfg_c.seed = 7;
    cfg_c.runs.truncate(1);
    let _ = std::fs::remove_dir_all(&c);
    cfg_c.data.path = Some(c.join("data"));
    run_experiment(&cfg_c, &RunOptions::default(), &mut quiet).unwrap();
    assert!(model_bytes(&a, "co_vla") != model_bytes(&c, "co_vla"));
}

/// Corrupts one client's upload on its way to the server.
struct Corrupting<'a> {
    inner: InMemory<'a>,
    victim: usize,
    how: fn(&mut ResultMsg),
}

impl Transport for Corrupting<'_> {
    fn exchange(
        &mut self,
        round: u64,
        tasks: Vec<(usize, TaskMsg)>,
    ) -> covla_runtime::Result<Vec<(usize, Result<ResultMsg, String>)>> {
        let mut out = self.inner.exchange(round, tasks)?;
        for (c, r) in &mut out {
            if *c == self.victim
                && let Ok(m) = r
            {
                (self.how)(m);
            }
        }
        Ok(out)
    }
}

#[test]
fn bad_uploads_are_dropped_with_their_reason_and_never_reach_the_model() {
    use covla_runtime::experiment::*;
    let data = tmp("bad-data");
    let out = tmp("bad-out");
    let cfg = smoke(&out, &data);
    let mut quiet = |_p: covla_runtime::Progress| {};
    let prep = prepare(&cfg, &mut quiet).unwrap();
    let run = &cfg.runs[0];
    let (_, steps, n) = run_shape(&cfg, &prep, run);
    let host = prep.data.host_normalizer(&prep.model.host_modes().unwrap()).unwrap();
    let policy = prep.model.initial_policy(&cfg, run, covla_policies::nn::Device::Cpu).unwrap();
    let init = policy.store().to_paramset(|_, p| p.trainable).unwrap();
    let mut workers = vec![covla_runtime::node::DeviceWorker {
        device: covla_policies::nn::Device::Cpu,
        trainer: covla_policies::train::VlaTrainer::new(
            policy,
            covla_runtime::node::SourceSlot::default(),
            train_settings(&cfg, 4, cfg.seed),
        ),
    }];
    let mut nodes: Vec<covla_runtime::node::ClientNode> = (0..n)
        .map(|i| covla_runtime::node::ClientNode {
            id: i,
            strategy: run.strategy.client(i).unwrap(),
            source: Some(
                covla_runtime::source::DatasetSource::new(
                    prep.data.dataset_of(i).unwrap().clone(),
                    prep.data.train_frames(i).unwrap(),
                    sampler_config(&cfg, &host, i),
                    prep.tokenizer.clone(),
                    covla_policies::nn::Device::Cpu,
                )
                .unwrap(),
            ),
            params: init.clone(),
            trainer_state: client_seed_state(i),
            num_samples: prep.data.train_frames(i).unwrap().len() as u64,
        })
        .collect();
    let infos: Vec<covla_fed::ClientInfo> =
        nodes.iter().map(|c| covla_fed::ClientInfo { num_samples: c.num_samples }).collect();
    let mut coord = Coordinator {
        server: run.strategy.server(&init, &infos).unwrap(),
        local_steps: steps,
        min_clients: 2,
        upload_dtype: Default::default(),
    };
    let all: Vec<usize> = (0..n).collect();
    type Corruption = fn(&mut ResultMsg);
    let corruptions: [(Corruption, &str); 4] = [
        (|m| m.payload = b"not safetensors at all".to_vec(), "upload of client 1"),
        (|m| m.payload.truncate(m.payload.len() / 2), "upload of client 1"),
        (
            |m| {
                // A NaN in the first tensor's data (after the 8-byte length and the header).
                let h = u64::from_le_bytes(m.payload[..8].try_into().unwrap()) as usize;
                m.payload[8 + h..8 + h + 4].copy_from_slice(&f32::NAN.to_le_bytes());
            },
            "",
        ),
        (|m| m.payload.extend_from_slice(&[0u8; 4096]), "upload of client 1"),
    ];
    for (how, _) in corruptions {
        let before = coord.server.state().unwrap();
        let outcome = {
            let inner = InMemory { nodes: &mut nodes, workers: &mut workers };
            let mut t = Corrupting { inner, victim: 1, how };
            coord.round(&all, &mut t).unwrap()
        };
        assert_eq!(outcome.rejected.len(), 1, "{:?}", outcome.rejected);
        assert_eq!(outcome.rejected[0].0, 1);
        assert!(!outcome.rejected[0].1.is_empty());
        assert_eq!(outcome.report.participants, vec![0, 2]);
        assert_ne!(coord.server.state().unwrap(), before);
        coord.server.global().check_finite().unwrap();
    }
    // With every upload needed, a bad one fails the round and changes nothing.
    coord.min_clients = 3;
    let before = coord.server.state().unwrap();
    let err = {
        let inner = InMemory { nodes: &mut nodes, workers: &mut workers };
        let mut t = Corrupting { inner, victim: 2, how: |m| m.payload.clear() };
        coord.round(&all, &mut t).unwrap_err()
    };
    assert!(err.to_string().contains("client 2"), "{err}");
    assert_eq!(coord.server.state().unwrap(), before);
}

#[test]
fn open_loop_error_is_measured_on_the_held_out_episodes_in_action_units() {
    let data = tmp("ol-data");
    let out = tmp("ol-out");
    let mut cfg = smoke(&out, &data);
    cfg.data.heldout_fraction = 0.5;
    cfg.runs.truncate(1);
    let mut quiet = |_p: covla_runtime::Progress| {};
    run_experiment(&cfg, &RunOptions::default(), &mut quiet).unwrap();
    let policy = out.join("runs/co_vla/policy");
    let ol = covla_runtime::openloop::OpenLoopConfig {
        policy: policy.clone(),
        data: vec![data.clone()],
        heldout_fraction: 0.5,
        seed: cfg.seed,
        stride: 1,
        batch_size: 16,
        device: covla_policies::nn::Device::Cpu,
    };
    let r = covla_runtime::openloop::evaluate(&ol).unwrap();
    assert_eq!(r.len(), 1);
    // One held-out episode per task of the 10-task suite (2 recorded per task).
    assert_eq!(r[0].episodes.len(), 10);
    let ds = covla_data::LeRobotDataset::open(&data).unwrap();
    let frames: usize = r[0].episodes.iter().map(|&e| ds.episode_range(e).unwrap().len()).sum();
    assert_eq!(r[0].frames, frames);
    assert_eq!(r[0].mae_per_dim.len(), 3);
    assert!(r[0].mae.is_finite() && r[0].mae > 0.0);
    let mean = r[0].mae_per_dim.iter().sum::<f64>() / 3.0;
    assert!((mean - r[0].mae).abs() < 1e-12);
    let rel = covla_runtime::openloop::relative_percent(&r, &r);
    assert!((rel[0].unwrap() - 100.0).abs() < 1e-9);
    // Same seed, same number.
    let again = covla_runtime::openloop::evaluate(&ol).unwrap();
    assert_eq!(again[0].mae.to_bits(), r[0].mae.to_bits());
    // A stride halves the frames (rounded up).
    let strided = covla_runtime::openloop::evaluate(&covla_runtime::openloop::OpenLoopConfig {
        stride: 2,
        ..ol
    })
    .unwrap();
    assert_eq!(strided[0].frames, frames.div_ceil(2));
}

/// `run_seeds` runs every method once per seed, each seed a full experiment in its own
/// folder, and pools them: the losses are the per-seed runs' own, the success counts are the
/// sums of every seed's episodes, the interval is Wilson's and brackets the pooled rate.
#[test]
fn seeds_are_run_apart_and_pooled_with_intervals() {
    let out = tmp("seeds");
    let mut cfg = ExperimentConfig::preset("tabletop-smoke").unwrap();
    cfg.out_dir = Some(out.clone());
    cfg.runs.retain(|r| r.label() != "fedavg");
    let mut quiet = |_: Progress| {};
    let opts = RunOptions::default();
    let s = covla_runtime::seeds::run_seeds(&cfg, &[0, 1], &opts, &mut quiet).unwrap();
    assert_eq!(
        s.runs.iter().map(|r| r.label.as_str()).collect::<Vec<_>>(),
        ["co_vla", "centralized"]
    );
    for r in &s.runs {
        assert_eq!(r.losses.len(), 2);
        let mut per_seed = Vec::new();
        let mut successes = 0;
        for seed in [0u64, 1] {
            let dir = out.join(format!("seed-{seed}"));
            let sum: serde_json::Value =
                serde_json::from_slice(&std::fs::read(dir.join("summary.json")).unwrap()).unwrap();
            let run = sum["runs"]
                .as_array()
                .unwrap()
                .iter()
                .find(|x| x["label"] == r.label.as_str())
                .unwrap();
            per_seed.push(run["final_loss"].as_f64().unwrap());
            successes += run["successes"].as_u64().unwrap() as usize;
            assert!(dir.join("report.md").is_file());
        }
        assert_eq!(r.losses, per_seed, "{}", r.label);
        assert_ne!(per_seed[0], per_seed[1], "{}: both seeds gave the same loss", r.label);
        // 3 tasks x 1 episode per seed.
        assert_eq!((r.episodes, r.successes), (6, successes), "{}", r.label);
        let (lo, hi) = r.success_ci.unwrap();
        let p = r.success.unwrap();
        assert!(lo <= p && p <= hi && hi - lo > 0.2, "{}: {p} in [{lo}, {hi}]", r.label);
    }
    assert_eq!(s.runs[0].separated_from_first, None);
    assert!(s.runs[1].separated_from_first.is_some());
    let md = std::fs::read_to_string(out.join("seeds.md")).unwrap();
    assert!(md.contains("success % [95% CI]") && md.contains("vs co_vla"), "{md}");
    let _ = std::fs::remove_dir_all(&out);
}

/// `[pretrain]`: the experiment first trains its model centralized on another suite, every
/// run fine-tunes that policy, a `pretrained` row evaluates it as it is, and a second
/// experiment with the same settings reuses the stage instead of training it again (the same
/// bytes, the same results).
#[test]
fn a_pretraining_stage_is_run_once_and_fine_tuned_by_every_run() {
    let out = tmp("pretrain");
    let mut cfg = ExperimentConfig::preset("tabletop-smoke").unwrap();
    cfg.out_dir = Some(out.clone());
    cfg.runs.retain(|r| r.label() == "co_vla");
    cfg.pretrain = Some(covla_runtime::config::PretrainConfig {
        suite: covla_tabletop::Suite::Object,
        episodes_per_task: Some(1),
        steps: 6,
        warmup_steps: 1,
    });
    cfg.validate("test").unwrap();
    let mut phases = Vec::new();
    let first = run_experiment(&cfg, &RunOptions::default(), &mut |p| {
        if let Progress::Phase(s) = p {
            phases.push(s);
        }
    })
    .unwrap();
    assert!(phases.iter().any(|p| p.starts_with("pretraining: centralized on the object suite")));
    let init = out.join("pretrain/runs/centralized/policy/model.safetensors");
    let init_bytes = std::fs::read(&init).unwrap();
    let labels: Vec<_> = first.runs.iter().map(|r| r.label.as_str()).collect();
    assert_eq!(labels, ["co_vla", "pretrained"]);
    let pre = &first.runs[1];
    assert_eq!(pre.rounds, 0);
    assert!(pre.final_loss.is_finite());
    assert_eq!(pre.episodes, 3);
    // The stage's data is the other suite's, recorded under the stage's folder.
    assert!(out.join("pretrain/data/object").is_dir());
    // Fine-tuning moved the model away from the pretrained one.
    assert_ne!(model_bytes(&out, "co_vla"), init_bytes);
    let co_vla = model_bytes(&out, "co_vla");

    let mut phases = Vec::new();
    let second = run_experiment(&cfg, &RunOptions::default(), &mut |p| {
        if let Progress::Phase(s) = p {
            phases.push(s);
        }
    })
    .unwrap();
    assert!(phases.iter().any(|p| p.starts_with("pretrained policy reused")), "{phases:?}");
    assert!(!phases.iter().any(|p| p.starts_with("pretraining:")), "{phases:?}");
    assert_eq!(std::fs::read(&init).unwrap(), init_bytes);
    assert_eq!(model_bytes(&out, "co_vla"), co_vla);
    assert_eq!(second.runs[1].final_loss, pre.final_loss);

    // A stage that names the experiment's own suite, or a model.init beside it, is refused.
    let mut own = cfg.clone();
    own.pretrain.as_mut().unwrap().suite = covla_tabletop::Suite::Spatial;
    assert!(own.validate("test").unwrap_err().to_string().contains("own suite"));
    let mut both = cfg.clone();
    both.model.init = Some(out.join("x"));
    assert!(both.validate("test").unwrap_err().to_string().contains("model.init"));
    let _ = std::fs::remove_dir_all(&out);
}

/// `covla simulate --cross-task`: one copy fine-tuned per task, every copy evaluated on every
/// task; fine-tuning on a task lowers that task's loss below the initial policy's, and the
/// matrix, its table and its heatmap are written (the same numbers on a second run).
#[test]
fn the_cross_task_matrix_fine_tunes_one_copy_per_task_and_evaluates_it_on_every_task() {
    let out = tmp("cross-task");
    let mut cfg = ExperimentConfig::preset("tabletop-smoke").unwrap();
    cfg.out_dir = Some(out.clone());
    cfg.validate("test").unwrap();
    let m = covla_runtime::cross_task::run(&cfg, 20, &mut |_| {}).unwrap();
    let n = m.tasks.len();
    assert!(n >= 2);
    assert_eq!(m.loss.len(), n);
    assert!(m.loss.iter().all(|r| r.len() == n && r.iter().all(|v| v.is_finite() && *v > 0.0)));
    assert_eq!(m.initial.len(), n);
    for i in 0..n {
        assert!(m.loss[i][i] < m.initial[i], "task {i}: {} vs {}", m.loss[i][i], m.initial[i]);
    }
    for f in ["matrix.json", "matrix.md", "cross_task.png", "cross_task.svg"] {
        assert!(std::fs::metadata(m.dir.join(f)).unwrap().len() > 0, "{f}");
    }
    let md = std::fs::read_to_string(m.dir.join("matrix.md")).unwrap();
    assert!(md.contains("(initial policy)") && md.contains(&m.tasks[0]));
    let again = covla_runtime::cross_task::run(&cfg, 20, &mut |_| {}).unwrap();
    assert_eq!(again.loss, m.loss);
    assert!(covla_runtime::cross_task::run(&cfg, 0, &mut |_| {}).is_err());
    let _ = std::fs::remove_dir_all(&out);
}

/// `data.embodiments`: the suite recorded once per robot as its own LeRobot dataset (that
/// robot's fps and image size), one client per dataset, the centralized run over all of them,
/// and every robot evaluated closed loop on the suite.
#[test]
fn a_split_by_robot_records_one_dataset_per_robot_and_evaluates_every_robot() {
    let out = tmp("robots");
    let mut cfg = ExperimentConfig::preset("tabletop-smoke").unwrap();
    cfg.out_dir = Some(out.clone());
    cfg.data.clients = None;
    cfg.data.episodes_per_task = 1;
    cfg.data.embodiments = vec!["canonical".into(), "side-small".into()];
    cfg.federation.min_clients = 2;
    cfg.runs.retain(|r| r.label() != "fedavg");
    cfg.validate("test").unwrap();
    let summary = run_experiment(&cfg, &RunOptions::default(), &mut |_| {}).unwrap();
    for (robot, fps, side) in [("canonical", 10.0, 64), ("side-small", 15.0, 48)] {
        let ds =
            covla_data::LeRobotDataset::open(out.join(format!("data/spatial-{robot}"))).unwrap();
        assert_eq!(ds.fps(), fps);
        let top = &ds.meta().info.features["observation.images.top"];
        assert_eq!(top.shape, vec![side, side, 3]);
        assert_eq!(ds.meta().episodes.len(), 10);
    }
    let labels: Vec<_> = summary.runs.iter().map(|r| r.label.as_str()).collect();
    assert_eq!(labels, ["co_vla", "centralized"]);
    for r in &summary.runs {
        assert!(r.final_loss.is_finite(), "{}", r.label);
        assert_eq!(r.episodes, 20, "{}", r.label);
        assert!(r.task_success.iter().any(|(t, _)| t == "side-small/spatial_00"), "{}", r.label);
    }
    // One client per robot, in the order named.
    let global = std::fs::read_to_string(out.join("runs/co_vla/metrics.jsonl")).unwrap();
    assert!(global.contains("client_01_global_loss") && !global.contains("client_02_"));
    // A robot that does not exist, or clients set beside robots, is refused.
    let mut bad = cfg.clone();
    bad.data.embodiments = vec!["hexapod".into()];
    assert!(bad.validate("test").unwrap_err().to_string().contains("hexapod"));
    let mut both = cfg.clone();
    both.data.clients = Some(2);
    assert!(both.validate("test").unwrap_err().to_string().contains("one client per robot"));
    let _ = std::fs::remove_dir_all(&out);
}

/// `privacy = {...}` on a run: uploads clipped and noised, ε logged per round, and the run
/// stops at the last round within `max_epsilon`; the same seed gives the same model.
#[test]
fn a_private_run_logs_epsilon_and_stops_at_its_budget() {
    let out = tmp("dp");
    let mut cfg = co_vla_only(&out);
    cfg.federation.rounds = 3;
    let dp = covla_fed::privacy::DpConfig {
        clip_norm: 1.0,
        noise_multiplier: 1.0,
        delta: 1e-5,
        max_epsilon: Some(7.0),
        seed: 0,
    };
    cfg.runs[0].privacy = Some(dp);
    cfg.validate("test").unwrap();
    assert_eq!(cfg.runs[0].label(), "co_vla+dp");
    let acc = covla_fed::privacy::Accountant::new(1.0, 1.0);
    let allowed = acc.max_rounds(7.0, 1e-5, 3);
    assert!((1..3).contains(&allowed), "{allowed}");
    let s = run_experiment(&cfg, &RunOptions::default(), &mut |_| {}).unwrap();
    assert_eq!(s.runs[0].rounds as u64, allowed);
    let rows = covla_report::read_jsonl(&out.join("runs/co_vla+dp/metrics.jsonl")).unwrap();
    let eps: Vec<f64> = rows.iter().filter_map(|r| r.values.get("dp_epsilon").copied()).collect();
    assert_eq!(eps.len() as u64, allowed);
    assert_eq!(eps.last().copied().unwrap(), acc.epsilon(allowed, 1e-5));
    // The run's total ε, at its δ, in the summary and the report's table.
    assert_eq!(s.runs[0].metrics["dp_epsilon"], acc.epsilon(allowed, 1e-5));
    let report = std::fs::read_to_string(out.join("report.md")).unwrap();
    assert!(report.contains("ε (δ)") && report.contains("(1e-5)"), "{report}");
    let first = model_bytes(&out, "co_vla+dp");
    run_experiment(&cfg, &RunOptions::default(), &mut |_| {}).unwrap();
    assert_eq!(model_bytes(&out, "co_vla+dp"), first);
    let mut central = cfg.clone();
    central.runs = vec![covla_runtime::config::RunConfig {
        privacy: Some(dp),
        ..covla_runtime::config::RunConfig::centralized(None)
    }];
    assert!(central.validate("test").unwrap_err().to_string().contains("centralized"));
    let _ = std::fs::remove_dir_all(&out);
}

/// `secagg = {...}` on a run: each round's mean goes through the masked protocol; the model
/// matches the plain run's to the quantisation error, and the round logs its encoding.
#[test]
fn a_securely_aggregated_run_matches_the_plain_run_to_the_quantisation_error() {
    let out = tmp("secagg");
    let mut cfg = co_vla_only(&out);
    let mut sec = cfg.runs[0].clone();
    sec.secagg = Some(covla_secagg::rule::SecAggConfig::with_range(4.0));
    cfg.runs.push(sec);
    cfg.validate("test").unwrap();
    let s = run_experiment(&cfg, &RunOptions::default(), &mut |_| {}).unwrap();
    assert_eq!(s.runs[1].label, "co_vla+secagg");
    let (plain, masked) = (s.runs[0].final_loss, s.runs[1].final_loss);
    assert!(((plain - masked) / plain).abs() < 1e-3, "{plain} vs {masked}");
    let rows = covla_report::read_jsonl(&out.join("runs/co_vla+secagg/metrics.jsonl")).unwrap();
    assert!(
        rows.iter().all(|r| r.values.get("secagg_bits").is_some_and(|b| *b >= 20.0)),
        "{:?}",
        rows.iter().map(|r| r.values.keys().cloned().collect::<Vec<_>>()).collect::<Vec<_>>()
    );
    assert!(rows.iter().all(|r| r.values.get("secagg_clipped_values") == Some(&0.0)));
    // With privacy too, each upload is clipped and noised before it is masked (distributed
    // DP's arithmetic): both rules log their round.
    let mut both = cfg.clone();
    both.runs.truncate(1);
    both.runs[0].secagg = Some(covla_secagg::rule::SecAggConfig {
        range: 8.0,
        threshold: Some(2),
        degree: Some(2),
        seed: 0,
        graph: Default::default(),
    });
    both.runs[0].privacy = Some(covla_fed::privacy::DpConfig {
        clip_norm: 1.0,
        noise_multiplier: 0.5,
        delta: 1e-5,
        max_epsilon: None,
        seed: 0,
    });
    both.validate("test").unwrap();
    let s = run_experiment(&both, &RunOptions::default(), &mut |_| {}).unwrap();
    assert_eq!(s.runs[0].label, "co_vla+dp+secagg");
    let rows = covla_report::read_jsonl(&out.join("runs/co_vla+dp+secagg/metrics.jsonl")).unwrap();
    for r in &rows {
        assert!(r.values.contains_key("dp_epsilon") && r.values.contains_key("secagg_bits"));
    }
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn bf16_uploads_halve_the_bytes_up_and_stay_near_the_native_run() {
    let out = tmp("bf16-native");
    let cfg = co_vla_only(&out);
    let native = run_experiment(&cfg, &RunOptions::default(), &mut |_| {}).unwrap();
    let out16 = tmp("bf16");
    let mut half = co_vla_only(&out16);
    half.federation.upload_dtype = covla_runtime::protocol::UploadDtype::Bf16;
    half.validate("test").unwrap();
    let s = run_experiment(&half, &RunOptions::default(), &mut |_| {}).unwrap();
    let (a, b) = (&native.runs[0], &s.runs[0]);
    let ratio = b.bytes_up as f64 / a.bytes_up as f64;
    assert!((0.49..0.56).contains(&ratio), "bf16 uploads are {ratio:.3} of native");
    assert_eq!(a.bytes_down, b.bytes_down, "broadcasts are not affected");
    assert!(((a.final_loss - b.final_loss) / a.final_loss).abs() < 2e-2, "{a:?} vs {b:?}");
    assert_ne!(model_bytes(&out, "co_vla"), model_bytes(&out16, "co_vla"), "rounding is applied");
    // Under secure aggregation the upload is the masked fixed-point input: refused.
    let mut sec = half.clone();
    sec.runs[0].secagg = Some(covla_secagg::rule::SecAggConfig::with_range(4.0));
    let e = sec.validate("test").unwrap_err().to_string();
    assert!(e.contains("upload_dtype"), "{e}");
    let _ = std::fs::remove_dir_all(&out);
    let _ = std::fs::remove_dir_all(&out16);
}
