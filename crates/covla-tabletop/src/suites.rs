//! The four task suites, mirroring LIBERO's axes of variation.
//!
//! * [`Suite::Spatial`]: two identical red cubes; the instruction names a spatial relation that
//!   picks one, which goes on the plate. Each task has its own layout.
//! * [`Suite::Object`]: five distinct objects in fixed slots; the target object differs.
//! * [`Suite::Goal`]: one scene, ten different goals.
//! * [`Suite::Long`]: two-stage tasks (two placements) over two scenes.
//!
//! Every layout is jittered per seed: objects by up to [`OBJECT_JITTER`], receptacles by up to
//! [`RECEPTACLE_JITTER`] along each axis, and the gripper starts near the robot edge. The
//! jitter is small enough that every spatial relation named in an instruction holds for every
//! seed. Task ids (`spatial_00` ... `long_09`), names and instructions are stable.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::TabletopError;
use crate::rng::{SplitMix64, derive_seed};
use crate::scene::{Colour, Gripper, Object, ObjectKind, Receptacle, ReceptacleKind, Scene, Shape};

/// Largest displacement of an object from its layout position, per axis, in table units.
pub const OBJECT_JITTER: f32 = 0.04;
/// Largest displacement of a receptacle from its layout position, per axis.
pub const RECEPTACLE_JITTER: f32 = 0.03;
/// Largest displacement of an object placed inside a receptacle from the receptacle centre.
pub const CONTAINED_JITTER: f32 = 0.025;
/// Step limit of a single-placement task (4 s at 10 Hz).
pub const MAX_STEPS_SINGLE: usize = 40;
/// Step limit of a two-stage task.
pub const MAX_STEPS_LONG: usize = 80;
/// Tasks per suite.
pub const TASKS_PER_SUITE: usize = 10;

/// A task suite.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Suite {
    /// Same objects, different layouts; the instruction names a spatial relation.
    Spatial,
    /// The target object differs.
    Object,
    /// Same scene, different goals.
    Goal,
    /// Two-stage tasks.
    Long,
}

impl Suite {
    /// All suites in canonical order.
    pub const ALL: [Suite; 4] = [Suite::Spatial, Suite::Object, Suite::Goal, Suite::Long];

    /// Lower-case name, as accepted by [`Suite::from_str`].
    pub fn name(self) -> &'static str {
        match self {
            Suite::Spatial => "spatial",
            Suite::Object => "object",
            Suite::Goal => "goal",
            Suite::Long => "long",
        }
    }

    /// Position in [`Suite::ALL`] (used in seed derivation, so stable).
    pub fn index(self) -> usize {
        match self {
            Suite::Spatial => 0,
            Suite::Object => 1,
            Suite::Goal => 2,
            Suite::Long => 3,
        }
    }

    /// The suite's ten tasks, in id order.
    pub fn tasks(self) -> Vec<Task> {
        (0..TASKS_PER_SUITE).filter_map(|i| build_task(self, i)).collect()
    }

    /// Task `index` (0..10).
    pub fn task(self, index: usize) -> Result<Task, TabletopError> {
        build_task(self, index).ok_or_else(|| TabletopError::UnknownTask {
            suite: self.name().to_owned(),
            index,
            len: TASKS_PER_SUITE,
        })
    }
}

impl fmt::Display for Suite {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Suite {
    type Err = TabletopError;

    /// Case-insensitive; also accepts LIBERO's names (`libero_spatial`, `libero_10`, ...).
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let lower = s.trim().to_ascii_lowercase();
        match lower.strip_prefix("libero_").unwrap_or(&lower) {
            "spatial" => Ok(Suite::Spatial),
            "object" => Ok(Suite::Object),
            "goal" => Ok(Suite::Goal),
            "long" | "10" => Ok(Suite::Long),
            _ => Err(TabletopError::UnknownSuite(s.to_owned())),
        }
    }
}

/// One stage of a goal: `object` must rest in/on `receptacle` (indices into the [`Scene`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Placement {
    /// Index into [`Scene::objects`].
    pub object: usize,
    /// Index into [`Scene::receptacles`].
    pub receptacle: usize,
}

