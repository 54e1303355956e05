//! The replay server's command line, shared by the `replay-server` binary and `td3fd replay-server`.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, Result};

use crate::{Durability, RateLimiterConfig, ReplayConfig};

/// TD3fD replay server: gRPC intake from actors, sampling for the learner, snapshots.
#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// gRPC address.
    #[arg(long, env = "TD3FD_REPLAY_ADDR", default_value = "127.0.0.1:50051")]
    pub addr: String,
    /// Prometheus metrics address (`/metrics`); empty = off.
    #[arg(long, env = "TD3FD_REPLAY_METRICS_ADDR", default_value = "127.0.0.1:9151")]
    pub metrics_addr: String,
    /// FIFO capacity in transitions.
    #[arg(long, env = "TD3FD_REPLAY_BUFFER_SIZE", default_value_t = 50_000)]
    pub buffer_size: usize,
    /// Keep demonstrations forever instead of evicting them like other transitions.
    #[arg(long)]
    pub pin_demos: bool,
    /// Demonstration file to preload (ignored when a snapshot is restored).
    #[arg(long, env = "TD3FD_DEMOS")]
    pub demos: Option<PathBuf>,
    /// Snapshot file: restored at start, written periodically, on request and on SIGTERM.
    #[arg(long, env = "TD3FD_REPLAY_SNAPSHOT")]
    pub snapshot: Option<PathBuf>,
    /// When an insert is acknowledged: `wal` once it is in the synced write-ahead log (kept at
    /// `<snapshot>.wal/`, truncated by each snapshot; a crash loses nothing acknowledged), or
    /// `snapshot` once it is in memory (a crash loses what came after the last snapshot).
    #[arg(long, env = "TD3FD_REPLAY_DURABILITY", value_enum, default_value_t = Durability::Wal)]
    pub durability: Durability,
    /// Directory of the write-ahead log (default: the snapshot path with `.wal` appended).
    #[arg(long, env = "TD3FD_REPLAY_WAL_DIR")]
    pub wal_dir: Option<PathBuf>,
    /// Damage in the log's last segment with intact records after it is corruption, not a torn
    /// tail: `refuse` to start (naming the segment, the offset and the records after it), or
    /// `truncate` — cut there and start, dropping those acknowledged records (their count is
    /// logged and exported as `td3fd_replay_wal_dropped_transitions`).
    #[arg(long, env = "TD3FD_REPLAY_WAL_RECOVERY", value_enum, default_value_t = crate::wal::WalRecovery::Refuse)]
    pub wal_recovery: crate::wal::WalRecovery,
    /// Most writer incarnations whose dedupe state is kept (least recently used forgotten first).
    #[arg(long, default_value_t = crate::buffer::MAX_WRITERS)]
    pub max_writers: usize,
    /// Seconds after which the dedupe state of a writer incarnation that stored nothing is
    /// forgotten (0 = never). A writer that comes back later starts a new incarnation; a batch
    /// whose ack it lost that long ago could then be stored twice.
    #[arg(long, default_value_t = 24 * 3600)]
    pub writer_idle_expiry_s: u64,
    /// Seconds between automatic snapshots (0 = only on request and at shutdown).
    #[arg(long, default_value_t = 300)]
    pub snapshot_interval_s: u64,
    /// Transitions held before any batch is sampled.
    #[arg(long, default_value_t = 128)]
    pub min_size_to_sample: usize,
    /// Batches per inserted transition (1 = one update per environment step; 0 = off).
    #[arg(long, env = "TD3FD_SAMPLES_PER_INSERT", default_value_t = 1.0)]
    pub samples_per_insert: f64,
    /// How far, in batches, sampling and inserting may drift apart.
    #[arg(long, default_value_t = 256.0)]
    pub error_buffer: f64,
    /// Actor inserts the learner takes no batch for at the start (TD3's warm-up,
    /// `learning_starts`): admitted without the ratio and not counted by it.
    #[arg(long, env = "TD3FD_UNCOUNTED_INSERTS", default_value_t = 0)]
    pub uncounted_inserts: u64,
    /// Rate-limited batches the learner draws in all (its reinforcement updates); once drawn,
    /// inserts are no longer held (absent = no end).
    #[arg(long, env = "TD3FD_SAMPLE_BUDGET")]
    pub sample_budget: Option<u64>,
    /// Seed of the sampler.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also accept inserts over iceoryx2 shared memory (same host) under this service name.
    #[arg(long, env = "TD3FD_ICEORYX2_SERVICE", num_args = 0..=1, default_missing_value = replay_client::shm::SERVICE_NAME)]
    pub iceoryx2: Option<String>,
    /// The cluster configuration file (td3fd.toml): its `[replay]` section sets these flags by
    /// their long names (`buffer_size = 50000`); flags and their environment variables win.
    #[arg(long, env = service_runtime::config::CONFIG_ENV)]
    pub config: Option<PathBuf>,
    /// Reflection and metrics without authentication.
    #[command(flatten)]
    pub open: proto::security::OpenArgs,
    /// Connection limits (streams per connection and in all, keepalive).
    #[command(flatten)]
    pub server_limits: proto::limits::ServerLimits,
    /// Longest a unary Sample may wait for the rate limiter, in seconds (a longer timeout_ms is
    /// refused with RESOURCE_EXHAUSTED).
    #[arg(long, default_value_t = 60, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_sample_wait_s: u64,
    /// MiB one SampleStream may hold in flight (batch_size × (prefetch + 1) transitions).
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_sample_stream_mib: u64,
    /// MiB all sampling calls together may hold in flight.
    #[arg(long, default_value_t = 1024, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_sample_mib: u64,
}

