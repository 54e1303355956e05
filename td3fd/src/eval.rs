//! `td3fd eval`: fly a policy (the expert, a scripted baseline or learned weights) in one world
//! or on the held-out suite, without noise unless asked, and report the paper's table.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::Result;
use clap::{Args, ValueEnum};
use sim::episode::{EvalReport, run_episode};
use sim::{ClimbThenStraight, Env, EnvConfig, Expert, Policy, StraightLine, World};
use tracing::info;

use crate::{WorldArgs, plot, progress, suite, write};

/// The policies `td3fd eval` flies without weights.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum PolicyChoice {
    /// The 3DVFH*-style planner that records the demonstrations.
    Expert,
    /// Straight at the goal at take-off altitude (a baseline).
    StraightLine,
    /// Climb to 14 m, then straight at the goal (a baseline).
    ClimbThenStraight,
    /// Uniform random actions (what an untrained policy flies like).
    Random,
}

/// `td3fd eval`.
#[derive(Debug, Args)]
pub struct Eval {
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

/// The first episode seed of `td3fd eval` and of the final evaluations (apart from the
/// demonstrations' 0… and the evaluations during training, 20 000…).
pub(crate) const EVAL_FIRST_SEED: u64 = 10_000;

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
    Ok(evaluate_policy(world, &mut learner::NetworkPolicy::new(policy, label), episodes, first_seed))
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

/// Flies the policy `args` name and prints (and writes) its report.
pub fn eval(args: &Eval) -> Result<()> {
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
            Box::new(learner::NetworkPolicy::new(loaded, args.label.clone().unwrap_or_else(|| format!("learned ({what}{})", path.display()))))
        }
        (None, PolicyChoice::Expert) => Box::new(Expert::default()),
        (None, PolicyChoice::StraightLine) => Box::new(StraightLine),
        (None, PolicyChoice::ClimbThenStraight) => Box::new(ClimbThenStraight::default()),
        (None, PolicyChoice::Random) => Box::new(sim::UniformRandom::new(args.seed)),
    };
    crate::check_action_noise("--action-noise-sigma", args.action_noise_sigma)?;
    if args.action_noise_sigma > 0.0 {
        policy = Box::new(sim::NoisyPolicy::new(policy, args.action_noise_sigma, args.seed));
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
        json["command"] = serde_json::Value::String(crate::run_record::invocation().join(" "));
        write(path, serde_json::to_string_pretty(&json)?.as_bytes())?;
    }
    if let Some(path) = &args.plot {
        let title = format!("{} in {}: {:.0} % success over {} episodes", report.policy, report.world, report.success_rate * 100.0, report.episodes);
        plot::trajectories(&world, &report.records, &title, path)?;
        info!(path = %path.display(), "trajectory plot written");
    }
    Ok(())
}
