//! `td3fd train`: the whole cluster as local processes (the embedded default, no Docker).
//!
//! Records demonstrations when the file is missing, then starts `td3fd replay-server`,
//! `td3fd learner` and the actors as child processes of this one (same executable), shows the
//! learner's status as a live progress line, restarts actors that die, and when the learner's
//! schedule is finished evaluates the final policy without noise and writes the paper's table into
//! the run directory. Ctrl-C (or SIGTERM) stops the actors first (they flush), then the learner
//! (final checkpoint), then the replay server (final snapshot).
//!
//! Run directory: `run.json` (command, commit, seed, host, wall-clock of each session),
//! `td3fd.toml` (the cluster file every process of the run read: `--config` with the run's settings
//! applied), `config.toml` (the learner's resolved `[learner]`, written by the learner),
//! `checkpoints/`, `tensorboard/` (+ `scalars.csv`), `policy.safetensors` (the final policy),
//! `policies/` (each policy evaluated during training, `best.safetensors`, `evaluations.jsonl`),
//! `replay/snapshot.bin`, `logs/<process>.log`, and the final evaluation of the final and the best
//! policy: `eval.md`, `eval.json`, `eval-best.json`, `trajectories.png`, `trajectories-best.png`;
//! and `profile.json`, the CPU time of every thread of every process of the session
//! ([`crate::profile`]), beside the learner's `trainer-time.json`.
//!
//! At the end the actors are stopped first (the replay server no longer holds their last
//! flush: the rate limiter counts only inserts the learner takes batches for), the learner
//! finishes its last evaluation, then it and the replay server stop.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use learner::config::{Algorithm, TrainConfig};
use proto::v1;
use service_runtime::config::ClusterConfig;
use sim::{World, WorldKind};
use tracing::{info, warn};

use crate::profile::CpuProfile;
use crate::run_record::RunRecord;
use crate::supervisor::{Proc, metrics_addr, stop_all};

/// Budgets of `--quick`: every phase in a few minutes on a laptop CPU. λ decays over the whole
/// short reinforcement phase, so the policy keeps what imitation taught it.
const QUICK: [&str; 6] =
    ["imitation_updates=1000", "bc_decay_steps=1500", "total_timesteps=1500", "checkpoint_interval=250", "log_interval=20", "policy_broadcast_interval=25"];

/// Expert episodes recorded for `--pool`: one layout's 10 would cover 10 of its 7 000 layouts.
/// BC from them flies 30 % of the held-out suite from 50 episodes, 62 % from 200 and 78 % from
/// 500, and TD3fD 73 % from 50 and 80–82 % from 500 (results/ANALYSIS.md).
const POOL_DEMO_EPISODES: u64 = 500;

/// `[replay] buffer_size` under `--pool` (unless the file or `--set` says otherwise): the 500
/// episodes are ≈ 50 000 transitions, and the FIFO must keep them beside the paper's 50 000
/// actor transitions instead of evicting them.
const POOL_BUFFER_SIZE: i64 = 150_000;