/// Serialisable summary of a task, handed to policies and reports.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct TaskInfo {
    /// Suite.
    pub suite: Suite,
    /// Index within the suite.
    pub index: usize,
    /// Stable id, e.g. `spatial_03`.
    pub id: String,
    /// Stable short name, e.g. `behind_bowl`.
    pub name: String,
    /// Natural-language instruction.
    pub instruction: String,
    /// Step limit.
    pub max_steps: usize,
    /// Placements that must all hold, in the intended order.
    pub goal: Vec<Placement>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Anchor {
    At([f32; 2]),
    In(usize),
}

/// A task: layout, goal, instruction and step limit.
#[derive(Debug, Clone, PartialEq)]
pub struct Task {
    info: TaskInfo,
    objects: Vec<(ObjectKind, Anchor)>,
    receptacles: Vec<(ReceptacleKind, [f32; 2])>,
}

impl Task {
    /// The task's summary.
    pub fn info(&self) -> &TaskInfo {
        &self.info
    }

    /// Stable id, e.g. `goal_07`.
    pub fn id(&self) -> &str {
        &self.info.id
    }

    /// Natural-language instruction.
    pub fn instruction(&self) -> &str {
        &self.info.instruction
    }

    /// Step limit.
    pub fn max_steps(&self) -> usize {
        self.info.max_steps
    }

    /// Placements that make up success.
    pub fn goal(&self) -> &[Placement] {
        &self.info.goal
    }

    /// The initial state for `seed`: jittered layout, gripper open near the robot edge.
    pub fn sample_scene(&self, seed: u64) -> Scene {
        let s = &self.info;
        let mut rng = SplitMix64::new(derive_seed(seed, &[s.suite.index() as u64, s.index as u64]));
        let mut jitter =
            |p: [f32; 2], j: f32| [p[0] + rng.uniform(-j, j), p[1] + rng.uniform(-j, j)];
        let receptacles: Vec<Receptacle> = self
            .receptacles
            .iter()
            .map(|&(kind, pos)| Receptacle { kind, pos: jitter(pos, RECEPTACLE_JITTER) })
            .collect();
        let objects = self
            .objects
            .iter()
            .map(|&(kind, anchor)| {
                let pos = match anchor {
                    Anchor::At(p) => jitter(p, OBJECT_JITTER),
                    Anchor::In(r) => {
                        let c = receptacles.get(r).map_or([0.0, 0.0], |r| r.pos);
                        jitter(c, CONTAINED_JITTER)
                    }
                };
                Object { kind, pos }
            })
            .collect();
        let gripper = Gripper { pos: jitter([0.0, -0.8], 0.08), closed: false, held: None };
        Scene { objects, receptacles, gripper }
    }

    /// The success predicate: every goal placement holds (nothing counts while held).
    pub fn is_success(&self, scene: &Scene) -> bool {
        self.info.goal.iter().all(|p| scene.is_in(p.object, p.receptacle))
    }
}

const fn kind(colour: Colour, shape: Shape) -> ObjectKind {
    ObjectKind::new(colour, shape)
}

const RED_CUBE: ObjectKind = kind(Colour::Red, Shape::Cube);

/// Assembles a task; the instruction is derived from the goal unless given.
fn make(
    suite: Suite,
    index: usize,
    name: &str,
    instruction: Option<String>,
    objects: Vec<(ObjectKind, Anchor)>,
    receptacles: Vec<(ReceptacleKind, [f32; 2])>,
    goal: Vec<Placement>,
) -> Task {
    let instruction =
        instruction.unwrap_or_else(|| goal_instruction(&objects, &receptacles, &goal));
    let max_steps = if goal.len() > 1 { MAX_STEPS_LONG } else { MAX_STEPS_SINGLE };
    Task {
        info: TaskInfo {
            suite,
            index,
            id: format!("{}_{index:02}", suite.name()),
            name: name.to_owned(),
            instruction,
            max_steps,
            goal,
        },
        objects,
        receptacles,
    }
}

