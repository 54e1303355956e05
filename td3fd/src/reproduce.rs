//! `td3fd reproduce`: the paper's experiments (Table II, Fig. 3) in one resumable command.
//!
//! For each seed and algorithm (`bc`, `td3fd`, `td3`) it runs `td3fd train` in its own run
//! directory under `--work` (checkpoints and replay snapshots: large), then evaluates the run's
//! final and best policies for `--eval-episodes` noiseless episodes in every test world, next to
//! the expert and the scripted baselines, and writes under `--out`:
//!
//! ```text
//! README.md                      the tables (paper beside ours), the targets, the runs, the machine
//! fig3.png                       noiseless evaluation during training: success and reward against
//!                                env steps, mean and min–max over seeds, TD3fD vs TD3, BC as a line
//! trajectories-<variant>-<run>-<world>.png   50 trajectories of each TD3fD run in world1 and world2
//! raw/baselines/<policy>-<world>.json        the expert's and the scripts' evaluations
//! raw/<variant>/experiment.json              the command and budgets of the variant
//! raw/<variant>/runs/<run>/                  run.json, config.toml, evaluations.jsonl,
//!                                            scalars.csv, policy.safetensors, best.safetensors
//! raw/<variant>/eval/<run>/<final|best>-<world>.json (+ .trajectories.csv for the plotted ones)
//! raw/suite/baselines/<policy>.json          the expert and the scripts on the held-out suite
//! raw/<variant>/suite/<run>.json             each final policy on the held-out suite
//! ```
//!
//! `--world-seeds` (and `--world-kinds`) train a variant on a pool of layouts instead of the
//! training world's layout 0, with the demonstrations recorded across the pool; the README's
//! "Held-out suite" table shows every variant's policies on layouts none of them trained on.
//!
//! It resumes where it stopped: a run with results in `raw/` is not trained again, a run
//! directory with a checkpoint is resumed by `td3fd train`, an evaluation already written is
//! not flown again. `--plots-only` rebuilds every table and figure from `raw/` alone.
//! `--variant <name> --set key=value` adds an ablation: its runs sit beside the paper's and get
//! rows of their own.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use serde::{Deserialize, Serialize};
use sim::episode::EpisodeRecord;
use sim::suite::SuiteReport;
use sim::{ClimbThenStraight, Expert, Policy, StraightLine, World, WorldKind};
use tracing::info;

/// The paper's Table II: (world, policy, average reward, success rate).
const PAPER_TABLE: [(&str, &str, f64, f64); 10] = [
    ("world1", "expert", 32.12, 0.96),
    ("world1", "bc", 10.08, 0.22),
    ("world1", "td3fd", 35.99, 0.90),
    ("world2", "expert", 33.02, 0.96),
    ("world2", "bc", 2.79, 0.16),
    ("world2", "td3fd", 28.98, 0.72),
    ("rocks", "bc", 5.95, 0.0),
    ("rocks", "td3fd", 56.92, 0.98),
    ("neighborhood", "bc", -10.62, 0.0),
    ("neighborhood", "td3fd", 34.67, 0.90),
];

/// The success TD3fD's final policies should reach in each test world, on the mean and on the
/// worst seed: the paper's figure or above it in every world.
const TD3FD_TARGETS: [(&str, f64); 4] = [("world1", 0.95), ("world2", 0.85), ("rocks", 0.98), ("neighborhood", 0.90)];

/// The scripted and classical policies evaluated beside the learned ones.
const BASELINES: [&str; 3] = ["expert", "straight-line", "climb-then-straight"];

/// `td3fd reproduce`.
#[derive(Debug, Args)]
pub struct Reproduce {
    /// Seeds per algorithm (0, 1, …).
    #[arg(long, default_value_t = 3)]
    seeds: u64,
    /// Algorithms to train, in this order for each seed.
    #[arg(long, value_delimiter = ',', default_value = "bc,td3fd,td3")]
    algorithms: Vec<String>,
    /// Results: tables, figures, raw data, small policy files (meant to be committed).
    #[arg(long, default_value = "results")]
    out: PathBuf,
    /// Run directories: checkpoints, replay snapshots, logs (large; not for a repository).
    #[arg(long, default_value = "runs/reproduce")]
    work: PathBuf,
    /// Name of this configuration; another name with `--set` makes an ablation beside it.
    #[arg(long, default_value = "paper")]
    variant: String,
    /// A configuration key for every run of the variant (`--set bc_weight=10`); repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// N_imitation (the paper: 5 000).
    #[arg(long, default_value_t = 5000)]
    imitation_updates: u64,
    /// Env steps of the reinforcement phase (the paper: 50 000).
    #[arg(long, default_value_t = 50_000)]
    total_timesteps: u64,
    /// TD3's random warm-up, env steps (the paper: 1 000).
    #[arg(long, default_value_t = 1000)]
    learning_starts: u64,
    /// N_decay (the paper: 5 000).
    #[arg(long, default_value_t = 5000)]
    bc_decay_steps: u64,
    /// Env steps between evaluations during training.
    #[arg(long, default_value_t = 2500)]
    eval_interval: u64,
    /// Episodes of each evaluation during training.
    #[arg(long, default_value_t = 20)]
    eval_episodes_during_training: usize,
    /// Episodes of each final evaluation (the paper: 50).
    #[arg(long, default_value_t = 50)]
    eval_episodes: usize,
    /// Expert episodes of the demonstrations (the paper: 10).
    #[arg(long, default_value_t = 10)]
    demo_episodes: u64,
    /// σ of Gaussian noise on the expert's actions while it records them (`train
    /// --demo-action-noise`; 0: none, the paper).
    #[arg(long, default_value_t = 0.0)]
    demo_action_noise: f64,
    /// Train on a pool of layouts (`[actor] world_seeds`, e.g. "1..1001") instead of the
    /// training world's layout 0; the demonstrations are recorded across the pool.
    #[arg(long)]
    world_seeds: Option<String>,
    /// With --world-seeds: the pool's kinds, comma-separated (default: the training world).
    #[arg(long, requires = "world_seeds")]
    world_kinds: Option<String>,
    /// Worlds every final policy is evaluated in (the first is the training world).
    #[arg(long, value_delimiter = ',', default_value = "world1,world2,rocks,neighborhood")]
    worlds: Vec<WorldKind>,
    /// Held-out layouts per kind of the suite every final policy flies (the suite: 20).
    #[arg(long, default_value_t = sim::suite::SUITE_LAYOUTS)]
    suite_layouts: u64,
    /// Episodes per held-out layout (the suite: 5).
    #[arg(long, default_value_t = sim::suite::SUITE_EPISODES_PER_LAYOUT)]
    suite_episodes: u64,
    /// Worlds whose 50 trajectories of each TD3fD run are plotted.
    #[arg(long, value_delimiter = ',', default_value = "world1,world2")]
    trajectory_worlds: Vec<WorldKind>,
    /// gRPC actors of each run, and environments per actor.
    #[arg(long, default_value_t = 2)]
    actors: usize,
    #[arg(long, default_value_t = 4)]
    envs: usize,
    /// Ports of each run's replay server and learner on 127.0.0.1.
    #[arg(long, default_value_t = 50061)]
    replay_port: u16,
    #[arg(long, default_value_t = 50062)]
    learner_port: u16,
    /// Only rebuild the tables and figures from `<out>/raw` (no training, no evaluation).
    #[arg(long)]
    plots_only: bool,
}

