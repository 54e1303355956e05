//! `td3fd status`: the learner's and the replay server's state, as a table or JSON, and the live
//! line `td3fd train` shows.

use anyhow::{Context, Result};
use clap::Args;
use proto::v1;

pub(crate) fn status_line(s: &v1::LearnerStatus) -> String {
    let e = s.episodes.unwrap_or_default();
    let success = if e.episodes > 0 { format!("{:.0} % of {}", 100.0 * e.success_rate, e.episodes) } else { "–".into() };
    let eval = s.last_evaluation.as_ref().map_or(String::new(), |e| format!("  eval {:.0} % @{}", 100.0 * e.success_rate, e.env_steps));
    format!(
        "{:<13} update {}/{}  λ {:.2}  env steps {}  success {}{eval}  {:.1} upd/s  {:.0} steps/s  policy v{}  actors {}",
        s.phase,
        s.update_step,
        s.total_updates_planned,
        s.bc_lambda,
        s.env_steps,
        success,
        s.updates_per_second,
        s.env_steps_per_second,
        s.policy_version,
        s.connected_actors
    )
}

/// `td3fd status`.
#[derive(Debug, Args)]
pub struct Status {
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

/// Prints the learner's (and the replay server's) status once, as a table or JSON.
pub fn status(args: &Status) -> Result<()> {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let credentials = proto::security::Credentials::from_env()?;
    let (s, replay) = rt.block_on(async {
        let mut c = proto::clients::learner(&args.learner, &credentials).await.with_context(|| format!("no learner answers at {}", args.learner))?;
        let s = c.status(v1::StatusRequest {}).await.with_context(|| format!("status from {}", args.learner))?.into_inner();
        let replay = if args.replay.is_empty() { None } else { Some(replay_stats(&args.replay, &credentials).await) };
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
    let evaluation = |e: &v1::Evaluation| {
        format!(
            "at {} env steps ({} updates): success {:.0} %  crash {:.0} %  timeout {:.0} %  mean reward {:.2} over {} episodes, {}",
            e.env_steps,
            e.update_step,
            100.0 * e.success_rate,
            100.0 * e.crash_rate,
            100.0 * e.timeout_rate,
            e.mean_reward,
            e.episodes,
            e.policy
        )
    };
    match (&s.last_evaluation, &s.best_evaluation) {
        (Some(last), best) => {
            println!("evaluation       {}", evaluation(last));
            if let Some(best) = best.as_ref().filter(|b| b.env_steps != last.env_steps) {
                println!("  best           {}", evaluation(best));
            }
            if s.evaluations_pending > 0 {
                println!("  pending        {}", s.evaluations_pending);
            }
        }
        (None, _) => println!("evaluation       none yet{}", if s.evaluations_pending > 0 { " (one running)" } else { "" }),
    }
    if s.skipped_updates > 0 {
        println!("skipped          {} gradient steps (non-finite loss or gradient; networks left as they were)", s.skipped_updates);
    }
    println!("actors           {} connected", s.connected_actors);
    for a in &s.actors {
        println!("  {:<24} policy v{:<6} episodes {:<6}", a.actor_id, a.policy_version, a.episodes);
    }
    match replay {
        None => {}
        Some(Err(e)) => println!("replay           does not answer at {} ({e:#})", args.replay),
        Some(Ok(r)) => {
            let pinned = if r.demos_pinned { ", pinned" } else { "" };
            println!(
                "replay           {} of {} transitions ({} demonstrations{pinned}), {:.0} bytes each",
                r.size, r.capacity, r.demos_held, r.bytes_per_transition
            );
            println!(
                "  intake         {:.1} inserts/s from {} writers, {} from actors in all, {} duplicates dropped",
                r.insert_rate, r.connected_writers, r.actor_inserts_total, r.duplicates_total
            );
            println!("  sampling       {:.1} batches/s, {} in all", r.sample_rate, r.samples_total);
            let durability = match r.durability.as_str() {
                "wal" => format!("acks once in the synced write-ahead log (record {}, {} batches in {} syncs)", r.wal_lsn, r.wal_records, r.wal_syncs),
                "snapshot" => "acks once in memory; a crash loses what came after the last snapshot".to_string(),
                "memory" => "acks once in memory; no snapshot, nothing survives a restart".to_string(),
                other => other.to_string(),
            };
            println!("  durability     {durability}; {} writer incarnations known", r.writers);
            if let Some(l) = &r.rate_limiter {
                let ratio = if l.samples_per_insert > 0.0 {
                    format!("{} samples per insert ± {}", l.samples_per_insert, l.error_buffer)
                } else {
                    "ratio off".to_string()
                };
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

async fn replay_stats(url: &str, credentials: &proto::security::Credentials) -> Result<v1::ReplayStats> {
    let mut c = proto::clients::replay(url, credentials).await?;
    Ok(c.stats(v1::StatsRequest {}).await?.into_inner())
}

fn replay_json(r: &v1::ReplayStats) -> serde_json::Value {
    serde_json::json!({
        "size": r.size, "capacity": r.capacity, "demos_held": r.demos_held, "demos_pinned": r.demos_pinned,
        "inserts_total": r.inserts_total, "actor_inserts_total": r.actor_inserts_total, "samples_total": r.samples_total,
        "duplicates_total": r.duplicates_total, "insert_rate": r.insert_rate, "sample_rate": r.sample_rate,
        "bytes_per_transition": r.bytes_per_transition, "connected_writers": r.connected_writers,
        "last_snapshot_unix_ms": r.last_snapshot_unix_ms,
        "durability": r.durability, "wal_lsn": r.wal_lsn, "wal_records": r.wal_records, "wal_bytes": r.wal_bytes, "wal_syncs": r.wal_syncs,
        "writers": r.writers,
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
        "last_evaluation": s.last_evaluation.as_ref().map(evaluation_json), "best_evaluation": s.best_evaluation.as_ref().map(evaluation_json),
        "evaluations": s.evaluations, "evaluations_pending": s.evaluations_pending, "skipped_updates": s.skipped_updates,
        "actors": s.actors.iter().map(|a| serde_json::json!({"actor_id": a.actor_id, "policy_version": a.policy_version, "episodes": a.episodes, "last_seen_unix_ms": a.last_seen_unix_ms})).collect::<Vec<_>>(),
    })
}

fn evaluation_json(e: &v1::Evaluation) -> serde_json::Value {
    serde_json::json!({
        "env_steps": e.env_steps, "actual_env_steps": e.actual_env_steps, "update_step": e.update_step, "episodes": e.episodes,
        "success_rate": e.success_rate, "crash_rate": e.crash_rate, "timeout_rate": e.timeout_rate, "mean_reward": e.mean_reward, "policy": e.policy,
    })
}
