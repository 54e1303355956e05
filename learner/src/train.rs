//! The learner process: Algorithm 1's schedule driving [`Agent`] updates on batches streamed from
//! the replay server, with policy broadcast, status, scalars and checkpoints.
//!
//! Threads and tasks:
//! - the **trainer** (one blocking thread) owns the agent; per iteration it reads the phase from
//!   the counters ([`TrainConfig::phase`]), takes one prefetched batch and updates;
//! - the **sampler** task keeps one `SampleStream` open in the mode the trainer asks for
//!   (imitation batches bypass the rate limiter; reinforcement batches are paced by it),
//!   reopens it after a replay restart, and turns each batch into tensors on the device
//!   ([`Batch::from_sample`]) on a blocking-pool thread, off the update threads: a batch
//!   reaches the trainer ready to compute on;
//! - the **stats** task polls the replay server's `Stats` for env steps and insert rate;
//! - the gRPC server answers `StreamPolicy`, `ReportEpisodes`, `Status` from [`Shared`].
//!
//! A checkpoint is written every `checkpoint_interval` updates, at every phase change and at
//! shutdown; at start the newest checkpoint in the run directory is resumed: same update step,
//! phase, λ, networks, targets and optimiser moments.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result, bail};
use bytes::Bytes;
use proto::domain::{PolicyWeights, SampleStreamSpec};
use proto::v1;
use service_runtime::grpc::GrpcServer;
use tch::Device;
use tokio::sync::{mpsc, watch};
use tracing::{info, warn};

use crate::agent::{Agent, Batch, Losses};
use crate::checkpoint::{self, Checkpoint, CheckpointMeta};
use crate::config::{Algorithm, Phase, TrainConfig};
use crate::evaluation::{EvaluationJob, EvaluationSetup, Evaluator};
use crate::scalars::{COLUMNS, Row, ScalarLog};
use crate::service::{Progress, Shared};

/// Where the learner keeps its files inside the run directory.
#[derive(Debug, Clone)]
pub struct RunPaths {
    /// The run directory.
    pub dir: PathBuf,
}

impl RunPaths {
    /// The latest checkpoint.
    pub fn checkpoint(&self) -> PathBuf {
        self.dir.join("checkpoints").join("learner.safetensors")
    }
    /// TensorBoard event files and `scalars.csv`.
    pub fn tensorboard(&self) -> PathBuf {
        self.dir.join("tensorboard")
    }
    /// Where the trainer thread's time went ([`TrainerTime`]).
    pub fn trainer_time(&self) -> PathBuf {
        self.dir.join("trainer-time.json")
    }
    /// The latest policy weights (what actors receive), for `td3fd eval`.
    pub fn policy(&self) -> PathBuf {
        self.dir.join("policy.safetensors")
    }
    /// The last policy version broadcast (written with every broadcast, so that versions stay
    /// monotonic across a restart from an older checkpoint).
    pub fn policy_version(&self) -> PathBuf {
        self.dir.join("policy-version")
    }
    /// The configuration in effect.
    pub fn config(&self) -> PathBuf {
        self.dir.join("config.toml")
    }
}

/// What the learner process needs besides its listeners.
#[derive(Debug, Clone)]
pub struct LearnerOptions {
    /// The training configuration.
    pub config: TrainConfig,
    /// Replay server URL (`http://127.0.0.1:50051`).
    pub replay_url: String,
    /// What this service requires of its callers (token, TLS).
    pub security: proto::security::ServerSecurity,
    /// What it presents to the replay server.
    pub credentials: proto::security::Credentials,
    /// Connection and stream limits of its service.
    pub limits: proto::limits::ServerLimits,
    /// Run directory (checkpoints, TensorBoard logs, config, policy).
    pub run_dir: PathBuf,
}

