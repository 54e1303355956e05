//! The learner's command line, shared by the `learner` binary and `td3fd learner`.

use std::path::PathBuf;

use anyhow::{Context, Result};

use crate::config::TrainConfig;
use crate::train::LearnerOptions;

/// TD3fD learner: trains on batches from the replay server and streams policy weights to actors.
#[derive(Debug, Clone, clap::Args)]
pub struct Args {
    /// gRPC address of the learner service.
    #[arg(long, env = "TD3FD_LEARNER_ADDR", default_value = "127.0.0.1:50052")]
    pub addr: String,
    /// Prometheus metrics address (`/metrics`); empty = off.
    #[arg(long, env = "TD3FD_LEARNER_METRICS_ADDR", default_value = "127.0.0.1:9152")]
    pub metrics_addr: String,
    /// Replay server URL.
    #[arg(long, env = "TD3FD_REPLAY_URL", default_value = "http://127.0.0.1:50051")]
    pub replay: String,
    /// Run directory: checkpoints (resumed at start), TensorBoard logs, config, latest policy.
    #[arg(long, env = "TD3FD_RUN_DIR", default_value = "runs/learner")]
    pub run_dir: PathBuf,
    /// The cluster configuration file (td3fd.toml): the learner reads its `[learner]` section;
    /// missing keys take the paper's defaults.
    #[arg(long, env = service_runtime::config::CONFIG_ENV)]
    pub config: Option<PathBuf>,
    /// Override one configuration key (`--set batch_size=64`); repeatable.
    /// From the environment: `TD3FD_LEARNER_SET="imitation_updates=500 batch_size=64"`.
    #[arg(long = "set", value_name = "KEY=VALUE", env = "TD3FD_LEARNER_SET", value_delimiter = ' ')]
    pub overrides: Vec<String>,
    /// Reflection and metrics without authentication.
    #[command(flatten)]
    pub open: proto::security::OpenArgs,
    /// Connection limits (streams per connection and in all, keepalive).
    #[command(flatten)]
    pub limits: proto::limits::ServerLimits,
}

/// Runs the learner until SIGTERM or Ctrl-C (logging is the caller's).
pub fn main(args: Args) -> Result<()> {
    // Before any thread starts (see the function).
    if !crate::memory::keep_freed_memory() {
        tracing::warn!("the C allocator refused the memory settings; updates will be slower");
    }
    tokio::runtime::Runtime::new()?.block_on(serve_args(args))
}

async fn serve_args(args: Args) -> Result<()> {
    let config = TrainConfig::load(args.config.as_deref(), &args.overrides)?;
    // Held until the learner has stopped: one learner per run directory (kill -9 frees it).
    let _lock =
        service_runtime::data_lock::DataLock::acquire(&args.run_dir.join("learner.lock"), &format!("the learner's run directory {}", args.run_dir.display()))?;
    let listener = tokio::net::TcpListener::bind(&args.addr).await.with_context(|| format!("binding {}", args.addr))?;
    let metrics = if args.metrics_addr.is_empty() {
        None
    } else {
        Some(tokio::net::TcpListener::bind(&args.metrics_addr).await.with_context(|| format!("binding {}", args.metrics_addr))?)
    };
    let options = LearnerOptions {
        config,
        replay_url: args.replay,
        security: proto::security::ServerSecurity::from_env(&args.open)?,
        credentials: proto::security::Credentials::from_env()?,
        limits: args.limits,
        run_dir: args.run_dir,
    };
    crate::train::run(listener, metrics, options, service_runtime::shutdown_signal()).await
}
