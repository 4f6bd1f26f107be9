//! The world state and its kinematic rules.
//!
//! # Coordinate frame
//! The table is the square `[-1, 1] x [-1, 1]` in table units (1 unit ≈ 30 cm), seen from
//! above. `+x` points to the robot's right, `+y` points away from the robot ("behind" in
//! instructions; "in front of" means smaller `y`, closer to the robot). The robot sits at the
//! `-y` edge. There is no height axis: an object is either resting on the table (or in/on a
//! receptacle) or held, and a held object is lifted and moves with the gripper.
//!
//! # Rules (one step = 1/[`crate::FPS`] s)
//! 1. The gripper moves by `clip(dx, dy, -1, 1) * MAX_STEP`, clamped to `[-GRIPPER_LIMIT, GRIPPER_LIMIT]^2`.
//! 2. A held object moves with it.
//! 3. Gripper command `> 0` means closed. Closing an open gripper grasps the nearest resting
//!    object whose centre lies within [`GRASP_RADIUS`] of the gripper centre (or nothing).
//!    Opening a closed gripper releases the held object where it is; whether it is "in the
//!    bowl" is decided geometrically by [`Scene::is_in`].

use serde::{Deserialize, Serialize};

/// Largest gripper displacement per step along each axis, in table units.
pub const MAX_STEP: f32 = 0.15;
/// Grasp succeeds when the object centre is within this distance of the gripper centre.
pub const GRASP_RADIUS: f32 = 0.1;
/// The gripper centre stays within `[-GRIPPER_LIMIT, GRIPPER_LIMIT]^2`.
pub const GRIPPER_LIMIT: f32 = 0.95;
/// Object "radius" (half side of a cube, radius of a disc), in table units.
pub const OBJECT_RADIUS: f32 = 0.1;

/// An RGB colour with a name used in instructions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Colour {
    /// Red.
    Red,
    /// Green.
    Green,
    /// Blue.
    Blue,
    /// Yellow.
    Yellow,
    /// Purple.
    Purple,
    /// Orange.
    Orange,
    /// Cyan.
    Cyan,
}

impl Colour {
    /// The colour's word in instructions.
    pub fn name(self) -> &'static str {
        match self {
            Colour::Red => "red",
            Colour::Green => "green",
            Colour::Blue => "blue",
            Colour::Yellow => "yellow",
            Colour::Purple => "purple",
            Colour::Orange => "orange",
            Colour::Cyan => "cyan",
        }
    }

    /// sRGB value used by the renderer.
    pub fn rgb(self) -> [u8; 3] {
        match self {
            Colour::Red => [220, 40, 40],
            Colour::Green => [40, 170, 60],
            Colour::Blue => [40, 80, 220],
            Colour::Yellow => [240, 205, 30],
            Colour::Purple => [150, 60, 190],
            Colour::Orange => [245, 130, 25],
            Colour::Cyan => [30, 195, 205],
        }
    }
}

/// Object shapes, all of size [`OBJECT_RADIUS`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Shape {
    /// A square block (axis aligned).
    Cube,
    /// A round disc.
    Disc,
    /// An equilateral triangle pointing away from the robot (+y).
    Triangle,
    /// A plus-shaped cross.
    Cross,
}

impl Shape {
    /// The shape's word in instructions.
    pub fn name(self) -> &'static str {
        match self {
            Shape::Cube => "cube",
            Shape::Disc => "disc",
            Shape::Triangle => "triangle",
            Shape::Cross => "cross",
        }
    }
}

/// What an object looks like: its colour and shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct ObjectKind {
    /// Colour.
    pub colour: Colour,
    /// Shape.
    pub shape: Shape,
}

impl ObjectKind {
    /// Creates an object kind.
    pub const fn new(colour: Colour, shape: Shape) -> Self {
        Self { colour, shape }
    }

