//! A learner process (`td3fd learner`) against an in-process replay server on 127.0.0.1: the
//! imitation phase with no actor, the reinforcement phase fed by a fake actor, status over gRPC,
//! `kill -9` and resume from the checkpoint, TensorBoard's own reader on the event files.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::Duration;

use learner::checkpoint::Checkpoint;
use proto::domain::InsertBatch;
use proto::v1;
use replay_server::{RateLimiterConfig, Replay, ReplayConfig};
use sim::{DEPTH_FRAME_BYTES, Observation, STATE_DIM, Transition};
use tests::process::{Process, free_addr, run_bounded, wait_for_learner};

const TOKEN: &str = "learner-test-token";

fn transitions(n: usize, is_demo: bool, tag: u8) -> Vec<Transition> {
    (0..n)
        .map(|k| {
            let frame = |j: usize| vec![tag.wrapping_add((j % 200) as u8); DEPTH_FRAME_BYTES];
            Transition {
                observation: Observation { depth: frame(k), state: [0.1 * (k % 7) as f32; STATE_DIM] },
                action: [0.5, 0.0, -0.25],
                reward: -0.1,
                next_observation: Observation { depth: frame(k + 1), state: [0.1 * ((k + 1) % 7) as f32; STATE_DIM] },
                terminated: k % 50 == 49,
                truncated: false,
                is_demo,
            }
        })
        .collect()
}

/// A learner process and where it serves and logs.
struct Learner {
    process: Process,
    addr: std::net::SocketAddr,
    log: PathBuf,
}

impl Learner {
    /// `td3fd learner` on a free port, sampling from `replay`, in `run_dir`, with `overrides`
    /// (`key=value`), logging to `log`.
    fn spawn(replay: std::net::SocketAddr, run_dir: &Path, overrides: &[&str], log: PathBuf) -> Learner {
        let addr = free_addr();
        let mut command = Command::new(env!("CARGO_BIN_EXE_td3fd"));
        command
            .args(["learner", "--addr", &addr.to_string(), "--metrics-addr", "", "--replay", &format!("http://{replay}"), "--run-dir"])
            .arg(run_dir)
            .env("TD3FD_TOKEN", TOKEN);
        for o in overrides {
            command.args(["--set", o]);
        }
        Learner { process: Process::spawn("learner", command, &log), addr, log }
    }

    /// Polls status until `done` holds (bounded).
    async fn wait_for(&self, what: &str, done: impl Fn(&v1::LearnerStatus) -> bool) -> v1::LearnerStatus {
        wait_for_learner(&format!("http://{}", self.addr), &proto::security::Credentials::with_token(Some(TOKEN.into())), what, Duration::from_secs(240), done)
            .await
    }

    fn log_lines(&self) -> Vec<String> {
        std::fs::read_to_string(&self.log).unwrap_or_default().lines().map(String::from).collect()
    }
}

async fn start_replay() -> (std::net::SocketAddr, Arc<Replay>, tokio::sync::oneshot::Sender<()>) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let config = ReplayConfig {
        rate_limiter: RateLimiterConfig { min_size_to_sample: 16, samples_per_insert: 1.0, error_buffer: 64.0, ..Default::default() },
        snapshot_interval: None,
        ..ReplayConfig::default()
    };
    let replay = Arc::new(Replay::open(config).unwrap());
    replay.preload("demo", &transitions(400, true, 0)).unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(replay_server::serve(
        listener,
        None,
        replay.clone(),
        proto::security::ServerSecurity::with_token(Some(TOKEN.into())),
        Default::default(),
        async {
            stopped.await.ok();
        },
    ));
    (addr, replay, stop)
}

/// A fake actor: one transition every 4 ms, as if one env stepped at 250 Hz.
fn feed(replay: Arc<Replay>) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        for sequence in 1u64.. {
            let batch =
                InsertBatch { actor_id: "fake-actor".into(), incarnation: 7, sequence, policy_version: 1, transitions: transitions(1, false, sequence as u8) };
            if replay.insert(&batch, Some(Duration::from_secs(5))).await.is_err() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(4)).await;
        }
    })
}

