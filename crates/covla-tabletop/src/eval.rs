//! Closed-loop evaluation: success rate per task and per suite over seeded episodes.
//!
//! Episodes run `batch_size` at a time in lock step with one [`Policy::act_batch`] call per
//! step for the slots whose action queue is empty (see [`crate::policy`] for the protocol).
//! Environment stepping and rendering of the batch can be spread over `threads` scoped
//! threads; the policy always runs on the caller's thread. Episode `e` of task `t` in suite
//! `s` starts from the state drawn from [`episode_seed`]`(seed, s, t, e)`, so results do not
//! depend on batch size or thread count.

use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::env::{Env, EnvConfig, Observation};
use crate::image_io::write_gif;
use crate::policy::{Policy, PolicyInput};
use crate::render::Image;
use crate::rng::derive_seed;
use crate::scene::Action;
use crate::suites::{Suite, Task};
use crate::{STATE_DIM, TabletopError};

/// Where and how many rollouts to save as animated GIFs (top | wrist side by side).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RecordConfig {
    /// Output folder (created if missing).
    pub dir: PathBuf,
    /// The first this-many episodes of each task are recorded.
    pub episodes_per_task: usize,
}

/// Evaluation settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalConfig {
    /// Episodes per task (LIBERO uses 50).
    pub episodes_per_task: usize,
    /// Master seed; every initial state derives from it.
    pub seed: u64,
    /// Environments run in lock step, i.e. the largest batch a policy sees.
    pub batch_size: usize,
    /// Threads stepping and rendering environments (the policy stays on the caller's thread).
    pub threads: usize,
    /// Execute at most this many actions of each chunk before re-querying (`None`: all).
    pub max_actions_per_chunk: Option<usize>,
    /// Camera settings.
    pub env: EnvConfig,
    /// Optional GIF recording of some rollouts.
    pub record: Option<RecordConfig>,
}

impl Default for EvalConfig {
    fn default() -> Self {
        Self {
            episodes_per_task: 50,
            seed: 0,
            batch_size: 16,
            threads: 1,
            max_actions_per_chunk: None,
            env: EnvConfig::default(),
            record: None,
        }
    }
}

/// Results for one task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskReport {
    /// Stable task id, e.g. `spatial_03`.
    pub task_id: String,
    /// Short task name.
    pub name: String,
    /// Instruction.
    pub instruction: String,
    /// Episodes run.
    pub episodes: usize,
    /// Episodes that succeeded.
    pub successes: usize,
    /// `successes / episodes`.
    pub success_rate: f64,
    /// Mean episode length in steps (failures count the full step limit).
    pub mean_steps: f64,
    /// Per-episode success, in episode order.
    pub episode_success: Vec<bool>,
}

/// Results for one suite.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SuiteReport {
    /// Suite.
    pub suite: Suite,
    /// Mean of the task success rates.
    pub success_rate: f64,
    /// Per-task results in task order.
    pub tasks: Vec<TaskReport>,
}

/// Results of [`evaluate`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Policy name.
    pub policy: String,
    /// Master seed.
    pub seed: u64,
    /// Episodes per task.
    pub episodes_per_task: usize,
    /// Camera resolution.
    pub resolution: usize,
    /// Mean of the suite success rates.
    pub success_rate: f64,
    /// Per-suite results.
    pub suites: Vec<SuiteReport>,
    /// Environment steps taken in total.
    pub env_steps: u64,
    /// Number of `act_batch` calls.
    pub policy_calls: u64,
    /// Wall-clock time of the evaluation (not deterministic).
    pub wall_seconds: f64,
}

/// One rollout, as returned by [`run_episode`] (e.g. for demonstration datasets).
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRecord {
    /// Task id.
    pub task_id: String,
    /// The task's instruction.
    pub instruction: String,
    /// Episode seed.
    pub seed: u64,
    /// Whether the task succeeded.
    pub success: bool,
    /// `observations[i]` is what the policy saw before `actions[i]`; one more at the end.
    /// Empty unless frames were requested.
    pub observations: Vec<Observation>,
    /// `states[i]` is the state before `actions[i]`, plus the final state.
    pub states: Vec<[f32; STATE_DIM]>,
    /// Actions executed.
    pub actions: Vec<Action>,
}

