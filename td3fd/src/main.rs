//! The `td3fd` binary: parses the command line and hands it to the command's module of the
//! `td3fd` library (see its docs for every command).

use anyhow::Result;
use clap::{Parser, Subcommand};
use td3fd::{certs, demos, eval, export, reproduce, scene, status, train};

#[derive(Debug, Parser)]
#[command(name = "td3fd", version, about = "TD3 from demonstrations for depth-camera UAV obstacle avoidance")]
struct Cli {
    /// Log as JSON lines instead of text.
    #[arg(long, global = true)]
    log_json: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Fly the expert planner and write every transition to a demonstration file.
    RecordDemos(demos::RecordDemos),
    /// Fly a policy for N episodes without noise and report the paper's evaluation table.
    Eval(eval::Eval),
    /// Write a world as a scene file (TOML or JSON) and optionally as an OBJ mesh.
    ExportScene(scene::ExportScene),
    /// Write a trained policy as an ONNX model (opset 17) with its card, for the drone.
    Export(export::Export),
    /// Run the local cluster: demonstrations, replay server, learner and actors.
    Train(train::Train),
    /// The paper's experiments: BC, TD3fD and TD3 over seeds, every policy in every test world,
    /// Table II and Fig. 3 beside the paper's (resumable; `--plots-only` redraws).
    Reproduce(reproduce::Reproduce),
    /// Show the learner's status (phase, step, λ, losses, rates, episodes, actors).
    Status(status::Status),
    /// Make a local CA and one certificate per role (replay server, learner, actor, operator)
    /// for mTLS between the services, each in a cert-manager Secret's layout.
    Certs(certs::Certs),
    /// Run the replay server (the `replay-server` binary's command).
    ReplayServer(replay_server::cli::Args),
    /// Run the learner (the `learner` binary's command).
    Learner(learner::cli::Args),
    /// Run one actor (the `actor` binary's command).
    Actor(actor::cli::Args),
}

fn main() -> Result<()> {
    let cli = Cli::parse_from(with_service_section(std::env::args_os().collect())?);
    service_runtime::init_logging(cli.log_json);
    match cli.command {
        Command::RecordDemos(args) => demos::record_demos(&args),
        Command::Eval(args) => eval::eval(&args),
        Command::ExportScene(args) => scene::export_scene(&args),
        Command::Export(args) => export::export(&args),
        Command::Train(args) => train::train(&args),
        Command::Status(args) => status::status(&args),
        Command::Certs(args) => certs::certs(&args),
        Command::Reproduce(args) => reproduce::reproduce(&args),
        Command::ReplayServer(args) => replay_server::cli::main(args),
        Command::Learner(args) => learner::cli::main(args),
        Command::Actor(args) => actor::cli::main(args),
    }
}

/// `argv` of `td3fd replay-server …` or `td3fd actor …` with the service's section of the cluster
/// file it names put in as flags (`service_runtime::config::service_args`); other commands'
/// `argv` unchanged (the learner and `train` read the file themselves).
fn with_service_section(argv: Vec<std::ffi::OsString>) -> Result<Vec<std::ffi::OsString>> {
    use clap::CommandFactory;
    let Some(at) = argv.iter().skip(1).position(|a| !a.to_string_lossy().starts_with('-')).map(|i| i + 1) else {
        return Ok(argv);
    };
    let section = match argv[at].to_string_lossy().as_ref() {
        "replay-server" => replay_server::cli::CONFIG_SECTION,
        "actor" => actor::cli::CONFIG_SECTION,
        _ => return Ok(argv),
    };
    let name = argv[at].to_string_lossy().into_owned();
    let command = Cli::command();
    let sub = command.find_subcommand(&name).expect("a subcommand of td3fd").clone();
    service_runtime::config::service_args(&sub, argv, at + 1, section)
}
