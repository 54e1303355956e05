//! `td3fd`: the command line of the TD3fD cluster.
//!
//! ```text
//! td3fd record-demos --world world1 --episodes 10 --out demos.safetensors
//! td3fd eval --world world2 --policy expert --episodes 50 --markdown eval.md --json eval.json --plot traj.png
//! td3fd eval --suite --weights runs/train/policy.safetensors --markdown suite.md   # held-out layouts
//! td3fd export-scene --world rocks --out rocks.toml --obj rocks.obj
//! td3fd train --quick     # the local cluster: demonstrations, replay, learner, actors
//! td3fd status            # the learner's status (--json for scripts)
//! td3fd certs --out tls   # a local CA and a certificate for TLS/mTLS between the services
//! td3fd reproduce --seeds 3 --out results/   # the paper's experiments, resumable
//! td3fd replay-server | learner | actor   # one service (what `train` and the containers run)
//! ```

mod certs;
mod cluster;
mod plot;
mod profile;
mod reproduce;
mod suite;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use sim::policy::{EvalReport, run_episode};
use sim::{ClimbThenStraight, Demonstrations, Env, EnvConfig, Expert, Policy, StraightLine, World, WorldKind};
use tracing::info;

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
    RecordDemos(RecordDemos),
    /// Fly a policy for N episodes without noise and report the paper's evaluation table.
    Eval(Eval),
    /// Write a world as a scene file (TOML or JSON) and optionally as an OBJ mesh.
    ExportScene(ExportScene),
    /// Run the local cluster: demonstrations, replay server, learner and actors.
    Train(cluster::Train),
    /// The paper's experiments: BC, TD3fD and TD3 over seeds, every policy in every test world,
    /// Table II and Fig. 3 beside the paper's (resumable; `--plots-only` redraws).
    Reproduce(reproduce::Reproduce),
    /// Show the learner's status (phase, step, λ, losses, rates, episodes, actors).
    Status(cluster::Status),
    /// Make a local CA and a certificate for TLS/mTLS between all services (ca.crt, tls.crt,
    /// tls.key: a cert-manager Secret's layout).
    Certs(certs::Certs),
    /// Run the replay server (the `replay-server` binary's command).
    ReplayServer(replay_server::cli::Args),
    /// Run the learner (the `learner` binary's command).
    Learner(learner::cli::Args),
    /// Run one actor (the `actor` binary's command).
    Actor(actor::cli::Args),
}

/// Which world to fly in.
#[derive(Debug, Args)]
struct WorldArgs {
    /// Built-in world: world1, world2, rocks, neighborhood (the paper's), forest, walls or poles.
    #[arg(long, default_value = "world1", conflicts_with = "scene")]
    world: WorldKind,
    /// Seed the built-in world is generated from.
    #[arg(long, default_value_t = 0)]
    world_seed: u64,
    /// A scene file (TOML or JSON) instead of a built-in world.
    #[arg(long)]
    scene: Option<PathBuf>,
}

impl WorldArgs {
    fn load(&self) -> Result<World> {
        match &self.scene {
            Some(path) => Ok(World::load(path)?),
            None => Ok(World::generate(self.world, self.world_seed)),
        }
    }
}

