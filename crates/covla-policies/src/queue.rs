//! The action queue of `select_action`: one chunk planned, its first n_action_steps actions
//! handed out one per call, re-planned when empty (LeRobot's `_queues[ACTION]`).

use std::collections::VecDeque;

use crate::nn::Tensor;
use crate::{PolicyError, Result};

/// Queued actions, each (B, action_dim).
#[derive(Debug, Default)]
pub struct ActionQueue {
    queue: VecDeque<Tensor>,
}

impl ActionQueue {
    /// The next action, calling `plan` for a chunk (B, chunk, action_dim) when the queue is
    /// empty and keeping its first `n_action_steps` actions.
    pub fn next(
        &mut self,
        n_action_steps: usize,
        plan: impl FnOnce() -> Result<Tensor>,
    ) -> Result<Tensor> {
        if self.queue.is_empty() {
            let chunk = plan()?;
            let steps = (n_action_steps as i64).min(chunk.size()[1]);
            for i in 0..steps {
                self.queue.push_back(chunk.f_select(1, i)?);
            }
        }
        self.queue.pop_front().ok_or_else(|| PolicyError::Config("n_action_steps is 0".into()))
    }

    /// Forgets the queued actions (episode start).
    pub fn clear(&mut self) {
        self.queue.clear();
    }

    /// Actions left.
    pub fn len(&self) -> usize {
        self.queue.len()
    }

    /// Whether no action is queued.
    pub fn is_empty(&self) -> bool {
        self.queue.is_empty()
    }
}