fn checkpoint_path(run_dir: &Path) -> PathBuf {
    run_dir.join("checkpoints/learner.safetensors")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn imitation_then_reinforcement_then_kill_9_and_resume() {
    let (replay_addr, replay, _stop_replay) = start_replay().await;
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let overrides = [
        "imitation_updates=200",
        "bc_decay_steps=400",
        "batch_size=16",
        "checkpoint_interval=20",
        "log_interval=10",
        "policy_broadcast_interval=10",
        "total_timesteps=100000",
        "threads=1",
        "eval_interval=40",
        "eval_episodes=2",
    ];

    // Imitation runs with no actor connected; the first policy comes when it ends.
    let first = Learner::spawn(replay_addr, &run_dir, &overrides, dir.path().join("learner-1.log"));
    let s = first.wait_for("the imitation phase", |s| s.phase == "imitation" && s.update_step >= 5).await;
    assert_eq!((s.algorithm.as_str(), s.bc_lambda, s.connected_actors), ("td3fd", 1.0, 0));
    assert_eq!(s.policy_version, 0, "no policy is broadcast during imitation");
    let s = first.wait_for("the reinforcement phase", |s| s.phase == "reinforcement").await;
    assert!(s.policy_version >= 1 && s.update_step >= 200, "{s:?}");
    assert_eq!(s.env_steps, 0, "no actor has inserted yet");
    // The policy the reinforcement phase starts from is evaluated at env step 0, off the
    // training path (updates go on meanwhile).
    let s = first.wait_for("the evaluation at env step 0", |s| s.last_evaluation.is_some()).await;
    let e = s.last_evaluation.clone().unwrap();
    assert_eq!((e.env_steps, e.update_step, e.episodes, e.policy.as_str()), (0, 200, 2, "policies/step-0.safetensors"), "{e:?}");
    assert!((e.success_rate + e.crash_rate + e.timeout_rate - 1.0).abs() < 1e-9, "{e:?}");
    assert!(run_dir.join("policies/step-0.safetensors").exists() && run_dir.join("policies/best.safetensors").exists());

    // Reinforcement updates are paced by actor inserts (samples-per-insert 1).
    let actor = feed(replay.clone());
    let s = first
        .wait_for("reinforcement updates and a later evaluation", |s| s.update_step >= 200 + 45 && s.env_steps > 0 && s.bc_lambda < 1.0 && s.evaluations >= 2)
        .await;
    let e = s.last_evaluation.clone().unwrap();
    assert!(e.env_steps > 0 && e.env_steps.is_multiple_of(40) && e.actual_env_steps >= e.env_steps, "{e:?}");
    let evaluated_before_the_kill = learner::evaluation::read_log(&run_dir).unwrap();

    // kill -9: what is on disk is the last checkpoint.
    let mut first = first;
    first.process.kill_9();
    let meta = Checkpoint::read(&checkpoint_path(&run_dir)).unwrap().meta;
    assert_eq!(meta.phase, "reinforcement");
    assert!(meta.update_step >= 220 && meta.update_step.is_multiple_of(20), "{meta:?}");
    assert_eq!(meta.reinforcement_updates, meta.update_step - 200);
    let expected_lambda = 1.0 - (meta.reinforcement_updates as f64 - 1.0) / 400.0;
    assert!((meta.bc_lambda - expected_lambda).abs() < 1e-9, "λ of the last update before the checkpoint: {meta:?}");

    // The restarted learner continues at that step, phase and λ.
    let second = Learner::spawn(replay_addr, &run_dir, &overrides, dir.path().join("learner-2.log"));
    let s = second.wait_for("the resumed learner", |s| s.phase != "starting").await;
    assert!(s.update_step >= meta.update_step, "resumed at {} < checkpoint {}", s.update_step, meta.update_step);
    let resumed = second.log_lines().into_iter().find(|l| l.contains("resumed from checkpoint")).expect("a resume line in the log");
    assert!(resumed.contains(&format!("update_step={}", meta.update_step)) && resumed.contains("phase=reinforcement"), "{resumed}");
    assert!(resumed.contains(&format!("bc_lambda={}", meta.bc_lambda)), "{resumed}");
    let s = second.wait_for("the resumed learner's evaluations", |s| s.evaluations as usize >= evaluated_before_the_kill.len()).await;
    assert!(s.best_evaluation.is_some(), "the best so far is read back: {s:?}");
    let s = second.wait_for("updates after the resume", |s| s.update_step >= meta.update_step + 10).await;
    assert_eq!(s.phase, "reinforcement");
    assert!(s.bc_lambda < meta.bc_lambda, "λ keeps decaying from where it was: {} vs {}", s.bc_lambda, meta.bc_lambda);
    assert!(s.policy_version > meta.policy_version, "versions continue from the checkpoint's");
    actor.abort();

    // SIGTERM writes a final checkpoint at the step it stopped.
    let mut second = second;
    let status = second.process.sigterm_status();
    assert!(status.success(), "learner exit status {status}");
    let last = Checkpoint::read(&checkpoint_path(&run_dir)).unwrap().meta;
    assert!(last.update_step >= s.update_step, "{last:?}");

    // TensorBoard's own reader sees the scalars the CSV holds.
    let python = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python");
    let code = r#"
import sys, json
from tensorboard.backend.event_processing.event_multiplexer import EventMultiplexer
m = EventMultiplexer()
m.AddRunsFromDirectory(sys.argv[1])
m.Reload()
out = {}
for run in m.Runs():
    acc = m.GetAccumulator(run)
    for tag in acc.Tags()["scalars"]:
        out.setdefault(tag, []).extend((e.step, e.value) for e in acc.Scalars(tag))
print(json.dumps(out))
"#;
    let tb_dir = run_dir.join("tensorboard");
    let out = Command::new(&python).arg("-c").arg(code).arg(&tb_dir).output().expect("the venv's python (scripts/setup.sh)");
    assert!(out.status.success(), "tensorboard reader failed: {}", String::from_utf8_lossy(&out.stderr));
    let scalars: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let critic = scalars["train/critic_loss"].as_array().expect("train/critic_loss in the event files");
    let csv = std::fs::read_to_string(tb_dir.join("scalars.csv")).unwrap();
    let (rows, evaluation_rows): (Vec<Vec<&str>>, Vec<Vec<&str>>) =
        csv.lines().skip(1).map(|l| l.split(',').collect::<Vec<_>>()).partition(|row| row[2] != "evaluation");
    let eval_success = scalars["eval/success_rate"].as_array().expect("eval/success_rate in the event files");
    assert_eq!(eval_success.len(), evaluation_rows.len(), "one eval event per evaluation row");
    let logged = learner::evaluation::read_log(&run_dir).unwrap();
    assert!(logged.len() >= evaluation_rows.len() && !logged.is_empty());
    for event in eval_success {
        // Eval events are at their env-step point (a kill can leave a logged evaluation without its event).
        let e = logged.iter().find(|e| e.env_steps == event[0].as_u64().unwrap()).unwrap_or_else(|| panic!("{event} has no evaluation in {logged:?}"));
        assert!((event[1].as_f64().unwrap() - e.success_rate).abs() < 1e-6, "{event} vs {e:?}");
    }
    assert_eq!(critic.len(), rows.len(), "one event per CSV row");
    for (event, row) in critic.iter().zip(&rows) {
        assert_eq!(event[0].as_u64().unwrap(), row[0].parse::<u64>().unwrap());
        let csv_value: f64 = row[3].parse().unwrap();
        assert!((event[1].as_f64().unwrap() - csv_value).abs() <= 1e-5 * csv_value.abs().max(1.0), "{event} vs {row:?}");
    }
    for tag in ["train/bc_lambda", "train/mean_q", "train/updates_per_second", "train/actor_loss"] {
        assert!(scalars[tag].as_array().is_some_and(|v| !v.is_empty()), "{tag} missing from {scalars}");
    }
}

/// The learner's stream limit: with `--max-streams 1`, a second actor's policy stream is refused
/// with RESOURCE_EXHAUSTED naming the flag while the first is open, status is still served, and
/// the slot is free again once the first stream ends.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn policy_streams_beyond_the_limit_are_refused_by_name() {
    let (replay_addr, _replay, _stop_replay) = start_replay().await;
    let dir = tempfile::tempdir().unwrap();
    let addr = free_addr();
    let mut command = Command::new(env!("CARGO_BIN_EXE_td3fd"));
    command
        .args(["learner", "--addr", &addr.to_string(), "--metrics-addr", "", "--replay", &format!("http://{replay_addr}"), "--max-streams", "1", "--run-dir"])
        .arg(dir.path().join("run"))
        .env("TD3FD_TOKEN", TOKEN);
    let _learner = Process::spawn("learner", command, &dir.path().join("learner.log"));
    let url = format!("http://{addr}");
    let credentials = proto::security::Credentials::with_token(Some(TOKEN.into()));
    wait_for_learner(&url, &credentials, "the learner to answer", Duration::from_secs(120), |_| true).await;
    let mut client = proto::clients::learner(&url, &credentials).await.unwrap();
    let request = |id: &str| v1::PolicyRequest { actor_id: id.into(), ..Default::default() };
    let first = client.stream_policy(request("actor-a")).await.expect("the first stream");
    let refused = client.stream_policy(request("actor-b")).await.expect_err("a second stream past --max-streams 1");
    assert_eq!(refused.code(), tonic::Code::ResourceExhausted, "{refused:?}");
    assert!(refused.message().contains("--max-streams"), "{}", refused.message());
    client.status(v1::StatusRequest {}).await.expect("status is not a stream");
    drop(first);
    tests::process::wait_for("the first stream's slot to be given back", Duration::from_secs(10), || {
        let mut client = client.clone();
        async move { client.stream_policy(request("actor-b")).await.map(drop).map_err(|e| e.to_string()) }
    })
    .await;
}