#[derive(Debug, Args)]
struct RecordDemos {
    #[command(flatten)]
    world: WorldArgs,
    /// Episodes to fly (the paper: 10).
    #[arg(long, default_value_t = 10)]
    episodes: u64,
    /// Record across a pool of layouts instead of one: each episode flies the layout its seed
    /// draws from these layout seeds ("1..1001", "3,5,8..12"; never a reserved evaluation seed).
    #[arg(long, conflicts_with = "scene")]
    world_seeds: Option<String>,
    /// With --world-seeds: the kinds of the pool, comma-separated (default: --world).
    #[arg(long, requires = "world_seeds")]
    world_kinds: Option<String>,
    /// Domain randomisation of the expert's episodes (the actors' flags of the same names).
    #[command(flatten)]
    randomisation: actor::cli::RandomisationArgs,
    /// Seed of the first episode; episode k uses seed + k.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output file.
    #[arg(long, default_value = "demos.safetensors")]
    out: PathBuf,
    /// Keep an existing, readable output file instead of recording again (one-shot recorder
    /// containers rerun on every `docker compose up`).
    #[arg(long)]
    if_missing: bool,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum PolicyChoice {
    /// The 3DVFH*-style planner that records the demonstrations.
    Expert,
    /// Straight at the goal at take-off altitude (a baseline).
    StraightLine,
    /// Climb to 14 m, then straight at the goal (a baseline).
    ClimbThenStraight,
    /// Uniform random actions (what an untrained policy flies like).
    Random,
}

#[derive(Debug, Args)]
struct Eval {
    #[command(flatten)]
    world: WorldArgs,
    /// The policy to fly.
    #[arg(long, value_enum, default_value = "expert", conflicts_with = "weights")]
    policy: PolicyChoice,
    /// Fly a learned policy instead: the learner's `policy.safetensors` (in its run directory),
    /// or one of its `policies/*.safetensors`.
    #[arg(long)]
    weights: Option<PathBuf>,
    /// Name of the learned policy in the table and the plot (default: `learned (<path>)`).
    #[arg(long, requires = "weights")]
    label: Option<String>,
    /// Of a mixed policy (`ibrl`: an RL actor, the frozen imitation actor and a critic that
    /// chooses between them), fly the RL actor alone.
    #[arg(long, requires = "weights")]
    rl_actor_only: bool,
    /// Add the actors' exploration noise, N(0, σ) clipped to [-1, 1], to every action (seeded
    /// from --seed): how the policy's noisy twin flies the same episodes. 0 = none (the paper's
    /// evaluation).
    #[arg(long, default_value_t = 0.0)]
    action_noise_sigma: f64,
    /// Episodes (the paper: 50).
    #[arg(long, default_value_t = 50)]
    episodes: usize,
    /// Seed of the first episode (kept apart from the demonstration seeds by default).
    #[arg(long, default_value_t = EVAL_FIRST_SEED)]
    seed: u64,
    /// Write the report (summary and every episode) as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// Write the summary as a markdown table here.
    #[arg(long)]
    markdown: Option<PathBuf>,
    /// Write a top-down trajectory plot (PNG) here.
    #[arg(long, conflicts_with = "suite")]
    plot: Option<PathBuf>,
    /// Fly the held-out suite instead of one world: every suite kind (world2, forest, walls,
    /// poles) on 20 layouts no training pool may hold × 5 episodes, with the expert,
    /// straight-line and climb-then-straight beside the policy; --json and --markdown write it.
    #[arg(long, conflicts_with_all = ["scene", "action_noise_sigma"])]
    suite: bool,
    /// With --suite: fly the policy alone, without the three baselines.
    #[arg(long, requires = "suite")]
    no_baselines: bool,
    /// With --suite: worker threads (default: every core).
    #[arg(long, requires = "suite")]
    threads: Option<usize>,
    /// Domain randomisation of the episodes (the actors' flags of the same names; the obstacle
    /// variation needs a pool, so not here): how a policy copes with a noisier camera.
    #[command(flatten)]
    randomisation: actor::cli::RandomisationArgs,
}

#[derive(Debug, Args)]
struct ExportScene {
    #[command(flatten)]
    world: WorldArgs,
    /// Scene file to write (.toml or .json).
    #[arg(long)]
    out: PathBuf,
    /// Also write the obstacles and ground as a Wavefront OBJ mesh here.
    #[arg(long)]
    obj: Option<PathBuf>,
}

fn main() -> Result<()> {
    let cli = Cli::parse_from(with_service_section(std::env::args_os().collect())?);
    service_runtime::init_logging(cli.log_json);
    match cli.command {
        Command::RecordDemos(args) => record_demos(&args),
        Command::Eval(args) => eval(&args),
        Command::ExportScene(args) => export_scene(&args),
        Command::Train(args) => cluster::train(&args),
        Command::Status(args) => cluster::status(&args),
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

fn progress(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:30}] {pos}/{len} episodes, {elapsed} elapsed, eta {eta} {prefix}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

fn record_demos(args: &RecordDemos) -> Result<()> {
    if args.if_missing && args.out.exists() {
        let demos = Demonstrations::load(&args.out)
            .with_context(|| format!("{} exists but is not a demonstration file (delete it to record a new one)", args.out.display()))?;
        info!(path = %args.out.display(), transitions = demos.transitions.len(), "demonstrations already recorded");
        return Ok(());
    }
    let obstacles = args.randomisation.obstacles_for(args.world_seeds.is_some())?;
    let layouts = match &args.world_seeds {
        Some(seeds) => sim::suite::Layouts::pool(
            sim::suite::LayoutPool::from_lists(args.world_kinds.as_deref(), args.world.world, seeds).map_err(anyhow::Error::msg)?.with_variation(obstacles),
            0,
        ),
        None => sim::suite::Layouts::Fixed(Arc::new(args.world.load()?)),
    };
    record_demonstrations(layouts, args.randomisation.env_config()?, args.episodes, args.seed, &args.out)
}

/// Flies the expert for `episodes` episodes (seeds `first_seed`, `first_seed + 1`, …) in
/// environments configured by `env` with a progress bar and writes the demonstrations to
/// `path` (atomically, parent folders made).
pub(crate) fn record_demonstrations(mut layouts: sim::suite::Layouts, env: EnvConfig, episodes: u64, first_seed: u64, path: &Path) -> Result<()> {
    let mut expert = Expert::default();
    let seeds: Vec<u64> = (first_seed..first_seed + episodes).collect();
    let bar = progress(episodes, "recording");
    let mut successes = 0;
    let variation = match &layouts {
        sim::suite::Layouts::Pool { pool, .. } => *pool.variation(),
        sim::suite::Layouts::Fixed(_) => sim::ObstacleVariation::default(),
    };
    let mut demos = Demonstrations::record_layouts(&mut layouts, env, &mut expert, &seeds, |record| {
        successes += usize::from(record.outcome == sim::EpisodeOutcome::Success);
        bar.set_prefix(format!("({successes} successful)"));
        bar.inc(1);
    });
    bar.finish();
    if env.randomisation.is_active() {
        demos.metadata.insert("randomisation".into(), serde_json::to_string(&env.randomisation)?);
    }
    if variation.is_active() {
        demos.metadata.insert("obstacle_variation".into(), serde_json::to_string(&variation)?);
    }
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    demos.save(path)?;
    info!(path = %path.display(), world = demos.metadata["world"], episodes, transitions = demos.transitions.len(), successes, "demonstrations written");
    Ok(())
}

/// The first episode seed of `td3fd eval` and of the final evaluations (apart from the
/// demonstrations' 0… and the evaluations during training, 20 000…).
pub(crate) const EVAL_FIRST_SEED: u64 = 10_000;

/// This invocation as run records keep it: the program as `td3fd` (not the path it was started
/// from, which names a directory of one machine), then its arguments.
pub(crate) fn invocation() -> Vec<String> {
    std::iter::once("td3fd".to_string()).chain(std::env::args().skip(1)).collect()
}

/// Flies `policy` for `episodes` noiseless episodes from `first_seed` on, with a progress bar.
pub(crate) fn evaluate_policy(world: &Arc<World>, policy: &mut dyn Policy, episodes: usize, first_seed: u64) -> EvalReport {
    evaluate_policy_in(world, EnvConfig::default(), policy, episodes, first_seed)
}

/// [`evaluate_policy`] in environments configured by `config` (domain randomisation).
fn evaluate_policy_in(world: &Arc<World>, config: EnvConfig, policy: &mut dyn Policy, episodes: usize, first_seed: u64) -> EvalReport {
    let mut env = Env::new(world.clone(), config);
    let bar = progress(episodes as u64, "evaluating");
    let records = (0..episodes as u64)
        .map(|k| {
            let r = run_episode(&mut env, policy, first_seed + k, |_, _, _| {});
            bar.inc(1);
            r
        })
        .collect();
    bar.finish_and_clear();
    EvalReport::new(world.name(), policy.name(), records)
}

/// [`evaluate_policy`] for a learned policy file, shown as `label` (of a mixed policy, the RL
/// actor alone with `rl_actor_only`).
pub(crate) fn evaluate_weights(world: &Arc<World>, path: &Path, label: &str, rl_actor_only: bool, episodes: usize, first_seed: u64) -> Result<EvalReport> {
    let policy = policy::LoadedPolicy::from_file(path, tch::Device::Cpu)?;
    let policy = if rl_actor_only { policy.rl_actor_only() } else { policy };
    Ok(evaluate_policy(world, &mut policy::NetworkPolicy::new(policy, label), episodes, first_seed))
}

/// `td3fd eval --suite`.
fn eval_suite(args: &Eval) -> Result<()> {
    anyhow::ensure!(!args.randomisation.is_active()?, "--suite flies the held-out suite as defined, without domain randomisation");
    let policy: suite::PolicyFactory = match (&args.weights, args.policy) {
        (Some(path), _) => {
            let what = if args.rl_actor_only { "RL actor of " } else { "" };
            let label = args.label.clone().unwrap_or_else(|| format!("learned ({what}{})", path.display()));
            suite::learned(path, &label, args.rl_actor_only)?
        }
        (None, PolicyChoice::Expert) => suite::baselines().remove(0),
        (None, PolicyChoice::StraightLine) => suite::baselines().remove(1),
        (None, PolicyChoice::ClimbThenStraight) => suite::baselines().remove(2),
        (None, PolicyChoice::Random) => {
            let seed = args.seed;
            Arc::new(move || Box::new(sim::UniformRandom::new(seed)) as Box<dyn Policy>)
        }
    };
    let mut policies = vec![policy];
    if !args.no_baselines && args.weights.is_some() {
        policies.extend(suite::baselines());
    } else if !args.no_baselines {
        // A scripted policy was asked for: the others beside it, each once.
        let asked = policies[0]().name().to_string();
        policies.extend(suite::baselines().into_iter().filter(|make| make().name() != asked));
    }
    let threads = args.threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, usize::from)).max(1);
    let reports = suite::fly(&sim::suite::SuiteSpec::held_out(), &policies, threads);
    let table = suite::markdown(&reports);
    println!("{table}");
    if let Some(path) = &args.markdown {
        write(path, table.as_bytes())?;
    }
    if let Some(path) = &args.json {
        suite::write_json(&reports, path)?;
    }
    Ok(())
}

