//! `td3fd train`: the whole cluster as local processes (the embedded default, no Docker).
//!
//! Records demonstrations when the file is missing, then starts `td3fd replay-server`,
//! `td3fd learner` and the actors as child processes of this one (same executable), shows the
//! learner's status as a live progress line, restarts actors that die, and when the learner's
//! schedule is finished evaluates the final policy without noise and writes the paper's table into
//! the run directory. Ctrl-C (or SIGTERM) stops the actors first (they flush), then the learner
//! (final checkpoint), then the replay server (final snapshot).
//!
//! Run directory: `config.toml`, `checkpoints/`, `tensorboard/` (+ `scalars.csv`),
//! `policy.safetensors`, `replay/snapshot.bin`, `logs/<process>.log`, `eval.md`, `eval.json`,
//! `trajectories.png`.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use learner::config::TrainConfig;
use proto::v1;
use sim::{Env, EnvConfig, World, WorldKind};
use tracing::{info, warn};

/// Budgets of `--quick`: every phase in a few minutes on a laptop CPU. λ decays over the whole
/// short reinforcement phase, so the policy keeps what imitation taught it.
const QUICK: [&str; 6] = ["imitation_updates=1000", "bc_decay_steps=1500", "total_timesteps=1500", "checkpoint_interval=250", "log_interval=20", "policy_broadcast_interval=25"];

#[derive(Debug, Args)]
pub(crate) struct Train {
    /// Training configuration (TOML); missing keys take the paper's defaults.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override one configuration key (`--set total_timesteps=20000`); repeatable, wins over
    /// `--quick` and the file.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    overrides: Vec<String>,
    /// Short budgets for a quick look (1 000 imitation updates, 1 500 env steps, 10 evaluation
    /// episodes) instead of the paper's.
    #[arg(long)]
    quick: bool,
    /// Run directory (default: runs/<unix time>).
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// World the actors fly in.
    #[arg(long, default_value = "world1")]
    world: WorldKind,
    /// Demonstration file; recorded with the expert when missing (default:
    /// runs/demos/<world>-<episodes>.safetensors).
    #[arg(long)]
    demos: Option<PathBuf>,
    /// Expert episodes to record when the demonstration file is missing (the paper: 10).
    #[arg(long)]
    demo_episodes: Option<u64>,
    /// Actors sending over gRPC.
    #[arg(long, default_value_t = 2)]
    actors: usize,
    /// Actors sending over iceoryx2 shared memory.
    #[arg(long, default_value_t = 0)]
    iceoryx2_actors: usize,
    /// Environments per actor.
    #[arg(long, default_value_t = 4)]
    envs: usize,
    /// Episodes of the final evaluation (the paper: 50).
    #[arg(long)]
    eval_episodes: Option<usize>,
    /// Replay server gRPC port on 127.0.0.1.
    #[arg(long, default_value_t = 50051)]
    replay_port: u16,
    /// Learner gRPC port on 127.0.0.1 (`td3fd status` asks here by default).
    #[arg(long, default_value_t = 50052)]
    learner_port: u16,
}

/// A child process of the cluster.
struct Proc {
    name: String,
    args: Vec<String>,
    child: Child,
    log: PathBuf,
    restarts: u32,
    next_restart: Instant,
}

impl Proc {
    fn spawn(name: &str, args: Vec<String>, logs: &Path) -> Result<Proc> {
        let log = logs.join(format!("{name}.log"));
        let child = spawn_child(&args, &log)?;
        Ok(Proc { name: name.to_string(), args, child, log, restarts: 0, next_restart: Instant::now() })
    }

