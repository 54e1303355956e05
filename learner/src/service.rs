//! `td3fd.v1.LearnerService`: policy broadcast, episode reports and status.
//!
//! The training loop ([`crate::train`]) and the gRPC handlers share one [`Shared`]: the loop
//! publishes policy versions and its counters; the handlers stream the latest version to every
//! connected actor (a slow actor skips versions rather than queueing them), fold episode reports
//! into a window of the last [`EPISODE_WINDOW`], and answer `Status` from both.

use std::collections::{HashMap, VecDeque};
use std::pin::Pin;
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{SystemTime, UNIX_EPOCH};

use proto::domain::{EpisodeReport, PolicyWeights};

use crate::evaluation::Evaluation;
use proto::v1;
use proto::v1::learner_service_server::LearnerService;
use sim::EpisodeOutcome;
use tokio::sync::watch;
use tokio_stream::Stream;
use tonic::{Request, Response, Status};
use tracing::{debug, info};

/// Episodes the status statistics cover (the last 100, as SB3's `ep_info_buffer`).
pub const EPISODE_WINDOW: usize = 100;

/// Counters the training loop publishes.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Progress {
    /// `imitation`, `warmup`, `reinforcement`, `finished` (or `starting`).
    pub phase: String,
    /// `td3fd`, `td3`, `bc`.
    pub algorithm: String,
    /// Updates done.
    pub update_step: u64,
    /// Env steps the replay server counted.
    pub env_steps: u64,
    /// λ of the last actor update.
    pub bc_lambda: f64,
    /// Last critic loss.
    pub critic_loss: f64,
    /// Last actor loss.
    pub actor_loss: f64,
    /// Last L_BC.
    pub bc_loss: f64,
    /// Last mean Q₁(s, a).
    pub mean_q: f64,
    /// Updates per second over the last log interval.
    pub updates_per_second: f64,
    /// Env steps per second, as the replay server measures inserts.
    pub env_steps_per_second: f64,
    /// Updates the schedule plans in all.
    pub total_updates_planned: u64,
    /// Evaluations queued or running.
    pub evaluations_pending: u32,
    /// Gradient steps skipped for a non-finite loss or gradient.
    pub skipped_updates: u64,
}

/// The evaluations during training, as status shows them.
#[derive(Debug, Clone, Default, PartialEq)]
struct Evaluations {
    last: Option<Evaluation>,
    best: Option<Evaluation>,
    count: u32,
}

impl From<&Evaluation> for v1::Evaluation {
    fn from(e: &Evaluation) -> Self {
        v1::Evaluation {
            env_steps: e.env_steps,
            actual_env_steps: e.actual_env_steps,
            update_step: e.update_step,
            episodes: e.episodes as u32,
            success_rate: e.success_rate,
            crash_rate: e.crash_rate,
            timeout_rate: e.timeout_rate,
            mean_reward: e.mean_reward,
            policy: e.policy.clone(),
        }
    }
}

#[derive(Debug, Default)]
struct ActorEntry {
    policy_version: u64,
    episodes: u64,
    last_seen_unix_ms: u64,
}

/// Most actors the status table keeps; past that, the one seen longest ago is forgotten, so
/// that clients inventing identities cannot grow the learner without bound.
pub const MAX_TRACKED_ACTORS: usize = 4096;

#[derive(Debug, Default)]
struct Episodes {
    window: VecDeque<EpisodeReport>,
    total: u64,
    actors: HashMap<String, ActorEntry>,
}

impl Episodes {
    /// The table entry of `actor_id`, made (and the oldest forgotten, past
    /// [`MAX_TRACKED_ACTORS`]) if new.
    fn actor(&mut self, actor_id: &str) -> &mut ActorEntry {
        if !self.actors.contains_key(actor_id) && self.actors.len() >= MAX_TRACKED_ACTORS {
            let oldest = self.actors.iter().min_by_key(|(_, a)| a.last_seen_unix_ms).map(|(id, _)| id.clone());
            if let Some(oldest) = oldest {
                self.actors.remove(&oldest);
            }
        }
        self.actors.entry(actor_id.to_string()).or_default()
    }
}

/// State shared by the training loop and the gRPC handlers.
#[derive(Debug)]
pub struct Shared {
    progress: Mutex<Progress>,
    episodes: Mutex<Episodes>,
    policy: watch::Sender<Option<Arc<v1::PolicyUpdate>>>,
    connected: AtomicU32,
    evaluations: Mutex<Evaluations>,
}

fn now_ms() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0)
}