/// `td3fd train`.
#[derive(Debug, Args)]
pub struct Train {
    /// The cluster configuration file (td3fd.toml, e.g. deploy/td3fd.toml): every process of the
    /// run reads its section of it; missing keys take their defaults (the paper's).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override one key of the cluster file: `key=value` for the learner
    /// (`--set total_timesteps=20000`), `replay.key=value` or `actor.key=value` for the others;
    /// repeatable, wins over `--quick` and the file.
    #[arg(long = "set", value_name = "[SECTION.]KEY=VALUE")]
    overrides: Vec<String>,
    /// Short budgets for a quick look (1 000 imitation updates, 1 500 env steps, 10 evaluation
    /// episodes) instead of the paper's.
    #[arg(long)]
    quick: bool,
    /// Train for layouts never seen: every actor episode flies a new layout drawn from every
    /// built-in kind × layout seeds 1…1000 (sets `[actor] world_seeds` and `world_kinds`), the
    /// demonstrations are 500 expert episodes across that pool (unless --demo-episodes says
    /// otherwise) and the replay buffer holds 150 000 transitions, so that none of them is
    /// evicted: what flies best on the held-out suite (results/ANALYSIS.md). `--set …` and the
    /// file's `[replay] buffer_size` still win.
    #[arg(long)]
    pool: bool,
    /// Run directory (default: runs/<unix time>).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Training world (the actors fly in it, evaluations during training too); sets `[actor]`
    /// and `[learner]` `world` (default world1).
    #[arg(long)]
    world: Option<WorldKind>,
    /// Demonstration file; recorded with the expert when missing (default:
    /// runs/demos/<world>-<episodes>.safetensors).
    #[arg(long)]
    demos: Option<PathBuf>,
    /// Expert episodes to record when the demonstration file is missing (the paper: 10).
    #[arg(long)]
    demo_episodes: Option<u64>,
    /// σ of Gaussian noise on the expert's actions while it records the demonstrations
    /// (`record-demos --action-noise-sigma`; 0: none, the paper). The file's name says it.
    #[arg(long, default_value_t = 0.0)]
    demo_action_noise: f64,
    /// Actors sending over gRPC.
    #[arg(long, default_value_t = 2)]
    actors: usize,
    /// Actors sending over iceoryx2 shared memory.
    #[arg(long, default_value_t = 0)]
    iceoryx2_actors: usize,
    /// Environments per actor (sets `[actor] envs`; default 4).
    #[arg(long)]
    envs: Option<usize>,
    /// Episodes of the final evaluation (the paper: 50).
    #[arg(long)]
    eval_episodes: Option<usize>,
    /// Replay server gRPC port on 127.0.0.1.
    #[arg(long, default_value_t = 50051)]
    replay_port: u16,
    /// Learner gRPC port on 127.0.0.1 (`td3fd status` asks here by default).
    #[arg(long, default_value_t = 50052)]
    learner_port: u16,
    /// Replay server's Prometheus port on 127.0.0.1 (0 = off; default 9151, moved by as much as
    /// `--replay-port` is moved from 50051).
    #[arg(long)]
    replay_metrics_port: Option<u16>,
    /// Learner's Prometheus port on 127.0.0.1 (0 = off; default 9152, moved like the replay's).
    #[arg(long)]
    learner_metrics_port: Option<u16>,
    /// Print where the CPU time went at the end (per process and thread, and the learner's
    /// trainer thread by part); `profile.json` in the run directory is written either way.
    #[arg(long)]
    profile: bool,
}