/// The libtorch device named by `device` (`cpu`, `cuda`, `cuda:N`); CUDA that is not present is
/// an error, not a silent fallback.
pub fn device(device: &str) -> Result<Device> {
    if device == "cpu" {
        return Ok(Device::Cpu);
    }
    let index = match device.strip_prefix("cuda") {
        Some("") => 0,
        Some(n) => n.strip_prefix(':').and_then(|n| n.parse().ok()).with_context(|| format!("device {device:?} is not cpu, cuda or cuda:N"))?,
        None => bail!("device {device:?} is not cpu, cuda or cuda:N"),
    };
    if !tch::Cuda::is_available() {
        bail!("device {device:?} was asked for, but libtorch sees no CUDA device");
    }
    let count = tch::Cuda::device_count() as usize;
    if index >= count {
        bail!("device {device:?} was asked for, but only {count} CUDA device(s) exist");
    }
    Ok(Device::Cuda(index))
}

/// The replay server as the stats task last saw it.
#[derive(Debug, Default)]
struct ReplayView {
    /// Highest actor-insert count seen (never goes back, even if the server restarts empty).
    env_steps: AtomicU64,
    /// Insert rate, f64 bits.
    insert_rate: AtomicU64,
    /// Whether a `Stats` call has succeeded yet.
    reached: AtomicBool,
}

/// A sampled batch, as tensors on the device, and the mode it was asked for in.
struct Sampled {
    imitation: bool,
    batch: Batch,
}

