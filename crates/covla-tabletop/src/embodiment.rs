//! Embodiments: the same tabletop world seen and driven the way different robots see and drive
//! it, for cross-embodiment federations (one robot, one dataset, one client).
//!
//! An [`Embodiment`] changes only the interface between the world and the policy, never the
//! world's rules or its tasks:
//!
//! - **camera pose and field of view**: the top camera looks at `top_centre` and sees a square
//!   of half side `top_half_extent` (beyond 1 it sees the floor around the table, below 1 it
//!   cuts the table's edges); both cameras are mounted `quarter_turns` x 90 degrees
//!   counter-clockwise;
//! - **action axes and scaling**: a robot action `(a0, a1)` moves the gripper along the table
//!   axes given by [`Axes`], `action_gain` times as far as the canonical robot's;
//! - **control rate**: at `fps` actions per second each action moves the gripper `FPS / fps`
//!   as far (the same speed in table units per second), and episodes get `fps / FPS` times as
//!   many steps;
//! - the proprioceptive state gives the gripper's position in the robot's own axes.
//!
//! The image size is [`crate::EnvConfig::resolution`]; [`builtin`] names four robots with
//! their resolutions.

use serde::{Deserialize, Serialize};

use crate::env::EnvConfig;
use crate::render::{DEFAULT_WRIST_HALF_EXTENT, Image};
use crate::scene::Action;
use crate::{FPS, STATE_DIM, TabletopError};

/// How a robot's two motion axes map onto the table's `x` and `y`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Axes {
    /// The robot's first axis drives table `y`, its second table `x`.
    pub swap: bool,
    /// Table `x` runs against the robot's axis.
    pub flip_x: bool,
    /// Table `y` runs against the robot's axis.
    pub flip_y: bool,
}

impl Axes {
    /// Robot-frame vector -> table-frame vector.
    pub fn to_table(&self, v: [f32; 2]) -> [f32; 2] {
        let [x, y] = if self.swap { [v[1], v[0]] } else { v };
        [if self.flip_x { -x } else { x }, if self.flip_y { -y } else { y }]
    }

    /// Table-frame vector -> robot-frame vector (the inverse of [`Axes::to_table`]).
    pub fn to_robot(&self, v: [f32; 2]) -> [f32; 2] {
        let x = if self.flip_x { -v[0] } else { v[0] };
        let y = if self.flip_y { -v[1] } else { v[1] };
        if self.swap { [y, x] } else { [x, y] }
    }
}

/// How one robot sees and drives the tabletop (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Embodiment {
    /// Table point at the top camera's image centre.
    pub top_centre: [f32; 2],
    /// Half side of the square the top camera sees, in table units.
    pub top_half_extent: f32,
    /// Counter-clockwise quarter turns of both cameras' mounting.
    pub quarter_turns: u8,
    /// Robot axes -> table axes.
    pub axes: Axes,
    /// Table motion of one robot action unit, relative to the canonical robot's.
    pub action_gain: f32,
    /// Actions per second.
    pub fps: u32,
}

impl Default for Embodiment {
    /// The canonical robot: the whole table seen square-on, table axes, [`FPS`].
    fn default() -> Self {
        Self {
            top_centre: [0.0, 0.0],
            top_half_extent: 1.0,
            quarter_turns: 0,
            axes: Axes::default(),
            action_gain: 1.0,
            fps: FPS,
        }
    }
}

/// Largest supported control rate, actions per second.
pub const MAX_FPS: u32 = 60;

impl Embodiment {
    /// Checks every field's range; the error names the field.
    pub fn validate(&self) -> Result<(), TabletopError> {
        let bad = |m: String| Err(TabletopError::Embodiment(m));
        if !self.top_centre.iter().all(|c| c.is_finite() && c.abs() <= 1.0) {
            return bad(format!(
                "top_centre {:?} must lie on the table, in [-1, 1]^2",
                self.top_centre
            ));
        }
        if !(self.top_half_extent.is_finite() && (0.5..=2.0).contains(&self.top_half_extent)) {
            return bad(format!("top_half_extent {} must be in [0.5, 2]", self.top_half_extent));
        }
        if self.quarter_turns > 3 {
            return bad(format!("quarter_turns {} must be 0..=3", self.quarter_turns));
        }
        if !(self.action_gain.is_finite() && (0.1..=10.0).contains(&self.action_gain)) {
            return bad(format!("action_gain {} must be in [0.1, 10]", self.action_gain));
        }
        // Below the canonical rate one action would move further than the expert's straight-
        // line approach assumes, so it would overshoot its targets.
        if !(FPS..=MAX_FPS).contains(&self.fps) {
            return bad(format!("fps {} must be in {FPS}..={MAX_FPS}", self.fps));
        }
        Ok(())
    }