/// What `raw/<variant>/experiment.json` keeps of a variant.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct Experiment {
    variant: String,
    command: Vec<String>,
    commit: String,
    overrides: Vec<String>,
    algorithms: Vec<String>,
    seeds: u64,
    train_world: String,
    worlds: Vec<String>,
    eval_episodes: usize,
    /// The pool of layouts trained on (`None`: the training world's layout 0).
    #[serde(default)]
    world_seeds: Option<String>,
    #[serde(default)]
    world_kinds: Option<String>,
}

/// The summary fields of an evaluation file (a [`sim::EvalReport`] as JSON), read as f64: the
/// shortest decimal of `0.95_f32` is "0.95", and comparing against a target of 0.95 must not
/// fail on the f32's binary rounding.
#[derive(Debug, Clone, Deserialize)]
struct EvalSummary {
    world: String,
    episodes: usize,
    average_reward: f64,
    success_rate: f64,
    crash_rate: f64,
    timeout_rate: f64,
    records: Vec<EpisodeRecord>,
}

/// Trains, evaluates and reports what `args` ask for, resuming whatever is done.
pub fn reproduce(args: &Reproduce) -> Result<()> {
    for a in &args.algorithms {
        learner::config::TrainConfig::load(None, &[format!("algorithm={a}")]).with_context(|| format!("--algorithms: {a:?}"))?;
    }
    ensure_name(&args.variant)?;
    let Some(&train_world) = args.worlds.first() else { bail!("--worlds names no world") };
    if !args.plots_only {
        run_experiment(args, train_world)?;
    }
    report(&args.out)
}

fn ensure_name(name: &str) -> Result<()> {
    if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
        bail!("--variant {name:?}: use letters, digits, '-' and '_'");
    }
    Ok(())
}

fn run_experiment(args: &Reproduce, train_world: WorldKind) -> Result<()> {
    tch::set_num_threads(1);
    let raw = args.out.join("raw");
    let variant_dir = raw.join(&args.variant);
    std::fs::create_dir_all(&variant_dir).with_context(|| format!("creating {}", variant_dir.display()))?;
    let experiment = Experiment {
        variant: args.variant.clone(),
        command: crate::run_record::invocation(),
        commit: env!("TD3FD_COMMIT").into(),
        overrides: args.overrides.clone(),
        algorithms: args.algorithms.clone(),
        seeds: args.seeds,
        train_world: train_world.name().into(),
        worlds: args.worlds.iter().map(|w| w.name().to_string()).collect(),
        eval_episodes: args.eval_episodes,
        world_seeds: args.world_seeds.clone(),
        world_kinds: args.world_kinds.clone(),
    };
    let pool = match &args.world_seeds {
        Some(seeds) => Some(sim::suite::LayoutPool::from_lists(args.world_kinds.as_deref(), train_world, seeds).map_err(anyhow::Error::msg)?),
        None => None,
    };
    write_json(&variant_dir.join("experiment.json"), &experiment)?;
    let stop = crate::stop_on_signal()?;

    // The expert and the scripts, once for every variant.
    let mut jobs: Vec<EvalJob> = Vec::new();
    for world in &args.worlds {
        for name in BASELINES {
            jobs.push(EvalJob {
                policy: PolicySource::Baseline(name),
                label: name.into(),
                world: *world,
                out: raw.join("baselines").join(format!("{name}-{}.json", world.name())),
                trajectories: false,
            });
        }
    }
    run_evaluations(jobs, args.eval_episodes, &stop)?;
    let suite = raw.join("suite");
    let spec = sim::suite::SuiteSpec::held_out().with_size(args.suite_layouts, args.suite_episodes);
    for make in crate::suite::baselines() {
        let out = suite.join("baselines").join(format!("{}.json", make().name()));
        fly_suite(make, &spec, &out, &stop)?;
    }
    report(&args.out)?;

    // `--set actor.depth_noise=…` and the like randomise the expert's episodes too: their
    // demonstrations are a file of their own.
    let randomisation = actor::cli::RandomisationArgs::from_keys(|key| {
        let prefix = format!("actor.{key}=");
        let value = args.overrides.iter().rev().find_map(|o| o.strip_prefix(&prefix));
        value.map(|v| v.trim().parse::<f32>().with_context(|| format!("--set actor.{key}: {v:?} is not a number"))).transpose()
    })?;
    let obstacles = randomisation.obstacles_for(pool.is_some())?;
    let pool = pool.map(|pool| pool.with_variation(obstacles));
    let demo_stem = crate::train::demo_file_stem(pool.as_ref(), train_world, args.demo_episodes, &randomisation, args.demo_action_noise);
    let demos = args.work.join("demos").join(format!("{demo_stem}.safetensors"));
    let runs: Vec<(u64, &String)> = (0..args.seeds).flat_map(|seed| args.algorithms.iter().map(move |a| (seed, a))).collect();
    for (k, (seed, algorithm)) in runs.iter().enumerate() {
        let name = format!("{algorithm}-seed{seed}");
        let kept = variant_dir.join("runs").join(&name);
        let run_dir = args.work.join(&args.variant).join(&name);
        if !kept.join("eval.json").exists() {
            if stop.load(Ordering::SeqCst) {
                bail!("stopped; rerun the same command to go on");
            }
            eprintln!("td3fd reproduce: run {}/{}: {} {name} in {}", k + 1, runs.len(), args.variant, run_dir.display());
            train(args, train_world, algorithm, *seed, &run_dir, &demos, &stop)?;
            keep_run_files(&run_dir, &kept)?;
        }
        let mut jobs = Vec::new();
        let eval_dir = variant_dir.join("eval").join(&name);
        let mut policies = vec![("final", kept.join("policy.safetensors"))];
        if algorithm.as_str() != "bc" && kept.join("best.safetensors").exists() {
            policies.push(("best", kept.join("best.safetensors")));
        }
        for (which, path) in policies {
            for world in &args.worlds {
                let trajectories = algorithm.as_str() == "td3fd" && which == "final" && args.trajectory_worlds.contains(world);
                jobs.push(EvalJob {
                    policy: PolicySource::Weights(path.clone()),
                    label: format!("{algorithm} ({which})"),
                    world: *world,
                    out: eval_dir.join(format!("{which}-{}.json", world.name())),
                    trajectories,
                });
            }
        }
        run_evaluations(jobs, args.eval_episodes, &stop)?;
        let label = format!("{algorithm} (final)");
        fly_suite(
            crate::suite::learned(&kept.join("policy.safetensors"), &label, false)?,
            &spec,
            &variant_dir.join("suite").join(format!("{name}.json")),
            &stop,
        )?;
        report(&args.out)?;
    }
    Ok(())
}

