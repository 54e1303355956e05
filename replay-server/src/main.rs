//! `replay-server`: the replay service as its own binary (containers); `td3fd replay-server` is
//! the same command.

use clap::{CommandFactory, Parser};

/// TD3fD replay server: gRPC and iceoryx2 intake from actors, sampling for the learner, snapshots.
#[derive(Debug, Parser)]
#[command(version)]
struct Cli {
    #[command(flatten)]
    args: replay_server::cli::Args,
    /// Log JSON lines.
    #[arg(long)]
    log_json: bool,
}

fn main() -> anyhow::Result<()> {
    // The cluster file's section first, as flags the command line and environment override.
    let args = service_runtime::config::service_args(&Cli::command(), std::env::args_os().collect(), 1, replay_server::cli::CONFIG_SECTION)?;
    let cli = Cli::parse_from(args);
    service_runtime::init_logging(cli.log_json);
    replay_server::cli::main(cli.args)
}