/// Episode statistics over a window of reports.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct EpisodeSummary {
    /// Episodes in the window.
    pub episodes: usize,
    /// Fraction that reached the goal.
    pub success_rate: f64,
    /// Fraction that collided or left the workspace.
    pub crash_rate: f64,
    /// Fraction that ran out of steps.
    pub timeout_rate: f64,
    /// Mean total reward.
    pub mean_reward: f64,
}

impl EpisodeSummary {
    /// Summarises `reports`.
    pub fn of<'a>(reports: impl IntoIterator<Item = &'a EpisodeReport>) -> EpisodeSummary {
        let (mut n, mut success, mut crash, mut timeout, mut reward) = (0usize, 0usize, 0usize, 0usize, 0.0f64);
        for r in reports {
            n += 1;
            reward += f64::from(r.total_reward);
            match r.outcome {
                EpisodeOutcome::Success => success += 1,
                EpisodeOutcome::Crash => crash += 1,
                EpisodeOutcome::Timeout => timeout += 1,
            }
        }
        if n == 0 {
            return EpisodeSummary::default();
        }
        let f = |k: usize| k as f64 / n as f64;
        EpisodeSummary { episodes: n, success_rate: f(success), crash_rate: f(crash), timeout_rate: f(timeout), mean_reward: reward / n as f64 }
    }
}

impl Default for Shared {
    fn default() -> Self {
        Shared {
            progress: Mutex::new(Progress { phase: "starting".into(), ..Default::default() }),
            episodes: Mutex::default(),
            policy: watch::channel(None).0,
            connected: AtomicU32::new(0),
            evaluations: Mutex::default(),
        }
    }
}

impl Shared {
    /// Replaces the published counters.
    pub fn set_progress(&self, p: Progress) {
        *self.progress.lock().expect("progress lock") = p;
    }

    /// The published counters.
    pub fn progress(&self) -> Progress {
        self.progress.lock().expect("progress lock").clone()
    }

    /// Records a finished evaluation (`history` at start: what a resumed run evaluated before).
    pub fn record_evaluations(&self, evaluations: &[Evaluation]) {
        let mut state = self.evaluations.lock().expect("evaluations lock");
        for e in evaluations {
            if state.best.as_ref().is_none_or(|b| e.better_than(b)) {
                state.best = Some(e.clone());
            }
            state.last = Some(e.clone());
            state.count += 1;
        }
    }

    /// Publishes a policy version to every connected (and future) actor.
    pub fn publish(&self, weights: &PolicyWeights) {
        self.policy.send_replace(Some(Arc::new(v1::PolicyUpdate::from(weights))));
    }

    /// The latest published version (0 before the first).
    pub fn policy_version(&self) -> u64 {
        self.policy.borrow().as_ref().map_or(0, |p| p.version)
    }

    /// Actors with an open policy stream.
    pub fn connected_actors(&self) -> u32 {
        self.connected.load(Ordering::Relaxed)
    }

    /// Folds validated reports into the window and the per-actor table.
    pub fn record_episodes(&self, reports: Vec<EpisodeReport>) {
        let mut e = self.episodes.lock().expect("episodes lock");
        let now = now_ms();
        for r in reports {
            let entry = e.actor(&r.actor_id);
            entry.episodes += 1;
            entry.policy_version = entry.policy_version.max(r.policy_version);
            entry.last_seen_unix_ms = now;
            e.total += 1;
            e.window.push_back(r);
            if e.window.len() > EPISODE_WINDOW {
                e.window.pop_front();
            }
        }
    }

    /// Statistics over the last [`EPISODE_WINDOW`] episodes, and the total reported.
    pub fn episode_summary(&self) -> (EpisodeSummary, u64) {
        let e = self.episodes.lock().expect("episodes lock");
        (EpisodeSummary::of(&e.window), e.total)
    }

    fn seen(&self, actor_id: &str) {
        self.episodes.lock().expect("episodes lock").actor(actor_id).last_seen_unix_ms = now_ms();
    }