    fn alive(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    fn terminate(&mut self, grace: Duration) {
        if !self.alive() {
            return;
        }
        let _ = Command::new("kill").args(["-TERM", &self.child.id().to_string()]).status();
        let deadline = Instant::now() + grace;
        while Instant::now() < deadline {
            if !self.alive() {
                return;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        info!(process = %self.name, "did not stop within its grace period; killing it");
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn spawn_child(args: &[String], log: &Path) -> Result<Child> {
    let exe = std::env::current_exe().context("locating the td3fd executable")?;
    let file = std::fs::File::options().create(true).append(true).open(log).with_context(|| format!("opening {}", log.display()))?;
    Command::new(exe)
        .args(args)
        .stdin(Stdio::null())
        .stdout(file.try_clone()?)
        .stderr(file)
        .env("RUST_LOG", std::env::var("RUST_LOG").unwrap_or_else(|_| "info".into()))
        .spawn()
        .with_context(|| format!("starting td3fd {}", args.join(" ")))
}

fn wait_for_port(port: u16, proc: &mut Proc) -> Result<()> {
    let deadline = Instant::now() + Duration::from_secs(120);
    while Instant::now() < deadline {
        if std::net::TcpStream::connect(("127.0.0.1", port)).is_ok() {
            return Ok(());
        }
        if !proc.alive() {
            bail!("{} exited during start-up; see {}", proc.name, proc.log.display());
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    bail!("{} did not listen on port {port} within 120 s; see {}", proc.name, proc.log.display())
}

/// The local cluster's learner threads on a machine with `cores`: all but one, at least one.
fn local_learner_threads(cores: usize) -> usize {
    cores.saturating_sub(1).max(1)
}

fn status_line(s: &v1::LearnerStatus) -> String {
    let e = s.episodes.unwrap_or_default();
    let success = if e.episodes > 0 { format!("{:.0} % of {}", 100.0 * e.success_rate, e.episodes) } else { "–".into() };
    format!(
        "{:<13} update {}/{}  λ {:.2}  env steps {}  success {}  {:.1} upd/s  {:.0} steps/s  policy v{}  actors {}",
        s.phase, s.update_step, s.total_updates_planned, s.bc_lambda, s.env_steps, success, s.updates_per_second, s.env_steps_per_second, s.policy_version, s.connected_actors
    )
}

pub(crate) fn train(args: &Train) -> Result<()> {
    let mut overrides: Vec<String> = if args.quick { QUICK.iter().map(|s| s.to_string()).collect() } else { Vec::new() };
    overrides.extend(args.overrides.iter().cloned());
    let mut config = TrainConfig::load(args.config.as_deref(), &overrides)?;
    if config.threads == 0 && config.device == "cpu" {
        // The replay server and the actors share this machine with the learner: libtorch's
        // default (every core) leaves its two-thread convolutions waiting at each barrier for a
        // core another process holds (2-core VM, imitation phase: 27–28 updates/s on 2 threads,
        // 34–35 on 1). The learner gets the cores less one.
        config.threads = local_learner_threads(std::thread::available_parallelism().map_or(1, usize::from));
        info!(threads = config.threads, "learner intra-op threads (set `threads` to choose)");
    }
    let run_dir = args.run_dir.clone().unwrap_or_else(|| PathBuf::from(format!("runs/{}", std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs()))));
    let logs = run_dir.join("logs");
    std::fs::create_dir_all(&logs).with_context(|| format!("creating {}", logs.display()))?;
    let config_path = run_dir.join("config.toml");
    std::fs::write(&config_path, config.to_toml())?;
    let world = Arc::new(World::generate(args.world, 0));
    let demo_episodes = args.demo_episodes.unwrap_or(10);
    let eval_episodes = args.eval_episodes.unwrap_or(if args.quick { 10 } else { 50 });
    info!(run_dir = %run_dir.display(), algorithm = config.algorithm.name(), world = args.world.name(), actors = args.actors, iceoryx2_actors = args.iceoryx2_actors, "starting the local cluster");

    let demos = args.demos.clone().unwrap_or_else(|| PathBuf::from(format!("runs/demos/{}-{demo_episodes}.safetensors", args.world.name())));
    if config.algorithm.uses_demonstrations() && !demos.exists() {
        crate::record_demonstrations(&world, demo_episodes, 0, &demos)?;
    }

    let stop = Arc::new(std::sync::atomic::AtomicBool::new(false));
    {
        let stop = stop.clone();
        let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
        std::thread::spawn(move || {
            rt.block_on(proto::serve::shutdown_signal());
            stop.store(true, std::sync::atomic::Ordering::SeqCst);
        });
    }

    let replay_url = format!("http://127.0.0.1:{}", args.replay_port);
    let learner_url = format!("http://127.0.0.1:{}", args.learner_port);
    // One iceoryx2 service per run, so two runs on one host do not share an intake.
    let shm_service = format!("td3fd/{}/intake", std::process::id());
    let mut replay_args: Vec<String> = vec![
        "replay-server".into(),
        "--addr".into(),
        format!("127.0.0.1:{}", args.replay_port),
        "--metrics-addr".into(),
        format!("127.0.0.1:{}", 9151 + args.replay_port.saturating_sub(50051)),
        "--buffer-size".into(),
        config.buffer_size.to_string(),
        "--samples-per-insert".into(),
        config.gradient_steps.to_string(),
        "--min-size-to-sample".into(),
        config.batch_size.to_string(),
        "--snapshot".into(),
        run_dir.join("replay/snapshot.bin").display().to_string(),
        "--iceoryx2".into(),
        shm_service.clone(),
    ];
    if config.algorithm.uses_demonstrations() {
        replay_args.extend(["--demos".into(), demos.display().to_string()]);
    }
    let mut replay = Proc::spawn("replay-server", replay_args, &logs)?;
    wait_for_port(args.replay_port, &mut replay)?;
    let learner_args = vec![
        "learner".into(),
        "--addr".into(),
        format!("127.0.0.1:{}", args.learner_port),
        "--metrics-addr".into(),
        format!("127.0.0.1:{}", 9152 + args.learner_port.saturating_sub(50052)),
        "--replay".into(),
        replay_url.clone(),
        "--run-dir".into(),
        run_dir.display().to_string(),
        "--config".into(),
        config_path.display().to_string(),
    ];
    let mut learner = Proc::spawn("learner", learner_args, &logs)?;
    if let Err(e) = wait_for_port(args.learner_port, &mut learner) {
        replay.terminate(Duration::from_secs(30));
        return Err(e);
    }
    let mut actors: Vec<Proc> = (0..args.actors + args.iceoryx2_actors)
        .map(|k| {
            let shm = k >= args.actors;
            let id = if shm { format!("actor-shm-{}", k - args.actors) } else { format!("actor-{k}") };
            let actor_args = vec![
                "actor".into(),
                "--id".into(),
                id.clone(),
                "--replay".into(),
                replay_url.clone(),
                "--learner".into(),
                learner_url.clone(),
                "--transport".into(),
                if shm { "iceoryx2".into() } else { "grpc".into() },
                "--iceoryx2-service".into(),
                shm_service.clone(),
                "--world".into(),
                args.world.name().into(),
                "--envs".into(),
                args.envs.to_string(),
                "--seed".into(),
                (config.seed.wrapping_mul(1000) + k as u64).to_string(),
                "--action-noise-sigma".into(),
                config.action_noise_sigma.to_string(),
            ];
            Proc::spawn(&id, actor_args, &logs)
        })
        .collect::<Result<_>>()?;
    eprintln!("td3fd: run directory {}; logs in {}; `td3fd status --learner {learner_url}` answers while it runs", run_dir.display(), logs.display());

    let bar = ProgressBar::new(config.planned_updates().max(1));
    bar.set_style(ProgressStyle::with_template("[{elapsed_precise}] [{bar:25}] {msg}").expect("template").progress_chars("=> "));
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let mut client = None;
    let mut last_line = Instant::now() - Duration::from_secs(60);
    let mut outcome: Result<bool> = Ok(false);
    while !stop.load(std::sync::atomic::Ordering::SeqCst) {
        std::thread::sleep(Duration::from_millis(500));
        if !replay.alive() || !learner.alive() {
            let dead = if replay.alive() { &learner } else { &replay };
            outcome = Err(anyhow::anyhow!("{} exited; see {}", dead.name, dead.log.display()));
            break;
        }
        for a in &mut actors {
            if !a.alive() && Instant::now() >= a.next_restart {
                a.restarts += 1;
                // Back off when an actor keeps dying: 1 s, 2 s, 4 s, … up to a minute.
                a.next_restart = Instant::now() + Duration::from_secs(1 << a.restarts.min(6));
                warn!(actor = %a.name, restarts = a.restarts, "actor exited; restarting it");
                match spawn_child(&a.args, &a.log) {
                    Ok(c) => a.child = c,
                    Err(e) => warn!(actor = %a.name, error = %e, "actor restart failed"),
                }
            }
        }
        let status = rt.block_on(async {
            if client.is_none() {
                client = proto::clients::learner(&learner_url, proto::auth::token_from_env().as_deref()).await.ok();
            }
            match client.as_mut() {
                Some(c) => c.status(v1::StatusRequest {}).await.map(|r| r.into_inner()).ok(),
                None => None,
            }
        });
        let Some(status) = status else {
            client = None;
            continue;
        };
        bar.set_length(status.total_updates_planned.max(1));
        bar.set_position(status.update_step);
        let line = status_line(&status);
        bar.set_message(line.clone());
        if bar.is_hidden() && last_line.elapsed() > Duration::from_secs(10) {
            eprintln!("td3fd: {line}");
            last_line = Instant::now();
        }
        if status.phase == "finished" {
            outcome = Ok(true);
            break;
        }
    }
    bar.finish_and_clear();
    // Close the status connection first: a server's graceful shutdown waits for open connections.
    drop(client);
    drop(rt);
    let finished = outcome.as_ref().is_ok_and(|f| *f);
    for a in &mut actors {
        let _ = Command::new("kill").args(["-TERM", &a.child.id().to_string()]).status();
    }
    // Stopped mid-run, actors flush what they stepped (the learner still samples, so the rate
    // limiter lets it in). After the last update nothing samples any more: what they still hold
    // is not needed, so they get a short grace.
    let grace = if finished { Duration::from_secs(5) } else { Duration::from_secs(40) };
    let deadline = Instant::now() + grace;
    for a in &mut actors {
        a.terminate(deadline.saturating_duration_since(Instant::now()));
    }
    learner.terminate(Duration::from_secs(60));
    replay.terminate(Duration::from_secs(60));
    let finished = finished && outcome?;
    if finished {
        evaluate(&world, &run_dir, eval_episodes)?;
    } else {
        eprintln!("td3fd: stopped; the run directory {} resumes with `td3fd train --run-dir {}`", run_dir.display(), run_dir.display());
    }
    Ok(())
}

fn evaluate(world: &Arc<World>, run_dir: &Path, episodes: usize) -> Result<()> {
    let policy = actor::LoadedPolicy::from_file(&run_dir.join("policy.safetensors"), tch::Device::Cpu)?;
    let mut policy = actor::NetworkPolicy::new(policy, "td3fd (learned)");
    let mut env = Env::new(world.clone(), EnvConfig::default());
    let bar = ProgressBar::new(episodes as u64);
    bar.set_message("final evaluation");
    let records = (0..episodes as u64)
        .map(|k| {
            let r = sim::policy::run_episode(&mut env, &mut policy, 10_000 + k, |_, _, _| {});
            bar.inc(1);
            r
        })
        .collect();
    bar.finish_and_clear();
    let report = sim::EvalReport::new(world.name(), "td3fd (learned)", records);
    let table = format!("{}\n{}\n", sim::EvalReport::MARKDOWN_HEADER, report.markdown_row());
    std::fs::write(run_dir.join("eval.md"), &table)?;
    std::fs::write(run_dir.join("eval.json"), serde_json::to_string_pretty(&report)?)?;
    let title = format!("learned policy in {}: {:.0} % success over {} episodes", report.world, report.success_rate * 100.0, report.episodes);
    crate::plot::trajectories(world, &report.records, &title, &run_dir.join("trajectories.png"))?;
    println!("{table}");
    eprintln!("td3fd: finished; evaluation in {}", run_dir.join("eval.md").display());
    Ok(())
}

#[derive(Debug, Args)]
pub(crate) struct Status {
    /// Learner URL.
    #[arg(long, env = "TD3FD_LEARNER_URL", default_value = "http://127.0.0.1:50052")]
    learner: String,
    /// Replay server URL: its buffer and intake are shown too (empty = leave them out).
    #[arg(long, env = "TD3FD_REPLAY_URL", default_value = "http://127.0.0.1:50051")]
    replay: String,
    /// Print the status message as JSON (the gRPC message's fields; the replay server's under
    /// "replay", null when it does not answer).
    #[arg(long)]
    json: bool,
}

pub(crate) fn status(args: &Status) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let token = proto::auth::token_from_env();
    let (s, replay) = rt.block_on(async {
        let mut c = proto::clients::learner(&args.learner, token.as_deref()).await.with_context(|| format!("no learner answers at {}", args.learner))?;
        let s = c.status(v1::StatusRequest {}).await.with_context(|| format!("status from {}", args.learner))?.into_inner();
        let replay = if args.replay.is_empty() { None } else { Some(replay_stats(&args.replay, token.as_deref()).await) };
        anyhow::Ok((s, replay))
    })?;
    if args.json {
        let mut value = status_json(&s);
        value["replay"] = match &replay {
            Some(Ok(r)) => replay_json(r),
            _ => serde_json::Value::Null,
        };
        println!("{}", serde_json::to_string_pretty(&value)?);
        return Ok(());
    }
    let e = s.episodes.unwrap_or_default();
    println!("phase            {} ({})", s.phase, s.algorithm);
    println!("update step      {} of {} planned", s.update_step, s.total_updates_planned);
    println!("env steps        {}", s.env_steps);
    println!("λ (BC weight)    {:.4}", s.bc_lambda);
    println!("losses           critic {:.4}  actor {:.4}  bc {:.4}  mean Q {:.3}", s.critic_loss, s.actor_loss, s.bc_loss, s.mean_q);
    println!("rates            {:.1} updates/s  {:.1} env steps/s", s.updates_per_second, s.env_steps_per_second);
    println!("policy version   {}", s.policy_version);
    println!(
        "episodes         {} in window (of {} total): success {:.1} %  crash {:.1} %  timeout {:.1} %  mean reward {:.2}",
        e.episodes,
        e.episodes_total,
        100.0 * e.success_rate,
        100.0 * e.crash_rate,
        100.0 * e.timeout_rate,
        e.mean_reward
    );
    println!("actors           {} connected", s.connected_actors);
    for a in &s.actors {
        println!("  {:<24} policy v{:<6} episodes {:<6}", a.actor_id, a.policy_version, a.episodes);
    }
    match replay {
        None => {}
        Some(Err(e)) => println!("replay           does not answer at {} ({e:#})", args.replay),
        Some(Ok(r)) => {
            let pinned = if r.demos_pinned { ", pinned" } else { "" };
            println!("replay           {} of {} transitions ({} demonstrations{pinned}), {:.0} bytes each", r.size, r.capacity, r.demos_held, r.bytes_per_transition);
            println!("  intake         {:.1} inserts/s from {} writers, {} from actors in all, {} duplicates dropped", r.insert_rate, r.connected_writers, r.actor_inserts_total, r.duplicates_total);
            println!("  sampling       {:.1} batches/s, {} in all", r.sample_rate, r.samples_total);
            if let Some(l) = &r.rate_limiter {
                let ratio = if l.samples_per_insert > 0.0 { format!("{} samples per insert ± {}", l.samples_per_insert, l.error_buffer) } else { "ratio off".to_string() };
                println!("  rate limiter   min size {}, {ratio}, can sample {}, can insert {}", l.min_size_to_sample, l.can_sample, l.can_insert);
            }
            if !r.rejects.is_empty() {
                let reasons: Vec<String> = r.rejects.iter().map(|x| format!("{} {}", x.count, x.reason)).collect();
                println!("  rejected       {}", reasons.join(", "));
            }
        }
    }
    Ok(())
}

async fn replay_stats(url: &str, token: Option<&str>) -> Result<v1::ReplayStats> {
    let mut c = proto::clients::replay(url, token).await?;
    Ok(c.stats(v1::StatsRequest {}).await?.into_inner())
}

fn replay_json(r: &v1::ReplayStats) -> serde_json::Value {
    serde_json::json!({
        "size": r.size, "capacity": r.capacity, "demos_held": r.demos_held, "demos_pinned": r.demos_pinned,
        "inserts_total": r.inserts_total, "actor_inserts_total": r.actor_inserts_total, "samples_total": r.samples_total,
        "duplicates_total": r.duplicates_total, "insert_rate": r.insert_rate, "sample_rate": r.sample_rate,
        "bytes_per_transition": r.bytes_per_transition, "connected_writers": r.connected_writers,
        "last_snapshot_unix_ms": r.last_snapshot_unix_ms,
        "rejects": r.rejects.iter().map(|x| serde_json::json!({"reason": x.reason, "count": x.count})).collect::<Vec<_>>(),
    })
}

fn status_json(s: &v1::LearnerStatus) -> serde_json::Value {
    let e = s.episodes.unwrap_or_default();
    serde_json::json!({
        "phase": s.phase, "algorithm": s.algorithm, "update_step": s.update_step, "env_steps": s.env_steps,
        "bc_lambda": s.bc_lambda, "critic_loss": s.critic_loss, "actor_loss": s.actor_loss, "bc_loss": s.bc_loss,
        "mean_q": s.mean_q, "updates_per_second": s.updates_per_second, "env_steps_per_second": s.env_steps_per_second,
        "policy_version": s.policy_version, "connected_actors": s.connected_actors, "total_updates_planned": s.total_updates_planned,
        "episodes": {"window": e.window, "episodes": e.episodes, "success_rate": e.success_rate, "crash_rate": e.crash_rate,
                     "timeout_rate": e.timeout_rate, "mean_reward": e.mean_reward, "episodes_total": e.episodes_total},
        "actors": s.actors.iter().map(|a| serde_json::json!({"actor_id": a.actor_id, "policy_version": a.policy_version, "episodes": a.episodes, "last_seen_unix_ms": a.last_seen_unix_ms})).collect::<Vec<_>>(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_local_learner_leaves_a_core_to_the_others() {
        assert_eq!([1, 2, 4, 16].map(local_learner_threads), [1, 1, 3, 15]);
    }
}
