//! Episodes: a task, its seeded initial state, stepping and observations.

use serde::{Deserialize, Serialize};

use crate::embodiment::Embodiment;
use crate::render::{Camera, DEFAULT_RESOLUTION, DEFAULT_WRIST_HALF_EXTENT, Image, Renderer};
use crate::scene::{Action, Scene};
use crate::suites::Task;
use crate::{STATE_DIM, TabletopError};

/// Rendering and robot settings shared by every episode of an evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EnvConfig {
    /// Side length of both (square) cameras, in [`crate::render::MIN_RESOLUTION`]..=[`crate::render::MAX_RESOLUTION`].
    pub resolution: usize,
    /// Half side of the wrist camera's view in table units (the top camera sees all of `[-1, 1]^2`).
    pub wrist_half_extent: f32,
    /// How the robot sees and drives the table (default: the canonical robot).
    #[serde(default)]
    pub embodiment: Embodiment,
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            resolution: DEFAULT_RESOLUTION,
            wrist_half_extent: DEFAULT_WRIST_HALF_EXTENT,
            embodiment: Embodiment::default(),
        }
    }
}

/// What a policy perceives at one instant.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Top camera (over the whole table for the canonical robot), `resolution x resolution` RGB.
    pub top: Image,
    /// Wrist camera centred on the gripper, `resolution x resolution` RGB.
    pub wrist: Image,
    /// Proprioceptive state, [`STATE_DIM`] values laid out as documented there, positions in
    /// the robot's axes.
    pub state: Vec<f32>,
}

/// Result of one [`Env::step`].
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutcome {
    /// Observation after the step.
    pub observation: Observation,
    /// Whether the task's success predicate holds now.
    pub success: bool,
    /// Whether the episode is over (success, or the step limit reached).
    pub done: bool,
    /// Steps taken so far in this episode.
    pub steps: usize,
}

/// One task's environment. Deterministic: the same seed and actions give the same frames.
#[derive(Debug, Clone)]
pub struct Env {
    task: Task,
    renderer: Renderer,
    embodiment: Embodiment,
    scene: Scene,
    steps: usize,
    success: bool,
    seed: u64,
}

impl Env {
    /// An environment for `task`, reset to the initial state drawn from `seed`.
    pub fn new(task: Task, config: &EnvConfig, seed: u64) -> Result<Self, TabletopError> {
        let renderer = Renderer::new(config.resolution, config.wrist_half_extent)?;
        config.embodiment.validate()?;
        let scene = task.sample_scene(seed);
        Ok(Self {
            task,
            renderer,
            embodiment: config.embodiment,
            scene,
            steps: 0,
            success: false,
            seed,
        })
    }

    /// Starts a new episode from the initial state drawn from `seed`; returns its first observation.
    pub fn reset(&mut self, seed: u64) -> Observation {
        self.scene = self.task.sample_scene(seed);
        self.steps = 0;
        self.success = false;
        self.seed = seed;
        self.observe()
    }

    /// Applies one robot action (mapped through the embodiment); errors on non-finite actions
    /// and after the episode is over.
    pub fn step(&mut self, action: &Action) -> Result<StepOutcome, TabletopError> {
        if self.is_done() {
            return Err(TabletopError::EpisodeOver);
        }
        if !action.is_finite() {
            return Err(TabletopError::NonFiniteAction(action.to_array()));
        }
        let e = &self.embodiment;
        self.scene.apply_scaled(&e.to_canonical(action), e.step_scale());
        self.steps += 1;
        self.success = self.task.is_success(&self.scene);
        Ok(StepOutcome {
            observation: self.observe(),
            success: self.success,
            done: self.is_done(),
            steps: self.steps,
        })
    }

    /// Renders the current observation.
    pub fn observe(&mut self) -> Observation {
        let e = self.embodiment;
        let top_cam = Camera { centre: e.top_centre, half_extent: e.top_half_extent };
        let top = e.mount(self.renderer.render(&self.scene, &top_cam));
        let wrist_cam = self.renderer.wrist_camera(&self.scene);
        let wrist = e.mount(self.renderer.render(&self.scene, &wrist_cam));
        Observation { top, wrist, state: self.state().to_vec() }
    }

    /// The proprioceptive state in the robot's axes (without rendering).
    pub fn state(&self) -> [f32; STATE_DIM] {
        self.embodiment.state(self.scene.state_vector())
    }

    /// The robot this environment is driven as.
    pub fn embodiment(&self) -> &Embodiment {
        &self.embodiment
    }

    /// Steps an episode may take: the task's limit at this robot's control rate.
    pub fn max_steps(&self) -> usize {
        self.embodiment.max_steps(self.task.max_steps())
    }

    /// The ground-truth world state (privileged; for experts, tests and debugging).
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// The task being run.
    pub fn task(&self) -> &Task {
        &self.task
    }

    /// Seed of the current episode.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Steps taken in the current episode.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// Whether the task's success predicate held after the last step.
    pub fn is_success(&self) -> bool {
        self.success
    }

    /// Whether the episode is over: success or the task's step limit.
    pub fn is_done(&self) -> bool {
        self.success || self.steps >= self.max_steps()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Suite;

    #[test]
    fn step_errors_are_clear() {
        let task = Suite::Goal.task(0).unwrap();
        let mut env = Env::new(task, &EnvConfig::default(), 1).unwrap();
        let err = env.step(&Action::new(f32::NAN, 0.0, 0.0)).unwrap_err();
        assert!(matches!(err, TabletopError::NonFiniteAction(_)), "{err}");
        for _ in 0..env.task().max_steps() {
            env.step(&Action::new(0.0, 0.0, -1.0)).unwrap();
        }
        assert!(env.is_done() && !env.is_success());
        assert!(matches!(env.step(&Action::default()), Err(TabletopError::EpisodeOver)));
        env.reset(2);
        assert!(env.step(&Action::default()).is_ok());
    }

    #[test]
    fn bad_resolution_is_an_error() {
        let task = Suite::Goal.task(0).unwrap();
        let cfg = EnvConfig { resolution: 300, ..EnvConfig::default() };
        let err = Env::new(task, &cfg, 0).unwrap_err();
        assert!(err.to_string().contains("300"), "{err}");
    }
}
