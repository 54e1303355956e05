//! `learner`: the learner service as its own binary (containers); `td3fd learner` is the same
//! command.

use clap::Parser;

/// TD3fD learner: trains on batches from the replay server and streams policy weights to actors.
#[derive(Debug, Parser)]
#[command(version)]
struct Cli {
    #[command(flatten)]
    args: learner::cli::Args,
    /// Log JSON lines.
    #[arg(long)]
    log_json: bool,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    service_runtime::init_logging(cli.log_json);
    learner::cli::main(cli.args)
}