/// Runs the learner: serves `td3fd.v1.LearnerService` on `listener` (plus metrics) and trains
/// until `shutdown` resolves; then writes a checkpoint and stops.
pub async fn run(
    listener: tokio::net::TcpListener,
    metrics: Option<tokio::net::TcpListener>,
    options: LearnerOptions,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<()> {
    let paths = RunPaths { dir: options.run_dir.clone() };
    std::fs::create_dir_all(&paths.dir).with_context(|| format!("creating run directory {}", paths.dir.display()))?;
    checkpoint::write_atomic(&paths.config(), options.config.to_toml().as_bytes())?;
    let device = device(&options.config.device)?;
    let shared = Arc::new(Shared::default());
    let view = Arc::new(ReplayView::default());
    let stop = Arc::new(AtomicBool::new(false));
    let (mode_tx, mode_rx) = watch::channel(None::<bool>);
    let (batch_tx, batch_rx) = mpsc::channel::<Sampled>(4);

    // The trainer is built (and a checkpoint resumed) before anything is served, so that the
    // first status already shows the resumed counters.
    let mut trainer = Trainer::new(&options, paths, device, shared.clone(), view.clone(), mode_tx, batch_rx)?;

    let (closing_tx, closing) = watch::channel(false);
    let service =
        v1::learner_service_server::LearnerServiceServer::new(crate::service::LearnerGrpc::new(shared.clone(), closing.clone(), options.limits.stream_slots()))
            .max_decoding_message_size(proto::domain::MAX_LEARNER_REQUEST_BYTES)
            .max_encoding_message_size(proto::serve::MAX_MESSAGE_BYTES);
    let s = shared.clone();
    let mut server_closing = closing.clone();
    let server = tokio::spawn(GrpcServer::new(options.security.clone(), options.limits).metrics(metrics, Arc::new(move || s.metrics())).start(
        listener,
        service,
        async move {
            let _ = server_closing.wait_for(|v| *v).await;
        },
    )?);
    info!(replay = %options.replay_url, algorithm = options.config.algorithm.name(), "learner training");

    let c = &options.config;
    let sampling = Sampling {
        batch_size: c.batch_size,
        demo_share: c.sampled_demo_share() as f32,
        return_discount: c.return_discount() as f32,
        random_shift: c.random_shift as usize,
        seed: c.seed,
        device,
    };
    tokio::spawn(sample_loop(options.replay_url.clone(), options.credentials.clone(), sampling, mode_rx, batch_tx));
    tokio::spawn(stats_loop(options.replay_url.clone(), options.credentials.clone(), view, closing.clone()));

    let handle = tokio::runtime::Handle::current();
    let stop_trainer = stop.clone();
    // A named thread, so that profiles (`td3fd train --profile`, `top -H`) show it as `trainer`.
    let (trained, mut training) = tokio::sync::oneshot::channel();
    std::thread::Builder::new().name("trainer".into()).spawn(move || {
        let _ = trained.send(trainer.run(&stop_trainer, &handle));
    })?;
    let result = tokio::select! {
        r = &mut training => r,
        () = shutdown => {
            info!("shutting down: finishing the current update and writing a checkpoint");
            stop.store(true, Ordering::SeqCst);
            training.await
        }
    };
    let _ = closing_tx.send(true);
    // Graceful shutdown waits for clients to hang up; a stuck client does not hold the exit.
    match tokio::time::timeout(Duration::from_secs(5), server).await {
        Err(_) => warn!("clients still connected after 5 s; stopping anyway"),
        Ok(Ok(Err(e))) => warn!(error = %format!("{e:#}"), "the gRPC server failed"),
        Ok(_) => {}
    }
    let outcome = result.context("the training thread panicked")?;
    info!("learner stopped");
    outcome
}

/// Where the trainer thread's wall-clock goes, by part, since the process started: written to
/// `trainer-time.json` in the run directory with every checkpoint and at exit, and summarised in
/// the log at exit. `td3fd train --profile` prints it beside every thread's CPU time.
#[derive(Debug, Default, Clone, Copy)]
pub struct TrainerTime {
    /// Blocked on the next batch: the replay server's rate limiter pacing the learner to the
    /// actors, or the sample stream itself.
    pub waiting_for_a_batch: Duration,
    /// The gradient steps (forward, backward, Adam, Polyak).
    pub updating: Duration,
    /// Policy weights out (safetensors, broadcast, `policy.safetensors`).
    pub broadcasting: Duration,
    /// Handing policies to the evaluator and taking its results.
    pub evaluating: Duration,
    /// Checkpoints.
    pub checkpointing: Duration,
    /// Scalars, status and everything else.
    pub other: Duration,
}

impl TrainerTime {
    fn json(&self) -> serde_json::Value {
        let s = |d: Duration| (d.as_secs_f64() * 1000.0).round() / 1000.0;
        serde_json::json!({
            "waiting_for_a_batch": s(self.waiting_for_a_batch),
            "updating": s(self.updating),
            "broadcasting": s(self.broadcasting),
            "evaluating": s(self.evaluating),
            "checkpointing": s(self.checkpointing),
            "other": s(self.other),
        })
    }
}

/// What the learner samples: batch size, the demonstrations' share, the device of its tensors.
#[derive(Debug, Clone, Copy)]
struct Sampling {
    batch_size: usize,
    demo_share: f32,
    return_discount: f32,
    /// DrQ's random shift in pixels (0: none) and the seed of its offsets.
    random_shift: usize,
    seed: u64,
    device: Device,
}

/// Keeps one sample stream open in the mode the trainer asks for, and hands its batches on as
/// tensors on the device.
async fn sample_loop(
    url: String,
    credentials: proto::security::Credentials,
    sampling: Sampling,
    mut mode: watch::Receiver<Option<bool>>,
    out: mpsc::Sender<Sampled>,
) {
    let Sampling { batch_size, demo_share, return_discount, random_shift, seed, device } = sampling;
    let mut backoff = Duration::from_millis(100);
    let mut batches = 0u64;
    loop {
        let Some(imitation) = *mode.borrow_and_update() else {
            if mode.changed().await.is_err() {
                return;
            }
            continue;
        };
        let opened = async {
            let mut client = proto::clients::replay(&url, &credentials).await?;
            let spec = SampleStreamSpec { batch_size, prefetch: 4, max_batches: None, imitation, demo_share, return_discount };
            anyhow::Ok(client.sample_stream(v1::SampleStreamRequest::from(spec)).await?.into_inner())
        };
        let mut stream = match opened.await {
            Ok(s) => s,
            Err(e) => {
                warn!(error = %e, retry_in_ms = backoff.as_millis() as u64, "cannot sample from the replay server; retrying");
                tokio::time::sleep(backoff).await;
                backoff = (backoff * 2).min(Duration::from_secs(5));
                continue;
            }
        };
        backoff = Duration::from_millis(100);
        loop {
            tokio::select! {
                message = stream.message() => match message {
                    Ok(Some(wire)) => match sim::SampleBatch::try_from(wire) {
                        // The conversion is a few milliseconds of CPU: not on a runtime worker.
                        Ok(mut sample) => match tokio::task::spawn_blocking(move || {
                            if random_shift > 0 {
                                let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(seed ^ 0x5348_4946_5400_0000);
                                rng.set_stream(batches);
                                crate::augment::random_shift(&mut sample.depth, random_shift, &mut rng);
                                crate::augment::random_shift(&mut sample.next_depth, random_shift, &mut rng);
                            }
                            Batch::from_sample(&sample, device)
                        }).await {
                            Ok(batch) => { batches += 1; if out.send(Sampled { imitation, batch }).await.is_err() { return } },
                            Err(e) => { warn!(error = %e, "converting a sampled batch to tensors failed"); break }
                        },
                        Err(e) => { warn!(error = %e, "replay server sent a malformed batch"); break }
                    },
                    Ok(None) => break,
                    Err(status) => { warn!(code = ?status.code(), message = status.message(), "sample stream ended"); tokio::time::sleep(backoff).await; break }
                },
                changed = mode.changed() => if changed.is_err() { return } else { break },
            }
        }
    }
}

/// Polls the replay server's stats twice a second.
async fn stats_loop(url: String, credentials: proto::security::Credentials, view: Arc<ReplayView>, mut closing: watch::Receiver<bool>) {
    let mut client = None;
    let mut tick = tokio::time::interval(Duration::from_millis(500));
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = closing.wait_for(|v| *v) => return,
        }
        if client.is_none() {
            client = proto::clients::replay(&url, &credentials).await.ok();
        }
        let Some(c) = client.as_mut() else { continue };
        match c.stats(v1::StatsRequest {}).await {
            Ok(s) => {
                let s = s.into_inner();
                view.env_steps.fetch_max(s.actor_inserts_total, Ordering::Relaxed);
                view.insert_rate.store(s.insert_rate.to_bits(), Ordering::Relaxed);
                if !view.reached.swap(true, Ordering::Relaxed) {
                    info!(size = s.size, demos = s.demos_held, env_steps = s.actor_inserts_total, "replay server reached");
                }
            }
            Err(status) => {
                warn!(code = ?status.code(), message = status.message(), "replay stats failed");
                client = None;
            }
        }
    }
}