/// The section of the cluster file this service reads.
pub const CONFIG_SECTION: &str = "replay";

/// Runs the replay server until SIGTERM or Ctrl-C (logging is the caller's).
pub fn main(args: Args) -> Result<()> {
    tokio::runtime::Runtime::new()?.block_on(serve_args(args))
}

async fn serve_args(args: Args) -> Result<()> {
    // Held until the server has stopped: one server per snapshot and log (kill -9 frees it).
    let _locks = data_locks(&args)?;
    if let Some(name) = &args.iceoryx2 {
        anyhow::ensure!(!name.is_empty() && name.len() <= 255, "--iceoryx2: the service name must be 1 to 255 bytes, got {}", name.len());
    }
    let config = ReplayConfig {
        buffer_size: args.buffer_size,
        pin_demos: args.pin_demos,
        rate_limiter: RateLimiterConfig {
            min_size_to_sample: args.min_size_to_sample,
            samples_per_insert: args.samples_per_insert,
            error_buffer: args.error_buffer,
            uncounted_inserts: args.uncounted_inserts,
            sample_budget: args.sample_budget,
        },
        demos: args.demos,
        snapshot_path: args.snapshot,
        snapshot_interval: (args.snapshot_interval_s > 0).then(|| Duration::from_secs(args.snapshot_interval_s)),
        seed: args.seed,
        iceoryx2_service: args.iceoryx2,
        durability: args.durability,
        wal_dir: args.wal_dir,
        wal_recovery: args.wal_recovery,
        max_writers: args.max_writers,
        writer_idle_expiry: (args.writer_idle_expiry_s > 0).then(|| Duration::from_secs(args.writer_idle_expiry_s)),
        ..ReplayConfig::default()
    };
    let listener = tokio::net::TcpListener::bind(&args.addr).await.with_context(|| format!("binding {}", args.addr))?;
    let metrics = if args.metrics_addr.is_empty() {
        None
    } else {
        Some(tokio::net::TcpListener::bind(&args.metrics_addr).await.with_context(|| format!("binding {}", args.metrics_addr))?)
    };
    let limits = crate::ReplayLimits {
        server: args.server_limits,
        max_sample_wait: Duration::from_secs(args.max_sample_wait_s),
        max_sample_stream_bytes: args.max_sample_stream_mib * 1024 * 1024,
        max_sample_bytes: args.max_sample_mib * 1024 * 1024,
    };
    crate::run(listener, metrics, config, proto::security::ServerSecurity::from_env(&args.open)?, limits, service_runtime::shutdown_signal()).await
}

/// The locks of this server's data: `<snapshot>.lock` beside the snapshot (it covers the log
/// kept beside it), and `<wal dir>/LOCK` when `--wal-dir` puts the log elsewhere.
fn data_locks(args: &Args) -> Result<Vec<service_runtime::data_lock::DataLock>> {
    let mut locks = Vec::new();
    if let Some(snapshot) = &args.snapshot {
        let mut name = snapshot.file_name().unwrap_or_default().to_os_string();
        name.push(".lock");
        locks.push(service_runtime::data_lock::DataLock::acquire(&snapshot.with_file_name(name), &format!("the replay snapshot {}", snapshot.display()))?);
    }
    if let Some(dir) = args.wal_dir.as_ref().filter(|_| args.durability == Durability::Wal) {
        locks.push(service_runtime::data_lock::DataLock::acquire(&dir.join("LOCK"), &format!("the write-ahead log {}", dir.display()))?);
    }
    Ok(locks)
}