fn goal_instruction(
    objects: &[(ObjectKind, Anchor)],
    receptacles: &[(ReceptacleKind, [f32; 2])],
    goal: &[Placement],
) -> String {
    let obj = |p: &Placement| objects.get(p.object).map_or_else(String::new, |o| o.0.name());
    let rec = |p: &Placement| {
        receptacles
            .get(p.receptacle)
            .map_or_else(String::new, |r| format!("{} the {}", r.0.preposition(), r.0.name()))
    };
    match goal {
        [a] => format!("put the {} {}", obj(a), rec(a)),
        [a, b] if a.receptacle == b.receptacle => {
            format!("put both the {} and the {} {}", obj(a), obj(b), rec(a))
        }
        [a, b] => format!("put the {} {} and put the {} {}", obj(a), rec(a), obj(b), rec(b)),
        _ => String::new(),
    }
}

fn build_task(suite: Suite, index: usize) -> Option<Task> {
    match suite {
        Suite::Spatial => spatial(index),
        Suite::Object => object(index),
        Suite::Goal => goal(index),
        Suite::Long => long(index),
    }
}

/// Spatial layouts: `(name, relation phrase, target, distractor, plate, bowl, extra)`.
/// Receptacle 0 is the plate, 1 the bowl; the target cube is object 0.
fn spatial(index: usize) -> Option<Task> {
    use Anchor::{At, In};
    let zone = ReceptacleKind::Zone(Colour::Yellow);
    let blue_disc = kind(Colour::Blue, Shape::Disc);
    #[allow(clippy::type_complexity)] // a literal table reads best as tuples
    let (name, relation, target, distractor, plate, bowl, extra): (
        &str,
        &str,
        Anchor,
        [f32; 2],
        [f32; 2],
        [f32; 2],
        Option<(Option<(ObjectKind, [f32; 2])>, Option<(ReceptacleKind, [f32; 2])>)>,
    ) = match index {
        0 => (
            "left_of_bowl",
            "left of the bowl",
            At([-0.42, 0.35]),
            [0.42, 0.35],
            [0.45, -0.35],
            [0.0, 0.35],
            None,
        ),
        1 => (
            "right_of_bowl",
            "right of the bowl",
            At([0.3, 0.05]),
            [-0.6, 0.05],
            [-0.45, -0.45],
            [-0.15, 0.05],
            None,
        ),
        2 => (
            "front_of_bowl",
            "in front of the bowl",
            At([0.4, 0.08]),
            [-0.35, 0.5],
            [-0.45, -0.3],
            [0.4, 0.5],
            None,
        ),
        3 => (
            "behind_bowl",
            "behind the bowl",
            At([-0.3, 0.45]),
            [0.25, 0.0],
            [0.45, -0.45],
            [-0.3, 0.0],
            None,
        ),
        4 => ("in_bowl", "in the bowl", In(1), [-0.45, 0.35], [-0.05, -0.3], [0.45, 0.35], None),
        5 => (
            "next_to_plate",
            "next to the plate",
            At([-0.02, -0.15]),
            [0.45, 0.45],
            [-0.45, -0.15],
            [-0.2, 0.5],
            None,
        ),
        6 => (
            "between_bowl_and_plate",
            "between the bowl and the plate",
            At([0.0, 0.35]),
            [0.0, -0.2],
            [0.55, 0.35],
            [-0.55, 0.35],
            None,
        ),
        7 => (
            "in_zone",
            "in the yellow zone",
            In(2),
            [0.15, 0.5],
            [0.0, -0.3],
            [0.55, 0.05],
            Some((None, Some((zone, [-0.5, 0.4])))),
        ),
        8 => (
            "nearest_robot",
            "nearest the robot",
            At([0.35, -0.3]),
            [0.35, 0.5],
            [-0.45, -0.3],
            [-0.4, 0.45],
            None,
        ),
        9 => (
            "next_to_disc",
            "next to the blue disc",
            At([0.58, 0.55]),
            [-0.5, 0.05],
            [0.25, -0.35],
            [-0.25, 0.5],
            Some((Some((blue_disc, [0.2, 0.55])), None)),
        ),
        _ => return None,
    };
    let mut objects = vec![(RED_CUBE, target), (RED_CUBE, At(distractor))];
    let mut receptacles = vec![(ReceptacleKind::Plate, plate), (ReceptacleKind::Bowl, bowl)];
    if let Some((obj, rec)) = extra {
        objects.extend(obj.map(|(k, p)| (k, At(p))));
        receptacles.extend(rec);
    }
    let instruction = format!("pick up the red cube {relation} and place it on the plate");
    let goal = vec![Placement { object: 0, receptacle: 0 }];
    Some(make(Suite::Spatial, index, name, Some(instruction), objects, receptacles, goal))
}