/// The training loop's state.
struct Trainer {
    config: TrainConfig,
    paths: RunPaths,
    agent: Agent,
    shared: Arc<Shared>,
    view: Arc<ReplayView>,
    mode: watch::Sender<Option<bool>>,
    batches: mpsc::Receiver<Sampled>,
    scalars: ScalarLog,
    phase: Option<Phase>,
    reinforcement_updates: u64,
    policy_version: u64,
    last: Losses,
    lambda: f64,
    rate_mark: (Instant, u64),
    updates_per_second: f64,
    /// The evaluation thread (`None` when `eval_interval` is 0).
    evaluator: Option<Evaluator>,
    /// The next env-step point to evaluate at (`None`: every point is done).
    next_evaluation: Option<u64>,
    /// Gradient steps skipped for a non-finite loss or gradient since start.
    skipped_updates: u64,
    /// Where the trainer thread's time went.
    time: TrainerTime,
}

impl Trainer {
    fn new(
        options: &LearnerOptions,
        paths: RunPaths,
        device: Device,
        shared: Arc<Shared>,
        view: Arc<ReplayView>,
        mode: watch::Sender<Option<bool>>,
        batches: mpsc::Receiver<Sampled>,
    ) -> Result<Trainer> {
        let config = options.config.clone();
        // The networks' initialisation; the target noise has its own stream per update.
        tch::manual_seed(config.seed as i64);
        let mut agent = Agent::new(config.update_config(), device)?;
        agent.seed_target_noise(config.seed);
        agent.set_threads(config.threads).context("starting the update threads")?;
        info!(update_threads = agent.update_threads(), "each batch is computed in this many parts, one thread each (`threads` to choose)");
        let mut reinforcement_updates = 0;
        let mut policy_version = 0;
        let path = paths.checkpoint();
        if path.exists() {
            let ckpt = Checkpoint::read(&path)?;
            let m = &ckpt.meta;
            if m.algorithm != config.algorithm.name() {
                bail!("{} is a {} checkpoint but the configuration says {}; use another run directory", path.display(), m.algorithm, config.algorithm.name());
            }
            agent.load_state(&|name| ckpt.tensor(name)).with_context(|| format!("restoring {}", path.display()))?;
            reinforcement_updates = m.reinforcement_updates;
            policy_version = m.policy_version;
            view.env_steps.store(m.env_steps, Ordering::Relaxed);
            // The restored update counter picks the target noise up where the run stopped.
            info!(update_step = m.update_step, phase = %m.phase, bc_lambda = m.bc_lambda, env_steps = m.env_steps, policy_version, "resumed from checkpoint {}", path.display());
        }
        // Versions broadcast after the checkpoint (before a crash) are never issued again for
        // other weights: actors holding them take the next ones.
        if let Ok(text) = std::fs::read_to_string(paths.policy_version()) {
            match text.trim().parse::<u64>() {
                Ok(last) if last > policy_version => {
                    info!(checkpoint = policy_version, broadcast = last, "policy versions go on after the last one broadcast");
                    policy_version = last;
                }
                Ok(_) => {}
                Err(_) => warn!(path = %paths.policy_version().display(), "not a policy version; ignored"),
            }
        }
        let scalars = ScalarLog::create(&paths.tensorboard())?;
        let (evaluator, next_evaluation) = if config.eval_interval > 0 {
            let history = crate::evaluation::read_log(&paths.dir)?;
            shared.record_evaluations(&history);
            let world = Arc::new(sim::World::generate(config.world_kind()?, config.world_seed));
            let seeds = (0..config.eval_episodes).map(|k| config.eval_episode_seed(k)).collect();
            let next = match history.last() {
                None => Some(0),
                Some(last) => next_evaluation_point(&config, last.env_steps),
            };
            (Some(Evaluator::start(EvaluationSetup { world, seeds, run_dir: paths.dir.clone() }, &history)?), next)
        } else {
            (None, None)
        };
        let lambda = config.lambda(config.phase(agent.updates(), view.env_steps.load(Ordering::Relaxed)), reinforcement_updates);
        let trainer = Trainer {
            rate_mark: (Instant::now(), agent.updates()),
            config,
            paths,
            agent,
            shared,
            view,
            mode,
            batches,
            scalars,
            phase: None,
            reinforcement_updates,
            policy_version,
            last: Losses::default(),
            lambda,
            updates_per_second: 0.0,
            evaluator,
            next_evaluation,
            skipped_updates: 0,
            time: TrainerTime::default(),
        };
        trainer.publish_progress("starting");
        Ok(trainer)
    }