/// `td3fd train` stops the cluster as soon as the learner reports "finished" with no evaluation
/// pending, so that state must never be seen before the final policy's evaluation is written.
/// A `bc` learner (imitation only; its final policy is evaluated at point 0) is polled on one
/// connection as fast as it answers, from before imitation ends until that state is reached.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn finished_with_nothing_pending_means_the_final_evaluation_is_written() {
    let (replay_addr, _replay, _stop_replay) = start_replay().await;
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let overrides = ["algorithm=bc", "imitation_updates=40", "batch_size=16", "log_interval=10", "threads=1", "eval_interval=40", "eval_episodes=2"];
    let learner = Learner::spawn(replay_addr, &run_dir, &overrides, dir.path().join("learner.log"));
    learner.wait_for("the learner to answer", |_| true).await;
    let credentials = proto::security::Credentials::with_token(Some(TOKEN.into()));
    let mut client = proto::clients::learner(&format!("http://{}", learner.addr), &credentials).await.unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(240);
    let mut polls = 0u64;
    loop {
        let s = client.status(v1::StatusRequest {}).await.expect("status").into_inner();
        polls += 1;
        if s.phase == "finished" && s.evaluations_pending == 0 {
            let log = learner::evaluation::read_log(&run_dir).unwrap();
            assert!(log.iter().any(|e| e.env_steps == 0), "finished with nothing pending at poll {polls}, yet no final evaluation in {log:?}: {s:?}");
            assert_eq!(s.last_evaluation.map(|e| e.env_steps), Some(0), "the status names the final evaluation");
            break;
        }
        assert!(std::time::Instant::now() < deadline, "not finished after {polls} polls: {s:?}");
    }
}

