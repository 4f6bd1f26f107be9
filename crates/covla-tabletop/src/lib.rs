//! covla's built-in tabletop benchmark: a seeded, kinematic pick-and-place world seen from
//! above, rendered by an anti-aliased software rasteriser, with four LIBERO-style suites of ten
//! natural-language tasks, a scripted expert, a [`Policy`] trait and a closed-loop evaluator.
//!
//! It needs no simulator, assets or GPU: an episode is a few dozen steps and a step with both
//! cameras at 64x64 costs tens of microseconds, so a laptop evaluates hundreds of episodes per
//! second of policy time.
//!
//! ```
//! use covla_tabletop::{Action, Env, EnvConfig, Suite};
//! let task = Suite::Spatial.task(0)?;
//! let mut env = Env::new(task, &EnvConfig::default(), 42)?;
//! let out = env.step(&Action::new(0.5, 1.0, -1.0))?;
//! assert_eq!(out.observation.top.width(), 64);
//! # Ok::<(), covla_tabletop::TabletopError>(())
//! ```
//!
//! Modules: [`scene`] (state, coordinate frame, kinematic rules), [`render`] (cameras and image
//! layout), [`embodiment`] (robots that see and drive the table differently), [`env`](mod@env)
//! (episodes and observations), [`suites`] (tasks), [`expert`] and
//! [`policy`] (policies), [`eval`] (closed-loop evaluation), [`record`](mod@record)
//! (expert demonstrations as a LeRobot dataset), [`image_io`] (PNG/GIF), [`bench`](mod@bench).

pub mod bench;
pub mod embodiment;
pub mod env;
pub mod error;
pub mod eval;
pub mod expert;
pub mod image_io;
pub mod policy;
pub mod record;
pub mod render;
pub mod rng;
pub mod scene;
pub mod suites;

pub use embodiment::Embodiment;
pub use env::{Env, EnvConfig, Observation, StepOutcome};
pub use error::TabletopError;
pub use eval::{
    EpisodeRecord, EvalConfig, EvalReport, RecordConfig, SuiteReport, TaskReport, episode_seed,
    evaluate, evaluate_tasks, run_episode,
};
pub use expert::{ExpertConfig, ExpertPolicy};
pub use policy::{BUILTIN_POLICIES, Policy, PolicyError, PolicyInput, RandomPolicy, builtin};
pub use record::{DemoConfig, RecordReport, RecordedEpisode, record, record_with};
pub use render::{Camera, Image, Renderer};
pub use scene::{Action, Colour, ObjectKind, ReceptacleKind, Scene, Shape};
pub use suites::{Placement, Suite, Task, TaskInfo};

/// Values per action: `[dx, dy, grip]`; `dx, dy` in [-1, 1] (scaled by [`scene::MAX_STEP`]),
/// `grip > 0` closes the gripper.
pub const ACTION_DIM: usize = 3;
/// Values in the proprioceptive state: `[gripper_x, gripper_y, closed (0/1), holding (0/1)]`,
/// positions in table units (see [`scene`]).
pub const STATE_DIM: usize = 4;
/// The canonical robot's control rate: one action per 1/`FPS` seconds.
pub const FPS: u32 = 10;