    /// Name in instructions, e.g. "red cube".
    pub fn name(&self) -> String {
        format!("{} {}", self.colour.name(), self.shape.name())
    }
}

/// Receptacle kinds; all are fixed to the table.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ReceptacleKind {
    /// A dark bowl (ring); inside means within [`ReceptacleKind::BOWL_INNER`] of its centre.
    Bowl,
    /// A white plate; on means within [`ReceptacleKind::PLATE_RADIUS`] of its centre.
    Plate,
    /// A tinted square zone; in means within [`ReceptacleKind::ZONE_HALF`] along both axes.
    Zone(Colour),
}

impl ReceptacleKind {
    /// Outer radius of a bowl's rim.
    pub const BOWL_OUTER: f32 = 0.17;
    /// Inner radius of a bowl (the region counting as "in the bowl").
    pub const BOWL_INNER: f32 = 0.13;
    /// Radius of a plate.
    pub const PLATE_RADIUS: f32 = 0.19;
    /// Half side of a zone.
    pub const ZONE_HALF: f32 = 0.18;

    /// Name in instructions, e.g. "bowl", "yellow zone".
    pub fn name(&self) -> String {
        match self {
            ReceptacleKind::Bowl => "bowl".to_owned(),
            ReceptacleKind::Plate => "plate".to_owned(),
            ReceptacleKind::Zone(c) => format!("{} zone", c.name()),
        }
    }

    /// Preposition used in instructions ("in the bowl", "on the plate").
    pub fn preposition(&self) -> &'static str {
        match self {
            ReceptacleKind::Plate => "on",
            ReceptacleKind::Bowl | ReceptacleKind::Zone(_) => "in",
        }
    }

    /// Radius of the smallest circle around the centre containing the whole receptacle.
    pub fn extent(&self) -> f32 {
        match self {
            ReceptacleKind::Bowl => Self::BOWL_OUTER,
            ReceptacleKind::Plate => Self::PLATE_RADIUS,
            ReceptacleKind::Zone(_) => Self::ZONE_HALF * std::f32::consts::SQRT_2,
        }
    }

    /// Whether a point at offset `d` from the centre counts as inside.
    pub fn contains_offset(&self, d: [f32; 2]) -> bool {
        match self {
            ReceptacleKind::Bowl => d[0].hypot(d[1]) < Self::BOWL_INNER,
            ReceptacleKind::Plate => d[0].hypot(d[1]) < Self::PLATE_RADIUS,
            ReceptacleKind::Zone(_) => d[0].abs() < Self::ZONE_HALF && d[1].abs() < Self::ZONE_HALF,
        }
    }
}

/// A movable object.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Object {
    /// Appearance.
    pub kind: ObjectKind,
    /// Centre in table coordinates.
    pub pos: [f32; 2],
}

/// A fixed receptacle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Receptacle {
    /// Kind.
    pub kind: ReceptacleKind,
    /// Centre in table coordinates.
    pub pos: [f32; 2],
}

/// The gripper: a parallel-jaw gripper seen from above.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Gripper {
    /// Centre between the fingers, table coordinates.
    pub pos: [f32; 2],
    /// Whether the jaws are closed.
    pub closed: bool,
    /// Index into [`Scene::objects`] of the held object.
    pub held: Option<usize>,
}

/// The full world state. Plain data: cloning it and calling [`Scene::apply`] simulates ahead.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    /// Movable objects.
    pub objects: Vec<Object>,
    /// Fixed receptacles.
    pub receptacles: Vec<Receptacle>,
    /// The gripper.
    pub gripper: Gripper,
}

/// A low-level command for one step; see the module docs for the rules.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Action {
    /// Motion along +x, in units of [`MAX_STEP`]; clipped to [-1, 1].
    pub dx: f32,
    /// Motion along +y, in units of [`MAX_STEP`]; clipped to [-1, 1].
    pub dy: f32,
    /// Gripper command: `> 0` closed, `<= 0` open.
    pub grip: f32,
}

