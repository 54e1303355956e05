//! The actor loop: several environments stepped together, one batched forward pass per step,
//! Gaussian exploration noise, transitions to the replay server, policy updates from the learner,
//! episode reports back to it.
//!
//! Tasks: the **policy** task keeps a `StreamPolicy` stream open (reconnecting with backoff) and
//! swaps in each new version; the **report** task sends finished episodes every second (kept and
//! retried when the learner is away); the main loop steps the environments and writes through a
//! [`Writer`] (gRPC or iceoryx2), which keeps unacknowledged batches and resends them. On
//! shutdown the loop stops stepping, flushes (bounded) and returns its counters.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Result;
use proto::domain::{EpisodeReport, PolicyWeights};
use proto::v1;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use replay_client::{PendingSteps, Writer};
use sim::suite::Layouts;
use sim::{Env, EnvConfig};
use tch::Device;
use tokio::sync::watch;
use tracing::{info, warn};

use policy::LoadedPolicy;

/// Which transport the actor writes transitions over.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Transport {
    /// gRPC to this URL.
    Grpc(String),
    /// iceoryx2 shared memory, this service name.
    Iceoryx2(String),
}

/// Everything an actor process needs.
#[derive(Debug, Clone)]
pub struct ActorOptions {
    /// Identity (sequence numbers, reports, status).
    pub actor_id: String,
    /// Where transitions go.
    pub transport: Transport,
    /// Learner URL (policy stream, episode reports).
    pub learner_url: String,
    /// Token and TLS settings for both services.
    pub credentials: proto::security::Credentials,
    /// Environments stepped together.
    pub envs: usize,
    /// Seed of this actor's episodes and noise.
    pub seed: u64,
    /// σ of the Gaussian exploration noise.
    pub action_noise_sigma: f64,
    /// Transitions per insert batch (an environment's batch also goes at episode end).
    pub batch_transitions: usize,
    /// Inference device.
    pub device: Device,
    /// Stop after this many env steps (all environments together); `None` = until shutdown.
    pub max_env_steps: Option<u64>,
    /// The environments' settings (the training reward among them).
    pub env: EnvConfig,
    /// Where to record every acknowledged batch ([`AckLog`](replay_client::AckLog)), if anywhere.
    pub acked_log: Option<std::path::PathBuf>,
    /// Counters the loop keeps up to date, for the metrics endpoint.
    pub metrics: Arc<ActorMetrics>,
}

/// What an actor has done so far, as its `/metrics` endpoint shows it (Prometheus adds the
/// instance; the learner's `td3fd_learner_policy_version` minus this actor's is its lag).
#[derive(Debug, Default)]
pub struct ActorMetrics {
    env_steps: AtomicU64,
    episodes: AtomicU64,
    successes: AtomicU64,
    acked_transitions: AtomicU64,
    policy_version: AtomicU64,
}

impl ActorMetrics {
    /// The counters in Prometheus text format.
    pub fn render(&self) -> String {
        let mut out = String::new();
        let get = |c: &AtomicU64| c.load(Ordering::Relaxed) as f64;
        let metric = |out: &mut String, name, kind, help, value| service_runtime::prometheus_metric(out, name, kind, help, value);
        metric(&mut out, "td3fd_actor_env_steps_total", "counter", "Env steps this actor took.", get(&self.env_steps));
        metric(&mut out, "td3fd_actor_episodes_total", "counter", "Episodes this actor finished.", get(&self.episodes));
        metric(&mut out, "td3fd_actor_successes_total", "counter", "Episodes this actor finished at the goal.", get(&self.successes));
        metric(
            &mut out,
            "td3fd_actor_acked_transitions_total",
            "counter",
            "Transitions the replay server acknowledged to this actor.",
            get(&self.acked_transitions),
        );
        metric(&mut out, "td3fd_actor_policy_version", "gauge", "Policy version this actor flies.", get(&self.policy_version));
        out
    }
}

/// What an actor did, reported at exit.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct ActorSummary {
    /// Env steps taken.
    pub env_steps: u64,
    /// Transitions the replay server acknowledged.
    pub acked_transitions: u64,
    /// Batches still unacknowledged at exit (0 after a successful flush).
    pub unacked_batches: u64,
    /// Episodes finished.
    pub episodes: u64,
    /// Highest policy version acted with.
    pub policy_version: u64,
}

/// splitmix64: distinct, reproducible episode seeds from (actor seed, env, episode).
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The seed of episode `episode` of environment `env` of an actor seeded `seed`.
pub fn episode_seed(seed: u64, env: usize, episode: u64) -> u64 {
    mix(mix(seed) ^ mix(((env as u64) << 40) ^ episode))
}

struct Slot {
    env: Env,
    /// The steps not sent yet and the observation the environment is at.
    pending: PendingSteps,
    episode: u64,
    seed: u64,
    reward: f32,
}