/// The cluster file of a run: `--config` (or defaults), then `--quick`, `--world`, `--envs` and
/// `--set`, and the replay server's keys that follow from the learner's schedule; with the
/// learner's configuration it gives.
fn run_configuration(args: &Train) -> Result<(ClusterConfig, TrainConfig)> {
    let mut cluster = match &args.config {
        Some(path) => ClusterConfig::read(path)?,
        None => ClusterConfig::parse("", "the configuration")?,
    };
    let set = |cluster: &mut ClusterConfig, o: &str| -> Result<()> {
        let (key, value) = learner::config::parse_override(o)?;
        match key.split_once('.') {
            None => cluster.set("learner", &key, value),
            Some((section, key)) if service_runtime::config::SECTIONS.contains(&section) => cluster.set(section, key, value),
            Some((section, _)) => bail!("--set {o}: no section `{section}` (sections: {})", service_runtime::config::SECTIONS.join(", ")),
        }
        Ok(())
    };
    if args.quick {
        for o in QUICK {
            set(&mut cluster, o)?;
        }
    }
    if args.pool {
        let seeds = sim::suite::DEFAULT_POOL_SEEDS;
        cluster.set("actor", "world_seeds", toml::Value::String(format!("{}..{}", seeds.start, seeds.end)));
        let kinds: Vec<&str> = WorldKind::ALL.iter().map(|k| k.name()).collect();
        cluster.set("actor", "world_kinds", toml::Value::String(kinds.join(",")));
        if !cluster.section("replay").contains_key("buffer_size") {
            cluster.set("replay", "buffer_size", toml::Value::Integer(POOL_BUFFER_SIZE));
        }
    }
    if let Some(world) = args.world {
        cluster.set("learner", "world", toml::Value::String(world.name().into()));
        cluster.set("actor", "world", toml::Value::String(world.name().into()));
    }
    if let Some(envs) = args.envs {
        cluster.set("actor", "envs", toml::Value::Integer(envs as i64));
    }
    for o in &args.overrides {
        set(&mut cluster, o)?;
    }
    let config = TrainConfig::from_section(cluster.section("learner"), &[], &format!("{} [learner]", cluster.shown()))?;
    // The rate limiter paces one update per env step of the learner's schedule: these follow it.
    let (uncounted, budget) = config.rate_limiter_schedule();
    let derived = [
        ("samples_per_insert", toml::Value::Float(config.gradient_steps)),
        ("min_size_to_sample", toml::Value::Integer(config.batch_size as i64)),
        ("uncounted_inserts", toml::Value::Integer(uncounted as i64)),
        ("sample_budget", toml::Value::Integer(budget as i64)),
        ("seed", toml::Value::Integer(config.seed as i64)),
    ];
    let replay = cluster.section("replay");
    for (key, value) in derived {
        let number = |v: &toml::Value| v.as_float().or_else(|| v.as_integer().map(|i| i as f64));
        if let Some(given) = replay.get(key)
            && number(given) != number(&value)
        {
            warn!(key, file = %given, run = %value, "under td3fd train [replay] {key} follows [learner] (the schedule and the run's seed); the file's value is replaced");
        }
        cluster.set("replay", key, value);
    }
    Ok((cluster, config))
}

/// The actors' world and its seed (`[actor] world`, `world_seed`; default world1, 0).
fn actor_world(cluster: &ClusterConfig) -> Result<(WorldKind, u64)> {
    let actor = cluster.section("actor");
    let world = match actor.get("world") {
        Some(v) => v.as_str().with_context(|| format!("{} [actor] world must be a world's name", cluster.shown()))?.parse::<WorldKind>()?,
        None => WorldKind::World1,
    };
    let seed = match actor.get("world_seed") {
        Some(v) => {
            v.as_integer().and_then(|i| u64::try_from(i).ok()).with_context(|| format!("{} [actor] world_seed must be a number ≥ 0", cluster.shown()))?
        }
        None => 0,
    };
    Ok((world, seed))
}

/// The name (without extension) of the demonstration file of `episodes` expert episodes in
/// `world`, or across `pool`: a pool's file is named by its kinds and a digest of its seeds, so
/// that another pool records its own.
/// With domain randomisation the name ends in `-dr<digest>`, with noise on the expert's actions
/// in `-noise<σ>`.
pub(crate) fn demo_file_stem(
    pool: Option<&sim::suite::LayoutPool>,
    world: WorldKind,
    episodes: u64,
    randomisation: &actor::cli::RandomisationArgs,
    action_noise_sigma: f64,
) -> String {
    let stem = match pool {
        Some(pool) => {
            let kinds: Vec<&str> = pool.kinds().iter().map(|k| k.name()).collect();
            let digest = pool.seeds().iter().fold(pool.seeds().len() as u64, |h, &s| sim::suite::splitmix64(h ^ s));
            format!("pool-{}-{:08x}-{episodes}", kinds.join("+"), digest as u32)
        }
        None => format!("{}-{episodes}", world.name()),
    };
    let stem = match randomisation.digest() {
        0 => stem,
        digest => format!("{stem}-dr{:08x}", digest as u32),
    };
    if action_noise_sigma > 0.0 { format!("{stem}-noise{action_noise_sigma}") } else { stem }
}