/// The ten target objects of the object suite.
const CATALOGUE: [ObjectKind; 10] = [
    kind(Colour::Red, Shape::Cube),
    kind(Colour::Green, Shape::Disc),
    kind(Colour::Blue, Shape::Triangle),
    kind(Colour::Yellow, Shape::Cross),
    kind(Colour::Purple, Shape::Cube),
    kind(Colour::Orange, Shape::Disc),
    kind(Colour::Cyan, Shape::Triangle),
    kind(Colour::Green, Shape::Cube),
    kind(Colour::Blue, Shape::Disc),
    kind(Colour::Orange, Shape::Triangle),
];
const OBJECT_SLOTS: [[f32; 2]; 5] =
    [[-0.55, 0.5], [0.0, 0.55], [0.55, 0.5], [-0.3, 0.05], [0.3, 0.05]];
/// Which slot holds the target in object task `i`.
const TARGET_SLOT: [usize; 10] = [1, 3, 0, 4, 2, 2, 0, 4, 1, 3];

fn object(index: usize) -> Option<Task> {
    let target = *CATALOGUE.get(index)?;
    let target_slot = *TARGET_SLOT.get(index)?;
    let mut distractors =
        [3, 5, 7, 9].into_iter().filter_map(|o| CATALOGUE.get((index + o) % CATALOGUE.len()));
    // The target is object 0, distractors fill the other slots in order.
    let mut objects = vec![(target, Anchor::At(OBJECT_SLOTS[target_slot]))];
    for (slot, &pos) in OBJECT_SLOTS.iter().enumerate() {
        if slot != target_slot {
            objects.extend(distractors.next().map(|&k| (k, Anchor::At(pos))));
        }
    }
    let receptacles = vec![(ReceptacleKind::Bowl, [0.5, -0.45])];
    let name = format!("{}_{}", target.colour.name(), target.shape.name());
    let instruction = format!("pick up the {} and place it in the bowl", target.name());
    let goal = vec![Placement { object: 0, receptacle: 0 }];
    Some(make(Suite::Object, index, &name, Some(instruction), objects, receptacles, goal))
}

/// Objects with their anchors, and receptacles with their positions.
type Layout = (Vec<(ObjectKind, Anchor)>, Vec<(ReceptacleKind, [f32; 2])>);

/// Scene A: the goal suite's scene, also used by the first half of the long suite.
fn scene_a() -> Layout {
    use Anchor::At;
    (
        vec![
            (RED_CUBE, At([-0.5, 0.45])),
            (kind(Colour::Blue, Shape::Disc), At([0.0, 0.55])),
            (kind(Colour::Green, Shape::Triangle), At([0.5, 0.45])),
            (kind(Colour::Yellow, Shape::Cross), At([0.0, 0.1])),
        ],
        vec![
            (ReceptacleKind::Bowl, [-0.5, -0.3]),
            (ReceptacleKind::Plate, [0.5, -0.3]),
            (ReceptacleKind::Zone(Colour::Purple), [0.0, -0.42]),
        ],
    )
}

/// Scene B: the second half of the long suite.
fn scene_b() -> Layout {
    use Anchor::At;
    (
        vec![
            (kind(Colour::Orange, Shape::Disc), At([-0.55, 0.5])),
            (kind(Colour::Cyan, Shape::Triangle), At([0.0, 0.55])),
            (kind(Colour::Purple, Shape::Cube), At([0.55, 0.5])),
            (kind(Colour::Green, Shape::Cross), At([-0.35, 0.05])),
        ],
        vec![
            (ReceptacleKind::Plate, [-0.5, -0.35]),
            (ReceptacleKind::Bowl, [0.5, -0.35]),
            (ReceptacleKind::Zone(Colour::Yellow), [0.2, 0.1]),
        ],
    )
}

fn placements(pairs: &[(usize, usize)]) -> Vec<Placement> {
    pairs.iter().map(|&(object, receptacle)| Placement { object, receptacle }).collect()
}

