//! The whole loop as local processes of the `td3fd` binary on 127.0.0.1, with small budgets:
//! demonstrations → imitation → reinforcement with two gRPC actors and one iceoryx2 actor;
//! phases advance, actors act on new policy versions, every transition an actor counts as
//! acknowledged is counted by the replay server; a SIGKILLed actor does not stop training and,
//! restarted, rejoins.

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use proto::v1;

const TD3FD: &str = env!("CARGO_BIN_EXE_td3fd");

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// A child that is killed if the test fails.
struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn spawn(args: &[&str], log: &Path) -> Proc {
    let file = std::fs::File::create(log).unwrap();
    Proc(Command::new(TD3FD).args(args).env("RUST_LOG", "info").stdout(Stdio::piped()).stderr(file).spawn().unwrap())
}

fn sigterm(p: &mut Proc) -> String {
    assert!(Command::new("kill").args(["-TERM", &p.0.id().to_string()]).status().unwrap().success());
    let mut out = String::new();
    std::io::Read::read_to_string(p.0.stdout.as_mut().unwrap(), &mut out).unwrap();
    let status = p.0.wait().unwrap();
    assert!(status.success(), "exit status {status}");
    out
}

async fn learner_status(url: &str) -> Option<v1::LearnerStatus> {
    let mut c = proto::clients::learner(url, None).await.ok()?;
    c.status(v1::StatusRequest {}).await.ok().map(|r| r.into_inner())
}

async fn replay_stats(url: &str) -> v1::ReplayStats {
    proto::clients::replay(url, None).await.unwrap().stats(v1::StatsRequest {}).await.unwrap().into_inner()
}