/// Seed of episode `episode` of task `task` of `suite` under master seed `seed`.
pub fn episode_seed(seed: u64, suite: Suite, task: usize, episode: usize) -> u64 {
    derive_seed(seed, &[suite.index() as u64, task as u64, episode as u64])
}

/// Evaluates `policy` on every task of `suites`.
pub fn evaluate(
    policy: &mut dyn Policy,
    suites: &[Suite],
    config: &EvalConfig,
) -> Result<EvalReport, TabletopError> {
    let start = Instant::now();
    let tasks: Vec<Task> = suites.iter().flat_map(|s| s.tasks()).collect();
    let (task_reports, stats) = run_jobs(policy, &tasks, config)?;
    let mut suite_reports = Vec::new();
    for &suite in suites {
        let tasks: Vec<TaskReport> = task_reports
            .iter()
            .zip(&tasks)
            .filter(|(_, t)| t.info().suite == suite)
            .map(|(r, _)| r.clone())
            .collect();
        let success_rate = mean(tasks.iter().map(|t| t.success_rate));
        suite_reports.push(SuiteReport { suite, success_rate, tasks });
    }
    Ok(EvalReport {
        policy: policy.name(),
        seed: config.seed,
        episodes_per_task: config.episodes_per_task,
        resolution: config.env.resolution,
        success_rate: mean(suite_reports.iter().map(|s| s.success_rate)),
        suites: suite_reports,
        env_steps: stats.env_steps,
        policy_calls: stats.policy_calls,
        wall_seconds: start.elapsed().as_secs_f64(),
    })
}

/// Evaluates `policy` on an explicit list of tasks (e.g. one federated client's task).
pub fn evaluate_tasks(
    policy: &mut dyn Policy,
    tasks: &[Task],
    config: &EvalConfig,
) -> Result<Vec<TaskReport>, TabletopError> {
    Ok(run_jobs(policy, tasks, config)?.0)
}

/// Runs one episode with slot 0 of `policy`, recording states and actions, and observations
/// when `keep_frames` is set.
pub fn run_episode(
    policy: &mut dyn Policy,
    task: &Task,
    env_config: &EnvConfig,
    seed: u64,
    keep_frames: bool,
) -> Result<EpisodeRecord, TabletopError> {
    let mut env = Env::new(task.clone(), env_config, seed)?;
    let mut obs = env.observe();
    policy.reset(0, task.info(), seed)?;
    let mut rec = EpisodeRecord {
        task_id: task.id().to_owned(),
        instruction: task.instruction().to_owned(),
        seed,
        success: false,
        observations: Vec::new(),
        states: vec![env.state()],
        actions: Vec::new(),
    };
    let mut queue = VecDeque::new();
    while !env.is_done() {
        if queue.is_empty() {
            let input = PolicyInput {
                slot: 0,
                observation: &obs,
                instruction: task.instruction(),
                task: task.info(),
                step: env.steps(),
                privileged: env.scene(),
            };
            let chunk = policy.act(&input)?;
            if chunk.is_empty() {
                return Err(TabletopError::EmptyChunk { policy: policy.name() });
            }
            queue.extend(chunk);
        }
        let Some(action) = queue.pop_front() else { break };
        let out = env.step(&action)?;
        rec.actions.push(action);
        rec.states.push(env.state());
        if keep_frames {
            rec.observations.push(std::mem::replace(&mut obs, out.observation));
        } else {
            obs = out.observation;
        }
    }
    if keep_frames {
        rec.observations.push(obs);
    }
    rec.success = env.is_success();
    Ok(rec)
}

