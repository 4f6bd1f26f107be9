//! The scripted expert: privileged, closed-loop pick-and-place with seeded noise.
//!
//! For each goal stage in order it moves to the object, closes, carries it to a point near the
//! receptacle centre and opens. Motion is a straight line at top speed plus Gaussian noise on
//! `dx, dy`; the approach and drop points get a per-episode random offset. Noise is seeded by
//! the episode seed, so demonstrations are reproducible yet diverse. It reads the ground
//! truth through [`PolicyInput::privileged`].

use crate::embodiment::Embodiment;
use crate::policy::{Policy, PolicyError, PolicyInput};
use crate::rng::SplitMix64;
use crate::scene::{Action, MAX_STEP, Scene};
use crate::suites::{Placement, TaskInfo};

/// Expert settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpertConfig {
    /// Standard deviation of the Gaussian noise added to `dx, dy` (action units).
    pub noise_std: f32,
    /// Largest random offset of grasp and drop points from object and receptacle centres,
    /// per axis, in table units.
    pub point_jitter: f32,
    /// Actions per chunk; the expert simulates ahead on a copy of the scene, so chunks are
    /// exactly what it would have done closed loop.
    pub chunk: usize,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self { noise_std: 0.15, point_jitter: 0.03, chunk: 1 }
    }
}

/// Close enough to grasp or release, in table units (well inside every tolerance).
const ARRIVE: f32 = 0.035;

#[derive(Debug, Clone)]
struct SlotState {
    rng: SplitMix64,
    goal: Vec<Placement>,
    /// Per stage: (grasp offset, drop offset).
    offsets: Vec<([f32; 2], [f32; 2])>,
}

/// The scripted expert policy (see the module docs).
#[derive(Debug, Clone, Default)]
pub struct ExpertPolicy {
    config: ExpertConfig,
    embodiment: Embodiment,
    slots: Vec<Option<SlotState>>,
}

impl ExpertPolicy {
    /// An expert with the given settings.
    pub fn new(config: ExpertConfig) -> Self {
        Self { config, embodiment: Embodiment::default(), slots: Vec::new() }
    }

    /// The expert driving `embodiment`: it plans on the table and emits that robot's actions.
    pub fn for_robot(mut self, embodiment: Embodiment) -> Self {
        self.embodiment = embodiment;
        self
    }

    fn slot_mut(&mut self, slot: usize) -> Result<&mut SlotState, PolicyError> {
        self.slots
            .get_mut(slot)
            .and_then(Option::as_mut)
            .ok_or_else(|| PolicyError::Message(format!("slot {slot} was never reset")))
    }
}

/// Moves towards `target` at top speed (straight line), with noise; `grip` as given.
fn toward(scene: &Scene, target: [f32; 2], grip: f32, rng: &mut SplitMix64, std: f32) -> Action {
    let g = scene.gripper.pos;
    let mut v = [(target[0] - g[0]) / MAX_STEP, (target[1] - g[1]) / MAX_STEP];
    let n = v[0].abs().max(v[1].abs());
    if n > 1.0 {
        v = [v[0] / n, v[1] / n];
    }
    // Noise shrinks on the final approach so that arriving does not become a random walk.
    let s = std * n.min(1.0);
    Action::new(
        (v[0] + s * rng.normal()).clamp(-1.0, 1.0),
        (v[1] + s * rng.normal()).clamp(-1.0, 1.0),
        grip,
    )
}

fn near(a: [f32; 2], b: [f32; 2]) -> bool {
    (a[0] - b[0]).hypot(a[1] - b[1]) < ARRIVE
}

fn add(a: [f32; 2], b: [f32; 2]) -> [f32; 2] {
    [a[0] + b[0], a[1] + b[1]]
}

fn expert_action(scene: &Scene, st: &mut SlotState, std: f32) -> Action {
    let stage = st.goal.iter().position(|p| !scene.is_in(p.object, p.receptacle));
    let (Some(k), g) = (stage, scene.gripper) else {
        return Action::new(0.0, 0.0, -1.0);
    };
    let (Some(p), Some(&(grasp_off, drop_off))) = (st.goal.get(k), st.offsets.get(k)) else {
        return Action::new(0.0, 0.0, -1.0);
    };
    let (Some(obj), Some(rec)) = (scene.objects.get(p.object), scene.receptacles.get(p.receptacle))
    else {
        return Action::new(0.0, 0.0, -1.0);
    };
    match g.held {
        Some(h) if h == p.object => {
            let target = add(rec.pos, drop_off);
            let grip = if near(g.pos, target) { -1.0 } else { 1.0 };
            toward(scene, target, grip, &mut st.rng, std)
        }
        // Holding the wrong thing (never happens to the expert itself): put it down.
        Some(_) => Action::new(0.0, 0.0, -1.0),
        None => {
            let target = add(obj.pos, grasp_off);
            let grip = if !g.closed && near(g.pos, target) { 1.0 } else { -1.0 };
            toward(scene, target, grip, &mut st.rng, std)
        }
    }
}

impl Policy for ExpertPolicy {
    fn name(&self) -> String {
        "expert".to_owned()
    }

    fn reset(
        &mut self,
        slot: usize,
        task: &TaskInfo,
        episode_seed: u64,
    ) -> Result<(), PolicyError> {
        if self.slots.len() <= slot {
            self.slots.resize(slot + 1, None);
        }
        let mut rng = SplitMix64::new(episode_seed ^ 0x00E3_9E27);
        let j = self.config.point_jitter;
        let off = |rng: &mut SplitMix64| [rng.uniform(-j, j), rng.uniform(-j, j)];
        let offsets = task.goal.iter().map(|_| (off(&mut rng), off(&mut rng))).collect();
        self.slots[slot] = Some(SlotState { rng, goal: task.goal.clone(), offsets });
        Ok(())
    }

    fn act(&mut self, input: &PolicyInput<'_>) -> Result<Vec<Action>, PolicyError> {
        let ExpertConfig { noise_std, chunk, .. } = self.config;
        let e = self.embodiment;
        let st = self.slot_mut(input.slot)?;
        let mut sim = input.privileged.clone();
        let mut out = Vec::with_capacity(chunk.max(1));
        for _ in 0..chunk.max(1) {
            let a = expert_action(&sim, st, noise_std);
            sim.apply_scaled(&a, e.step_scale());
            out.push(e.to_robot(&a));
        }
        Ok(out)
    }
}