impl Action {
    /// Creates an action.
    pub const fn new(dx: f32, dy: f32, grip: f32) -> Self {
        Self { dx, dy, grip }
    }

    /// As a flat array `[dx, dy, grip]` (the layout policies emit).
    pub fn to_array(self) -> [f32; crate::ACTION_DIM] {
        [self.dx, self.dy, self.grip]
    }

    /// From a flat array `[dx, dy, grip]`.
    pub fn from_array(a: [f32; crate::ACTION_DIM]) -> Self {
        Self { dx: a[0], dy: a[1], grip: a[2] }
    }

    /// From a slice of exactly [`crate::ACTION_DIM`] values.
    pub fn from_slice(a: &[f32]) -> Result<Self, crate::TabletopError> {
        match a {
            &[dx, dy, grip] => Ok(Self { dx, dy, grip }),
            _ => Err(crate::TabletopError::ActionDim { got: a.len(), expected: crate::ACTION_DIM }),
        }
    }

    /// Whether every component is finite.
    pub fn is_finite(&self) -> bool {
        self.dx.is_finite() && self.dy.is_finite() && self.grip.is_finite()
    }
}

impl Scene {
    /// Whether object `object` rests (is not held) inside receptacle `receptacle`.
    /// Out-of-range indices are never inside.
    pub fn is_in(&self, object: usize, receptacle: usize) -> bool {
        let (Some(o), Some(r)) = (self.objects.get(object), self.receptacles.get(receptacle))
        else {
            return false;
        };
        self.gripper.held != Some(object)
            && r.kind.contains_offset([o.pos[0] - r.pos[0], o.pos[1] - r.pos[1]])
    }

    /// Index of the object a closing gripper would grasp now, if any.
    pub fn graspable(&self) -> Option<usize> {
        let g = self.gripper.pos;
        self.objects
            .iter()
            .enumerate()
            .map(|(i, o)| (i, (o.pos[0] - g[0]).hypot(o.pos[1] - g[1])))
            .filter(|&(_, d)| d <= GRASP_RADIUS)
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .map(|(i, _)| i)
    }

    /// Applies one action (which must be finite; [`crate::Env::step`] checks) per the module rules.
    pub fn apply(&mut self, action: &Action) {
        self.apply_scaled(action, 1.0);
    }

    /// [`Scene::apply`] with the motion scaled by `scale` (a robot at another control rate
    /// moves less per action; see [`crate::embodiment`]).
    pub fn apply_scaled(&mut self, action: &Action, scale: f32) {
        let g = &mut self.gripper;
        let dx = action.dx.clamp(-1.0, 1.0) * MAX_STEP * scale;
        let dy = action.dy.clamp(-1.0, 1.0) * MAX_STEP * scale;
        g.pos[0] = (g.pos[0] + dx).clamp(-GRIPPER_LIMIT, GRIPPER_LIMIT);
        g.pos[1] = (g.pos[1] + dy).clamp(-GRIPPER_LIMIT, GRIPPER_LIMIT);
        let pos = g.pos;
        if let Some(o) = g.held.and_then(|i| self.objects.get_mut(i)) {
            o.pos = pos;
        }
        let close = action.grip > 0.0;
        if close && !self.gripper.closed {
            self.gripper.closed = true;
            self.gripper.held = self.graspable();
            // The jaws centre the object between them.
            if let Some(o) = self.gripper.held.and_then(|i| self.objects.get_mut(i)) {
                o.pos = pos;
            }
        } else if !close && self.gripper.closed {
            // Releasing leaves the object where the gripper is; it already follows the gripper.
            self.gripper.closed = false;
            self.gripper.held = None;
        }
    }

