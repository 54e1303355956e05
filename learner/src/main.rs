//! `learner`: parses arguments and the training configuration, installs signal handling and
//! calls [`learner::train::run`].

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Parser;
use learner::config::TrainConfig;
use learner::train::LearnerOptions;

/// TD3fD learner: trains on batches from the replay server and streams policy weights to actors.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// gRPC address of the learner service.
    #[arg(long, env = "TD3FD_LEARNER_ADDR", default_value = "127.0.0.1:50052")]
    addr: String,
    /// Prometheus metrics address (`/metrics`); empty = off.
    #[arg(long, env = "TD3FD_LEARNER_METRICS_ADDR", default_value = "127.0.0.1:9152")]
    metrics_addr: String,
    /// Replay server URL.
    #[arg(long, env = "TD3FD_REPLAY_URL", default_value = "http://127.0.0.1:50051")]
    replay: String,
    /// Run directory: checkpoints (resumed at start), TensorBoard logs, config, latest policy.
    #[arg(long, env = "TD3FD_RUN_DIR", default_value = "runs/learner")]
    run_dir: PathBuf,
    /// Training configuration (TOML); missing keys take the paper's defaults.
    #[arg(long, env = "TD3FD_CONFIG")]
    config: Option<PathBuf>,
    /// Override one configuration key (`--set batch_size=64`); repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// Log JSON lines.
    #[arg(long)]
    log_json: bool,
}

#[tokio::main]
async fn main() -> Result<()> {
    let args = Args::parse();
    proto::serve::init_logging(args.log_json);
    let config = TrainConfig::load(args.config.as_deref(), &args.overrides)?;
    let listener = tokio::net::TcpListener::bind(&args.addr).await.with_context(|| format!("binding {}", args.addr))?;
    let metrics = if args.metrics_addr.is_empty() {
        None
    } else {
        Some(tokio::net::TcpListener::bind(&args.metrics_addr).await.with_context(|| format!("binding {}", args.metrics_addr))?)
    };
    let options = LearnerOptions { config, replay_url: args.replay, token: proto::auth::token_from_env(), run_dir: args.run_dir };
    learner::train::run(listener, metrics, options, proto::serve::shutdown_signal()).await
}
