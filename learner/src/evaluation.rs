//! Evaluation during training (Acme's evaluator, Stable-Baselines3's `EvalCallback`): at fixed
//! env-step points the current policy flies a fixed set of episodes in the training world
//! without noise, on a thread of its own so that the trainer does not wait for it.
//!
//! Each evaluated policy is kept as `policies/step-<env steps>.safetensors`, the best so far (by
//! success rate, then mean reward) as `policies/best.safetensors`, and every result as one JSON
//! line of `policies/evaluations.jsonl`, which a restarted learner reads back to continue the
//! series (a line cut short by a kill is skipped with a warning).
//!
//! The points are nominal: `0` (the policy the reinforcement phase starts from: after imitation
//! for `td3fd`, the initial network for `td3`, the final one for `bc`), every `eval_interval`
//! env steps, and the end of the budget. A point is evaluated with the weights of the first
//! update at or after it; the env steps actually counted then are recorded too.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use sim::{Action, Env, EnvConfig, EpisodeOutcome, Observation, World};
use tracing::{info, warn};

use policy::LoadedPolicy;

/// A learned policy as a [`sim::Policy`] (no noise), for `td3fd eval` and the evaluations here.
#[derive(Debug)]
pub struct NetworkPolicy {
    policy: LoadedPolicy,
    name: String,
}

impl NetworkPolicy {
    /// Wraps a loaded network under `name` (shown in tables).
    pub fn new(policy: LoadedPolicy, name: impl Into<String>) -> NetworkPolicy {
        NetworkPolicy { policy, name: name.into() }
    }
}

impl sim::Policy for NetworkPolicy {
    fn name(&self) -> &str {
        &self.name
    }

    fn act(&mut self, _env: &Env, observation: &Observation) -> Action {
        self.policy.act_batch(&[observation]).and_then(|a| a.into_iter().next()).expect("a network policy acts")
    }
}

/// One evaluation's result (a line of `evaluations.jsonl`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Evaluation {
    /// The nominal env-step point (0, k · `eval_interval`, or `total_timesteps`).
    pub env_steps: u64,
    /// Env steps the replay server had counted when the weights were taken.
    pub actual_env_steps: u64,
    /// Learner updates done when the weights were taken.
    pub update_step: u64,
    /// Episodes flown.
    pub episodes: usize,
    /// Fraction that reached the goal.
    pub success_rate: f64,
    /// Fraction that collided or left the workspace.
    pub crash_rate: f64,
    /// Fraction cut by the step limit.
    pub timeout_rate: f64,
    /// Mean episode reward.
    pub mean_reward: f64,
    /// The kept weights, relative to the run directory.
    pub policy: String,
    /// Whether this became `best.safetensors` when it was evaluated.
    pub best: bool,
    /// Unix time the evaluation finished, seconds.
    pub wall_time: f64,
}

impl Evaluation {
    /// Whether `self` is a better policy than `other`: higher success, then higher mean reward.
    pub fn better_than(&self, other: &Evaluation) -> bool {
        (self.success_rate, self.mean_reward) > (other.success_rate, other.mean_reward)
    }
}

/// What an evaluation flies.
#[derive(Debug, Clone)]
pub struct EvaluationSetup {
    /// The training world.
    pub world: Arc<World>,
    /// Seeds of the episodes (the same for every evaluation of a run).
    pub seeds: Vec<u64>,
    /// The run directory (`policies/` is made inside it).
    pub run_dir: PathBuf,
}

/// A policy to evaluate at a point.
#[derive(Debug)]
pub struct EvaluationJob {
    /// The nominal point.
    pub env_steps: u64,
    /// Env steps counted when the weights were taken.
    pub actual_env_steps: u64,
    /// Updates done when the weights were taken.
    pub update_step: u64,
    /// The actor network as safetensors (what actors receive).
    pub safetensors: Vec<u8>,
}

/// `policies/` in a run directory.
pub fn policies_dir(run_dir: &Path) -> PathBuf {
    run_dir.join("policies")
}

/// The evaluation log of a run directory.
pub fn log_path(run_dir: &Path) -> PathBuf {
    policies_dir(run_dir).join("evaluations.jsonl")
}

