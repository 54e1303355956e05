//! `replay-server`: the replay service as its own binary (containers); `td3fd replay-server` is
//! the same command.

use clap::Parser;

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
    let cli = Cli::parse();
    service_runtime::init_logging(cli.log_json);
    replay_server::cli::main(cli.args)
}