    fn env_steps(&self) -> u64 {
        self.view.env_steps.load(Ordering::Relaxed)
    }

    fn run(&mut self, stop: &AtomicBool, rt: &tokio::runtime::Handle) -> Result<()> {
        let mut waiting_logged = false;
        while !stop.load(Ordering::SeqCst) {
            if !self.view.reached.load(Ordering::Relaxed) {
                if !waiting_logged {
                    info!("waiting for the replay server");
                    waiting_logged = true;
                }
                self.publish_progress("waiting for replay");
                std::thread::sleep(Duration::from_millis(100));
                continue;
            }
            let phase = self.config.phase(self.agent.updates(), self.env_steps());
            // Phases only move forward, whatever the replay server reports after a restart.
            let phase = match self.phase {
                Some(current) if phase_rank(phase) < phase_rank(current) => current,
                _ => phase,
            };
            if self.phase != Some(phase) {
                self.enter(phase)?;
            }
            let started = Instant::now();
            self.evaluate_when_due(phase)?;
            self.time.evaluating += started.elapsed();
            match phase {
                Phase::Warmup | Phase::Finished => {
                    self.publish_progress(phase.name());
                    std::thread::sleep(Duration::from_millis(100));
                }
                Phase::Imitation | Phase::Reinforcement => {
                    let started = Instant::now();
                    let sampled = rt.block_on(async { tokio::time::timeout(Duration::from_millis(200), self.batches.recv()).await.ok().flatten() });
                    self.time.waiting_for_a_batch += started.elapsed();
                    let Some(sampled) = sampled else {
                        self.publish_progress(phase.name());
                        continue;
                    };
                    if sampled.imitation != (phase == Phase::Imitation) {
                        continue; // prefetched in the previous phase's mode
                    }
                    self.update(phase, &sampled.batch)?;
                }
            }
        }
        let t = self.time;
        info!(
            waiting_for_a_batch_s = t.waiting_for_a_batch.as_secs(),
            updating_s = t.updating.as_secs(),
            broadcasting_s = t.broadcasting.as_secs(),
            evaluating_s = t.evaluating.as_secs(),
            checkpointing_s = t.checkpointing.as_secs(),
            other_s = t.other.as_secs(),
            "where the trainer's time went"
        );
        self.save_checkpoint()
    }