/// Flies the held-out suite with the policy `make` builds into `out` (a [`SuiteReport`] as
/// JSON), unless it is there.
fn fly_suite(make: crate::suite::PolicyFactory, spec: &sim::suite::SuiteSpec, out: &Path, stop: &AtomicBool) -> Result<()> {
    let name = make().name().to_string();
    if out.exists() {
        return Ok(());
    }
    if stop.load(Ordering::SeqCst) {
        bail!("stopped; rerun the same command to go on");
    }
    eprintln!("td3fd reproduce: the held-out suite for {name} ({})", out.display());
    let threads = std::thread::available_parallelism().map_or(1, usize::from);
    let reports = crate::suite::fly(spec, &[make], threads);
    write_json(out, &reports[0])
}

/// `td3fd train` for one run, in a child process (this executable); resumes a run directory
/// that has a checkpoint. A stop request is passed on as SIGTERM (the run checkpoints).
fn train(args: &Reproduce, world: WorldKind, algorithm: &str, seed: u64, run_dir: &Path, demos: &Path, stop: &AtomicBool) -> Result<()> {
    let mut command = Command::new(std::env::current_exe().context("locating the td3fd executable")?);
    command.args(["train", "--run-dir"]).arg(run_dir).arg("--demos").arg(demos);
    command.args(["--world", world.name(), "--demo-episodes", &args.demo_episodes.to_string(), "--eval-episodes", &args.eval_episodes.to_string()]);
    command.args(["--demo-action-noise", &args.demo_action_noise.to_string()]);
    command.args([
        "--actors",
        &args.actors.to_string(),
        "--envs",
        &args.envs.to_string(),
        "--replay-port",
        &args.replay_port.to_string(),
        "--learner-port",
        &args.learner_port.to_string(),
    ]);
    // An experiment is watched with `td3fd status` and its results; no Prometheus ports to clash.
    command.args(["--replay-metrics-port", "0", "--learner-metrics-port", "0"]);
    let settings = [
        format!("algorithm={algorithm}"),
        format!("seed={seed}"),
        format!("imitation_updates={}", args.imitation_updates),
        format!("total_timesteps={}", args.total_timesteps),
        format!("learning_starts={}", args.learning_starts),
        format!("bc_decay_steps={}", args.bc_decay_steps),
        format!("eval_interval={}", args.eval_interval),
        format!("eval_episodes={}", args.eval_episodes_during_training),
    ];
    let pool = [("world_seeds", &args.world_seeds), ("world_kinds", &args.world_kinds)];
    let pool: Vec<String> = pool.iter().filter_map(|(key, v)| v.as_ref().map(|v| format!("actor.{key}={v}"))).collect();
    for s in settings.iter().chain(&pool).chain(&args.overrides) {
        command.args(["--set", s]);
    }
    let started = Instant::now();
    let mut child = command.spawn().context("starting td3fd train")?;
    let mut terminated = false;
    let status = loop {
        if let Some(status) = child.try_wait()? {
            break status;
        }
        if stop.load(Ordering::SeqCst) && !terminated {
            let _ = Command::new("kill").args(["-TERM", &child.id().to_string()]).status();
            terminated = true;
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    if terminated || stop.load(Ordering::SeqCst) {
        bail!("stopped during {}; rerun the same command to resume it", run_dir.display());
    }
    if !status.success() || !run_dir.join("eval.json").exists() {
        bail!("td3fd train failed for {} ({status}); its logs are in {}", run_dir.display(), run_dir.join("logs").display());
    }
    info!(run = %run_dir.display(), minutes = started.elapsed().as_secs_f64() / 60.0, "run finished");
    Ok(())
}

/// Copies the small files of a finished run into the results (`eval.json` last: it marks the
/// copy complete).
fn keep_run_files(run_dir: &Path, kept: &Path) -> Result<()> {
    std::fs::create_dir_all(kept).with_context(|| format!("creating {}", kept.display()))?;
    let files = [
        ("run.json", "run.json"),
        ("config.toml", "config.toml"),
        ("policy.safetensors", "policy.safetensors"),
        ("policies/best.safetensors", "best.safetensors"),
        ("policies/evaluations.jsonl", "evaluations.jsonl"),
        ("tensorboard/scalars.csv", "scalars.csv"),
        ("eval.md", "eval.md"),
        ("eval.json", "eval.json"),
    ];
    for (from, to) in files {
        let from = run_dir.join(from);
        if from.exists() {
            std::fs::copy(&from, kept.join(to)).with_context(|| format!("copying {}", from.display()))?;
        }
    }
    Ok(())
}

enum PolicySource {
    Baseline(&'static str),
    Weights(PathBuf),
}

struct EvalJob {
    policy: PolicySource,
    label: String,
    world: WorldKind,
    out: PathBuf,
    trajectories: bool,
}

/// Flies the jobs whose output is missing, on every core (each job its own environment and
/// network); each result is written as soon as it is done.
fn run_evaluations(jobs: Vec<EvalJob>, episodes: usize, stop: &AtomicBool) -> Result<()> {
    let jobs: Vec<EvalJob> = jobs.into_iter().filter(|j| !j.out.exists()).collect();
    if jobs.is_empty() {
        return Ok(());
    }
    eprintln!("td3fd reproduce: {} evaluations of {episodes} episodes", jobs.len());
    let queue = Mutex::new(jobs);
    let threads = std::thread::available_parallelism().map_or(1, usize::from);
    std::thread::scope(|scope| {
        let workers: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(|| -> Result<()> {
                    loop {
                        if stop.load(Ordering::SeqCst) {
                            bail!("stopped; rerun the same command to go on");
                        }
                        let Some(job) = queue.lock().expect("queue lock").pop() else { return Ok(()) };
                        evaluate_job(&job, episodes)?;
                    }
                })
            })
            .collect();
        workers.into_iter().try_for_each(|w| w.join().map_err(|_| anyhow::anyhow!("an evaluation thread panicked"))?)
    })
}

fn evaluate_job(job: &EvalJob, episodes: usize) -> Result<()> {
    let world = Arc::new(World::generate(job.world, 0));
    let mut policy: Box<dyn Policy> = match &job.policy {
        PolicySource::Baseline("expert") => Box::new(Expert::default()),
        PolicySource::Baseline("straight-line") => Box::new(StraightLine),
        PolicySource::Baseline(_) => Box::new(ClimbThenStraight::default()),
        PolicySource::Weights(path) => Box::new(learner::NetworkPolicy::new(policy::LoadedPolicy::from_file(path, tch::Device::Cpu)?, job.label.clone())),
    };
    let mut env = sim::Env::new(world, sim::EnvConfig::default());
    let report = sim::evaluate(&mut env, policy.as_mut(), crate::eval::EVAL_FIRST_SEED, episodes);
    if job.trajectories {
        write_trajectories(&trajectories_path(&job.out), &report.records)?;
    }
    write_json(&job.out, &report)?;
    info!(policy = %job.label, world = %report.world, success_rate = report.success_rate, out = %job.out.display(), "evaluated");
    Ok(())
}

fn trajectories_path(eval_json: &Path) -> PathBuf {
    eval_json.with_extension("trajectories.csv")
}

/// One row per position: `episode,x,y,z` (metres, centimetre precision).
fn write_trajectories(path: &Path, records: &[EpisodeRecord]) -> Result<()> {
    let mut text = String::from("episode,x,y,z\n");
    for (k, r) in records.iter().enumerate() {
        for p in &r.trajectory {
            text.push_str(&format!("{k},{:.2},{:.2},{:.2}\n", p.x, p.y, p.z));
        }
    }
    sim::files::write_atomic(path, text.as_bytes()).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn read_trajectories(path: &Path, records: &mut [EpisodeRecord]) -> Result<()> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    for (n, line) in text.lines().enumerate().skip(1) {
        let cells: Vec<&str> = line.split(',').collect();
        let parsed = (|| -> Option<(usize, [f32; 3])> {
            Some((cells.first()?.parse().ok()?, [cells.get(1)?.parse().ok()?, cells.get(2)?.parse().ok()?, cells.get(3)?.parse().ok()?]))
        })();
        let Some((k, [x, y, z])) = parsed else { bail!("{} line {}: not `episode,x,y,z`", path.display(), n + 1) };
        let Some(r) = records.get_mut(k) else { bail!("{} line {}: episode {k} is not in the evaluation", path.display(), n + 1) };
        r.trajectory.push(sim::math::Vec3::new(x, y, z));
    }
    Ok(())
}

fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    sim::files::write_atomic(path, serde_json::to_string_pretty(value)?.as_bytes()).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_slice(&bytes).with_context(|| format!("{} is not what td3fd reproduce writes", path.display()))
}

