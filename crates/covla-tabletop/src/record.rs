//! Demonstration recording: the scripted expert's successful episodes written as a LeRobot v3.0
//! dataset through `covla-data`'s [`DatasetWriter`], ready for training and federated splits.
//!
//! Frame `i` of an episode holds the observation the expert saw before its `i`-th action and
//! that action (LeRobot's convention); the observation after the last action is not stored.
//! Episode `k` of task `t` is tried with seeds [`episode_seed`]`(seed, suite, t, a)` for
//! attempts `a = 0, 1, ...`; failed attempts are discarded and the next seed is tried.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use covla_data::Feature;
use covla_data::png_io::HwcImage;
use covla_data::write::{DatasetWriter, Frame, FrameValue};
use serde::Serialize;
use serde_json::{Value, json};

use crate::embodiment::Embodiment;
use crate::env::EnvConfig;
use crate::eval::{episode_seed, run_episode};
use crate::expert::{ExpertConfig, ExpertPolicy};
use crate::render::Image;
use crate::suites::Suite;
use crate::{ACTION_DIM, STATE_DIM, TabletopError};

/// `robot_type` written to `meta/info.json`.
pub const ROBOT_TYPE: &str = "covla_tabletop";
/// Feature key of the top camera.
pub const TOP_KEY: &str = "observation.images.top";
/// Feature key of the wrist camera.
pub const WRIST_KEY: &str = "observation.images.wrist";
/// Feature key of the proprioceptive state.
pub const STATE_KEY: &str = "observation.state";
/// Feature key of the action.
pub const ACTION_KEY: &str = "action";
/// Channel names of `observation.state` (see [`STATE_DIM`]).
pub const STATE_NAMES: [&str; STATE_DIM] = ["gripper_x", "gripper_y", "gripper_closed", "holding"];
/// Channel names of `action` (see [`ACTION_DIM`]).
pub const ACTION_NAMES: [&str; ACTION_DIM] = ["dx", "dy", "grip"];

/// Settings of [`record_with`].
#[derive(Debug, Clone, PartialEq)]
pub struct DemoConfig {
    /// Suite whose ten tasks are recorded.
    pub suite: Suite,
    /// Successful episodes kept per task.
    pub episodes_per_task: usize,
    /// Master seed of the episode seeds.
    pub seed: u64,
    /// Dataset folder to create (must not exist).
    pub out_dir: PathBuf,
    /// Store cameras as AV1 video instead of PNG images.
    pub video: bool,
    /// Camera side length in pixels.
    pub resolution: usize,
    /// The robot recorded (its cameras, action frame and control rate, which becomes the
    /// dataset's `fps`).
    pub embodiment: Embodiment,
    /// The expert's settings.
    pub expert: ExpertConfig,
    /// Attempts allowed per kept episode before giving up on a task.
    pub max_attempts_per_episode: usize,
}

/// One kept episode.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct RecordedEpisode {
    /// `episode_index` in the dataset.
    pub episode_index: usize,
    /// Task id, e.g. `spatial_03`.
    pub task_id: String,
    /// Episode seed that produced it.
    pub seed: u64,
    /// Frames (= actions) stored.
    pub length: usize,
}

/// What [`record`] wrote.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RecordReport {
    /// The dataset folder.
    pub out_dir: PathBuf,
    /// Suite recorded.
    pub suite: Suite,
    /// Kept episodes, in dataset order.
    pub episodes: Vec<RecordedEpisode>,
    /// Frames in the dataset.
    pub frames: usize,
    /// Failed expert episodes that were discarded.
    pub discarded: usize,
    /// Whether cameras are AV1 video.
    pub video: bool,
    /// Camera side length.
    pub resolution: usize,
    /// Wall-clock seconds.
    pub seconds: f64,
}

/// Records `episodes_per_task` successful expert episodes of every task of `suite` into a new
/// LeRobot v3.0 dataset at `out_dir` (PNG images, or AV1 video with `video`).
pub fn record(
    suite: Suite,
    episodes_per_task: usize,
    seed: u64,
    out_dir: &Path,
    video: bool,
    resolution: usize,
) -> Result<RecordReport, TabletopError> {
    record_with(&DemoConfig {
        video,
        ..DemoConfig::new(
            suite,
            episodes_per_task,
            seed,
            out_dir,
            &EnvConfig { resolution, ..EnvConfig::default() },
        )
    })
}