    /// Hands the current policy to the evaluator when an evaluation point is reached, and logs
    /// the evaluations that finished.
    fn evaluate_when_due(&mut self, phase: Phase) -> Result<()> {
        let Some(evaluator) = self.evaluator.as_mut() else { return Ok(()) };
        let finished = evaluator.finished();
        if !finished.is_empty() {
            self.shared.record_evaluations(&finished);
            for e in &finished {
                self.scalars.log_evaluation(e)?;
            }
        }
        let Some(point) = self.next_evaluation else { return Ok(()) };
        // One evaluation at a time: a point reached while the last one still runs is taken
        // when it is done, at the latest point reached then (actors far faster than the
        // evaluator skip points rather than queue them). The final one always waits its turn.
        if evaluator.pending() > 0 && phase != Phase::Finished {
            return Ok(());
        }
        let env_steps = self.view.env_steps.load(Ordering::Relaxed);
        let point = match phase {
            Phase::Imitation => return Ok(()),
            // The final policy is always evaluated, at the end of the budget.
            Phase::Finished => final_evaluation_point(&self.config),
            // The latest point reached (a resumed run may have passed several); the last one
            // waits for the learner's last update.
            Phase::Warmup | Phase::Reinforcement if env_steps >= point && point < final_evaluation_point(&self.config) => {
                let interval = self.config.eval_interval;
                (env_steps.min(final_evaluation_point(&self.config) - 1) / interval * interval).max(point)
            }
            Phase::Warmup | Phase::Reinforcement => return Ok(()),
        };
        let safetensors = self.agent.policy_safetensors()?;
        evaluator.submit(EvaluationJob { env_steps: point, actual_env_steps: env_steps, update_step: self.agent.updates(), safetensors });
        self.next_evaluation = if phase == Phase::Finished { None } else { next_evaluation_point(&self.config, point) };
        Ok(())
    }

    fn enter(&mut self, phase: Phase) -> Result<()> {
        let from = self.phase.map_or("start", Phase::name);
        info!(from, to = phase.name(), update_step = self.agent.updates(), env_steps = self.env_steps(), "phase");
        let resumed_or_moved = self.phase.is_some() || self.agent.updates() > 0;
        self.phase = Some(phase);
        self.agent.set_q_filter(self.config.bc_q_filter && phase == Phase::Reinforcement);
        self.agent.set_policy_delay(self.config.policy_delay_in(phase));
        match phase {
            Phase::Imitation => {
                let _ = self.mode.send(Some(true));
            }
            Phase::Warmup => {
                let _ = self.mode.send(None);
                self.publish_policy(true)?;
            }
            Phase::Reinforcement => {
                let _ = self.mode.send(Some(false));
                if self.agent.freeze_imitation_policy() {
                    info!(update_step = self.agent.updates(), "imitation policy frozen; actors fly the mixed policy (IBRL)");
                }
                self.publish_policy(false)?;
            }
            Phase::Finished => {
                let _ = self.mode.send(None);
                self.publish_policy(false)?;
                info!(update_step = self.agent.updates(), env_steps = self.env_steps(), "training finished; serving the final policy until stopped");
            }
        }
        if resumed_or_moved {
            self.save_checkpoint()?;
        }
        self.publish_progress(phase.name());
        Ok(())
    }