/// The actors' domain randomisation, from the `[actor]` keys of the same names.
fn actor_randomisation(cluster: &ClusterConfig) -> Result<actor::cli::RandomisationArgs> {
    let actor = cluster.section("actor");
    let args = actor::cli::RandomisationArgs::from_keys(|key| {
        actor
            .get(key)
            .map(|v| {
                v.as_float()
                    .or_else(|| v.as_integer().map(|i| i as f64))
                    .map(|x| x as f32)
                    .with_context(|| format!("{} [actor] {key} must be a number", cluster.shown()))
            })
            .transpose()
    })?;
    args.is_active().with_context(|| format!("{} [actor]", cluster.shown()))?;
    Ok(args)
}

/// The actors' pool of layouts, when `[actor] world_seeds` names one (with `world_kinds`,
/// default `[actor] world`).
fn actor_pool(cluster: &ClusterConfig, world: WorldKind) -> Result<Option<sim::suite::LayoutPool>> {
    let actor = cluster.section("actor");
    let text = |key: &str| -> Result<Option<String>> {
        // One seed may come as a number.
        let shown = |v: &toml::Value| v.as_str().map(str::to_string).or_else(|| v.as_integer().map(|i| i.to_string()));
        actor.get(key).map(|v| shown(v).with_context(|| format!("{} [actor] {key} must be a string such as \"1..1001\"", cluster.shown()))).transpose()
    };
    let Some(seeds) = text("world_seeds")? else { return Ok(None) };
    let kinds = text("world_kinds")?;
    sim::suite::LayoutPool::from_lists(kinds.as_deref(), world, &seeds).map(Some).map_err(|e| anyhow::anyhow!("{} [actor]: {e}", cluster.shown()))
}

/// Runs the local cluster `args` describe to the end of its schedule (or until Ctrl-C / SIGTERM).
pub fn train(args: &Train) -> Result<()> {
    let run = prepare(args)?;
    let stop = crate::stop_on_signal()?;
    let mut record = RunRecord::start(&run.dir, &run.config)?;
    let mut cluster = Cluster::start(args, &run)?;
    eprintln!(
        "td3fd: run directory {}; logs in {}; `td3fd status --learner {}` answers while it runs",
        run.dir.display(),
        run.logs.display(),
        cluster.learner_url
    );
    let mut profile = CpuProfile::new();
    let outcome = cluster.supervise(&run.config, &stop, &mut profile);
    cluster.shut_down(&mut profile);
    let report = profile.report(std::thread::available_parallelism().map_or(1, usize::from));
    sim::files::write_atomic(&run.dir.join("profile.json"), serde_json::to_string_pretty(&report)?.as_bytes())
        .with_context(|| format!("writing {}", run.dir.join("profile.json").display()))?;
    eprintln!(
        "td3fd: {:.2} of {} cores busy on average this session (`profile.json`; `--profile` prints where)",
        report["busy_cores"].as_f64().unwrap_or(0.0),
        report["cores"]
    );
    if args.profile {
        eprintln!("{}", crate::profile::table(&report, crate::profile::trainer_time(&run.dir).as_ref()));
    }
    record.end(match &outcome {
        Ok(true) => "finished",
        Ok(false) => "stopped",
        Err(_) => "failed",
    })?;
    if outcome? {
        crate::final_eval::evaluate(&run.world, &run.dir, run.eval_episodes, &run.config)?;
    } else {
        eprintln!("td3fd: stopped; the run directory {} resumes with `td3fd train --run-dir {}`", run.dir.display(), run.dir.display());
    }
    Ok(())
}

/// What a run needs before any process starts: its configuration, world, folders and
/// demonstrations.
struct Run {
    config: TrainConfig,
    dir: PathBuf,
    logs: PathBuf,
    /// The cluster file every process of the run reads (`<run dir>/td3fd.toml`).
    config_file: String,
    world: Arc<World>,
    demos: PathBuf,
    eval_episodes: usize,
}