impl DemoConfig {
    /// PNG frames of `env`'s robot at its resolution, the default expert, 20 attempts per
    /// kept episode.
    pub fn new(
        suite: Suite,
        episodes_per_task: usize,
        seed: u64,
        out_dir: &Path,
        env: &EnvConfig,
    ) -> Self {
        Self {
            suite,
            episodes_per_task,
            seed,
            out_dir: out_dir.to_path_buf(),
            video: false,
            resolution: env.resolution,
            embodiment: env.embodiment,
            expert: ExpertConfig::default(),
            max_attempts_per_episode: 20,
        }
    }
}

/// The dataset features: two HWC cameras, state and action with channel names.
pub fn features(resolution: usize, video: bool) -> BTreeMap<String, Feature> {
    let camera = || Feature {
        dtype: if video { "video" } else { "image" }.into(),
        shape: vec![resolution, resolution, 3],
        names: json!(["height", "width", "channels"]),
        info: None,
    };
    let vector = |names: &[&str]| Feature {
        dtype: "float32".into(),
        shape: vec![names.len()],
        names: Value::from(names.to_vec()),
        info: None,
    };
    BTreeMap::from([
        (TOP_KEY.to_string(), camera()),
        (WRIST_KEY.to_string(), camera()),
        (STATE_KEY.to_string(), vector(&STATE_NAMES)),
        (ACTION_KEY.to_string(), vector(&ACTION_NAMES)),
    ])
}

fn hwc(image: &Image) -> HwcImage {
    HwcImage {
        height: image.height(),
        width: image.width(),
        channels: 3,
        data: image.data().to_vec(),
    }
}

/// [`record`] with every setting explicit.
pub fn record_with(config: &DemoConfig) -> Result<RecordReport, TabletopError> {
    let start = Instant::now();
    if config.episodes_per_task == 0 {
        return Err(TabletopError::EvalConfig("episodes_per_task must be at least 1".into()));
    }
    let env = EnvConfig {
        resolution: config.resolution,
        embodiment: config.embodiment,
        ..EnvConfig::default()
    };
    // Validate the settings before creating any file.
    crate::render::Renderer::new(env.resolution, env.wrist_half_extent)?;
    config.embodiment.validate()?;
    let mut writer = DatasetWriter::create(
        &config.out_dir,
        config.embodiment.fps,
        ROBOT_TYPE,
        features(config.resolution, config.video),
    )?;
    let mut expert = ExpertPolicy::new(config.expert).for_robot(config.embodiment);
    let mut episodes = Vec::new();
    let mut discarded = 0;
    let mut frames = 0;
    for task in config.suite.tasks() {
        let index = task.info().index;
        let mut attempt = 0;
        let mut kept = 0;
        while kept < config.episodes_per_task {
            if attempt >= config.max_attempts_per_episode * config.episodes_per_task {
                return Err(TabletopError::ExpertFailed {
                    task_id: task.id().to_owned(),
                    kept,
                    attempts: attempt,
                });
            }
            let ep_seed = episode_seed(config.seed, config.suite, index, attempt);
            attempt += 1;
            let rec = run_episode(&mut expert, &task, &env, ep_seed, true)?;
            if !rec.success {
                discarded += 1;
                continue;
            }
            for (obs, action) in rec.observations.iter().zip(&rec.actions) {
                let values = BTreeMap::from([
                    (TOP_KEY.to_string(), FrameValue::Image(hwc(&obs.top))),
                    (WRIST_KEY.to_string(), FrameValue::Image(hwc(&obs.wrist))),
                    (STATE_KEY.to_string(), FrameValue::F32(obs.state.clone())),
                    (ACTION_KEY.to_string(), FrameValue::F32(action.to_array().to_vec())),
                ]);
                writer.add_frame(Frame { values, task: task.instruction().to_owned() })?;
            }
            writer.save_episode()?;
            episodes.push(RecordedEpisode {
                episode_index: episodes.len(),
                task_id: task.id().to_owned(),
                seed: ep_seed,
                length: rec.actions.len(),
            });
            frames += rec.actions.len();
            kept += 1;
        }
    }
    let out_dir = writer.finalize()?;
    Ok(RecordReport {
        out_dir,
        suite: config.suite,
        episodes,
        frames,
        discarded,
        video: config.video,
        resolution: config.resolution,
        seconds: start.elapsed().as_secs_f64(),
    })
}