/// Runs the actor until `stop` turns true (or `max_env_steps`).
pub async fn run(mut layouts: Layouts, options: ActorOptions, mut stop: watch::Receiver<bool>) -> Result<ActorSummary> {
    let mut writer = match &options.transport {
        Transport::Grpc(url) => Writer::Grpc(replay_client::ReplayWriter::new(url, options.credentials.clone(), &options.actor_id)?),
        Transport::Iceoryx2(name) => Writer::Iceoryx2(replay_client::ShmWriter::new(name, &options.actor_id)?),
    };
    if let Some(path) = &options.acked_log {
        writer.set_ack_log(replay_client::AckLog::open(path)?);
    }
    let policy: Arc<Mutex<Option<LoadedPolicy>>> = Arc::default();
    tokio::spawn(policy_loop(options.clone(), policy.clone(), stop.clone()));
    let reports: Arc<Mutex<Vec<EpisodeReport>>> = Arc::default();
    let reporter = tokio::spawn(report_loop(options.clone(), reports.clone(), stop.clone()));

    let mut rng = ChaCha8Rng::seed_from_u64(mix(options.seed));
    let mut slots: Vec<Slot> = (0..options.envs.max(1))
        .map(|k| {
            let seed = episode_seed(options.seed, k, 0);
            let mut env = Env::new(layouts.world_for(seed), options.env);
            let mut pending = PendingSteps::default();
            writer.begin(&mut pending, env.reset(seed));
            Slot { env, pending, episode: 0, seed, reward: 0.0 }
        })
        .collect();
    let mut summary = ActorSummary::default();
    let mut waiting_since = Some(Instant::now());
    let mut last_log = Instant::now();
    info!(actor = %options.actor_id, envs = slots.len(), transport = ?options.transport, "actor started; waiting for the first policy");

    while !*stop.borrow() && options.max_env_steps.is_none_or(|m| summary.env_steps < m) {
        // Inference holds the lock for one forward pass; the policy task swaps versions between.
        let decided = policy.lock().expect("policy lock").as_ref().map(|p| {
            (p.version, p.is_random(), p.act_batch(&slots.iter().map(|s| s.pending.observation().expect("every episode is begun")).collect::<Vec<_>>()))
        });
        let Some((version, random, actions)) = decided else {
            tokio::select! {
                _ = tokio::time::sleep(Duration::from_millis(100)) => {}
                _ = stop.changed() => {}
            }
            continue;
        };
        if let Some(since) = waiting_since.take() {
            info!(version, random, waited_s = since.elapsed().as_secs_f64(), "first policy received; flying");
        }
        summary.policy_version = summary.policy_version.max(version);
        options.metrics.policy_version.store(summary.policy_version, Ordering::Relaxed);
        let actions: Vec<[f32; 3]> = match actions {
            Some(actions) => actions.into_iter().map(|a| sim::episode::add_exploration_noise(a, options.action_noise_sigma, &mut rng)).collect(),
            None => slots.iter().map(|_| [rng.gen_range(-1.0f32..=1.0), rng.gen_range(-1.0f32..=1.0), rng.gen_range(-1.0f32..=1.0)]).collect(),
        };
        for (index, (slot, action)) in slots.iter_mut().zip(actions).enumerate() {
            let step = slot.env.step(&action);
            summary.env_steps += 1;
            slot.reward += step.reward;
            writer.record(&mut slot.pending, action, step.reward, step.observation, step.terminated, step.truncated);
            let done = step.terminated || step.truncated;
            if done {
                reports.lock().expect("reports lock").push(EpisodeReport {
                    actor_id: options.actor_id.clone(),
                    policy_version: version,
                    seed: slot.seed,
                    outcome: step.info.outcome.unwrap_or(sim::EpisodeOutcome::Timeout),
                    total_reward: slot.reward,
                    steps: step.info.steps,
                    path_length: step.info.path_length,
                });
                summary.episodes += 1;
                options.metrics.episodes.fetch_add(1, Ordering::Relaxed);
                if step.info.outcome == Some(sim::EpisodeOutcome::Success) {
                    options.metrics.successes.fetch_add(1, Ordering::Relaxed);
                }
                slot.episode += 1;
                slot.seed = episode_seed(options.seed, index, slot.episode);
                slot.env.set_world(layouts.world_for(slot.seed));
                writer.begin(&mut slot.pending, slot.env.reset(slot.seed));
                slot.reward = 0.0;
            }
            if done || slot.pending.len() >= options.batch_transitions {
                // A full in-flight window (a stalled or partitioned server, a rate limiter
                // holding the batch) waits here, and SIGTERM ends the wait: the batch stays
                // queued for the bounded flush below.
                tokio::select! {
                    () = writer.send_pending(&mut slot.pending, version) => {}
                    () = stopped(&mut stop) => {}
                }
            }
        }
        options.metrics.env_steps.store(summary.env_steps, Ordering::Relaxed);
        options.metrics.acked_transitions.store(writer.acked_transitions(), Ordering::Relaxed);
        if last_log.elapsed() > Duration::from_secs(10) {
            info!(actor = %options.actor_id, env_steps = summary.env_steps, episodes = summary.episodes, acked = writer.acked_transitions(), policy_version = summary.policy_version, "actor progress");
            last_log = Instant::now();
        }
    }

    // Shutdown: what was stepped goes out, then wait for the acks, 30 s at most in all.
    let drain = async {
        for slot in &mut slots {
            writer.send_pending(&mut slot.pending, summary.policy_version).await;
        }
        writer.flush().await;
    };
    if tokio::time::timeout(Duration::from_secs(30), drain).await.is_err() {
        warn!(actor = %options.actor_id, unacked = writer.unacked(), "replay server did not acknowledge everything before the deadline");
    }
    summary.acked_transitions = writer.acked_transitions();
    summary.unacked_batches = writer.unacked() as u64;
    let _ = tokio::time::timeout(Duration::from_secs(5), reporter).await;
    info!(actor = %options.actor_id, env_steps = summary.env_steps, acked = summary.acked_transitions, episodes = summary.episodes, "actor stopped");
    Ok(summary)
}

