//! The [`Policy`] trait that closed-loop evaluation drives, and a uniform random policy.
//!
//! # Protocol
//! The evaluator runs a batch of environments in lock step. Each environment occupies a
//! *slot* (`0..batch_size`) for a whole episode. When a slot starts an episode the evaluator
//! calls [`Policy::reset`] for it; whenever a slot has no queued actions it is included in the
//! next [`Policy::act_batch`] call, which returns one *action chunk* per input. The chunk is
//! executed open loop (optionally truncated, see [`crate::EvalConfig::max_actions_per_chunk`])
//! before that slot is queried again. A closed-loop policy returns chunks of length 1.
//!
//! Policies need not be `Send`: all policy calls happen on the caller's thread, so a libtorch
//! model works as is and batches across environments come for free.

use crate::TabletopError;
use crate::env::Observation;
use crate::expert::{ExpertConfig, ExpertPolicy};
use crate::rng::SplitMix64;
use crate::scene::{Action, Scene};
use crate::suites::TaskInfo;

/// Failure inside a policy (model error, bad input, ...).
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// A failure described in words.
    #[error("{0}")]
    Message(String),
    /// A failure from an underlying library.
    #[error(transparent)]
    Source(#[from] Box<dyn std::error::Error + Send + Sync>),
}

/// Everything a policy may look at for one query.
#[derive(Debug, Clone, Copy)]
pub struct PolicyInput<'a> {
    /// The environment slot asking; stable for the whole episode.
    pub slot: usize,
    /// Current observation.
    pub observation: &'a Observation,
    /// Natural-language instruction of the task.
    pub instruction: &'a str,
    /// The task (id, goal, step limit).
    pub task: &'a TaskInfo,
    /// Steps already taken in this episode.
    pub step: usize,
    /// Ground-truth world state. Only scripted or oracle policies may read it; a learned
    /// policy that does is cheating.
    pub privileged: &'a Scene,
}

/// A policy that maps observations and instructions to action chunks.
pub trait Policy {
    /// A short name for reports, e.g. `expert` or `smolvla`.
    fn name(&self) -> String;

    /// Called when `slot` starts a new episode of `task`; `episode_seed` seeds any noise.
    fn reset(&mut self, slot: usize, task: &TaskInfo, episode_seed: u64)
    -> Result<(), PolicyError>;

    /// The next action chunk (at least one action) for one slot.
    fn act(&mut self, input: &PolicyInput<'_>) -> Result<Vec<Action>, PolicyError>;

    /// One chunk per input, in order. Override to batch model inference.
    fn act_batch(&mut self, inputs: &[PolicyInput<'_>]) -> Result<Vec<Vec<Action>>, PolicyError> {
        inputs.iter().map(|i| self.act(i)).collect()
    }
}

/// Uniformly random actions in `[-1, 1]^3`, seeded per episode: the chance-level baseline.
#[derive(Debug, Clone, Default)]
pub struct RandomPolicy {
    rngs: Vec<SplitMix64>,
}

impl RandomPolicy {
    /// A random policy (seeded at each [`Policy::reset`]).
    pub fn new() -> Self {
        Self::default()
    }
}

impl Policy for RandomPolicy {
    fn name(&self) -> String {
        "random".to_owned()
    }

    fn reset(
        &mut self,
        slot: usize,
        _task: &TaskInfo,
        episode_seed: u64,
    ) -> Result<(), PolicyError> {
        if self.rngs.len() <= slot {
            self.rngs.resize(slot + 1, SplitMix64::new(0));
        }
        self.rngs[slot] = SplitMix64::new(episode_seed);
        Ok(())
    }

    fn act(&mut self, input: &PolicyInput<'_>) -> Result<Vec<Action>, PolicyError> {
        let rng = self
            .rngs
            .get_mut(input.slot)
            .ok_or_else(|| PolicyError::Message(format!("slot {} was never reset", input.slot)))?;
        let mut u = || rng.uniform(-1.0, 1.0);
        Ok(vec![Action::new(u(), u(), u())])
    }
}

/// Names accepted by [`builtin`].
pub const BUILTIN_POLICIES: [&str; 2] = ["expert", "random"];

/// A built-in policy by name (`expert` or `random`), e.g. for `covla eval closed-loop --policy expert`.
pub fn builtin(name: &str) -> Result<Box<dyn Policy>, TabletopError> {
    builtin_on(name, crate::Embodiment::default())
}

/// [`builtin`] driving `robot` (the expert emits that robot's actions).
pub fn builtin_on(name: &str, robot: crate::Embodiment) -> Result<Box<dyn Policy>, TabletopError> {
    match name {
        "expert" => Ok(Box::new(ExpertPolicy::new(ExpertConfig::default()).for_robot(robot))),
        "random" => Ok(Box::new(RandomPolicy::new())),
        other => Err(TabletopError::UnknownPolicy(other.to_owned())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_policies_by_name() {
        for name in BUILTIN_POLICIES {
            assert_eq!(builtin(name).unwrap().name(), name);
        }
        assert!(matches!(builtin("smolvla"), Err(TabletopError::UnknownPolicy(_))));
    }
}