    /// The `Status` message.
    pub fn status(&self) -> v1::LearnerStatus {
        let p = self.progress();
        let (summary, total) = self.episode_summary();
        let e = self.episodes.lock().expect("episodes lock");
        let mut actors: Vec<v1::ActorInfo> = e
            .actors
            .iter()
            .map(|(id, a)| v1::ActorInfo {
                actor_id: id.clone(),
                policy_version: a.policy_version,
                episodes: a.episodes,
                last_seen_unix_ms: a.last_seen_unix_ms,
            })
            .collect();
        actors.sort_by(|a, b| a.actor_id.cmp(&b.actor_id));
        let evaluations = self.evaluations.lock().expect("evaluations lock").clone();
        v1::LearnerStatus {
            phase: p.phase,
            algorithm: p.algorithm,
            update_step: p.update_step,
            env_steps: p.env_steps,
            bc_lambda: p.bc_lambda,
            critic_loss: p.critic_loss,
            actor_loss: p.actor_loss,
            bc_loss: p.bc_loss,
            mean_q: p.mean_q,
            updates_per_second: p.updates_per_second,
            env_steps_per_second: p.env_steps_per_second,
            policy_version: self.policy_version(),
            connected_actors: self.connected_actors(),
            episodes: Some(v1::EpisodeStats {
                window: EPISODE_WINDOW as u32,
                episodes: summary.episodes as u32,
                success_rate: summary.success_rate,
                crash_rate: summary.crash_rate,
                timeout_rate: summary.timeout_rate,
                mean_reward: summary.mean_reward,
                episodes_total: total,
            }),
            actors,
            total_updates_planned: p.total_updates_planned,
            last_evaluation: evaluations.last.as_ref().map(v1::Evaluation::from),
            best_evaluation: evaluations.best.as_ref().map(v1::Evaluation::from),
            evaluations: evaluations.count,
            evaluations_pending: p.evaluations_pending,
            skipped_updates: p.skipped_updates,
        }
    }

    /// Prometheus text of the status.
    pub fn metrics(&self) -> String {
        let s = self.status();
        let e = s.episodes.unwrap_or_default();
        let mut out = String::new();
        let m = service_runtime::prometheus_metric;
        m(&mut out, "td3fd_learner_update_step", "counter", "Updates done.", s.update_step as f64);
        m(&mut out, "td3fd_learner_env_steps", "counter", "Env steps the replay server counted.", s.env_steps as f64);
        m(&mut out, "td3fd_learner_bc_lambda", "gauge", "λ of eq. (7).", s.bc_lambda);
        m(&mut out, "td3fd_learner_critic_loss", "gauge", "Last critic loss.", s.critic_loss);
        m(&mut out, "td3fd_learner_actor_loss", "gauge", "Last actor loss.", s.actor_loss);
        m(&mut out, "td3fd_learner_mean_q", "gauge", "Last mean Q.", s.mean_q);
        m(&mut out, "td3fd_learner_updates_per_second", "gauge", "Updates per second.", s.updates_per_second);
        m(&mut out, "td3fd_learner_env_steps_per_second", "gauge", "Env steps per second.", s.env_steps_per_second);
        m(&mut out, "td3fd_learner_policy_version", "gauge", "Latest policy version.", s.policy_version as f64);
        m(&mut out, "td3fd_learner_skipped_updates_total", "counter", "Gradient steps skipped for a non-finite loss or gradient.", s.skipped_updates as f64);
        m(&mut out, "td3fd_learner_connected_actors", "gauge", "Actors with an open policy stream.", f64::from(s.connected_actors));
        m(&mut out, "td3fd_learner_episodes_total", "counter", "Episodes reported.", e.episodes_total as f64);
        m(&mut out, "td3fd_learner_success_rate", "gauge", "Success rate over the last 100 episodes.", e.success_rate);
        if let Some(l) = &s.last_evaluation {
            m(&mut out, "td3fd_learner_eval_success_rate", "gauge", "Success rate of the latest noiseless evaluation.", l.success_rate);
            m(&mut out, "td3fd_learner_eval_mean_reward", "gauge", "Mean reward of the latest noiseless evaluation.", l.mean_reward);
            m(&mut out, "td3fd_learner_eval_env_steps", "gauge", "Env-step point of the latest evaluation.", l.env_steps as f64);
        }
        m(&mut out, "td3fd_learner_evaluations_total", "counter", "Evaluations finished.", f64::from(s.evaluations));
        out
    }
}

/// The gRPC face of [`Shared`].
#[derive(Debug, Clone)]
pub struct LearnerGrpc {
    shared: Arc<Shared>,
    closing: watch::Receiver<bool>,
    /// Open policy streams, bounded by `--max-streams`.
    streams: proto::limits::StreamSlots,
}

impl LearnerGrpc {
    /// Serves `shared` until `closing` turns true (open policy streams then end), with at most
    /// as many policy streams open as `streams` allows.
    pub fn new(shared: Arc<Shared>, closing: watch::Receiver<bool>, streams: proto::limits::StreamSlots) -> Self {
        LearnerGrpc { shared, closing, streams }
    }
}

/// Decrements the connected-actor count however a policy stream ends.
struct StreamGuard(Arc<Shared>, String);