/// Keeps a policy stream open and swaps each new version in.
/// Resolves once `stop` is true (never, if its sender is gone without saying so).
async fn stopped(stop: &mut watch::Receiver<bool>) {
    if stop.wait_for(|stopped| *stopped).await.is_err() {
        std::future::pending::<()>().await;
    }
}

async fn policy_loop(options: ActorOptions, policy: Arc<Mutex<Option<LoadedPolicy>>>, mut stop: watch::Receiver<bool>) {
    let mut backoff = Duration::from_millis(200);
    let mut have = 0u64;
    loop {
        if *stop.borrow() {
            return;
        }
        let opened = async {
            let mut client = proto::clients::learner(&options.learner_url, &options.credentials).await?;
            anyhow::Ok(client.stream_policy(v1::PolicyRequest { actor_id: options.actor_id.clone(), have_version: have }).await?.into_inner())
        };
        let mut stream = match opened.await {
            Ok(s) => s,
            Err(e) => {
                warn!(actor = %options.actor_id, error = %e, retry_in_ms = backoff.as_millis() as u64, "cannot reach the learner; retrying");
                tokio::select! { _ = tokio::time::sleep(backoff) => {}, _ = stop.changed() => return }
                backoff = (backoff * 2).min(Duration::from_secs(5));
                continue;
            }
        };
        backoff = Duration::from_millis(200);
        loop {
            let message = tokio::select! { m = stream.message() => m, _ = stop.changed() => return };
            match message {
                Ok(Some(update)) => match PolicyWeights::try_from(update) {
                    Ok(weights) => match LoadedPolicy::from_broadcast(weights.version, weights.explore_randomly, &weights.safetensors, options.device) {
                        Ok(loaded) => {
                            have = loaded.version;
                            *policy.lock().expect("policy lock") = Some(loaded);
                        }
                        Err(e) => warn!(version = weights.version, error = %e, "policy update not usable; keeping the previous one"),
                    },
                    Err(e) => warn!(error = %e, "malformed policy update"),
                },
                Ok(None) => break,
                Err(status) => {
                    warn!(code = ?status.code(), message = status.message(), "policy stream ended; reconnecting");
                    break;
                }
            }
        }
        tokio::select! { _ = tokio::time::sleep(backoff) => {}, _ = stop.changed() => return }
    }
}

/// Sends finished episodes to the learner every second; keeps them while it is away.
async fn report_loop(options: ActorOptions, reports: Arc<Mutex<Vec<EpisodeReport>>>, mut stop: watch::Receiver<bool>) {
    let mut client = None;
    loop {
        let stopping = tokio::select! { _ = tokio::time::sleep(Duration::from_secs(1)) => false, _ = stop.changed() => true };
        let batch: Vec<EpisodeReport> = std::mem::take(&mut *reports.lock().expect("reports lock"));
        if !batch.is_empty() {
            if client.is_none() {
                client = proto::clients::learner(&options.learner_url, &options.credentials).await.ok();
            }
            let request = v1::ReportEpisodesRequest { episodes: batch.iter().map(v1::EpisodeReport::from).collect() };
            let sent = match client.as_mut() {
                Some(c) => c.report_episodes(request).await.is_ok(),
                None => false,
            };
            if !sent {
                client = None;
                let mut r = reports.lock().expect("reports lock");
                let newer = std::mem::take(&mut *r);
                *r = batch.into_iter().chain(newer).collect();
            }
        }
        if stopping || *stop.borrow() {
            return;
        }
    }
}