/// Reads a run's evaluations (oldest first); a line that does not parse (cut short by a kill)
/// is skipped with a warning, a missing file is an empty history.
pub fn read_log(run_dir: &Path) -> Result<Vec<Evaluation>> {
    read_log_file(&log_path(run_dir))
}

/// [`read_log`] of an evaluation log at any path (a copy kept elsewhere, as `td3fd reproduce`
/// keeps one per run).
pub fn read_log_file(path: &Path) -> Result<Vec<Evaluation>> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
    };
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        match serde_json::from_str::<Evaluation>(line) {
            Ok(e) => out.push(e),
            Err(e) => warn!(path = %path.display(), line = n + 1, error = %e, "skipping an unreadable evaluation line"),
        }
    }
    Ok(out)
}

/// The best of a history ([`Evaluation::better_than`]; the earliest of equals).
pub fn best_of(history: &[Evaluation]) -> Option<&Evaluation> {
    history.iter().fold(None, |best: Option<&Evaluation>, e| match best {
        Some(b) if !e.better_than(b) => Some(b),
        _ => Some(e),
    })
}

/// The evaluator thread and its queue.
#[derive(Debug)]
pub struct Evaluator {
    jobs: Option<mpsc::Sender<EvaluationJob>>,
    results: mpsc::Receiver<Result<Evaluation, String>>,
    cancel: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    pending: usize,
}

impl Evaluator {
    /// Starts the thread; `history` is what the run evaluated before (for the best so far).
    pub fn start(setup: EvaluationSetup, history: &[Evaluation]) -> Result<Evaluator> {
        std::fs::create_dir_all(policies_dir(&setup.run_dir)).with_context(|| format!("creating {}", policies_dir(&setup.run_dir).display()))?;
        let (jobs, job_rx) = mpsc::channel::<EvaluationJob>();
        let (result_tx, results) = mpsc::channel();
        let cancel = Arc::new(AtomicBool::new(false));
        let mut best = best_of(history).cloned();
        let stop = cancel.clone();
        let thread = std::thread::Builder::new()
            .name("evaluator".into())
            .spawn(move || {
                for job in job_rx {
                    let result = match evaluate(&setup, &job, best.as_ref(), &stop) {
                        Ok(None) => return, // cancelled
                        Ok(Some(e)) => {
                            if e.best {
                                best = Some(e.clone());
                            }
                            Ok(e)
                        }
                        Err(e) => Err(format!("{e:#}")),
                    };
                    if result_tx.send(result).is_err() {
                        return;
                    }
                }
            })
            .context("starting the evaluator thread")?;
        Ok(Evaluator { jobs: Some(jobs), results, cancel, thread: Some(thread), pending: 0 })
    }

    /// Queues a policy for evaluation.
    pub fn submit(&mut self, job: EvaluationJob) {
        if let Some(jobs) = &self.jobs
            && jobs.send(job).is_ok()
        {
            self.pending += 1;
        }
    }

    /// Evaluations queued or running.
    pub fn pending(&self) -> usize {
        self.pending
    }

    /// The evaluations finished since the last call (failures are logged and dropped: an
    /// evaluation never stops training).
    pub fn finished(&mut self) -> Vec<Evaluation> {
        let mut out = Vec::new();
        loop {
            match self.results.try_recv() {
                Ok(r) => {
                    self.pending = self.pending.saturating_sub(1);
                    match r {
                        Ok(e) => out.push(e),
                        Err(e) => warn!(error = %e, "evaluation failed"),
                    }
                }
                Err(mpsc::TryRecvError::Empty) => break,
                Err(mpsc::TryRecvError::Disconnected) => {
                    if self.pending > 0 {
                        warn!(pending = self.pending, "the evaluator thread is gone; its queued evaluations are dropped");
                        self.pending = 0;
                    }
                    break;
                }
            }
        }
        out
    }
}

