//! `actor`: the actor as its own binary (containers); `td3fd actor` is the same command.

use clap::Parser;

/// TD3fD actor: flies simulated UAVs with the learner's latest policy and sends transitions to
/// the replay server.
#[derive(Debug, Parser)]
#[command(version)]
struct Cli {
    #[command(flatten)]
    args: actor::cli::Args,
    /// Log JSON lines.
    #[arg(long)]
    log_json: bool,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    service_runtime::init_logging(cli.log_json);
    actor::cli::main(cli.args)
}