    fn update(&mut self, phase: Phase, batch: &Batch) -> Result<()> {
        let started = Instant::now();
        self.lambda = self.config.lambda(phase, self.reinforcement_updates);
        if self.config.algorithm == Algorithm::Bc {
            let bc = self.agent.bc_update(batch);
            self.last = Losses { bc: Some(bc), actor: Some(bc), ..self.last };
        } else {
            self.agent.hold_actor(self.config.actor_held(phase, self.reinforcement_updates));
            let l = self.agent.update(batch, self.lambda);
            if l.skipped > 0 {
                self.skipped_updates += u64::from(l.skipped);
                // The first few, then one in a hundred: a diverging run must not flood the log.
                if self.skipped_updates <= 10 || self.skipped_updates.is_multiple_of(100) {
                    warn!(
                        update_step = self.agent.updates(),
                        critic_loss = l.critic,
                        actor_loss = l.actor,
                        skipped_total = self.skipped_updates,
                        "non-finite loss or gradient: gradient step skipped, networks unchanged"
                    );
                }
            }
            self.last = Losses { critic: l.critic, mean_q: l.mean_q, actor: l.actor.or(self.last.actor), bc: l.bc.or(self.last.bc), skipped: 0 };
        }
        if phase == Phase::Reinforcement {
            self.reinforcement_updates += 1;
        }
        let updated = Instant::now();
        self.time.updating += updated - started;
        let step = self.agent.updates();
        let accounted_before = self.time.broadcasting + self.time.checkpointing;
        if step.is_multiple_of(self.config.log_interval) {
            self.log(phase)?;
        }
        // td3fd's imitation phase has no interaction: its policy goes out when the phase ends.
        let interacting = phase == Phase::Reinforcement || self.config.algorithm == Algorithm::Bc;
        if interacting && step.is_multiple_of(self.config.policy_broadcast_interval) {
            let started = Instant::now();
            self.publish_policy(false)?;
            self.time.broadcasting += started.elapsed();
        }
        if self.config.checkpoint_interval > 0 && step.is_multiple_of(self.config.checkpoint_interval) {
            self.save_checkpoint()?;
        }
        self.publish_progress(phase.name());
        let accounted = self.time.broadcasting + self.time.checkpointing - accounted_before;
        self.time.other += updated.elapsed().saturating_sub(accounted);
        Ok(())
    }

    fn log(&mut self, phase: Phase) -> Result<()> {
        let (now, step) = (Instant::now(), self.agent.updates());
        let dt = now.duration_since(self.rate_mark.0).as_secs_f64();
        if dt > 0.0 {
            self.updates_per_second = (step - self.rate_mark.1) as f64 / dt;
        }
        self.rate_mark = (now, step);
        let (episodes, _) = self.shared.episode_summary();
        let has_episodes = episodes.episodes > 0;
        let mut row: Row = [None; COLUMNS.len()];
        let values = [
            Some(self.last.critic).filter(|_| self.config.algorithm != Algorithm::Bc),
            self.last.actor,
            self.last.bc,
            Some(self.last.mean_q).filter(|_| self.config.algorithm != Algorithm::Bc),
            Some(self.lambda),
            Some(self.updates_per_second),
            Some(self.env_steps() as f64),
            Some(f64::from_bits(self.view.insert_rate.load(Ordering::Relaxed))),
            Some(self.policy_version as f64),
            Some(episodes.success_rate).filter(|_| has_episodes),
            Some(episodes.crash_rate).filter(|_| has_episodes),
            Some(episodes.timeout_rate).filter(|_| has_episodes),
            Some(episodes.mean_reward).filter(|_| has_episodes),
            None,
            None,
            None,
            None,
        ];
        row.copy_from_slice(&values);
        self.scalars.log(step, phase.name(), &row)?;
        info!(
            phase = phase.name(),
            update_step = step,
            env_steps = self.env_steps(),
            bc_lambda = self.lambda,
            critic_loss = self.last.critic,
            actor_loss = self.last.actor.unwrap_or(f64::NAN),
            updates_per_second = format!("{:.1}", self.updates_per_second),
            "progress"
        );
        Ok(())
    }