impl std::fmt::Display for EvalReport {
    /// A plain-text table: one line per task, then one per suite.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "policy {} | seed {} | {} episodes/task | {}x{}",
            self.policy, self.seed, self.episodes_per_task, self.resolution, self.resolution
        )?;
        for s in &self.suites {
            for t in &s.tasks {
                writeln!(
                    f,
                    "  {:<11} {:>6.1}%  {:>3}/{:<3} {:>5.1} steps  {}",
                    t.task_id,
                    100.0 * t.success_rate,
                    t.successes,
                    t.episodes,
                    t.mean_steps,
                    t.instruction
                )?;
            }
            writeln!(f, "{:<13} {:>6.1}%", s.suite.name(), 100.0 * s.success_rate)?;
        }
        write!(
            f,
            "{:<13} {:>6.1}%  ({} env steps, {} policy calls, {:.1} s)",
            "all",
            100.0 * self.success_rate,
            self.env_steps,
            self.policy_calls,
            self.wall_seconds
        )
    }
}

fn mean(it: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = it.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    if n == 0 { 0.0 } else { s / n as f64 }
}

#[derive(Default)]
struct Stats {
    env_steps: u64,
    policy_calls: u64,
}

/// One environment slot running one episode.
struct Slot {
    job: usize,
    env: Env,
    obs: Observation,
    queue: VecDeque<Action>,
    frames: Option<Vec<Image>>,
    error: Option<TabletopError>,
}

impl Slot {
    /// Executes the next queued action.
    fn advance(&mut self) {
        let Some(action) = self.queue.pop_front() else { return };
        match self.env.step(&action) {
            Ok(out) => {
                self.obs = out.observation;
                if let Some(frames) = &mut self.frames {
                    frames.extend(self.obs.top.hstack(&self.obs.wrist).ok());
                }
            }
            Err(e) => self.error = Some(e),
        }
    }
}

struct Job<'a> {
    task: &'a Task,
    task_pos: usize,
    episode: usize,
    seed: u64,
}

