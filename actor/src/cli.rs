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
    /// Append one JSON line per batch the replay server acknowledged (actor, incarnation,
    /// sequence, a digest of each transition) to this file: an audit of what the server promised
    /// to keep, to check against what it holds.
    #[arg(long, env = "TD3FD_ACKED_LOG")]
    pub acked_log: Option<std::path::PathBuf>,
    /// The cluster configuration file (td3fd.toml): its `[actor]` section sets these flags by
    /// their long names (`envs = 4`); flags and their environment variables win.
    #[arg(long, env = service_runtime::config::CONFIG_ENV)]
    pub config: Option<std::path::PathBuf>,
}

/// The layouts the actor's episodes fly: `--world` at `--world-seed`, or the pool of
/// `--world-kinds` × `--world-seeds` (checked: no reserved seed).
pub fn layouts(world: WorldKind, world_seed: u64, world_seeds: Option<&str>, world_kinds: Option<&str>, run_seed: u64) -> Result<Layouts> {
    let Some(seeds) = world_seeds else {
        return Ok(Layouts::Fixed(Arc::new(World::generate(world, world_seed))));
    };
    let pool = LayoutPool::from_lists(world_kinds, world, seeds).map_err(anyhow::Error::msg)?;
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
    let layouts = layouts(args.world, args.world_seed, args.world_seeds.as_deref(), args.world_kinds.as_deref(), seed)?;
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
        env: sim::EnvConfig { crash_penalty: args.crash_penalty, ..sim::EnvConfig::default() },
        acked_log: args.acked_log,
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
        crate::run::run(layouts, options, stop).await
    })?;
    println!("{}", serde_json::to_string(&summary)?);
    Ok(())
}