/// Resolves the configuration, makes the run directory and records the demonstrations when the
/// file is missing.
fn prepare(args: &Train) -> Result<Run> {
    let (cluster, config) = run_configuration(args)?;
    let (world_kind, world_seed) = actor_world(&cluster)?;
    let randomisation = actor_randomisation(&cluster)?;
    let pool = actor_pool(&cluster, world_kind)?;
    let obstacles = randomisation.obstacles_for(pool.is_some()).with_context(|| format!("{} [actor]", cluster.shown()))?;
    let pool = pool.map(|pool| pool.with_variation(obstacles));
    let dir = args
        .run_dir
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/{}", std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs()))));
    let logs = dir.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let config_path = dir.join("td3fd.toml");
    std::fs::write(&config_path, cluster.to_toml())?;
    let world = Arc::new(World::generate(world_kind, world_seed));
    let demo_episodes = args.demo_episodes.unwrap_or(if args.pool { POOL_DEMO_EPISODES } else { 10 });
    crate::check_action_noise("--demo-action-noise", args.demo_action_noise)?;
    let eval_episodes = args.eval_episodes.unwrap_or(if args.quick { 10 } else { 50 });
    let demo_name = demo_file_stem(pool.as_ref(), world_kind, demo_episodes, &randomisation, args.demo_action_noise);
    let demos = args.demos.clone().unwrap_or_else(|| PathBuf::from(format!("runs/demos/{demo_name}.safetensors")));
    if config.algorithm.uses_demonstrations() && !demos.exists() {
        // The demonstrations are the expert's on seeds 0…: the same for every run seed, as the
        // paper's one set of 10 episodes (across the actors' pool of layouts when they train on one).
        let layouts = match &pool {
            Some(pool) => sim::suite::Layouts::pool(pool.clone(), 0),
            None => sim::suite::Layouts::Fixed(world.clone()),
        };
        crate::demos::record_demonstrations(layouts, randomisation.env_config()?, demo_episodes, 0, args.demo_action_noise, &demos)?;
    }
    Ok(Run { config, dir, logs, config_file: config_path.display().to_string(), world, demos, eval_episodes })
}

/// The running processes of a local cluster.
struct Cluster {
    replay: Proc,
    learner: Proc,
    actors: Vec<Proc>,
    /// Whether the actors were stopped already (at the end of the schedule).
    actors_stopped: bool,
    learner_url: String,
    credentials: proto::security::Credentials,
}