fn run_jobs(
    policy: &mut dyn Policy,
    tasks: &[Task],
    config: &EvalConfig,
) -> Result<(Vec<TaskReport>, Stats), TabletopError> {
    if config.batch_size == 0 || config.threads == 0 {
        return Err(TabletopError::EvalConfig("batch_size and threads must be >= 1".into()));
    }
    if config.max_actions_per_chunk == Some(0) {
        return Err(TabletopError::EvalConfig("max_actions_per_chunk must be >= 1".into()));
    }
    // Validate the camera settings before any episode starts.
    crate::render::Renderer::new(config.env.resolution, config.env.wrist_half_extent)?;
    if let Some(rec) = &config.record {
        std::fs::create_dir_all(&rec.dir)
            .map_err(|source| TabletopError::Io { path: rec.dir.clone(), source })?;
    }
    let jobs: Vec<Job<'_>> = tasks
        .iter()
        .enumerate()
        .flat_map(|(task_pos, task)| {
            (0..config.episodes_per_task).map(move |episode| Job {
                task,
                task_pos,
                episode,
                seed: episode_seed(config.seed, task.info().suite, task.info().index, episode),
            })
        })
        .collect();
    let mut outcomes: Vec<Option<(bool, usize)>> = vec![None; jobs.len()];
    let mut stats = Stats::default();
    let mut slots: Vec<Option<Slot>> = Vec::new();
    let mut next = 0;
    let start_job =
        |job: usize, slot: usize, policy: &mut dyn Policy| -> Result<Slot, TabletopError> {
            let j = &jobs[job];
            let mut env = Env::new(j.task.clone(), &config.env, j.seed)?;
            let obs = env.observe();
            policy.reset(slot, j.task.info(), j.seed)?;
            let record = config.record.as_ref().is_some_and(|r| j.episode < r.episodes_per_task);
            let frames = record.then(|| obs.top.hstack(&obs.wrist).into_iter().collect());
            Ok(Slot { job, env, obs, queue: VecDeque::new(), frames, error: None })
        };
    while slots.len() < config.batch_size && next < jobs.len() {
        let s = start_job(next, slots.len(), policy)?;
        slots.push(Some(s));
        next += 1;
    }
    loop {
        // Query the policy for every active slot whose queue ran dry.
        let asking: Vec<usize> = (0..slots.len())
            .filter(|&i| slots[i].as_ref().is_some_and(|s| s.queue.is_empty()))
            .collect();
        if !asking.is_empty() {
            let inputs: Vec<PolicyInput<'_>> = asking
                .iter()
                .filter_map(|&i| {
                    let s = slots[i].as_ref()?;
                    let task = jobs[s.job].task;
                    Some(PolicyInput {
                        slot: i,
                        observation: &s.obs,
                        instruction: task.instruction(),
                        task: task.info(),
                        step: s.env.steps(),
                        privileged: s.env.scene(),
                    })
                })
                .collect();
            let chunks = policy.act_batch(&inputs)?;
            stats.policy_calls += 1;
            if chunks.len() != asking.len() {
                return Err(TabletopError::BatchSize {
                    policy: policy.name(),
                    got: chunks.len(),
                    expected: asking.len(),
                });
            }
            for (&i, mut chunk) in asking.iter().zip(chunks) {
                if chunk.is_empty() {
                    return Err(TabletopError::EmptyChunk { policy: policy.name() });
                }
                if let Some(n) = config.max_actions_per_chunk {
                    chunk.truncate(n);
                }
                if let Some(s) = slots[i].as_mut() {
                    s.queue.extend(chunk);
                }
            }
        }
        step_all(&mut slots, config.threads);
        // Retire finished episodes and start new ones in their slots.
        for (i, entry) in slots.iter_mut().enumerate() {
            let Some(s) = entry.as_mut() else { continue };
            if let Some(e) = s.error.take() {
                return Err(e);
            }
            stats.env_steps += 1;
            if !s.env.is_done() {
                continue;
            }
            let (job, success, steps) = (s.job, s.env.is_success(), s.env.steps());
            outcomes[job] = Some((success, steps));
            if let (Some(frames), Some(rec)) = (s.frames.take(), &config.record) {
                let j = &jobs[job];
                let tag = if success { "success" } else { "fail" };
                let path = rec.dir.join(format!("{}_ep{:03}_{tag}.gif", j.task.id(), j.episode));
                write_gif(&path, &frames, config.env.embodiment.fps)?;
            }
            *entry = if next < jobs.len() {
                next += 1;
                Some(start_job(next - 1, i, policy)?)
            } else {
                None
            };
        }
        if slots.iter().all(Option::is_none) {
            break;
        }
    }
    let reports = tasks
        .iter()
        .enumerate()
        .map(|(pos, task)| {
            let eps: Vec<(bool, usize)> = jobs
                .iter()
                .zip(&outcomes)
                .filter(|(j, _)| j.task_pos == pos)
                .filter_map(|(_, o)| *o)
                .collect();
            let successes = eps.iter().filter(|e| e.0).count();
            let n = eps.len();
            TaskReport {
                task_id: task.id().to_owned(),
                name: task.info().name.clone(),
                instruction: task.instruction().to_owned(),
                episodes: n,
                successes,
                success_rate: if n == 0 { 0.0 } else { successes as f64 / n as f64 },
                mean_steps: mean(eps.iter().map(|e| e.1 as f64)),
                episode_success: eps.iter().map(|e| e.0).collect(),
            }
        })
        .collect();
    Ok((reports, stats))
}

/// Advances every active slot by one action, on up to `threads` threads.
fn step_all(slots: &mut [Option<Slot>], threads: usize) {
    let active = slots.iter().filter(|s| s.is_some()).count();
    if threads <= 1 || active <= 1 {
        slots.iter_mut().flatten().for_each(Slot::advance);
        return;
    }
    let per = slots.len().div_ceil(threads);
    std::thread::scope(|scope| {
        for part in slots.chunks_mut(per) {
            scope.spawn(move || part.iter_mut().flatten().for_each(Slot::advance));
        }
    });
}