fn goal(index: usize) -> Option<Task> {
    // (object, receptacle) in scene A: objects red cube, blue disc, green triangle, yellow
    // cross; receptacles bowl, plate, purple zone.
    const GOALS: [(&str, usize, usize); 10] = [
        ("red_cube_bowl", 0, 0),
        ("red_cube_plate", 0, 1),
        ("blue_disc_plate", 1, 1),
        ("blue_disc_zone", 1, 2),
        ("green_triangle_bowl", 2, 0),
        ("green_triangle_zone", 2, 2),
        ("yellow_cross_plate", 3, 1),
        ("yellow_cross_bowl", 3, 0),
        ("red_cube_zone", 0, 2),
        ("blue_disc_bowl", 1, 0),
    ];
    let &(name, o, r) = GOALS.get(index)?;
    let (objects, receptacles) = scene_a();
    Some(make(Suite::Goal, index, name, None, objects, receptacles, placements(&[(o, r)])))
}

fn long(index: usize) -> Option<Task> {
    // Tasks 0-4 use scene A (bowl 0, plate 1, purple zone 2), 5-9 scene B (plate 0, bowl 1,
    // yellow zone 2).
    const LONG: [(&str, [(usize, usize); 2]); 10] = [
        ("red_cube_bowl_blue_disc_plate", [(0, 0), (1, 1)]),
        ("triangle_and_cross_zone", [(2, 2), (3, 2)]),
        ("blue_disc_bowl_red_cube_zone", [(1, 0), (0, 2)]),
        ("cross_plate_triangle_bowl", [(3, 1), (2, 0)]),
        ("cube_and_disc_plate", [(0, 1), (1, 1)]),
        ("orange_disc_bowl_cyan_triangle_plate", [(0, 1), (1, 0)]),
        ("cube_and_cross_zone", [(2, 2), (3, 2)]),
        ("cyan_triangle_zone_orange_disc_plate", [(1, 2), (0, 0)]),
        ("green_cross_bowl_purple_cube_plate", [(3, 1), (2, 0)]),
        ("disc_and_triangle_bowl", [(0, 1), (1, 1)]),
    ];
    let &(name, pairs) = LONG.get(index)?;
    let (objects, receptacles) = if index < 5 { scene_a() } else { scene_b() };
    Some(make(Suite::Long, index, name, None, objects, receptacles, placements(&pairs)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn suites_parse_and_have_ten_tasks_with_unique_ids() {
        for s in Suite::ALL {
            assert_eq!(s.name().parse::<Suite>().unwrap(), s);
            let tasks = s.tasks();
            assert_eq!(tasks.len(), TASKS_PER_SUITE);
            let mut ids: Vec<_> = tasks.iter().map(|t| t.id().to_owned()).collect();
            let mut instr: Vec<_> = tasks.iter().map(|t| t.instruction().to_owned()).collect();
            ids.dedup();
            instr.sort();
            instr.dedup();
            assert_eq!((ids.len(), instr.len()), (10, 10), "{s}");
            for (i, t) in tasks.iter().enumerate() {
                assert_eq!(t.info().index, i);
                assert!(!t.instruction().is_empty());
            }
        }
        assert_eq!("LIBERO_10".parse::<Suite>().unwrap(), Suite::Long);
        assert!(matches!("kitchen".parse::<Suite>(), Err(TabletopError::UnknownSuite(_))));
        assert!(Suite::Goal.task(10).is_err());
    }

    #[test]
    fn instructions_read_naturally() {
        assert_eq!(
            Suite::Spatial.task(0).unwrap().instruction(),
            "pick up the red cube left of the bowl and place it on the plate"
        );
        assert_eq!(
            Suite::Goal.task(3).unwrap().instruction(),
            "put the blue disc in the purple zone"
        );
        assert_eq!(
            Suite::Long.task(1).unwrap().instruction(),
            "put both the green triangle and the yellow cross in the purple zone"
        );
        assert_eq!(
            Suite::Long.task(5).unwrap().instruction(),
            "put the orange disc in the bowl and put the cyan triangle on the plate"
        );
        assert_eq!(
            Suite::Object.task(2).unwrap().instruction(),
            "pick up the blue triangle and place it in the bowl"
        );
    }

    /// Layouts never overlap, stay on the table, and start unsolved, for many seeds.
    #[test]
    fn sampled_layouts_are_valid() {
        for s in Suite::ALL {
            for t in s.tasks() {
                for seed in 0..200 {
                    let sc = t.sample_scene(seed);
                    assert!(!t.is_success(&sc), "{} starts solved", t.id());
                    let contained = |i: usize| (0..sc.receptacles.len()).any(|r| sc.is_in(i, r));
                    for (i, a) in sc.objects.iter().enumerate() {
                        assert!(a.pos.iter().all(|v| v.abs() < 0.85), "{} {a:?}", t.id());
                        for b in &sc.objects[i + 1..] {
                            let d = (a.pos[0] - b.pos[0]).hypot(a.pos[1] - b.pos[1]);
                            assert!(d > 0.25, "{} objects {d} apart", t.id());
                        }
                        for r in &sc.receptacles {
                            let d = (a.pos[0] - r.pos[0]).hypot(a.pos[1] - r.pos[1]);
                            let clear = d > r.kind.extent() + 0.1;
                            assert!(
                                clear || contained(i),
                                "{} object touches {:?}",
                                t.id(),
                                r.kind
                            );
                        }
                    }
                    for (i, a) in sc.receptacles.iter().enumerate() {
                        for b in &sc.receptacles[i + 1..] {
                            let d = (a.pos[0] - b.pos[0]).hypot(a.pos[1] - b.pos[1]);
                            assert!(
                                d > a.kind.extent() + b.kind.extent(),
                                "{} receptacles",
                                t.id()
                            );
                        }
                    }
                    assert!(sc.graspable().is_none(), "{} gripper starts on an object", t.id());
                }
            }
        }
    }

    /// The spatial relation named in each instruction holds for the target and not the distractor.
    #[test]
    fn spatial_relations_hold() {
        for seed in 0..200 {
            let tasks = Suite::Spatial.tasks();
            let sc: Vec<Scene> = tasks.iter().map(|t| t.sample_scene(seed)).collect();
            let p = |t: usize, o: usize| sc[t].objects[o].pos;
            let bowl = |t: usize| sc[t].receptacles[1].pos;
            let plate = |t: usize| sc[t].receptacles[0].pos;
            let dist = |a: [f32; 2], b: [f32; 2]| (a[0] - b[0]).hypot(a[1] - b[1]);
            let left_of =
                |a: [f32; 2], b: [f32; 2]| a[0] < b[0] - 0.2 && (a[1] - b[1]).abs() < 0.15;
            assert!(left_of(p(0, 0), bowl(0)) && !left_of(p(0, 1), bowl(0)));
            assert!(left_of(bowl(1), p(1, 0)) && !left_of(bowl(1), p(1, 1)));
            let front = |a: [f32; 2], b: [f32; 2]| a[1] < b[1] - 0.2 && (a[0] - b[0]).abs() < 0.15;
            assert!(front(p(2, 0), bowl(2)) && !front(p(2, 1), bowl(2)));
            assert!(front(bowl(3), p(3, 0)) && !front(bowl(3), p(3, 1)));
            assert!(sc[4].is_in(0, 1) && !sc[4].is_in(1, 1));
            assert!(dist(p(5, 0), plate(5)) < 0.55 && dist(p(5, 1), plate(5)) > 0.8);
            assert!(left_of(bowl(6), p(6, 0)) && left_of(p(6, 0), plate(6)));
            assert!(sc[7].is_in(0, 2) && !sc[7].is_in(1, 2));
            assert!(p(8, 0)[1] < p(8, 1)[1] - 0.5);
            let disc = sc[9].objects[2].pos;
            assert!(dist(p(9, 0), disc) < 0.5 && dist(p(9, 1), disc) > 0.7);
        }
    }

    #[test]
    fn sampling_is_deterministic_and_seed_dependent() {
        let t = Suite::Long.task(3).unwrap();
        assert_eq!(t.sample_scene(9), t.sample_scene(9));
        assert_ne!(t.sample_scene(9), t.sample_scene(10));
    }
}