impl Cluster {
    /// Starts the replay server, then the learner, then the actors, each once the one before
    /// listens.
    fn start(args: &Train, run: &Run) -> Result<Cluster> {
        // `bc` learns from the demonstrations alone: no actor would be used.
        let (grpc_actors, shm_actors) = if run.config.algorithm == Algorithm::Bc { (0, 0) } else { (args.actors, args.iceoryx2_actors) };
        info!(run_dir = %run.dir.display(), algorithm = run.config.algorithm.name(), world = run.world.name(), seed = run.config.seed, actors = grpc_actors, iceoryx2_actors = shm_actors, "starting the local cluster");
        // The children inherit the environment, TLS settings included (`proto::security`): with
        // them the local cluster speaks TLS on loopback too, so both halves must be there.
        let credentials = proto::security::Credentials::from_env()?;
        let server_tls = proto::security::ServerSecurity::from_env(&proto::security::OpenArgs::default())?.tls.is_some();
        if server_tls != (credentials.scheme() == "https") {
            bail!(
                "the local cluster needs both halves of TLS or neither: {} and {} make its servers speak TLS, {} makes its clients expect it",
                proto::security::TLS_CERT_ENV,
                proto::security::TLS_KEY_ENV,
                proto::security::TLS_CA_ENV
            );
        }
        let replay_url = format!("{}://127.0.0.1:{}", credentials.scheme(), args.replay_port);
        let learner_url = format!("{}://127.0.0.1:{}", credentials.scheme(), args.learner_port);
        // One iceoryx2 service per run, so two runs on one host do not share an intake.
        let shm_service = format!("td3fd/{}/intake", std::process::id());
        let mut replay_args = strings(&["replay-server", "--addr", &format!("127.0.0.1:{}", args.replay_port)]);
        replay_args.extend(strings(&["--metrics-addr", &metrics_addr(args.replay_metrics_port, 9151, args.replay_port, 50051), "--config", &run.config_file]));
        replay_args.extend(strings(&["--snapshot", &run.dir.join("replay/snapshot.bin").display().to_string(), "--iceoryx2", &shm_service]));
        if run.config.algorithm.uses_demonstrations() {
            replay_args.extend(strings(&["--demos", &run.demos.display().to_string()]));
        }
        let mut replay = Proc::spawn("replay-server", replay_args, &run.logs)?;
        replay.wait_for_port(args.replay_port)?;
        let mut learner_args = strings(&["learner", "--addr", &format!("127.0.0.1:{}", args.learner_port)]);
        learner_args.extend(strings(&["--metrics-addr", &metrics_addr(args.learner_metrics_port, 9152, args.learner_port, 50052), "--replay", &replay_url]));
        learner_args.extend(strings(&["--run-dir", &run.dir.display().to_string(), "--config", &run.config_file]));
        let mut learner = Proc::spawn("learner", learner_args, &run.logs)?;
        if let Err(e) = learner.wait_for_port(args.learner_port) {
            replay.terminate(Duration::from_secs(30));
            return Err(e);
        }
        let actors = (0..grpc_actors + shm_actors)
            .map(|k| {
                let shm = k >= grpc_actors;
                let id = if shm { format!("actor-shm-{}", k - grpc_actors) } else { format!("actor-{k}") };
                let transport = if shm { "iceoryx2" } else { "grpc" };
                let seed = (run.config.seed.wrapping_mul(1000) + k as u64).to_string();
                let actor_args = strings(&["actor", "--id", &id, "--replay", &replay_url, "--learner", &learner_url, "--transport", transport]);
                let actor_args = [actor_args, strings(&["--iceoryx2-service", &shm_service, "--config", &run.config_file, "--seed", &seed])].concat();
                Proc::spawn(&id, actor_args, &run.logs)
            })
            .collect::<Result<_>>()?;
        Ok(Cluster { replay, learner, actors, actors_stopped: false, learner_url, credentials })
    }

    /// Shows the learner's status as a progress line and restarts actors that exit, until the
    /// schedule and its last evaluation are done (`Ok(true)`), `stop` is set (`Ok(false)`) or the
    /// replay server or the learner exits (an error). Samples every process's CPU time meanwhile.
    fn supervise(&mut self, config: &TrainConfig, stop: &AtomicBool, profile: &mut CpuProfile) -> Result<bool> {
        let bar = ProgressBar::new(config.planned_updates().max(1));
        bar.set_style(ProgressStyle::with_template("[{elapsed_precise}] [{bar:25}] {msg}").expect("template").progress_chars("=> "));
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
        let mut client = None;
        let mut last_line = Instant::now() - Duration::from_secs(60);
        let mut last_sample = Instant::now() - Duration::from_secs(60);
        let mut outcome = Ok(false);
        while !stop.load(Ordering::SeqCst) {
            std::thread::sleep(Duration::from_millis(500));
            if last_sample.elapsed() >= Duration::from_secs(2) {
                self.sample(profile);
                last_sample = Instant::now();
            }
            if !self.replay.alive() || !self.learner.alive() {
                let dead = if self.replay.alive() { &self.learner } else { &self.replay };
                outcome = Err(anyhow::anyhow!("{} exited; see {}", dead.name, dead.log.display()));
                break;
            }
            if !self.actors_stopped {
                self.actors.iter_mut().for_each(Proc::restart_if_exited);
            }
            let status = rt.block_on(async {
                if client.is_none() {
                    client = proto::clients::learner(&self.learner_url, &self.credentials).await.ok();
                }
                match client.as_mut() {
                    Some(c) => c.status(v1::StatusRequest {}).await.map(|r| r.into_inner()).ok(),
                    None => None,
                }
            });
            let Some(status) = status else {
                client = None;
                continue;
            };
            bar.set_length(status.total_updates_planned.max(1));
            bar.set_position(status.update_step);
            let line = crate::status::status_line(&status);
            bar.set_message(line.clone());
            if bar.is_hidden() && last_line.elapsed() > Duration::from_secs(10) {
                eprintln!("td3fd: {line}");
                last_line = Instant::now();
            }
            if status.phase == "finished" {
                if !self.actors_stopped {
                    self.sample(profile);
                    // The budget is spent: the replay server no longer holds the actors' last
                    // flushes (the learner has drawn its sample budget), so they stop within seconds.
                    stop_all(&mut self.actors, Duration::from_secs(15));
                    self.actors_stopped = true;
                }
                if status.evaluations_pending == 0 {
                    outcome = Ok(true);
                    break;
                }
            }
        }
        bar.finish_and_clear();
        // Close the status connection first: a server's graceful shutdown waits for open connections.
        drop(client);
        outcome
    }

