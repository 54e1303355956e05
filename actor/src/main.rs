//! `actor`: the actor as its own binary (containers); `td3fd actor` is the same command.

use clap::{CommandFactory, Parser};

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
    // The cluster file's section first, as flags the command line and environment override.
    let args = service_runtime::config::service_args(&Cli::command(), std::env::args_os().collect(), 1, actor::cli::CONFIG_SECTION)?;
    let cli = Cli::parse_from(args);
    service_runtime::init_logging(cli.log_json);
    actor::cli::main(cli.args)
}