fn eval(args: &Eval) -> Result<()> {
    if args.suite {
        return eval_suite(args);
    }
    let world = Arc::new(args.world.load()?);
    let mut policy: Box<dyn Policy> = match (&args.weights, args.policy) {
        (Some(path), _) => {
            let loaded = policy::LoadedPolicy::from_file(path, tch::Device::Cpu)?;
            anyhow::ensure!(!args.rl_actor_only || loaded.is_mixed(), "--rl-actor-only: {} is not a mixed policy (it has no imitation actor)", path.display());
            let loaded = if args.rl_actor_only { loaded.rl_actor_only() } else { loaded };
            let what = if args.rl_actor_only { "RL actor of " } else { "" };
            Box::new(policy::NetworkPolicy::new(loaded, args.label.clone().unwrap_or_else(|| format!("learned ({what}{})", path.display()))))
        }
        (None, PolicyChoice::Expert) => Box::new(Expert::default()),
        (None, PolicyChoice::StraightLine) => Box::new(StraightLine),
        (None, PolicyChoice::ClimbThenStraight) => Box::new(ClimbThenStraight::default()),
        (None, PolicyChoice::Random) => Box::new(sim::UniformRandom::new(args.seed)),
    };
    anyhow::ensure!(args.action_noise_sigma.is_finite() && args.action_noise_sigma >= 0.0, "--action-noise-sigma must be ≥ 0, got {}", args.action_noise_sigma);
    if args.action_noise_sigma > 0.0 {
        policy = Box::new(NoisyPolicy::new(policy, args.action_noise_sigma, args.seed));
    }
    args.randomisation.obstacles_for(false)?;
    let report = evaluate_policy_in(&world, args.randomisation.env_config()?, policy.as_mut(), args.episodes, args.seed);
    let table = format!("{}\n{}\n", EvalReport::MARKDOWN_HEADER, report.markdown_row());
    println!("{table}");
    if let Some(path) = &args.markdown {
        write(path, table.as_bytes())?;
    }
    if let Some(path) = &args.json {
        let mut json = serde_json::to_value(&report)?;
        json["command"] = serde_json::Value::String(std::env::args().collect::<Vec<_>>().join(" "));
        write(path, serde_json::to_string_pretty(&json)?.as_bytes())?;
    }
    if let Some(path) = &args.plot {
        let title = format!("{} in {}: {:.0} % success over {} episodes", report.policy, report.world, report.success_rate * 100.0, report.episodes);
        plot::trajectories(&world, &report.records, &title, path)?;
        info!(path = %path.display(), "trajectory plot written");
    }
    Ok(())
}