async fn wait_for(url: &str, what: &str, done: impl Fn(&v1::LearnerStatus) -> bool) -> v1::LearnerStatus {
    let deadline = Instant::now() + Duration::from_secs(300);
    let mut last = None;
    while Instant::now() < deadline {
        if let Some(s) = learner_status(url).await {
            if done(&s) {
                return s;
            }
            last = Some(s);
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    panic!("timed out waiting for {what}; last status {last:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn demonstrations_imitation_reinforcement_with_grpc_and_iceoryx2_actors() {
    let dir = tempfile::tempdir().unwrap();
    let d = |name: &str| dir.path().join(name).display().to_string();
    let status = Command::new(TD3FD).args(["record-demos", "--episodes", "2", "--out", &d("demos.safetensors")]).status().unwrap();
    assert!(status.success());

    let (replay_port, learner_port) = (free_port(), free_port());
    let replay_url = format!("http://127.0.0.1:{replay_port}");
    let learner_url = format!("http://127.0.0.1:{learner_port}");
    let shm = format!("td3fd-test/{}/intake", std::process::id());
    let replay_addr = format!("127.0.0.1:{replay_port}");
    let _replay = spawn(
        &["replay-server", "--addr", &replay_addr, "--metrics-addr", "", "--demos", &d("demos.safetensors"), "--iceoryx2", &shm, "--min-size-to-sample", "32", "--snapshot-interval-s", "0",
          // The limiter would pace the actors to the learner (one update per env step): off here,
          // so that shutdown flushes are not held back by a learner sharing two cores with four
          // processes.
          "--samples-per-insert", "0"],
        &dir.path().join("replay.log"),
    );
    let learner_addr = format!("127.0.0.1:{learner_port}");
    let run_dir = d("run");
    let learner_args = [
        "learner", "--addr", &learner_addr, "--metrics-addr", "", "--replay", &replay_url, "--run-dir", &run_dir,
        "--set", "imitation_updates=40", "--set", "batch_size=32", "--set", "policy_broadcast_interval=5",
        "--set", "bc_decay_steps=300", "--set", "total_timesteps=1000000", "--set", "threads=1", "--set", "log_interval=10", "--set", "eval_interval=0",
    ];
    let _learner = spawn(&learner_args, &dir.path().join("learner.log"));

    // Imitation runs with no actor; reinforcement starts with the first broadcast.
    let s = wait_for(&learner_url, "the reinforcement phase", |s| s.phase == "reinforcement").await;
    assert!(s.update_step >= 40 && s.policy_version >= 1 && s.env_steps == 0, "{s:?}");

    let actor = |id: &str, transport: &str| -> Proc {
        spawn(
            &["actor", "--id", id, "--replay", &replay_url, "--learner", &learner_url, "--transport", transport, "--iceoryx2-service", &shm, "--envs", "2", "--batch-transitions", "16"],
            &dir.path().join(format!("{id}.log")),
        )
    };
    let mut actors = vec![actor("grpc-a", "grpc"), actor("grpc-b", "grpc"), actor("shm-a", "iceoryx2")];

    // Every actor reports episodes, then episodes flown with a newer version than those.
    let s = wait_for(&learner_url, "episodes from all three actors", |s| s.actors.len() == 3 && s.actors.iter().all(|a| a.episodes >= 1)).await;
    let first: std::collections::HashMap<String, u64> = s.actors.iter().map(|a| (a.actor_id.clone(), a.policy_version)).collect();
    let s = wait_for(&learner_url, "three actors on new policy versions", |s| s.actors.iter().all(|a| a.policy_version > first[&a.actor_id])).await;
    assert!(s.env_steps > 0 && s.bc_lambda < 1.0, "{s:?}");

    // Every transition an actor counts as acknowledged is counted by the replay server.
    let mut acked = 0;
    let mut warnings = String::new();
    for (a, id) in actors.iter_mut().zip(["grpc-a", "grpc-b", "shm-a"]) {
        let summary: serde_json::Value = serde_json::from_str(sigterm(a).trim()).unwrap();
        let log = std::fs::read_to_string(dir.path().join(format!("{id}.log"))).unwrap();
        assert_eq!(summary["unacked_batches"], 0, "{summary}\n{id}.log:\n{}", log.lines().rev().take(15).collect::<Vec<_>>().join("\n"));
        acked += summary["acked_transitions"].as_u64().unwrap();
        warnings.extend(log.lines().filter(|l| l.contains("WARN") || l.contains("ERROR")).map(|l| format!("{id}: {l}\n")));
    }
    let stats = replay_stats(&replay_url).await;
    assert!(acked > 0);
    assert_eq!(stats.actor_inserts_total, acked, "replay counts exactly what the actors saw acknowledged");
    let replay_log = std::fs::read_to_string(dir.path().join("replay.log")).unwrap();
    warnings.extend(replay_log.lines().filter(|l| l.contains("WARN") || l.contains("ERROR")).map(|l| format!("replay: {l}\n")));
    assert_eq!(stats.duplicates_total, 0, "a batch was resent without a failure to resend after; warnings:\n{warnings}");
    drop(actors);

    // SIGKILL of one actor: training goes on; the same actor restarted rejoins.
    let mut survivor = actor("grpc-c", "grpc");
    let mut victim = actor("grpc-d", "grpc");
    let before = wait_for(&learner_url, "both new actors connected", |s| s.connected_actors == 2).await;
    victim.0.kill().unwrap();
    victim.0.wait().unwrap();
    wait_for(&learner_url, "training to continue after the kill", |s| s.update_step > before.update_step + 20 && s.connected_actors == 1).await;
    let restarted = actor("grpc-d", "grpc");
    let s = wait_for(&learner_url, "the restarted actor to rejoin", |s| s.connected_actors == 2).await;
    assert!(s.actors.iter().any(|a| a.actor_id == "grpc-d"));
    sigterm(&mut survivor);
    drop(restarted);
}

/// Durable acks end to end: the replay server (write-ahead log beside its snapshot) is `kill -9`ed
/// three times while a learner trains and two gRPC actors and one iceoryx2 actor stream into
/// it, and restarted each time with the same arguments. After every restart the learner trains
/// on; at the end every transition an actor saw acknowledged is counted by the replay server
/// exactly once (nothing acknowledged lost, nothing resent stored twice).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn training_goes_on_across_replay_server_kill_9s_and_no_ack_is_lost() {
    let dir = tempfile::tempdir().unwrap();
    let d = |name: &str| dir.path().join(name).display().to_string();
    let status = Command::new(TD3FD).args(["record-demos", "--episodes", "2", "--out", &d("demos.safetensors")]).status().unwrap();
    assert!(status.success());
    let (replay_port, learner_port) = (free_port(), free_port());
    let replay_url = format!("http://127.0.0.1:{replay_port}");
    let learner_url = format!("http://127.0.0.1:{learner_port}");
    let shm = format!("td3fd-test/{}/kill-replay", std::process::id());
    let replay_addr = format!("127.0.0.1:{replay_port}");
    let (demos, snapshot) = (d("demos.safetensors"), d("replay.snap"));
    let replay_args = [
        "replay-server", "--addr", &replay_addr, "--metrics-addr", "", "--demos", &demos, "--iceoryx2", &shm, "--min-size-to-sample", "32",
        "--snapshot", &snapshot, "--snapshot-interval-s", "2", "--samples-per-insert", "0",
    ];
    let mut replay = spawn(&replay_args, &dir.path().join("replay-0.log"));
    let learner_addr = format!("127.0.0.1:{learner_port}");
    let run_dir = d("run");
    let learner_args = [
        "learner", "--addr", &learner_addr, "--metrics-addr", "", "--replay", &replay_url, "--run-dir", &run_dir,
        "--set", "imitation_updates=20", "--set", "batch_size=32", "--set", "policy_broadcast_interval=5",
        "--set", "total_timesteps=1000000", "--set", "threads=1", "--set", "log_interval=10", "--set", "eval_interval=0",
    ];
    let _learner = spawn(&learner_args, &dir.path().join("learner.log"));
    wait_for(&learner_url, "the reinforcement phase", |s| s.phase == "reinforcement").await;
    let actor = |id: &str, transport: &str| -> Proc {
        spawn(
            &["actor", "--id", id, "--replay", &replay_url, "--learner", &learner_url, "--transport", transport, "--iceoryx2-service", &shm, "--envs", "2", "--batch-transitions", "16"],
            &dir.path().join(format!("{id}.log")),
        )
    };
    let mut actors = vec![actor("grpc-a", "grpc"), actor("grpc-b", "grpc"), actor("shm-a", "iceoryx2")];
    wait_for(&learner_url, "env steps from the actors", |s| s.env_steps > 100).await;

    for kill in 1..=3 {
        let before = wait_for(&learner_url, "the learner to train", |_| true).await;
        replay.0.kill().unwrap(); // SIGKILL
        replay.0.wait().unwrap();
        tokio::time::sleep(Duration::from_millis(300)).await;
        replay = spawn(&replay_args, &dir.path().join(format!("replay-{kill}.log")));
        wait_for(&learner_url, "training to go on after the replay server came back", |s| s.update_step > before.update_step + 30 && s.env_steps > before.env_steps).await;
    }

    let mut acked = 0;
    for a in &mut actors {
        let summary: serde_json::Value = serde_json::from_str(sigterm(a).trim()).unwrap();
        assert_eq!(summary["unacked_batches"], 0, "{summary}");
        acked += summary["acked_transitions"].as_u64().unwrap();
    }
    let stats = replay_stats(&replay_url).await;
    assert_eq!(stats.durability, "wal");
    assert_eq!(stats.actor_inserts_total, acked, "the replay server counts exactly what the actors saw acknowledged, across 3 kills");
    assert_eq!(stats.size, acked + stats.demos_held, "and holds each of those transitions once");
}