    /// A robot action as the canonical robot's action at the canonical rate.
    pub fn to_canonical(&self, a: &Action) -> Action {
        let [x, y] = self.axes.to_table([a.dx * self.action_gain, a.dy * self.action_gain]);
        Action::new(x, y, a.grip)
    }

    /// The robot action that moves the gripper as the canonical action `a` does
    /// (the inverse of [`Embodiment::to_canonical`]).
    pub fn to_robot(&self, a: &Action) -> Action {
        let [x, y] = self.axes.to_robot([a.dx, a.dy]);
        Action::new(x / self.action_gain, y / self.action_gain, a.grip)
    }

    /// Fraction of the canonical step one action moves at this control rate.
    pub fn step_scale(&self) -> f32 {
        FPS as f32 / self.fps as f32
    }

    /// Steps this robot is given for a task the canonical robot gets `steps` for.
    pub fn max_steps(&self, steps: usize) -> usize {
        (steps * self.fps as usize).div_ceil(FPS as usize)
    }

    /// The canonical state vector in the robot's axes.
    pub fn state(&self, s: [f32; STATE_DIM]) -> [f32; STATE_DIM] {
        let [x, y] = self.axes.to_robot([s[0], s[1]]);
        [x, y, s[2], s[3]]
    }

    /// A rendered image as this robot's camera mounting shows it.
    pub fn mount(&self, image: Image) -> Image {
        image.rotated(self.quarter_turns)
    }
}

/// Names of the built-in robots, in the order of the cross-embodiment preset.
pub const BUILTIN: [&str; 4] = ["canonical", "opposite", "wide-fast", "side-small"];

/// A built-in robot's camera and embodiment settings:
///
/// - `canonical`: the default robot, 64 px, 10 fps;
/// - `opposite`: across the table (both axes reversed, cameras turned 180 degrees), 64 px;
/// - `wide-fast`: a zoomed-out, off-centre top camera that sees the floor, 96 px, 20 fps,
///   actions in half units (gain 0.5);
/// - `side-small`: mounted at the side (axes swapped, `y` reversed, cameras turned 90 degrees),
///   a zoomed-in top camera that cuts the table's edges, 48 px, 15 fps, actions in double
///   units (gain 2).
pub fn builtin(name: &str) -> Result<EnvConfig, TabletopError> {
    let base = Embodiment::default();
    let (resolution, embodiment) = match name {
        "canonical" => (64, base),
        "opposite" => (
            64,
            Embodiment {
                quarter_turns: 2,
                axes: Axes { swap: false, flip_x: true, flip_y: true },
                ..base
            },
        ),
        "wide-fast" => (
            96,
            Embodiment {
                top_centre: [0.15, -0.1],
                top_half_extent: 1.25,
                action_gain: 0.5,
                fps: 20,
                ..base
            },
        ),
        "side-small" => (
            48,
            Embodiment {
                top_half_extent: 0.9,
                quarter_turns: 1,
                axes: Axes { swap: true, flip_x: false, flip_y: true },
                action_gain: 2.0,
                fps: 15,
                ..base
            },
        ),
        other => {
            return Err(TabletopError::Embodiment(format!(
                "unknown embodiment {other:?}; expected one of {}",
                BUILTIN.join(", ")
            )));
        }
    };
    Ok(EnvConfig { resolution, wrist_half_extent: DEFAULT_WRIST_HALF_EXTENT, embodiment })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn robot_and_canonical_actions_are_inverse() {
        for name in BUILTIN {
            let e = builtin(name).unwrap().embodiment;
            e.validate().unwrap();
            let a = Action::new(0.3, -0.7, 1.0);
            let back = e.to_canonical(&e.to_robot(&a));
            assert!((back.dx - a.dx).abs() < 1e-6 && (back.dy - a.dy).abs() < 1e-6, "{name}");
            let [x, y] = e.axes.to_table(e.axes.to_robot([0.25, -0.5]));
            assert_eq!([x, y], [0.25, -0.5], "{name}");
        }
    }

    #[test]
    fn the_side_robot_drives_table_y_with_its_first_axis() {
        let e = builtin("side-small").unwrap().embodiment;
        let c = e.to_canonical(&Action::new(0.25, 0.0, 0.0));
        assert_eq!((c.dx, c.dy), (0.0, -0.5));
        assert_eq!(e.max_steps(40), 60);
        assert!(builtin("hexapod").unwrap_err().to_string().contains("side-small"));
        let bad = Embodiment { fps: 5, ..Embodiment::default() };
        assert!(bad.validate().unwrap_err().to_string().contains("fps 5"));
    }
}
