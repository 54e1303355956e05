//! The actor's command line, shared by the `actor` binary and `td3fd actor`.

use std::hash::{Hash, Hasher};
use std::sync::Arc;

use anyhow::Result;
use sim::suite::{LayoutPool, Layouts};
use sim::{World, WorldKind};

/// How an actor sends its transitions to the replay server.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum TransportKind {
    /// gRPC (`--replay` URL), from anywhere.
    Grpc,
    /// iceoryx2 shared memory (`--iceoryx2-service`), on the replay server's host.
    Iceoryx2,
}

/// TD3fD actor: flies simulated UAVs with the learner's latest policy and sends transitions to
/// the replay server.
#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// Identity (default: host name and process id).
    #[arg(long, env = "TD3FD_ACTOR_ID")]
    pub id: Option<String>,
    /// Replay server URL (gRPC transport).
    #[arg(long, env = "TD3FD_REPLAY_URL", default_value = "http://127.0.0.1:50051")]
    pub replay: String,
    /// Learner URL.
    #[arg(long, env = "TD3FD_LEARNER_URL", default_value = "http://127.0.0.1:50052")]
    pub learner: String,
    /// Transport for transitions: grpc, or iceoryx2 (same host as the replay server).
    #[arg(long, env = "TD3FD_TRANSPORT", value_enum, default_value_t = TransportKind::Grpc)]
    pub transport: TransportKind,
    /// iceoryx2 service name of the replay server's intake.
    #[arg(long, env = "TD3FD_ICEORYX2_SERVICE", default_value = replay_client::shm::SERVICE_NAME)]
    pub iceoryx2_service: String,
    /// Built-in world to fly in.
    #[arg(long, env = "TD3FD_WORLD", default_value = "world1")]
    pub world: WorldKind,
    /// Seed the world is generated from, when every episode flies one layout (no --world-seeds).
    #[arg(long, default_value_t = 0, conflicts_with = "world_seeds")]
    pub world_seed: u64,
    /// Train on a pool of layouts: each episode flies the layout of one of these seeds (a list
    /// such as "1..1001" or "3,5,8..12"), drawn from the episode's seed. Seeds reserved for
    /// evaluation (1000000..2000000) are refused.
    #[arg(long, env = "TD3FD_WORLD_SEEDS")]
    pub world_seeds: Option<String>,
    /// With --world-seeds: the world kinds of the pool, comma-separated (default: --world).
    #[arg(long, env = "TD3FD_WORLD_KINDS", requires = "world_seeds")]
    pub world_kinds: Option<String>,
    /// Environments stepped together (one batched forward pass per step).
    #[arg(long, env = "TD3FD_ENVS", default_value_t = 4)]
    pub envs: usize,
    /// Seed of this actor's episodes and noise (default: derived from the identity).
    #[arg(long, env = "TD3FD_ACTOR_SEED")]
    pub seed: Option<u64>,
    /// σ of the Gaussian exploration noise.
    #[arg(long, env = "TD3FD_ACTION_NOISE_SIGMA", default_value_t = 0.1)]
    pub action_noise_sigma: f64,
    /// Transitions per insert batch.
    #[arg(long, default_value_t = 64)]
    pub batch_transitions: usize,
    /// Stop after this many env steps (default: run until SIGTERM).
    #[arg(long)]
    pub max_env_steps: Option<u64>,
    /// Subtracted from the reward of a crashing step (the paper: none, 0).
    #[arg(long, env = "TD3FD_CRASH_PENALTY", default_value_t = 0.0)]
    pub crash_penalty: f32,
    /// Domain randomisation of the actors' episodes and layouts.
    #[command(flatten)]
    pub randomisation: RandomisationArgs,
    /// Append one JSON line per batch when it is sent and one when the replay server
    /// acknowledges it (event, actor, incarnation, sequence, policy version, a digest of each
    /// transition) to this file: an audit of what the server promised to keep, and of everything
    /// it could have received, to check against what it holds.
    #[arg(long, env = "TD3FD_ACKED_LOG")]
    pub acked_log: Option<std::path::PathBuf>,
    /// Prometheus metrics address (`/metrics`: env steps, episodes, successes, acked
    /// transitions, the policy version flown); empty = off. Behind the same TLS (a server
    /// certificate from `TD3FD_TLS_CERT`) and token as the services unless --open-metrics.
    #[arg(long, env = "TD3FD_ACTOR_METRICS_ADDR", default_value = "")]
    pub metrics_addr: String,
    /// Answer `/metrics` without the bearer token or, under mTLS, a client certificate.
    #[arg(long, env = "TD3FD_OPEN_METRICS")]
    pub open_metrics: bool,
    /// The cluster configuration file (td3fd.toml): its `[actor]` section sets these flags by
    /// their long names (`envs = 4`); flags and their environment variables win.
    #[arg(long, env = service_runtime::config::CONFIG_ENV)]
    pub config: Option<std::path::PathBuf>,
}