impl Drop for StreamGuard {
    fn drop(&mut self) {
        self.0.connected.fetch_sub(1, Ordering::Relaxed);
        debug!(actor = %self.1, "policy stream closed");
    }
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl LearnerService for LearnerGrpc {
    type StreamPolicyStream = BoxStream<v1::PolicyUpdate>;

    async fn stream_policy(&self, request: Request<v1::PolicyRequest>) -> Result<Response<Self::StreamPolicyStream>, Status> {
        let r = request.into_inner();
        proto::convert::validate_actor_id(&r.actor_id).map_err(|e| proto::serve::invalid_argument(&e.within("actor_id")))?;
        let slot = self.streams.open()?;
        self.shared.connected.fetch_add(1, Ordering::Relaxed);
        self.shared.seen(&r.actor_id);
        info!(actor = %r.actor_id, have = r.have_version, "actor connected for policy updates");
        let guard = StreamGuard(self.shared.clone(), r.actor_id.clone());
        let mut policy = self.shared.policy.subscribe();
        let mut closing = self.closing.clone();
        let mut sent = r.have_version;
        let stream = async_stream_from(move |tx| async move {
            let _held = (guard, slot);
            loop {
                let latest = policy.borrow_and_update().clone();
                if let Some(p) = latest.filter(|p| p.version > sent) {
                    sent = p.version;
                    if tx.send(Ok((*p).clone())).await.is_err() {
                        return;
                    }
                }
                // An actor that hangs up ends its stream at once (its slot and the connected
                // count are given back), not at the next broadcast.
                tokio::select! {
                    changed = policy.changed() => if changed.is_err() { return },
                    _ = closing.wait_for(|c| *c) => return,
                    () = tx.closed() => return,
                }
            }
        });
        Ok(Response::new(stream))
    }

    async fn report_episodes(&self, request: Request<v1::ReportEpisodesRequest>) -> Result<Response<v1::ReportEpisodesResponse>, Status> {
        let reports = proto::convert::episode_reports_from_wire(request.into_inner()).map_err(|e| proto::serve::invalid_argument(&e))?;
        let accepted = reports.len() as u32;
        self.shared.record_episodes(reports);
        Ok(Response::new(v1::ReportEpisodesResponse { accepted }))
    }

    async fn status(&self, _request: Request<v1::StatusRequest>) -> Result<Response<v1::LearnerStatus>, Status> {
        Ok(Response::new(self.shared.status()))
    }
}

/// A response stream fed by a task through a small channel.
fn async_stream_from<T, F, Fut>(body: F) -> BoxStream<T>
where
    T: Send + 'static,
    F: FnOnce(tokio::sync::mpsc::Sender<Result<T, Status>>) -> Fut,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    let (tx, rx) = tokio::sync::mpsc::channel(2);
    tokio::spawn(body(tx));
    Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(actor: &str, outcome: EpisodeOutcome, reward: f32) -> EpisodeReport {
        EpisodeReport { actor_id: actor.into(), policy_version: 3, seed: 1, outcome, total_reward: reward, steps: 10, path_length: 5.0 }
    }

    #[test]
    fn episode_window_keeps_the_last_hundred() {
        let shared = Shared::default();
        shared.record_episodes((0..50).map(|_| report("a", EpisodeOutcome::Crash, -1.0)).collect());
        shared.record_episodes((0..100).map(|_| report("b", EpisodeOutcome::Success, 3.0)).collect());
        let (s, total) = shared.episode_summary();
        assert_eq!((s.episodes, total), (100, 150));
        assert_eq!((s.success_rate, s.crash_rate, s.mean_reward), (1.0, 0.0, 3.0));
        let status = shared.status();
        assert_eq!(status.actors.iter().map(|a| (a.actor_id.as_str(), a.episodes)).collect::<Vec<_>>(), vec![("a", 50), ("b", 100)]);
    }

    #[test]
    fn the_actor_table_is_bounded_and_keeps_the_latest() {
        let shared = Shared::default();
        shared.record_episodes(vec![report("first", EpisodeOutcome::Success, 1.0)]);
        std::thread::sleep(std::time::Duration::from_millis(5));
        shared.record_episodes((0..MAX_TRACKED_ACTORS + 10).map(|k| report(&format!("made-up-{k}"), EpisodeOutcome::Crash, 0.0)).collect());
        let status = shared.status();
        assert_eq!(status.actors.len(), MAX_TRACKED_ACTORS);
        assert!(!status.actors.iter().any(|a| a.actor_id == "first"), "the actor seen longest ago is forgotten first");
        assert!(status.actors.iter().any(|a| a.actor_id == format!("made-up-{}", MAX_TRACKED_ACTORS + 9)), "the newest is kept");
    }
}