/// Everything `report` reads from `raw/`.
struct Raw {
    /// (policy, world) → evaluation.
    baselines: BTreeMap<(String, String), EvalSummary>,
    /// The expert and the scripts on the held-out suite.
    suite_baselines: Vec<SuiteReport>,
    variants: Vec<VariantData>,
}

struct VariantData {
    experiment: Experiment,
    runs: Vec<RunData>,
    /// Run name → its final policy on the held-out suite.
    suites: BTreeMap<String, SuiteReport>,
}

struct RunData {
    name: String,
    algorithm: String,
    seed: u64,
    /// `run.json` of the run.
    record: serde_json::Value,
    evaluations: Vec<learner::evaluation::Evaluation>,
    /// (final|best, world) → evaluation.
    evals: BTreeMap<(String, String), EvalSummary>,
    eval_dir: PathBuf,
}

fn read_raw(out: &Path) -> Result<Raw> {
    let raw = out.join("raw");
    let mut baselines = BTreeMap::new();
    for entry in list(&raw.join("baselines"))? {
        if entry.extension().is_some_and(|e| e == "json") {
            let e: EvalSummary = read_json(&entry)?;
            let stem = entry.file_stem().unwrap_or_default().to_string_lossy().to_string();
            let policy = stem.strip_suffix(&format!("-{}", e.world)).unwrap_or(&stem).to_string();
            baselines.insert((policy, e.world.clone()), e);
        }
    }
    let mut variants = Vec::new();
    for dir in list(&raw)?.into_iter().filter(|d| d.join("experiment.json").exists()) {
        let experiment: Experiment = read_json(&dir.join("experiment.json"))?;
        let mut runs = Vec::new();
        for run in list(&dir.join("runs"))?.into_iter().filter(|r| r.join("eval.json").exists()) {
            let name = run.file_name().unwrap_or_default().to_string_lossy().to_string();
            let Some((algorithm, seed)) = name.rsplit_once("-seed").and_then(|(a, s)| Some((a.to_string(), s.parse::<u64>().ok()?))) else { continue };
            let record: serde_json::Value = read_json(&run.join("run.json")).unwrap_or(serde_json::Value::Null);
            let evaluations = learner::evaluation::read_log_file(&run.join("evaluations.jsonl"))?;
            let eval_dir = dir.join("eval").join(&name);
            let mut evals = BTreeMap::new();
            for file in list(&eval_dir)?.into_iter().filter(|f| f.to_string_lossy().ends_with(".json")) {
                let e: EvalSummary = read_json(&file)?;
                let stem = file.file_stem().unwrap_or_default().to_string_lossy().to_string();
                let which = stem.split('-').next().unwrap_or_default().to_string();
                evals.insert((which, e.world.clone()), e);
            }
            runs.push(RunData { name, algorithm, seed, record, evaluations, evals, eval_dir });
        }
        runs.sort_by(|a, b| (a.seed, &a.algorithm).cmp(&(b.seed, &b.algorithm)));
        let mut suites = BTreeMap::new();
        for file in list(&dir.join("suite"))?.into_iter().filter(|f| f.extension().is_some_and(|e| e == "json")) {
            let name = file.file_stem().unwrap_or_default().to_string_lossy().to_string();
            suites.insert(name, read_json::<SuiteReport>(&file)?);
        }
        variants.push(VariantData { experiment, runs, suites });
    }
    let mut suite_baselines = Vec::new();
    for file in list(&raw.join("suite").join("baselines"))?.into_iter().filter(|f| f.extension().is_some_and(|e| e == "json")) {
        suite_baselines.push(read_json::<SuiteReport>(&file)?);
    }
    // In the order of BASELINES.
    suite_baselines.sort_by_key(|r| BASELINES.iter().position(|b| *b == r.policy).unwrap_or(usize::MAX));
    // The paper's configuration first, then the ablations by name.
    variants.sort_by_key(|v| (v.experiment.variant != "paper", v.experiment.variant.clone()));
    Ok(Raw { baselines, suite_baselines, variants })
}