/// Domain randomisation (`sim::randomise`), every switch off by default: the same flags for the
/// actors, `td3fd record-demos` and `td3fd eval`, and the same names as `[actor]` keys.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct RandomisationArgs {
    /// σ of the depth camera's error relative to the depth (0.02: 20 cm at 10 m).
    #[arg(long, env = "TD3FD_DEPTH_NOISE", default_value_t = 0.0)]
    pub depth_noise: f32,
    /// Probability that a 4×4 patch of the depth image reads "no return", as the holes of a
    /// stereo or time-of-flight camera.
    #[arg(long, env = "TD3FD_DEPTH_DROPOUT", default_value_t = 0.0)]
    pub depth_dropout: f32,
    /// Take-off anywhere in a disc of this radius around the world centre, metres (≤ 4).
    #[arg(long, env = "TD3FD_TAKEOFF_OFFSET", default_value_t = 0.0)]
    pub takeoff_offset: f32,
    /// Take-off altitude within ± this of 5 m, metres (the goal stays at 5 m).
    #[arg(long, env = "TD3FD_TAKEOFF_ALTITUDE_SPREAD", default_value_t = 0.0)]
    pub takeoff_altitude_spread: f32,
    /// A goal on a circle lies at its radius × U(1 − s, 1 + s).
    #[arg(long, env = "TD3FD_GOAL_DISTANCE_SPREAD", default_value_t = 0.0)]
    pub goal_distance_spread: f32,
    /// With a pool of layouts: each layout's obstacles are U(1 − s, 1 + s) as wide.
    #[arg(long, env = "TD3FD_OBSTACLE_SIZE_SPREAD", default_value_t = 0.0)]
    pub obstacle_size_spread: f32,
    /// With a pool of layouts: each layout loses up to this share of its obstacles.
    #[arg(long, env = "TD3FD_OBSTACLE_THINNING", default_value_t = 0.0)]
    pub obstacle_thinning: f32,
}

impl RandomisationArgs {
    /// The arguments whose keys `value` gives (the rest off); `value(key)` is `None` when unset.
    pub fn from_keys(mut value: impl FnMut(&str) -> Result<Option<f32>>) -> Result<Self> {
        let mut get = |key: &str| value(key).map(Option::unwrap_or_default);
        Ok(RandomisationArgs {
            depth_noise: get("depth_noise")?,
            depth_dropout: get("depth_dropout")?,
            takeoff_offset: get("takeoff_offset")?,
            takeoff_altitude_spread: get("takeoff_altitude_spread")?,
            goal_distance_spread: get("goal_distance_spread")?,
            obstacle_size_spread: get("obstacle_size_spread")?,
            obstacle_thinning: get("obstacle_thinning")?,
        })
    }

    /// The episode randomisation, checked against the default environment; the error names the flag.
    pub fn episodes(&self) -> Result<sim::Randomisation> {
        let r = sim::Randomisation {
            depth_noise: self.depth_noise,
            depth_dropout: self.depth_dropout,
            takeoff_offset: self.takeoff_offset,
            takeoff_altitude_spread: self.takeoff_altitude_spread,
            goal_distance_spread: self.goal_distance_spread,
        };
        r.validate(sim::EnvConfig::default().takeoff_altitude).map_err(|e| anyhow::anyhow!("--{}", e.replace('_', "-")))?;
        Ok(r)
    }

    /// The layouts' obstacle variation, checked; the error names the flag.
    pub fn obstacles(&self) -> Result<sim::ObstacleVariation> {
        let v = sim::ObstacleVariation { size_spread: self.obstacle_size_spread, thinning: self.obstacle_thinning };
        v.validate().map_err(|e| anyhow::anyhow!("--{}", e.replace('_', "-")))?;
        Ok(v)
    }

    /// [`RandomisationArgs::obstacles`] for a command that flies a pool of layouts (`pool`) or
    /// one layout, which has one variant: there, any variation is an error.
    pub fn obstacles_for(&self, pool: bool) -> Result<sim::ObstacleVariation> {
        let v = self.obstacles()?;
        anyhow::ensure!(
            pool || !v.is_active(),
            "--obstacle-size-spread and --obstacle-thinning ([actor] obstacle_size_spread, obstacle_thinning) vary the layouts of a pool: \
             give --world-seeds ([actor] world_seeds)"
        );
        Ok(v)
    }

    /// The environment configuration with this randomisation.
    pub fn env_config(&self) -> Result<sim::EnvConfig> {
        Ok(sim::EnvConfig { randomisation: self.episodes()?, ..sim::EnvConfig::default() })
    }

    /// Whether any switch is on.
    pub fn is_active(&self) -> Result<bool> {
        Ok(self.episodes()?.is_active() || self.obstacles()?.is_active())
    }

