//! Recording expert demonstrations as a LeRobot v3.0 dataset and reading them back through
//! covla-data's reader: frames, states, actions and task strings are what the env produced.
#![allow(clippy::unwrap_used)]

use covla_data::LeRobotDataset;
use covla_tabletop::record::{ACTION_KEY, STATE_KEY, TOP_KEY, WRIST_KEY};
use covla_tabletop::{
    DemoConfig, EnvConfig, ExpertConfig, ExpertPolicy, RecordReport, Suite, episode_seed, record,
    record_with, run_episode,
};

fn scratch(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("covla-tabletop-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir.join("ds")
}

/// HWC u8 of a CHW float tensor in [0, 1] (exact for PNG-stored frames).
fn to_hwc(chw: &[f32], res: usize) -> Vec<u8> {
    let n = res * res;
    (0..n * 3).map(|i| (chw[(i % 3) * n + i / 3] * 255.0).round() as u8).collect()
}

/// Replays every kept episode with the same expert and seed and compares it with the dataset;
/// `image_tol` is the largest mean |decoded - rendered| allowed (0 means exact).
fn check_against_env(report: &RecordReport, expert: ExpertConfig, res: usize, image_tol: f64) {
    let ds = LeRobotDataset::open(&report.out_dir).unwrap();
    assert_eq!(ds.len(), report.frames);
    assert_eq!(ds.meta().episodes.len(), report.episodes.len());
    assert_eq!(ds.fps(), 10.0);
    assert_eq!(ds.meta().info.robot_type.as_deref(), Some("covla_tabletop"));
    let tasks = report.suite.tasks();
    let env = EnvConfig { resolution: res, ..EnvConfig::default() };
    let mut policy = ExpertPolicy::new(expert);
    let mut worst = 0f64;
    for ep in &report.episodes {
        let task = tasks.iter().find(|t| t.id() == ep.task_id).unwrap();
        let rec = run_episode(&mut policy, task, &env, ep.seed, true).unwrap();
        assert!(rec.success);
        assert_eq!(rec.actions.len(), ep.length);
        let rows = ds.episode_range(ep.episode_index).unwrap();
        assert_eq!(rows.len(), ep.length);
        assert_eq!(ds.meta().episodes[ep.episode_index].tasks, vec![task.instruction()]);
        for (f, row) in rows.enumerate() {
            let item = ds.get(row).unwrap();
            assert_eq!(item.task, task.instruction());
            let t = &item.tensors;
            assert_eq!(t[STATE_KEY].as_f32().unwrap(), &rec.observations[f].state[..]);
            assert_eq!(t[STATE_KEY].as_f32().unwrap(), &rec.states[f][..]);
            assert_eq!(t[ACTION_KEY].as_f32().unwrap(), &rec.actions[f].to_array()[..]);
            assert_eq!(t["frame_index"].as_i64().unwrap(), &[f as i64]);
            for (key, img) in
                [(TOP_KEY, &rec.observations[f].top), (WRIST_KEY, &rec.observations[f].wrist)]
            {
                assert_eq!(t[key].shape, vec![3, res, res]);
                let got = to_hwc(t[key].as_f32().unwrap(), res);
                if image_tol == 0.0 {
                    assert!(got == img.data(), "{key} of episode {} frame {f}", ep.episode_index);
                } else {
                    let err = got
                        .iter()
                        .zip(img.data())
                        .map(|(a, b)| f64::from(a.abs_diff(*b)))
                        .sum::<f64>()
                        / got.len() as f64
                        / 255.0;
                    worst = worst.max(err);
                }
            }
        }
    }
    assert!(worst <= image_tol, "mean |decoded - rendered| up to {worst}");
    let stats = ds.meta().stats.as_ref().unwrap();
    for key in [TOP_KEY, WRIST_KEY] {
        assert_eq!(stats[key]["mean"].shape, vec![3, 1, 1], "{key}");
        assert_eq!(stats[key]["count"].values, vec![report.frames as f64]);
    }
    assert_eq!(stats[STATE_KEY]["mean"].values.len(), 4);
    assert_eq!(stats[ACTION_KEY]["std"].values.len(), 3);
    assert!(stats[ACTION_KEY]["max"].values[2] > 0.0, "the expert closes the gripper");
    let names = &ds.meta().info.features[STATE_KEY].names;
    assert_eq!(names[0], "gripper_x");
}

#[test]
fn recorded_png_dataset_reads_back_as_the_env_produced_it() {
    let dir = scratch("png");
    let report = record(Suite::Spatial, 2, 7, &dir, false, 32).unwrap();
    assert_eq!(report.episodes.len(), 20);
    let tasks = Suite::Spatial.tasks();
    let ds = LeRobotDataset::open(&dir).unwrap();
    let instructions: Vec<&str> = ds.meta().tasks.values().map(String::as_str).collect();
    assert_eq!(instructions, tasks.iter().map(|t| t.instruction()).collect::<Vec<_>>());
    check_against_env(&report, ExpertConfig::default(), 32, 0.0);
    // A second recording into the same folder is refused rather than mixed in.
    assert!(record(Suite::Spatial, 1, 7, &dir, false, 32).is_err());
}

#[test]
fn failed_expert_episodes_are_discarded_and_retried_with_the_next_seed() {
    // A very noisy expert fails some episodes; the kept ones are the first successes in seed
    // order, and every failure before them is counted.
    let expert = ExpertConfig { noise_std: 1.5, ..ExpertConfig::default() };
    let cfg = DemoConfig {
        suite: Suite::Goal,
        episodes_per_task: 1,
        seed: 3,
        out_dir: scratch("discard"),
        video: false,
        resolution: 32,
        embodiment: Default::default(),
        expert,
        max_attempts_per_episode: 50,
    };
    let report = record_with(&cfg).unwrap();
    let env = EnvConfig { resolution: 32, ..EnvConfig::default() };
    let mut policy = ExpertPolicy::new(expert);
    let mut failures = 0;
    for (task, ep) in Suite::Goal.tasks().iter().zip(&report.episodes) {
        let mut a = 0;
        loop {
            let seed = episode_seed(3, Suite::Goal, task.info().index, a);
            a += 1;
            if run_episode(&mut policy, task, &env, seed, false).unwrap().success {
                assert_eq!(ep.seed, seed, "{}", task.id());
                break;
            }
            failures += 1;
        }
    }
    assert_eq!(report.discarded, failures);
    assert!(failures > 0, "the noisy expert should fail at least once");
    check_against_env(&report, expert, 32, 0.0);
}

#[test]
fn recorded_video_dataset_decodes_close_to_the_rendered_frames() {
    let dir = scratch("video");
    let report = record(Suite::Object, 1, 5, &dir, true, 32).unwrap();
    assert!(report.video);
    assert!(dir.join("videos/observation.images.top/chunk-000/file-000.mp4").is_file());
    let ds = LeRobotDataset::open(&dir).unwrap();
    assert_eq!(ds.meta().info.video_keys(), vec![TOP_KEY, WRIST_KEY]);
    // AV1 in yuv420p is lossy: frames are compared by mean absolute error. At 32x32 the
    // saturated objects' edges lose most to 4:2:0 chroma (measured worst frame: 0.035). Frame
    // order and content are checked exactly by the PNG test; here states, actions and tasks
    // are still exact.
    check_against_env(&report, ExpertConfig::default(), 32, 0.05);
}

/// Each built-in robot's demonstrations: the dataset has that robot's fps and image size, its
/// actions replayed open loop in that robot's env reproduce the recorded states and succeed,
/// and the same actions mean different motions on different robots.
#[test]
fn every_builtin_robot_is_recorded_with_its_rate_size_and_action_frame() {
    let mut lengths = Vec::new();
    for name in covla_tabletop::embodiment::BUILTIN {
        let env = covla_tabletop::embodiment::builtin(name).unwrap();
        let out = scratch(&format!("robot-{name}"));
        let cfg = DemoConfig::new(Suite::Spatial, 1, 11, &out, &env);
        let report = record_with(&cfg).unwrap();
        let ds = LeRobotDataset::open(&report.out_dir).unwrap();
        assert_eq!(ds.fps(), f64::from(env.embodiment.fps), "{name}");
        let tasks = Suite::Spatial.tasks();
        for ep in &report.episodes {
            let task = tasks.iter().find(|t| t.id() == ep.task_id).unwrap();
            let mut e = covla_tabletop::Env::new(task.clone(), &env, ep.seed).unwrap();
            let rows = ds.episode_range(ep.episode_index).unwrap();
            let mut last = None;
            for (f, row) in rows.enumerate() {
                let item = ds.get(row).unwrap();
                let t = &item.tensors;
                assert_eq!(t[TOP_KEY].shape, vec![3, env.resolution, env.resolution]);
                assert_eq!(t[STATE_KEY].as_f32().unwrap(), &e.state()[..], "{name} frame {f}");
                let a = t[ACTION_KEY].as_f32().unwrap();
                last = Some(e.step(&covla_tabletop::Action::new(a[0], a[1], a[2])).unwrap());
            }
            assert!(last.unwrap().success, "{name}: {}", ep.task_id);
        }
        lengths.push(report.frames);
        // The canonical robot's first demonstration, replayed on this robot, fails.
        if name != "canonical" {
            let canon = covla_tabletop::embodiment::builtin("canonical").unwrap();
            let task = &tasks[0];
            let seed = report.episodes[0].seed;
            let mut expert = ExpertPolicy::new(ExpertConfig::default());
            let demo = run_episode(&mut expert, task, &canon, seed, false).unwrap();
            let mut e = covla_tabletop::Env::new(task.clone(), &env, seed).unwrap();
            let ok = demo.actions.iter().any(|a| e.step(a).is_ok_and(|o| o.success));
            assert!(!ok, "{name} replays the canonical robot's actions to success");
        }
    }
    // The faster robots take more steps for the same tasks.
    assert!(lengths[2] > lengths[0] && lengths[3] > lengths[0], "{lengths:?}");
}