/// The entries of a folder, sorted; a missing folder is empty.
fn list(dir: &Path) -> Result<Vec<PathBuf>> {
    match std::fs::read_dir(dir) {
        Ok(entries) => {
            let mut v: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).collect();
            v.sort();
            Ok(v)
        }
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(Vec::new()),
        Err(e) => Err(e).with_context(|| format!("listing {}", dir.display())),
    }
}

/// Mean, sample standard deviation, min and max.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Spread {
    pub(crate) mean: f64,
    pub(crate) sd: f64,
    pub(crate) min: f64,
    pub(crate) max: f64,
    pub(crate) n: usize,
}

impl Spread {
    fn of(values: &[f64]) -> Option<Spread> {
        let n = values.len();
        if n == 0 {
            return None;
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        let sd = if n > 1 { (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt() } else { 0.0 };
        let min = values.iter().copied().fold(f64::INFINITY, f64::min);
        let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        Some(Spread { mean, sd, min, max, n })
    }

    fn percent(&self) -> String {
        if self.n > 1 { format!("{:.0} ± {:.0} %", 100.0 * self.mean, 100.0 * self.sd) } else { format!("{:.0} %", 100.0 * self.mean) }
    }

    fn reward(&self) -> String {
        if self.n > 1 { format!("{:.2} ± {:.2}", self.mean, self.sd) } else { format!("{:.2}", self.mean) }
    }
}

/// Writes `README.md`, `fig3.png` and the trajectory plots from `raw/`.
pub(crate) fn report(out: &Path) -> Result<()> {
    let raw = read_raw(out)?;
    let mut md = String::new();
    md.push_str("# Reproducing the paper: results\n\n");
    md.push_str("Generated by `td3fd reproduce` from `raw/` (rebuild with `td3fd reproduce --plots-only --out <this folder>`); do not edit by hand.\n");
    md.push_str("Every learned policy is evaluated without noise for the same fixed episode seeds (10 000 on) as the expert and the scripts.\n");
    if out.join("ANALYSIS.md").exists() {
        md.push_str("The analysis of these numbers, and of every miss, is in [ANALYSIS.md](ANALYSIS.md).\n");
    }
    let worlds = test_worlds(&raw);
    md.push_str(&table_ii(&raw, &worlds));
    md.push_str(&targets(&raw, &worlds));
    md.push_str(&suite_table(&raw));
    md.push_str(&curve_figures(&raw, out)?);
    md.push_str(&trajectory_plots(&raw, out)?);
    md.push_str(&runs_table(&raw));
    sim::files::write_atomic(&out.join("README.md"), md.as_bytes()).with_context(|| format!("writing {}", out.join("README.md").display()))?;
    eprintln!("td3fd reproduce: results in {}", out.join("README.md").display());
    Ok(())
}

/// The test worlds of every variant, in the order they first appear (the baselines' when no
/// variant has run).
fn test_worlds(raw: &Raw) -> Vec<String> {
    let mut w: Vec<String> = raw.variants.iter().flat_map(|v| v.experiment.worlds.clone()).collect();
    if w.is_empty() {
        w = raw.baselines.keys().map(|(_, w)| w.clone()).collect();
    }
    let mut seen = Vec::new();
    for x in w {
        if !seen.contains(&x) {
            seen.push(x);
        }
    }
    seen
}

/// Table II: every policy in every test world beside the paper's figures.
fn table_ii(raw: &Raw, worlds: &[String]) -> String {
    let mut md = String::new();
    md.push_str("\n## Table II, side by side\n\n");
    md.push_str("Success, crash and timeout: mean ± sample standard deviation over seeds, and the worst seed. Paper: 50 episodes, one policy.\n\n");
    md.push_str("| world | policy | seeds | paper: avg reward | paper: success | avg reward | success | worst seed | crash | timeout |\n|---|---|---|---|---|---|---|---|---|---|\n");
    for world in worlds {
        for name in BASELINES {
            if let Some(e) = raw.baselines.get(&(name.to_string(), world.clone())) {
                let (pr, ps) = paper(world, name);
                md.push_str(&format!(
                    "| {world} | {name} | – | {pr} | {ps} | {:.2} | {:.0} % | – | {:.0} % | {:.0} % |\n",
                    e.average_reward,
                    100.0 * e.success_rate,
                    100.0 * e.crash_rate,
                    100.0 * e.timeout_rate
                ));
            }
        }
        for v in &raw.variants {
            for algorithm in algorithms_of(v) {
                for which in ["final", "best"] {
                    let evals: Vec<&EvalSummary> =
                        v.runs.iter().filter(|r| r.algorithm == algorithm).filter_map(|r| r.evals.get(&(which.to_string(), world.clone()))).collect();
                    if evals.is_empty() || (algorithm == "bc" && which == "best") {
                        continue;
                    }
                    let s = |f: fn(&EvalSummary) -> f64| Spread::of(&evals.iter().map(|e| f(e)).collect::<Vec<_>>()).expect("evaluations");
                    let success = s(|e| e.success_rate);
                    let (pr, ps) = if v.experiment.variant == "paper" && which == "final" { paper(world, &algorithm) } else { ("–".into(), "–".into()) };
                    let label = if v.experiment.variant == "paper" {
                        format!("{algorithm} ({which})")
                    } else {
                        format!("{algorithm} ({which}), {}", v.experiment.variant)
                    };
                    md.push_str(&format!(
                        "| {world} | {label} | {} | {pr} | {ps} | {} | {} | {:.0} % | {} | {} |\n",
                        success.n,
                        s(|e| e.average_reward).reward(),
                        success.percent(),
                        100.0 * success.min,
                        s(|e| e.crash_rate).percent(),
                        s(|e| e.timeout_rate).percent()
                    ));
                }
            }
        }
    }
    md
}

/// Fig. 3 (the paper variant's curves of every algorithm) and each ablation's TD3fD curve beside
/// the paper recipe's, drawn into `out`; the markdown that shows them.
fn curve_figures(raw: &Raw, out: &Path) -> Result<String> {
    let mut md = String::new();
    if let Some(paper_variant) = raw.variants.iter().find(|v| v.experiment.variant == "paper").or(raw.variants.first()) {
        let title = format!("noiseless evaluation in {} during training (mean and min-max over seeds)", paper_variant.experiment.train_world);
        let lines: Vec<(&VariantData, &str)> = ["td3fd", "td3", "bc"].into_iter().map(|a| (paper_variant, a)).collect();
        if curves(&lines, raw, &title, &out.join("fig3.png"))? {
            md.push_str("\n## Fig. 3: noiseless evaluation during training\n\n![success and reward against env steps](fig3.png)\n\n");
            md.push_str(&format!(
                "Each point: {} fixed-seed episodes in the training world without noise; line: mean over seeds, band: min–max. BC has no env steps: its one evaluation is a line.\n",
                paper_variant.runs.iter().flat_map(|r| r.evaluations.first()).map(|e| e.episodes).next().unwrap_or(0)
            ));
        }
    }
    // Each ablation's TD3fD curve beside the paper's recipe.
    let paper_variant = raw.variants.iter().find(|v| v.experiment.variant == "paper");
    for v in raw.variants.iter().filter(|v| v.experiment.variant != "paper" && v.runs.iter().any(|r| !r.evaluations.is_empty())) {
        let mut lines: Vec<(&VariantData, &str)> = paper_variant.map(|p| (p, "td3fd")).into_iter().collect();
        lines.extend(algorithms_of(v).iter().filter_map(|a| ["td3fd", "td3", "bc"].into_iter().find(|k| k == a)).map(|a| (v, a)));
        let file = format!("fig3-{}.png", v.experiment.variant);
        // What sets the variant apart: its keys, and its pool of layouts when it trains on one.
        let mut settings = v.experiment.overrides.clone();
        if let Some(seeds) = &v.experiment.world_seeds {
            let kinds = v.experiment.world_kinds.clone().unwrap_or_else(|| v.experiment.train_world.clone());
            settings.insert(0, format!("pool of {kinds} × layouts {seeds}"));
        }
        let settings = settings.join(", ");
        let title = format!("ablation {}: {settings}", v.experiment.variant);
        if curves(&lines, raw, &title, &out.join(&file))? {
            md.push_str(&format!("\n### Ablation `{}` ({settings})\n\n![{} against the paper's recipe]({file})\n", v.experiment.variant, v.experiment.variant));
        }
    }
    Ok(md)
}

/// A top-down plot of every evaluation that kept its trajectories, drawn into `out`; the list.
fn trajectory_plots(raw: &Raw, out: &Path) -> Result<String> {
    let mut md = String::new();
    let mut plots = Vec::new();
    for v in &raw.variants {
        for r in &v.runs {
            for ((which, world), e) in &r.evals {
                let csv = trajectories_path(&r.eval_dir.join(format!("{which}-{world}.json")));
                if !csv.exists() {
                    continue;
                }
                let mut records = e.records.clone();
                read_trajectories(&csv, &mut records)?;
                let file = format!("trajectories-{}-{}-{world}.png", v.experiment.variant, r.name);
                let kind: WorldKind = world.parse()?;
                let title =
                    format!("{} {which}, {}: {world}, {:.0} % success over {} episodes", r.name, v.experiment.variant, 100.0 * e.success_rate, e.episodes);
                crate::plot::trajectories(&World::generate(kind, 0), &records, &title, &out.join(&file))?;
                plots.push(file);
            }
        }
    }
    if !plots.is_empty() {
        md.push_str("\n## Trajectories\n\nTop-down, 50 noiseless episodes each: green success, red crash, orange timeout.\n\n");
        for p in &plots {
            md.push_str(&format!("- [{p}]({p})\n"));
        }
    }
    Ok(md)
}

fn algorithms_of(v: &VariantData) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for a in v.experiment.algorithms.iter().chain(v.runs.iter().map(|r| &r.algorithm)) {
        if !out.contains(a) {
            out.push(a.clone());
        }
    }
    out
}

fn paper(world: &str, policy: &str) -> (String, String) {
    PAPER_TABLE
        .iter()
        .find(|(w, p, _, _)| *w == world && *p == policy)
        .map_or(("–".into(), "–".into()), |(_, _, r, s)| (format!("{r:.2}"), format!("{:.0} %", 100.0 * s)))
}

/// The targets, each checked against the data ("met" / "missed", mean and worst seed).
fn targets(raw: &Raw, worlds: &[String]) -> String {
    let mut md = String::from("\n## Targets\n\n| target | measured | |\n|---|---|---|\n");
    let Some(v) = raw.variants.iter().find(|v| v.experiment.variant == "paper") else { return String::new() };
    let success = |algorithm: &str, which: &str, world: &str| {
        Spread::of(
            &v.runs
                .iter()
                .filter(|r| r.algorithm == algorithm)
                .filter_map(|r| r.evals.get(&(which.to_string(), world.to_string())))
                .map(|e| e.success_rate)
                .collect::<Vec<_>>(),
        )
    };
    let verdict = |ok: bool| if ok { "met" } else { "**missed**" };
    for (world, target) in TD3FD_TARGETS.iter().filter(|(w, _)| worlds.iter().any(|x| x == w)) {
        for which in ["final", "best"] {
            if let Some(s) = success("td3fd", which, world) {
                md.push_str(&format!(
                    "| TD3fD ({which}) ≥ {:.0} % success in {world} | mean {:.0} %, worst seed {:.0} % ({} seeds) | {} |\n",
                    100.0 * target,
                    100.0 * s.mean,
                    100.0 * s.min,
                    s.n,
                    verdict(s.mean >= *target && s.min >= *target)
                ));
            }
        }
    }
    if let (Some(s), Some(c)) = (success("td3fd", "final", "world2"), raw.baselines.get(&("climb-then-straight".to_string(), "world2".to_string()))) {
        md.push_str(&format!(
            "| TD3fD (final) above climb-then-straight in world2 | {:.0} % (worst {:.0} %) vs {:.0} % | {} |\n",
            100.0 * s.mean,
            100.0 * s.min,
            100.0 * c.success_rate,
            verdict(s.min > c.success_rate)
        ));
    }
    if let (Some(t), Some(b)) = (success("td3fd", "final", "world1"), success("bc", "final", "world1")) {
        md.push_str(&format!("| BC below TD3fD (world1) | BC {:.0} % vs TD3fD {:.0} % | {} |\n", 100.0 * b.mean, 100.0 * t.mean, verdict(b.mean < t.mean)));
    }
    if let Some(s) = success("td3fd", "final", "world1") {
        md.push_str(&format!(
            "| TD3fD (final) worst seed within 5 points of its best (world1) | {:.0}–{:.0} % | {} |\n",
            100.0 * s.min,
            100.0 * s.max,
            verdict(s.max - s.min <= 0.05 + 1e-9)
        ));
    }
    let (fd, td3) = (curve(v, "td3fd", |e| e.success_rate), curve(v, "td3", |e| e.success_rate));
    let shared: Vec<(u64, f64, f64)> = fd.iter().filter_map(|(x, a)| td3.iter().find(|(y, _)| y == x).map(|(_, b)| (*x, a.mean, b.mean))).collect();
    if !shared.is_empty() {
        let below: Vec<String> = shared.iter().filter(|(_, a, b)| a <= b).map(|(x, a, b)| format!("{x} ({:.0} vs {:.0} %)", 100.0 * a, 100.0 * b)).collect();
        let measured = if below.is_empty() { format!("above at all {} points", shared.len()) } else { format!("not above at {}", below.join(", ")) };
        md.push_str(&format!("| TD3fD's mean evaluation curve above TD3's at every point | {measured} | {} |\n", verdict(below.is_empty())));
    }
    md
}

/// The held-out suite: success per kind and overall of every final policy (mean over seeds and
/// the worst seed) beside the expert and the scripts.
fn suite_table(raw: &Raw) -> String {
    let Some(spec) = raw.suite_baselines.first().map(|r| &r.spec).or_else(|| raw.variants.iter().flat_map(|v| v.suites.values()).map(|r| &r.spec).next())
    else {
        return String::new();
    };
    let kinds: Vec<&str> = spec.kinds.iter().map(|k| k.name()).collect();
    let mut md = format!(
        "\n## Held-out suite\n\nEvery kind on {} layouts that no training run may draw (layout seeds {}…{}) × {} noiseless \
         episodes from fixed seeds: success, mean over seeds (worst seed); the scripts' and the expert's with their 95 % Wilson \
         interval. `td3fd eval --suite --weights <policy>` flies it for any policy.\n\n\
         | policy | trained on | seeds | {} | overall | worst seed, overall |\n|---|---|---|{}---|---|\n",
        spec.layout_seeds.len(),
        spec.layout_seeds.first().unwrap_or(&0),
        spec.layout_seeds.last().unwrap_or(&0),
        spec.episodes_per_layout,
        kinds.join(" | "),
        "---|".repeat(kinds.len())
    );
    for r in &raw.suite_baselines {
        let cells: Vec<String> = r.kinds.iter().map(|(_, o)| o.success.shown()).collect();
        md.push_str(&format!("| {} | – | – | {} | {} | – |\n", r.policy, cells.join(" | "), r.overall.success.shown()));
    }
    for v in &raw.variants {
        let trained_on = match &v.experiment.world_seeds {
            Some(seeds) => format!("pool: {} × layouts {seeds}", v.experiment.world_kinds.clone().unwrap_or_else(|| v.experiment.train_world.clone())),
            None => format!("{} layout 0", v.experiment.train_world),
        };
        for algorithm in algorithms_of(v) {
            let reports: Vec<&SuiteReport> = v.runs.iter().filter(|r| r.algorithm == algorithm).filter_map(|r| v.suites.get(&r.name)).collect();
            if reports.is_empty() {
                continue;
            }
            let cell = |rates: Vec<f64>| Spread::of(&rates).map_or("–".into(), |s| format!("{:.0} % ({:.0})", 100.0 * s.mean, 100.0 * s.min));
            let cells: Vec<String> =
                (0..kinds.len()).map(|k| cell(reports.iter().filter_map(|r| r.kinds.get(k)).map(|(_, o)| o.success.rate).collect())).collect();
            let overall = Spread::of(&reports.iter().map(|r| r.overall.success.rate).collect::<Vec<_>>()).expect("reports");
            let label = if v.experiment.variant == "paper" { algorithm.clone() } else { format!("{algorithm}, {}", v.experiment.variant) };
            md.push_str(&format!(
                "| {label} | {trained_on} | {} | {} | {:.0} % | {:.0} % |\n",
                reports.len(),
                cells.join(" | "),
                100.0 * overall.mean,
                100.0 * overall.min
            ));
        }
    }
    md
}

/// (env-step point, spread over the seeds that evaluated it) for one algorithm.
fn curve(v: &VariantData, algorithm: &str, value: fn(&learner::evaluation::Evaluation) -> f64) -> Vec<(u64, Spread)> {
    let mut points: BTreeMap<u64, Vec<f64>> = BTreeMap::new();
    for r in v.runs.iter().filter(|r| r.algorithm == algorithm) {
        for e in &r.evaluations {
            points.entry(e.env_steps).or_default().push(value(e));
        }
    }
    points.into_iter().filter_map(|(x, vals)| Spread::of(&vals).map(|s| (x, s))).collect()
}

/// Fig. 3: success rate and mean reward of the evaluations during training of each
/// `(variant, algorithm)` in `lines`; `false` when there is nothing to draw yet.
fn curves(lines: &[(&VariantData, &str)], raw: &Raw, title: &str, path: &Path) -> Result<bool> {
    let panels: [(&str, fn(&learner::evaluation::Evaluation) -> f64); 2] =
        [("success rate (%)", |e| 100.0 * e.success_rate), ("mean episode reward", |e| e.mean_reward)];
    let series: Vec<(String, Vec<Vec<(u64, Spread)>>)> = lines
        .iter()
        .map(|(v, a)| {
            let seeds = v.runs.iter().filter(|r| r.algorithm == *a).count();
            let variant = if v.experiment.variant == "paper" { String::new() } else { format!(", {}", v.experiment.variant) };
            (format!("{a}{variant} ({seeds} seed{})", if seeds == 1 { "" } else { "s" }), panels.iter().map(|(_, f)| curve(v, a, *f)).collect())
        })
        .collect();
    if series.iter().all(|(_, p)| p[0].is_empty()) {
        return Ok(false);
    }
    let world = lines.first().map_or(String::new(), |(v, _)| v.experiment.train_world.clone());
    let expert =
        raw.baselines.get(&("expert".to_string(), world)).map(|e| (format!("expert ({} episodes)", e.episodes), [100.0 * e.success_rate, e.average_reward]));
    crate::plot::learning_curves(path, title, &panels.map(|(name, _)| name), &series, expert.as_ref().map(|(l, r)| (l.as_str(), *r)))?;
    Ok(true)
}

/// The runs: seed, wall-clock, commit, command.
fn runs_table(raw: &Raw) -> String {
    let mut md = String::from("\n## Runs\n\n| variant | run | wall-clock | sessions | commit | host, cores |\n|---|---|---|---|---|---|\n");
    for v in &raw.variants {
        for r in &v.runs {
            let sessions = r.record["sessions"].as_array().cloned().unwrap_or_default();
            let last = sessions.last().cloned().unwrap_or(serde_json::Value::Null);
            let minutes = r.record["wall_clock_s"].as_f64().map_or("–".into(), |s| format!("{:.0} min {:.0} s", (s / 60.0).floor(), s % 60.0));
            md.push_str(&format!(
                "| {} | {} | {minutes} | {} | {} | {}, {} |\n",
                v.experiment.variant,
                r.name,
                sessions.len(),
                last["commit"].as_str().unwrap_or("–"),
                last["host"].as_str().unwrap_or("–"),
                last["cores"].as_u64().unwrap_or(0)
            ));
        }
        md.push_str(&format!(
            "\nVariant `{}`: `{}`; seeds {} (runs are seeded 0…{}; `seed` reaches the learner, the actors, the replay sampler and the evaluation seeds).\n",
            v.experiment.variant,
            v.experiment.command.join(" "),
            v.experiment.seeds,
            v.experiment.seeds.saturating_sub(1)
        ));
        if !v.experiment.overrides.is_empty() {
            md.push_str(&format!("Its settings beyond the paper's: `{}`.\n", v.experiment.overrides.join("`, `")));
        }
    }
    let machines: Vec<String> = {
        let mut m: Vec<String> = Vec::new();
        for s in raw.variants.iter().flat_map(|v| &v.runs).flat_map(|r| r.record["sessions"].as_array().cloned().unwrap_or_default()) {
            let line =
                format!("{} ({} logical cores, {})", s["host"].as_str().unwrap_or("?"), s["cores"].as_u64().unwrap_or(0), s["machine"].as_str().unwrap_or("?"));
            if !m.contains(&line) {
                m.push(line);
            }
        }
        m
    };
    if !machines.is_empty() {
        md.push_str(&format!("\nMachines the runs ran on: {}.\n", machines.join("; ")));
    }
    md
}