    /// A short digest of the switches (0 when all are off), to tell apart files recorded with
    /// different randomisation.
    pub fn digest(&self) -> u64 {
        [
            self.depth_noise,
            self.depth_dropout,
            self.takeoff_offset,
            self.takeoff_altitude_spread,
            self.goal_distance_spread,
            self.obstacle_size_spread,
            self.obstacle_thinning,
        ]
        .iter()
        .fold(0, |h, x| if *x == 0.0 && h == 0 { 0 } else { sim::suite::splitmix64(h ^ u64::from(x.to_bits())) })
    }
}

/// The layouts the actor's episodes fly: `--world` at `--world-seed`, or the pool of
/// `--world-kinds` × `--world-seeds` (checked: no reserved seed), its layouts varied as
/// `randomisation` says (which needs a pool: one layout has one variant).
pub fn layouts(
    world: WorldKind,
    world_seed: u64,
    world_seeds: Option<&str>,
    world_kinds: Option<&str>,
    randomisation: &RandomisationArgs,
    run_seed: u64,
) -> Result<Layouts> {
    let obstacles = randomisation.obstacles_for(world_seeds.is_some())?;
    let Some(seeds) = world_seeds else {
        return Ok(Layouts::Fixed(Arc::new(World::generate(world, world_seed))));
    };
    let pool = LayoutPool::from_lists(world_kinds, world, seeds).map_err(anyhow::Error::msg)?.with_variation(obstacles);
    tracing::info!(layouts = pool.len(), kinds = ?pool.kinds().iter().map(|k| k.name()).collect::<Vec<_>>(), "training on a pool of layouts");
    Ok(Layouts::pool(pool, run_seed))
}

/// The section of the cluster file this service reads.
pub const CONFIG_SECTION: &str = "actor";

/// Runs the actor until SIGTERM, Ctrl-C or `--max-env-steps`; prints its summary as one JSON
/// line on stdout (logging is the caller's).
pub fn main(args: Args) -> Result<()> {
    anyhow::ensure!(args.crash_penalty.is_finite() && args.crash_penalty >= 0.0, "--crash-penalty must be a finite number ≥ 0, got {}", args.crash_penalty);
    tch::set_num_threads(1);
    let host = std::fs::read_to_string("/etc/hostname").map(|h| h.trim().to_string()).unwrap_or_else(|_| "actor".into());
    let actor_id = args.id.unwrap_or_else(|| format!("{host}-{}", std::process::id()));
    let seed = args.seed.unwrap_or_else(|| {
        let mut h = std::collections::hash_map::DefaultHasher::new();
        actor_id.hash(&mut h);
        h.finish()
    });
    let layouts = layouts(args.world, args.world_seed, args.world_seeds.as_deref(), args.world_kinds.as_deref(), &args.randomisation, seed)?;
    if args.randomisation.is_active()? {
        tracing::info!(randomisation = ?args.randomisation, "domain randomisation on");
    }
    let transport = match args.transport {
        TransportKind::Iceoryx2 => crate::Transport::Iceoryx2(args.iceoryx2_service),
        TransportKind::Grpc => crate::Transport::Grpc(args.replay),
    };
    let options = crate::ActorOptions {
        actor_id,
        transport,
        learner_url: args.learner,
        credentials: proto::security::Credentials::from_env()?,
        envs: args.envs,
        seed,
        action_noise_sigma: args.action_noise_sigma,
        batch_transitions: args.batch_transitions.max(1),
        device: tch::Device::Cpu,
        max_env_steps: args.max_env_steps,
        env: sim::EnvConfig { crash_penalty: args.crash_penalty, ..args.randomisation.env_config()? },
        acked_log: args.acked_log,
        metrics: Arc::default(),
    };
    let metrics_access = if args.metrics_addr.is_empty() {
        None
    } else {
        let security = proto::security::ServerSecurity::from_env(&proto::security::OpenArgs { open_reflection: false, open_metrics: args.open_metrics })?;
        Some(service_runtime::MetricsAccess { tls: security.metrics_tls()?, token: security.metrics_token() })
    };
    // The actor loop holds iceoryx2 ports, which stay on one thread: it runs as the runtime's
    // main future; the policy and report tasks run on the worker threads.
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build()?;
    let summary = runtime.block_on(async {
        let (stop_tx, stop) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            service_runtime::shutdown_signal().await;
            let _ = stop_tx.send(true);
        });
        if let Some(access) = metrics_access {
            let listener =
                tokio::net::TcpListener::bind(&args.metrics_addr).await.map_err(|e| anyhow::anyhow!("binding --metrics-addr {}: {e}", args.metrics_addr))?;
            tracing::info!(addr = %listener.local_addr()?, "metrics on /metrics");
            let counters = options.metrics.clone();
            let mut stopped = stop.clone();
            tokio::spawn(service_runtime::serve_metrics(listener, Arc::new(move || counters.render()), access, async move {
                let _ = stopped.wait_for(|s| *s).await;
            }));
        }
        crate::run::run(layouts, options, stop).await
    })?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}