/// A policy with the actors' Gaussian exploration noise on every action.
struct NoisyPolicy {
    inner: Box<dyn Policy>,
    sigma: f64,
    rng: rand_chacha::ChaCha8Rng,
    name: String,
}

impl NoisyPolicy {
    fn new(inner: Box<dyn Policy>, sigma: f64, seed: u64) -> NoisyPolicy {
        let name = format!("{} + noise σ {sigma}", inner.name());
        NoisyPolicy { inner, sigma, rng: rand::SeedableRng::seed_from_u64(seed), name }
    }
}

impl Policy for NoisyPolicy {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, env: &Env) {
        self.inner.reset(env);
    }

    fn act(&mut self, env: &Env, observation: &sim::Observation) -> sim::Action {
        sim::policy::add_exploration_noise(self.inner.act(env, observation), self.sigma, &mut self.rng)
    }
}

fn export_scene(args: &ExportScene) -> Result<()> {
    let world = args.world.load()?;
    world.save(&args.out)?;
    info!(path = %args.out.display(), obstacles = world.obstacles().len(), "scene written");
    if let Some(path) = &args.obj {
        let mut out = std::io::BufWriter::new(std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?);
        world.write_obj(&mut out).with_context(|| format!("writing {}", path.display()))?;
        info!(path = %path.display(), "mesh written");
    }
    Ok(())
}

fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}
