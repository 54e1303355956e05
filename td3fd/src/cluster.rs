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

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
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

/// Budgets of `--quick`: every phase in a few minutes on a laptop CPU. λ decays over the whole
/// short reinforcement phase, so the policy keeps what imitation taught it.
const QUICK: [&str; 6] =
    ["imitation_updates=1000", "bc_decay_steps=1500", "total_timesteps=1500", "checkpoint_interval=250", "log_interval=20", "policy_broadcast_interval=25"];

/// Expert episodes recorded for `--pool`: one layout's 10 would cover 10 of its 7 000 layouts.
const POOL_DEMO_EPISODES: u64 = 50;

#[derive(Debug, Args)]
pub(crate) struct Train {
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
    /// built-in kind × layout seeds 1…1000 (sets `[actor] world_seeds` and `world_kinds`), and the
    /// demonstrations are 50 expert episodes across that pool (unless --demo-episodes says
    /// otherwise): what flies best on the held-out suite (results/ANALYSIS.md). `--set
    /// actor.world_seeds=…` and `--set actor.world_kinds=…` still win.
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

/// The `--metrics-addr` of a service: the port asked for (0 = off), else the default port moved
/// by as much as the service's gRPC port is moved from its default (two clusters on other gRPC
/// ports get other metrics ports); off when that leaves the port range.
fn metrics_addr(asked: Option<u16>, default: u16, grpc_port: u16, default_grpc_port: u16) -> String {
    let port = asked.or_else(|| u16::try_from(i32::from(default) + i32::from(grpc_port) - i32::from(default_grpc_port)).ok());
    port.filter(|p| *p > 0).map_or(String::new(), |p| format!("127.0.0.1:{p}"))
}

/// A child process of the cluster.
struct Proc {
    name: String,
    args: Vec<String>,
    child: Child,
    log: PathBuf,
    restarts: u32,
    next_restart: Instant,
}

impl Proc {
    fn spawn(name: &str, args: Vec<String>, logs: &Path) -> Result<Proc> {
        let log = logs.join(format!("{name}.log"));
        let child = spawn_child(&args, &log)?;
        Ok(Proc { name: name.to_string(), args, child, log, restarts: 0, next_restart: Instant::now() })
    }

    fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    fn terminate(&mut self, grace: Duration) {
        if !self.alive() {
            return;
        }
        let _ = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status();
        let deadline = Instant::now() + grace;
        while Instant::now() < deadline {
            if !self.alive() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        info!(process = %self.name, "did not stop within its grace period; killing it");
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn spawn_child(args: &[String], log: &Path) -> Result<Child> {
    let exe = std::env::current_exe().context("locating the td3fd executable")?;
    let file = std::fs::File::options().create(true).append(true).open(log).with_context(|| format!("opening {}", log.display()))?;
    Command::new(exe)
        .args(args)
        .stdin(Stdio::null())
        .stdout(file.try_clone()?)
        .stderr(file)
        .env("RUST_LOG", std::env::var("RUST_LOG").unwrap_or_else(|_| "info".into()))
        .spawn()
        .with_context(|| format!("starting td3fd {}", args.join(" ")))
}

fn wait_for_port(port: u16, proc: &mut Proc) -> Result<()> {
    let deadline = Instant::now() + Duration::from_secs(120);
    while Instant::now() < deadline {
        if std::net::TcpStream::connect(("127.0.0.1", port)).is_ok() {
            return Ok(());
        }
        if !proc.alive() {
            bail!("{} exited during start-up; see {}", proc.name, proc.log.display());
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    bail!("{} did not listen on port {port} within 120 s; see {}", proc.name, proc.log.display())
}

fn status_line(s: &v1::LearnerStatus) -> String {
    let e = s.episodes.unwrap_or_default();
    let success = if e.episodes > 0 { format!("{:.0} % of {}", 100.0 * e.success_rate, e.episodes) } else { "–".into() };
    let eval = s.last_evaluation.as_ref().map_or(String::new(), |e| format!("  eval {:.0} % @{}", 100.0 * e.success_rate, e.env_steps));
    format!(
        "{:<13} update {}/{}  λ {:.2}  env steps {}  success {}{eval}  {:.1} upd/s  {:.0} steps/s  policy v{}  actors {}",
        s.phase,
        s.update_step,
        s.total_updates_planned,
        s.bc_lambda,
        s.env_steps,
        success,
        s.updates_per_second,
        s.env_steps_per_second,
        s.policy_version,
        s.connected_actors
    )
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
/// With domain randomisation the name ends in `-dr<digest>`.
pub(crate) fn demo_file_stem(pool: Option<&sim::suite::LayoutPool>, world: WorldKind, episodes: u64, randomisation: &actor::cli::RandomisationArgs) -> String {
    let stem = match pool {
        Some(pool) => {
            let kinds: Vec<&str> = pool.kinds().iter().map(|k| k.name()).collect();
            let digest = pool.seeds().iter().fold(pool.seeds().len() as u64, |h, &s| sim::suite::splitmix64(h ^ s));
            format!("pool-{}-{:08x}-{episodes}", kinds.join("+"), digest as u32)
        }
        None => format!("{}-{episodes}", world.name()),
    };
    match randomisation.digest() {
        0 => stem,
        digest => format!("{stem}-dr{:08x}", digest as u32),
    }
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

pub(crate) fn train(args: &Train) -> Result<()> {
    let (cluster, config) = run_configuration(args)?;
    let (world_kind, world_seed) = actor_world(&cluster)?;
    let randomisation = actor_randomisation(&cluster)?;
    let pool = actor_pool(&cluster, world_kind)?;
    let obstacles = randomisation.obstacles_for(pool.is_some()).with_context(|| format!("{} [actor]", cluster.shown()))?;
    let pool = pool.map(|pool| pool.with_variation(obstacles));
    let run_dir = args
        .run_dir
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/{}", std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs()))));
    let logs = run_dir.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let config_path = run_dir.join("td3fd.toml");
    std::fs::write(&config_path, cluster.to_toml())?;
    let config_arg = config_path.display().to_string();
    let mut record = RunRecord::start(&run_dir, &config)?;
    let world = Arc::new(World::generate(world_kind, world_seed));
    let demo_episodes = args.demo_episodes.unwrap_or(if args.pool { POOL_DEMO_EPISODES } else { 10 });
    let eval_episodes = args.eval_episodes.unwrap_or(if args.quick { 10 } else { 50 });
    // `bc` learns from the demonstrations alone: no actor would be used.
    let (grpc_actors, shm_actors) = if config.algorithm == Algorithm::Bc { (0, 0) } else { (args.actors, args.iceoryx2_actors) };
    info!(run_dir = %run_dir.display(), algorithm = config.algorithm.name(), world = world_kind.name(), seed = config.seed, actors = grpc_actors, iceoryx2_actors = shm_actors, "starting the local cluster");

    let demo_name = demo_file_stem(pool.as_ref(), world_kind, demo_episodes, &randomisation);
    let demos = args.demos.clone().unwrap_or_else(|| PathBuf::from(format!("runs/demos/{demo_name}.safetensors")));
    if config.algorithm.uses_demonstrations() && !demos.exists() {
        // The demonstrations are the expert's on seeds 0…: the same for every run seed, as the
        // paper's one set of 10 episodes (across the actors' pool of layouts when they train on one).
        let layouts = match &pool {
            Some(pool) => sim::suite::Layouts::pool(pool.clone(), 0),
            None => sim::suite::Layouts::Fixed(world.clone()),
        };
        crate::record_demonstrations(layouts, randomisation.env_config()?, demo_episodes, 0, &demos)?;
    }

    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    {
        let stop = stop.clone();
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
        std::thread::spawn(move || {
            rt.block_on(service_runtime::shutdown_signal());
            stop.store(true, std::sync::atomic::Ordering::SeqCst);
        });
    }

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
    let mut replay_args: Vec<String> = vec![
        "replay-server".into(),
        "--addr".into(),
        format!("127.0.0.1:{}", args.replay_port),
        "--metrics-addr".into(),
        metrics_addr(args.replay_metrics_port, 9151, args.replay_port, 50051),
        "--config".into(),
        config_arg.clone(),
        "--snapshot".into(),
        run_dir.join("replay/snapshot.bin").display().to_string(),
        "--iceoryx2".into(),
        shm_service.clone(),
    ];
    if config.algorithm.uses_demonstrations() {
        replay_args.extend(["--demos".into(), demos.display().to_string()]);
    }
    let mut replay = Proc::spawn("replay-server", replay_args, &logs)?;
    wait_for_port(args.replay_port, &mut replay)?;
    let learner_args = vec![
        "learner".into(),
        "--addr".into(),
        format!("127.0.0.1:{}", args.learner_port),
        "--metrics-addr".into(),
        metrics_addr(args.learner_metrics_port, 9152, args.learner_port, 50052),
        "--replay".into(),
        replay_url.clone(),
        "--run-dir".into(),
        run_dir.display().to_string(),
        "--config".into(),
        config_arg.clone(),
    ];
    let mut learner = Proc::spawn("learner", learner_args, &logs)?;
    if let Err(e) = wait_for_port(args.learner_port, &mut learner) {
        replay.terminate(Duration::from_secs(30));
        return Err(e);
    }
    let mut actors: Vec<Proc> = (0..grpc_actors + shm_actors)
        .map(|k| {
            let shm = k >= grpc_actors;
            let id = if shm { format!("actor-shm-{}", k - grpc_actors) } else { format!("actor-{k}") };
            let actor_args = vec![
                "actor".into(),
                "--id".into(),
                id.clone(),
                "--replay".into(),
                replay_url.clone(),
                "--learner".into(),
                learner_url.clone(),
                "--transport".into(),
                if shm { "iceoryx2".into() } else { "grpc".into() },
                "--iceoryx2-service".into(),
                shm_service.clone(),
                "--config".into(),
                config_arg.clone(),
                "--seed".into(),
                (config.seed.wrapping_mul(1000) + k as u64).to_string(),
            ];
            Proc::spawn(&id, actor_args, &logs)
        })
        .collect::<Result<_>>()?;
    eprintln!("td3fd: run directory {}; logs in {}; `td3fd status --learner {learner_url}` answers while it runs", run_dir.display(), logs.display());

    let bar = ProgressBar::new(config.planned_updates().max(1));
    bar.set_style(ProgressStyle::with_template("[{elapsed_precise}] [{bar:25}] {msg}").expect("template").progress_chars("=> "));
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let mut client = None;
    let mut last_line = Instant::now() - Duration::from_secs(60);
    let mut profile = CpuProfile::new();
    let mut last_sample = Instant::now() - Duration::from_secs(60);
    let sample_all = |profile: &mut CpuProfile, replay: &Proc, learner: &Proc, actors: &[Proc]| {
        profile.sample("td3fd train", std::process::id());
        for p in std::iter::once(replay).chain(std::iter::once(learner)).chain(actors) {
            let label = if p.name.starts_with("actor") { "actors" } else { &p.name };
            profile.sample(label, p.child.id());
        }
        profile.mark();
    };
    let mut outcome: Result<bool> = Ok(false);
    let mut actors_stopped = false;
    while !stop.load(std::sync::atomic::Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(500));
        if last_sample.elapsed() >= Duration::from_secs(2) {
            sample_all(&mut profile, &replay, &learner, &actors);
            last_sample = Instant::now();
        }
        if !replay.alive() || !learner.alive() {
            let dead = if replay.alive() { &learner } else { &replay };
            outcome = Err(anyhow::anyhow!("{} exited; see {}", dead.name, dead.log.display()));
            break;
        }
        for a in actors.iter_mut().filter(|_| !actors_stopped) {
            if !a.alive() && Instant::now() >= a.next_restart {
                a.restarts += 1;
                // Back off when an actor keeps dying: 1 s, 2 s, 4 s, … up to a minute.
                a.next_restart = Instant::now() + Duration::from_secs(1 << a.restarts.min(6));
                warn!(actor = %a.name, restarts = a.restarts, "actor exited; restarting it");
                match spawn_child(&a.args, &a.log) {
                    Ok(c) => a.child = c,
                    Err(e) => warn!(actor = %a.name, error = %e, "actor restart failed"),
                }
            }
        }
        let status = rt.block_on(async {
            if client.is_none() {
                client = proto::clients::learner(&learner_url, &credentials).await.ok();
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
        let line = status_line(&status);
        bar.set_message(line.clone());
        if bar.is_hidden() && last_line.elapsed() > Duration::from_secs(10) {
            eprintln!("td3fd: {line}");
            last_line = Instant::now();
        }
        if status.phase == "finished" {
            if !actors_stopped {
                sample_all(&mut profile, &replay, &learner, &actors);
                // The budget is spent: the replay server no longer holds the actors' last
                // flushes (the learner has drawn its sample budget), so they stop within seconds.
                stop_actors(&mut actors, Duration::from_secs(15));
                actors_stopped = true;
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
    drop(rt);
    // Stopped mid-run, actors flush what they stepped (the learner still samples, so the rate
    // limiter lets it in); they get the writer's own flush bound and a margin.
    sample_all(&mut profile, &replay, &learner, &actors);
    if !actors_stopped {
        stop_actors(&mut actors, Duration::from_secs(40));
    }
    learner.terminate(Duration::from_secs(60));
    replay.terminate(Duration::from_secs(60));
    let report = profile.report(std::thread::available_parallelism().map_or(1, usize::from));
    sim::files::write_atomic(&run_dir.join("profile.json"), serde_json::to_string_pretty(&report)?.as_bytes())
        .with_context(|| format!("writing {}", run_dir.join("profile.json").display()))?;
    eprintln!(
        "td3fd: {:.2} of {} cores busy on average this session (`profile.json`; `--profile` prints where)",
        report["busy_cores"].as_f64().unwrap_or(0.0),
        report["cores"]
    );
    if args.profile {
        eprintln!("{}", crate::profile::table(&report, crate::profile::trainer_time(&run_dir).as_ref()));
    }
    record.end(match &outcome {
        Ok(true) => "finished",
        Ok(false) => "stopped",
        Err(_) => "failed",
    })?;
    let finished = outcome?;
    if finished {
        evaluate(&world, &run_dir, eval_episodes, &config)?;
    } else {
        eprintln!("td3fd: stopped; the run directory {} resumes with `td3fd train --run-dir {}`", run_dir.display(), run_dir.display());
    }
    Ok(())
}

/// SIGTERM to every actor, then waits up to `grace` for all of them (a straggler is killed).
fn stop_actors(actors: &mut [Proc], grace: Duration) {
    for a in actors.iter_mut() {
        let _ = Command::new("kill").args(["-TERM", &a.child.id().to_string()]).status();
    }
    let deadline = Instant::now() + grace;
    for a in actors.iter_mut() {
        a.terminate(deadline.saturating_duration_since(Instant::now()));
    }
}

/// What `run.json` in a run directory records: how the run was made and how long it took.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct RunRecord {
    /// The run's seed (also in `config.toml`).
    seed: u64,
    /// `td3fd`, `td3` or `bc`.
    algorithm: String,
    /// The training world.
    world: String,
    /// One entry per `td3fd train` on this directory (a resumed run has several).
    sessions: Vec<RunSession>,
    /// Wall-clock of the sessions together, seconds.
    wall_clock_s: f64,
    #[serde(skip)]
    path: PathBuf,
}

/// One `td3fd train` on a run directory.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct RunSession {
    /// The exact command line.
    command: Vec<String>,
    /// The commit the binary was built from (`git describe --always --dirty`).
    commit: String,
    /// Host name, logical cores, and CPU model and memory.
    host: String,
    cores: usize,
    #[serde(default)]
    machine: String,
    started_unix_s: f64,
    ended_unix_s: Option<f64>,
    /// `running`, `finished`, `stopped` (Ctrl-C / SIGTERM) or `failed`.
    outcome: String,
}

/// CPU model and memory of this machine, as Linux reports them.
fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| t.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split(':').nth(1)).map(|s| s.trim().to_string()))
        .unwrap_or_else(|| "unknown CPU".into());
    let memory = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|t| t.lines().next().and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok()))
        .map_or(String::new(), |kb| format!(", {:.0} GiB", kb / 1024.0 / 1024.0));
    format!("{cpu}{memory}")
}

fn unix_now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

impl RunRecord {
    /// Reads `run.json` (a fresh record when there is none), adds this session, writes it.
    fn start(run_dir: &Path, config: &TrainConfig) -> Result<RunRecord> {
        let path = run_dir.join("run.json");
        let mut record = match std::fs::read(&path) {
            Ok(bytes) => {
                serde_json::from_slice::<RunRecord>(&bytes).with_context(|| format!("{} is not a run record (move it away to start afresh)", path.display()))?
            }
            Err(_) => RunRecord {
                seed: config.seed,
                algorithm: config.algorithm.name().into(),
                world: config.world.clone(),
                sessions: Vec::new(),
                wall_clock_s: 0.0,
                path: PathBuf::new(),
            },
        };
        record.path = path;
        // A session that never wrote its end was killed: it ran until its last write at most.
        for s in record.sessions.iter_mut().filter(|s| s.ended_unix_s.is_none()) {
            s.outcome = "killed".into();
        }
        record.sessions.push(RunSession {
            command: crate::invocation(),
            commit: env!("TD3FD_COMMIT").into(),
            host: std::fs::read_to_string("/etc/hostname").map(|h| h.trim().to_string()).unwrap_or_default(),
            cores: std::thread::available_parallelism().map_or(1, usize::from),
            machine: machine(),
            started_unix_s: unix_now(),
            ended_unix_s: None,
            outcome: "running".into(),
        });
        record.seed = config.seed;
        record.write()?;
        Ok(record)
    }

    /// Marks this session ended with `outcome`.
    fn end(&mut self, outcome: &str) -> Result<()> {
        if let Some(s) = self.sessions.last_mut() {
            s.ended_unix_s = Some(unix_now());
            s.outcome = outcome.into();
        }
        self.wall_clock_s = self.sessions.iter().filter_map(|s| s.ended_unix_s.map(|e| e - s.started_unix_s)).sum();
        self.write()
    }

    fn write(&self) -> Result<()> {
        sim::files::write_atomic(&self.path, serde_json::to_string_pretty(self)?.as_bytes()).with_context(|| format!("writing {}", self.path.display()))?;
        Ok(())
    }
}

/// The final evaluation of a finished run: its final policy, its RL actor alone when the policy
/// is mixed (`ibrl`), and (when the run kept one) its best, `episodes` noiseless episodes each
/// from `td3fd eval`'s seeds.
fn evaluate(world: &Arc<World>, run_dir: &Path, episodes: usize, config: &TrainConfig) -> Result<()> {
    let algorithm = config.algorithm;
    let mut rows = Vec::new();
    let best = learner::evaluation::read_log(run_dir)?;
    let best = learner::evaluation::best_of(&best);
    let final_policy = run_dir.join("policy.safetensors");
    let mut policies = vec![(final_policy.clone(), format!("{} (final)", algorithm.name()), "", false)];
    if policy::LoadedPolicy::from_file(&final_policy, tch::Device::Cpu)?.is_mixed() {
        policies.push((final_policy, format!("{} (final, RL actor alone)", algorithm.name()), "-rl-actor", true));
    }
    // The best is worth its own row unless it is the final policy itself.
    let final_point = if algorithm == Algorithm::Bc { 0 } else { config.total_timesteps };
    if let Some(b) = best.filter(|b| b.env_steps != final_point) {
        let label = format!("{} (best: {:.0} % at {} env steps)", algorithm.name(), 100.0 * b.success_rate, b.env_steps);
        policies.push((learner::evaluation::policies_dir(run_dir).join("best.safetensors"), label, "-best", false));
    }
    for (path, label, suffix, rl_actor_only) in policies {
        let report = crate::evaluate_weights(world, &path, &label, rl_actor_only, episodes, crate::EVAL_FIRST_SEED)?;
        rows.push(report.markdown_row());
        std::fs::write(run_dir.join(format!("eval{suffix}.json")), serde_json::to_string_pretty(&report)?)?;
        let title = format!("{label} in {}: {:.0} % success over {} episodes", report.world, report.success_rate * 100.0, report.episodes);
        crate::plot::trajectories(world, &report.records, &title, &run_dir.join(format!("trajectories{suffix}.png")))?;
    }
    let table = format!("{}\n{}\n", sim::EvalReport::MARKDOWN_HEADER, rows.join("\n"));
    std::fs::write(run_dir.join("eval.md"), &table)?;
    println!("{table}");
    eprintln!("td3fd: finished; evaluation in {}", run_dir.join("eval.md").display());
    Ok(())
}

#[derive(Debug, Args)]
pub(crate) struct Status {
    /// Learner URL.
    #[arg(long, env = "TD3FD_LEARNER_URL", default_value = "http://127.0.0.1:50052")]
    learner: String,
    /// Replay server URL: its buffer and intake are shown too (empty = leave them out).
    #[arg(long, env = "TD3FD_REPLAY_URL", default_value = "http://127.0.0.1:50051")]
    replay: String,
    /// Print the status message as JSON (the gRPC message's fields; the replay server's under
    /// "replay", null when it does not answer).
    #[arg(long)]
    json: bool,
}

pub(crate) fn status(args: &Status) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let credentials = proto::security::Credentials::from_env()?;
    let (s, replay) = rt.block_on(async {
        let mut c = proto::clients::learner(&args.learner, &credentials).await.with_context(|| format!("no learner answers at {}", args.learner))?;
        let s = c.status(v1::StatusRequest {}).await.with_context(|| format!("status from {}", args.learner))?.into_inner();
        let replay = if args.replay.is_empty() { None } else { Some(replay_stats(&args.replay, &credentials).await) };
        anyhow::Ok((s, replay))
    })?;
    if args.json {
        let mut value = status_json(&s);
        value["replay"] = match &replay {
            Some(Ok(r)) => replay_json(r),
            _ => serde_json::Value::Null,
        };
        println!("{}", serde_json::to_string_pretty(&value)?);
        return Ok(());
    }
    let e = s.episodes.unwrap_or_default();
    println!("phase            {} ({})", s.phase, s.algorithm);
    println!("update step      {} of {} planned", s.update_step, s.total_updates_planned);
    println!("env steps        {}", s.env_steps);
    println!("λ (BC weight)    {:.4}", s.bc_lambda);
    println!("losses           critic {:.4}  actor {:.4}  bc {:.4}  mean Q {:.3}", s.critic_loss, s.actor_loss, s.bc_loss, s.mean_q);
    println!("rates            {:.1} updates/s  {:.1} env steps/s", s.updates_per_second, s.env_steps_per_second);
    println!("policy version   {}", s.policy_version);
    println!(
        "episodes         {} in window (of {} total): success {:.1} %  crash {:.1} %  timeout {:.1} %  mean reward {:.2}",
        e.episodes,
        e.episodes_total,
        100.0 * e.success_rate,
        100.0 * e.crash_rate,
        100.0 * e.timeout_rate,
        e.mean_reward
    );
    let evaluation = |e: &v1::Evaluation| {
        format!(
            "at {} env steps ({} updates): success {:.0} %  crash {:.0} %  timeout {:.0} %  mean reward {:.2} over {} episodes, {}",
            e.env_steps,
            e.update_step,
            100.0 * e.success_rate,
            100.0 * e.crash_rate,
            100.0 * e.timeout_rate,
            e.mean_reward,
            e.episodes,
            e.policy
        )
    };
    match (&s.last_evaluation, &s.best_evaluation) {
        (Some(last), best) => {
            println!("evaluation       {}", evaluation(last));
            if let Some(best) = best.as_ref().filter(|b| b.env_steps != last.env_steps) {
                println!("  best           {}", evaluation(best));
            }
            if s.evaluations_pending > 0 {
                println!("  pending        {}", s.evaluations_pending);
            }
        }
        (None, _) => println!("evaluation       none yet{}", if s.evaluations_pending > 0 { " (one running)" } else { "" }),
    }
    if s.skipped_updates > 0 {
        println!("skipped          {} gradient steps (non-finite loss or gradient; networks left as they were)", s.skipped_updates);
    }
    println!("actors           {} connected", s.connected_actors);
    for a in &s.actors {
        println!("  {:<24} policy v{:<6} episodes {:<6}", a.actor_id, a.policy_version, a.episodes);
    }
    match replay {
        None => {}
        Some(Err(e)) => println!("replay           does not answer at {} ({e:#})", args.replay),
        Some(Ok(r)) => {
            let pinned = if r.demos_pinned { ", pinned" } else { "" };
            println!(
                "replay           {} of {} transitions ({} demonstrations{pinned}), {:.0} bytes each",
                r.size, r.capacity, r.demos_held, r.bytes_per_transition
            );
            println!(
                "  intake         {:.1} inserts/s from {} writers, {} from actors in all, {} duplicates dropped",
                r.insert_rate, r.connected_writers, r.actor_inserts_total, r.duplicates_total
            );
            println!("  sampling       {:.1} batches/s, {} in all", r.sample_rate, r.samples_total);
            let durability = match r.durability.as_str() {
                "wal" => format!("acks once in the synced write-ahead log (record {}, {} batches in {} syncs)", r.wal_lsn, r.wal_records, r.wal_syncs),
                "snapshot" => "acks once in memory; a crash loses what came after the last snapshot".to_string(),
                "memory" => "acks once in memory; no snapshot, nothing survives a restart".to_string(),
                other => other.to_string(),
            };
            println!("  durability     {durability}; {} writer incarnations known", r.writers);
            if let Some(l) = &r.rate_limiter {
                let ratio = if l.samples_per_insert > 0.0 {
                    format!("{} samples per insert ± {}", l.samples_per_insert, l.error_buffer)
                } else {
                    "ratio off".to_string()
                };
                println!("  rate limiter   min size {}, {ratio}, can sample {}, can insert {}", l.min_size_to_sample, l.can_sample, l.can_insert);
            }
            if !r.rejects.is_empty() {
                let reasons: Vec<String> = r.rejects.iter().map(|x| format!("{} {}", x.count, x.reason)).collect();
                println!("  rejected       {}", reasons.join(", "));
            }
        }
    }
    Ok(())
}

async fn replay_stats(url: &str, credentials: &proto::security::Credentials) -> Result<v1::ReplayStats> {
    let mut c = proto::clients::replay(url, credentials).await?;
    Ok(c.stats(v1::StatsRequest {}).await?.into_inner())
}

fn replay_json(r: &v1::ReplayStats) -> serde_json::Value {
    serde_json::json!({
        "size": r.size, "capacity": r.capacity, "demos_held": r.demos_held, "demos_pinned": r.demos_pinned,
        "inserts_total": r.inserts_total, "actor_inserts_total": r.actor_inserts_total, "samples_total": r.samples_total,
        "duplicates_total": r.duplicates_total, "insert_rate": r.insert_rate, "sample_rate": r.sample_rate,
        "bytes_per_transition": r.bytes_per_transition, "connected_writers": r.connected_writers,
        "last_snapshot_unix_ms": r.last_snapshot_unix_ms,
        "durability": r.durability, "wal_lsn": r.wal_lsn, "wal_records": r.wal_records, "wal_bytes": r.wal_bytes, "wal_syncs": r.wal_syncs,
        "writers": r.writers,
        "rejects": r.rejects.iter().map(|x| serde_json::json!({"reason": x.reason, "count": x.count})).collect::<Vec<_>>(),
    })
}

fn status_json(s: &v1::LearnerStatus) -> serde_json::Value {
    let e = s.episodes.unwrap_or_default();
    serde_json::json!({
        "phase": s.phase, "algorithm": s.algorithm, "update_step": s.update_step, "env_steps": s.env_steps,
        "bc_lambda": s.bc_lambda, "critic_loss": s.critic_loss, "actor_loss": s.actor_loss, "bc_loss": s.bc_loss,
        "mean_q": s.mean_q, "updates_per_second": s.updates_per_second, "env_steps_per_second": s.env_steps_per_second,
        "policy_version": s.policy_version, "connected_actors": s.connected_actors, "total_updates_planned": s.total_updates_planned,
        "episodes": {"window": e.window, "episodes": e.episodes, "success_rate": e.success_rate, "crash_rate": e.crash_rate,
                     "timeout_rate": e.timeout_rate, "mean_reward": e.mean_reward, "episodes_total": e.episodes_total},
        "last_evaluation": s.last_evaluation.as_ref().map(evaluation_json), "best_evaluation": s.best_evaluation.as_ref().map(evaluation_json),
        "evaluations": s.evaluations, "evaluations_pending": s.evaluations_pending, "skipped_updates": s.skipped_updates,
        "actors": s.actors.iter().map(|a| serde_json::json!({"actor_id": a.actor_id, "policy_version": a.policy_version, "episodes": a.episodes, "last_seen_unix_ms": a.last_seen_unix_ms})).collect::<Vec<_>>(),
    })
}

fn evaluation_json(e: &v1::Evaluation) -> serde_json::Value {
    serde_json::json!({
        "env_steps": e.env_steps, "actual_env_steps": e.actual_env_steps, "update_step": e.update_step, "episodes": e.episodes,
        "success_rate": e.success_rate, "crash_rate": e.crash_rate, "timeout_rate": e.timeout_rate, "mean_reward": e.mean_reward, "policy": e.policy,
    })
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
    }

    #[test]
    fn metrics_ports_follow_the_grpc_ports_or_are_off() {
        assert_eq!(metrics_addr(None, 9151, 50051, 50051), "127.0.0.1:9151");
        assert_eq!(metrics_addr(None, 9151, 50061, 50051), "127.0.0.1:9161");
        assert_eq!(metrics_addr(None, 9151, 40000, 50051), "", "below the range: off, not another cluster's port");
        assert_eq!(metrics_addr(Some(0), 9151, 50051, 50051), "");
        assert_eq!(metrics_addr(Some(9999), 9151, 50051, 50051), "127.0.0.1:9999");
    }
}