    fn publish_progress(&self, phase: &str) {
        self.shared.set_progress(Progress {
            phase: phase.to_string(),
            algorithm: self.config.algorithm.name().to_string(),
            update_step: self.agent.updates(),
            env_steps: self.env_steps(),
            bc_lambda: self.lambda,
            critic_loss: self.last.critic,
            actor_loss: self.last.actor.unwrap_or(0.0),
            bc_loss: self.last.bc.unwrap_or(0.0),
            mean_q: self.last.mean_q,
            updates_per_second: self.updates_per_second,
            env_steps_per_second: f64::from_bits(self.view.insert_rate.load(Ordering::Relaxed)),
            total_updates_planned: self.config.planned_updates(),
            evaluations_pending: self.evaluations_pending(),
            skipped_updates: self.skipped_updates,
        });
    }

    /// Evaluations queued or running, and the final one once the schedule is finished but before
    /// it is queued: "finished with none pending" must mean the final policy's result is written
    /// (`td3fd train` stops the cluster on it).
    fn evaluations_pending(&self) -> u32 {
        let Some(evaluator) = self.evaluator.as_ref() else { return 0 };
        let final_one_due = self.phase == Some(Phase::Finished) && self.next_evaluation.is_some();
        evaluator.pending() as u32 + u32::from(final_one_due)
    }

    /// Broadcasts a new version: the current weights, or (TD3's warm-up) "explore at random".
    fn publish_policy(&mut self, explore_randomly: bool) -> Result<()> {
        if !explore_randomly && !self.agent.policy_is_finite() {
            warn!(update_step = self.agent.updates(), "policy weights are not finite: not broadcast (actors keep the last version)");
            return Ok(());
        }
        self.policy_version += 1;
        let safetensors = if explore_randomly { Bytes::new() } else { Bytes::from(self.agent.policy_safetensors()?) };
        if !explore_randomly {
            checkpoint::write_atomic(&self.paths.policy(), &safetensors)?;
        }
        checkpoint::write_atomic(&self.paths.policy_version(), self.policy_version.to_string().as_bytes())?;
        self.shared.publish(&PolicyWeights {
            version: self.policy_version,
            update_step: self.agent.updates(),
            algorithm: self.config.algorithm.name().to_string(),
            safetensors,
            explore_randomly,
        });
        Ok(())
    }

    fn save_checkpoint(&mut self) -> Result<()> {
        let started = Instant::now();
        let phase = self.phase.map_or("imitation", Phase::name);
        let meta = CheckpointMeta {
            format: checkpoint::FORMAT.into(),
            version: checkpoint::VERSION,
            algorithm: self.config.algorithm.name().into(),
            phase: phase.into(),
            update_step: self.agent.updates(),
            reinforcement_updates: self.reinforcement_updates,
            env_steps: self.env_steps(),
            bc_lambda: self.lambda,
            policy_version: self.policy_version,
            config: self.config.to_toml(),
            written_unix_ms: SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_millis() as u64).unwrap_or(0),
        };
        let path = self.paths.checkpoint();
        let bytes = checkpoint::save(&path, &self.agent.state(), &meta)?;
        info!(update_step = meta.update_step, phase, bytes, ms = started.elapsed().as_millis() as u64, "checkpoint written to {}", path.display());
        self.time.checkpointing += started.elapsed();
        checkpoint::write_atomic(&self.paths.trainer_time(), serde_json::to_string_pretty(&self.time.json())?.as_bytes())?;
        Ok(())
    }
}

/// The last evaluation point: the end of the reinforcement budget (`bc`, which has none: 0).
fn final_evaluation_point(config: &TrainConfig) -> u64 {
    if config.algorithm == Algorithm::Bc { 0 } else { config.total_timesteps }
}

/// The point after `point` (`None` after the last).
fn next_evaluation_point(config: &TrainConfig, point: u64) -> Option<u64> {
    let last = final_evaluation_point(config);
    (point < last).then(|| ((point / config.eval_interval + 1) * config.eval_interval).min(last))
}

fn phase_rank(p: Phase) -> u8 {
    match p {
        Phase::Imitation => 0,
        Phase::Warmup => 1,
        Phase::Reinforcement => 2,
        Phase::Finished => 3,
    }
}