impl Drop for Evaluator {
    /// Cancels what is queued or running (between episodes) and joins the thread.
    fn drop(&mut self) {
        self.cancel.store(true, Ordering::SeqCst);
        self.jobs = None;
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

/// Flies the job's episodes; `Ok(None)` when cancelled.
fn evaluate(setup: &EvaluationSetup, job: &EvaluationJob, best: Option<&Evaluation>, cancel: &AtomicBool) -> Result<Option<Evaluation>> {
    let dir = policies_dir(&setup.run_dir);
    let name = format!("step-{}.safetensors", job.env_steps);
    sim::files::write_atomic(&dir.join(&name), &job.safetensors).with_context(|| format!("writing {}", dir.join(&name).display()))?;
    let policy = LoadedPolicy::from_bytes(&job.safetensors, tch::Device::Cpu).context("loading the policy to evaluate")?;
    let mut policy = NetworkPolicy::new(policy, "evaluation");
    let mut env = Env::new(setup.world.clone(), EnvConfig::default());
    let (mut success, mut crash, mut timeout, mut reward) = (0usize, 0usize, 0usize, 0.0f64);
    for &seed in &setup.seeds {
        if cancel.load(Ordering::SeqCst) {
            return Ok(None);
        }
        let r = sim::episode::run_episode(&mut env, &mut policy, seed, |_, _, _| {});
        reward += f64::from(r.total_reward);
        match r.outcome {
            EpisodeOutcome::Success => success += 1,
            EpisodeOutcome::Crash => crash += 1,
            EpisodeOutcome::Timeout => timeout += 1,
        }
    }
    let n = setup.seeds.len().max(1) as f64;
    let mut e = Evaluation {
        env_steps: job.env_steps,
        actual_env_steps: job.actual_env_steps,
        update_step: job.update_step,
        episodes: setup.seeds.len(),
        success_rate: success as f64 / n,
        crash_rate: crash as f64 / n,
        timeout_rate: timeout as f64 / n,
        mean_reward: reward / n,
        policy: format!("policies/{name}"),
        best: false,
        wall_time: now(),
    };
    e.best = best.is_none_or(|b| e.better_than(b));
    if e.best {
        sim::files::write_atomic(&dir.join("best.safetensors"), &job.safetensors).context("writing policies/best.safetensors")?;
    }
    let path = log_path(&setup.run_dir);
    let mut log = std::fs::File::options().create(true).append(true).open(&path).with_context(|| format!("opening {}", path.display()))?;
    writeln!(log, "{}", serde_json::to_string(&e)?).and_then(|()| log.sync_data()).with_context(|| format!("writing {}", path.display()))?;
    info!(
        env_steps = e.env_steps,
        update_step = e.update_step,
        success_rate = e.success_rate,
        crash_rate = e.crash_rate,
        timeout_rate = e.timeout_rate,
        mean_reward = format!("{:.2}", e.mean_reward),
        best = e.best,
        "evaluation"
    );
    Ok(Some(e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn evaluation(env_steps: u64, success_rate: f64, mean_reward: f64) -> Evaluation {
        Evaluation {
            env_steps,
            actual_env_steps: env_steps,
            update_step: 0,
            episodes: 10,
            success_rate,
            crash_rate: 1.0 - success_rate,
            timeout_rate: 0.0,
            mean_reward,
            policy: format!("policies/step-{env_steps}.safetensors"),
            best: false,
            wall_time: 0.0,
        }
    }

    #[test]
    fn the_best_is_the_highest_success_then_reward_the_earliest_of_equals() {
        let history =
            [evaluation(0, 0.5, 10.0), evaluation(2500, 0.9, 5.0), evaluation(5000, 0.9, 20.0), evaluation(7500, 0.9, 20.0), evaluation(10_000, 0.1, 99.0)];
        assert_eq!(best_of(&history).unwrap().env_steps, 5000);
        assert!(best_of(&[]).is_none());
    }

    #[test]
    fn a_log_cut_short_keeps_its_whole_lines() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(policies_dir(dir.path())).unwrap();
        let lines = [serde_json::to_string(&evaluation(0, 0.5, 1.0)).unwrap(), serde_json::to_string(&evaluation(2500, 0.7, 2.0)).unwrap()];
        let cut = &lines[1][..lines[1].len() / 2];
        std::fs::write(log_path(dir.path()), format!("{}\n{}\n{cut}", lines[0], lines[1])).unwrap();
        let read = read_log(dir.path()).unwrap();
        assert_eq!(read.iter().map(|e| e.env_steps).collect::<Vec<_>>(), [0, 2500]);
        assert!(read_log(&dir.path().join("nothing")).unwrap().is_empty());
    }
}