    /// One CPU sample of every process of the run (this one included).
    fn sample(&self, profile: &mut CpuProfile) {
        profile.sample("td3fd train", std::process::id());
        for p in std::iter::once(&self.replay).chain(std::iter::once(&self.learner)).chain(&self.actors) {
            let label = if p.name.starts_with("actor") { "actors" } else { &p.name };
            profile.sample(label, p.pid());
        }
        profile.mark();
    }

    /// Stops the actors (mid-run they flush what they stepped: the learner still samples, so the
    /// rate limiter lets it in, and they get the writer's own flush bound and a margin), then the
    /// learner (final checkpoint), then the replay server (final snapshot).
    fn shut_down(&mut self, profile: &mut CpuProfile) {
        self.sample(profile);
        if !self.actors_stopped {
            stop_all(&mut self.actors, Duration::from_secs(40));
        }
        self.learner.terminate(Duration::from_secs(60));
        self.replay.terminate(Duration::from_secs(60));
    }
}

/// Owned copies of command-line words.
fn strings(words: &[&str]) -> Vec<String> {
    words.iter().map(|w| w.to_string()).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(clap::Parser)]
    struct TrainCommand {
        #[command(flatten)]
        train: Train,
    }

    fn configured(args: &[&str]) -> ClusterConfig {
        let parsed = <TrainCommand as clap::Parser>::try_parse_from(std::iter::once("train").chain(args.iter().copied())).unwrap();
        run_configuration(&parsed.train).unwrap().0
    }

    #[test]
    fn pool_trains_on_every_kind_of_the_default_pool_and_set_still_wins() {
        let pool = actor_pool(&configured(&["--pool"]), WorldKind::World1).unwrap().expect("a pool");
        assert_eq!(pool.kinds(), WorldKind::ALL);
        assert_eq!(pool.seeds(), sim::suite::DEFAULT_POOL_SEEDS.collect::<Vec<_>>());
        assert!(pool.len() >= 7000);
        let narrowed = actor_pool(&configured(&["--pool", "--set", "actor.world_kinds=forest"]), WorldKind::World1).unwrap().unwrap();
        assert_eq!(narrowed.kinds(), [WorldKind::Forest]);
        assert!(actor_pool(&configured(&[]), WorldKind::World1).unwrap().is_none(), "one layout by default");
        let buffer = |args: &[&str]| configured(args).section("replay").get("buffer_size").and_then(|v| v.as_integer());
        assert_eq!(buffer(&["--pool"]), Some(POOL_BUFFER_SIZE), "the pool's demonstrations are not evicted");
        assert!(POOL_BUFFER_SIZE as u64 >= 2 * 50_000, "room for ≈ 50 000 demonstration and 50 000 actor transitions");
        assert_eq!(buffer(&["--pool", "--set", "replay.buffer_size=70000"]), Some(70_000));
        assert_eq!(buffer(&[]), None, "the paper's buffer without --pool");
    }
}