    /// The proprioceptive state, layout documented at [`crate::STATE_DIM`].
    pub fn state_vector(&self) -> [f32; crate::STATE_DIM] {
        let g = &self.gripper;
        [g.pos[0], g.pos[1], f32::from(u8::from(g.closed)), f32::from(u8::from(g.held.is_some()))]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene() -> Scene {
        Scene {
            objects: vec![
                Object { kind: ObjectKind::new(Colour::Red, Shape::Cube), pos: [0.0, 0.0] },
                Object { kind: ObjectKind::new(Colour::Blue, Shape::Disc), pos: [0.5, 0.0] },
            ],
            receptacles: vec![Receptacle { kind: ReceptacleKind::Bowl, pos: [0.0, 0.6] }],
            gripper: Gripper { pos: [0.05, 0.0], closed: false, held: None },
        }
    }

    #[test]
    fn grasp_carry_release() {
        let mut s = scene();
        s.apply(&Action::new(0.0, 0.0, 1.0));
        assert_eq!(s.gripper.held, Some(0));
        for _ in 0..4 {
            s.apply(&Action::new(-1.0 / 12.0, 1.0, 1.0));
        }
        assert!((s.objects[0].pos[1] - 0.6).abs() < 1e-5, "{:?}", s.objects[0]);
        assert!(!s.is_in(0, 0), "held objects are not in a receptacle");
        s.apply(&Action::new(0.0, 0.0, -1.0));
        assert_eq!(s.gripper.held, None);
        assert!(s.is_in(0, 0));
        assert!(!s.is_in(1, 0));
    }

    #[test]
    fn closing_away_from_objects_grasps_nothing_and_motion_is_clipped() {
        let mut s = scene();
        s.apply(&Action::new(5.0, -5.0, 0.0));
        assert_eq!(s.gripper.pos, [0.05 + MAX_STEP, -MAX_STEP]);
        s.apply(&Action::new(0.0, 0.0, 1.0));
        assert!(s.gripper.closed);
        assert_eq!(s.gripper.held, None);
        // Already closed: moving onto an object does not grasp it.
        s.apply(&Action::new(-1.0, 1.0, 1.0));
        assert_eq!(s.gripper.held, None);
        for _ in 0..20 {
            s.apply(&Action::new(1.0, 1.0, 0.0));
        }
        assert_eq!(s.gripper.pos, [GRIPPER_LIMIT, GRIPPER_LIMIT]);
    }

    #[test]
    fn zone_and_plate_containment() {
        let z = ReceptacleKind::Zone(Colour::Yellow);
        assert!(z.contains_offset([0.17, -0.17]));
        assert!(!z.contains_offset([0.19, 0.0]));
        assert!(ReceptacleKind::Plate.contains_offset([0.13, 0.13]));
        assert!(!ReceptacleKind::Bowl.contains_offset([0.13, 0.0]));
    }

    proptest::proptest! {
        /// Whatever the actions, the gripper stays on the table, a held object sits between
        /// the jaws, and only a closed gripper holds anything.
        #[test]
        fn kinematic_invariants(actions in proptest::collection::vec(
            (-3.0f32..3.0, -3.0f32..3.0, -1.0f32..1.0), 1..80)
        ) {
            let mut s = scene();
            for (dx, dy, grip) in actions {
                s.apply(&Action::new(dx, dy, grip));
                let g = s.gripper;
                proptest::prop_assert!(g.pos.iter().all(|v| v.abs() <= GRIPPER_LIMIT));
                proptest::prop_assert!(g.held.is_none() || g.closed);
                if let Some(h) = g.held {
                    proptest::prop_assert_eq!(s.objects[h].pos, g.pos);
                }
                let st = s.state_vector();
                proptest::prop_assert_eq!(st[3] > 0.5, g.held.is_some());
            }
        }
    }

    #[test]
    fn action_slice_errors() {
        assert!(Action::from_slice(&[1.0, 2.0]).is_err());
        assert_eq!(Action::from_slice(&[1.0, 2.0, 3.0]).ok(), Some(Action::new(1.0, 2.0, 3.0)));
    }
}