/// One learner per run directory: a second `td3fd learner` on the same one is refused at start,
/// naming the directory and the first one's PID; after `kill -9` of the first, a new one starts
/// there and answers.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_second_learner_on_one_run_directory_is_refused_until_the_first_is_killed() {
    let (replay, _replay, _stop_replay) = start_replay().await;
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let mut first = Learner::spawn(replay, &run_dir, &[], dir.path().join("first.log"));
    first.wait_for("the first learner to answer", |_| true).await;
    let mut second = Command::new(env!("CARGO_BIN_EXE_td3fd"));
    second
        .args(["learner", "--addr", &free_addr().to_string(), "--metrics-addr", "", "--replay", &format!("http://{replay}"), "--run-dir"])
        .arg(&run_dir)
        .env("TD3FD_TOKEN", TOKEN);
    let out = run_bounded(second, Duration::from_secs(60), "a second learner");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "the second learner must not start: {stderr}");
    assert!(stderr.contains(&format!("the learner's run directory {} is in use", run_dir.display())), "{stderr}");
    assert!(stderr.contains(&format!("PID {}", first.process.id())), "{stderr}");
    first.process.kill_9();
    let third = Learner::spawn(replay, &run_dir, &[], dir.path().join("third.log"));
    third.wait_for("a learner to answer after the first was killed", |_| true).await;
}
