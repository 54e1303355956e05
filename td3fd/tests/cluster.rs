//! The whole loop as local processes of the `td3fd` binary on 127.0.0.1, with small budgets:
//! demonstrations → imitation → reinforcement with two gRPC actors and one iceoryx2 actor;
//! phases advance, actors act on new policy versions, every transition an actor counts as
//! acknowledged is counted by the replay server; a SIGKILLed actor does not stop training and,
//! restarted, rejoins.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use proto::security::Credentials;
use proto::v1;
use tests::process::{Process, free_port, wait_for_learner, wait_for_replay_stats};
use tests::sandbox::{SMALL_BUDGETS, Sandbox, Transport};

const TD3FD: &str = env!("CARGO_BIN_EXE_td3fd");

/// `td3fd <args>` logging to `log`.
fn spawn(args: &[&str], log: &Path) -> Process {
    let mut command = Command::new(TD3FD);
    command.args(args);
    Process::spawn(args[0], command, log)
}

/// The replay server's stats, waiting (bounded) for it to answer.
async fn replay_stats(url: &str) -> v1::ReplayStats {
    wait_for_replay_stats(url, &Credentials::none()).await
}

/// Polls the learner at `url` until `done` holds (at most 5 minutes).
async fn wait_for(url: &str, what: &str, done: impl Fn(&v1::LearnerStatus) -> bool) -> v1::LearnerStatus {
    wait_for_learner(url, &Credentials::none(), what, Duration::from_secs(300), done).await
}

/// The whole cluster over mTLS with the token: every process serves and connects with the
/// sandbox's local CA (`Sandbox::secured`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn demonstrations_imitation_reinforcement_with_grpc_and_iceoryx2_actors() {
    let dir = tempfile::tempdir().unwrap();
    let cluster = Sandbox::new(TD3FD, dir.path(), "intake").learner_settings(&["imitation_updates=40", "bc_decay_steps=300"]).secured().start().await;
    assert!(cluster.replay_url.starts_with("https://") && cluster.learner_url.starts_with("https://"));

    // Imitation runs with no actor; reinforcement starts with the first broadcast.
    let s = cluster.wait_for_learner("the reinforcement phase", |s| s.phase == "reinforcement").await;
    assert!(s.update_step >= 40 && s.policy_version >= 1 && s.env_steps == 0, "{s:?}");
    for log in ["replay-0.log", "learner.log"] {
        assert!(cluster.log(log).contains("mTLS, token required"), "{log} does not say it serves mTLS:\n{}", cluster.log(log));
    }

    let actor = |id: &str, transport| cluster.spawn_actor(id, transport, &[]);
    let mut actors = vec![actor("grpc-a", Transport::Grpc), actor("grpc-b", Transport::Grpc), actor("shm-a", Transport::Iceoryx2)];

    // Every actor reports episodes, then episodes flown with a newer version than those.
    let s = cluster.wait_for_learner("episodes from all three actors", |s| s.actors.len() == 3 && s.actors.iter().all(|a| a.episodes >= 1)).await;
    let first: std::collections::HashMap<String, u64> = s.actors.iter().map(|a| (a.actor_id.clone(), a.policy_version)).collect();
    let s = cluster.wait_for_learner("three actors on new policy versions", |s| s.actors.iter().all(|a| a.policy_version > first[&a.actor_id])).await;
    assert!(s.env_steps > 0 && s.bc_lambda < 1.0, "{s:?}");

    // Every transition an actor counts as acknowledged is counted by the replay server.
    let mut acked = 0;
    let mut warnings = String::new();
    for (a, id) in actors.iter_mut().zip(["grpc-a", "grpc-b", "shm-a"]) {
        let summary: serde_json::Value = serde_json::from_str(a.sigterm().trim()).unwrap();
        let log = cluster.log(&format!("{id}.log"));
        assert_eq!(summary["unacked_batches"], 0, "{summary}\n{id}.log:\n{}", log.lines().rev().take(15).collect::<Vec<_>>().join("\n"));
        acked += summary["acked_transitions"].as_u64().unwrap();
        warnings.extend(log.lines().filter(|l| l.contains("WARN") || l.contains("ERROR")).map(|l| format!("{id}: {l}\n")));
    }
    let stats = cluster.replay_stats().await;
    assert!(acked > 0);
    assert_eq!(stats.actor_inserts_total, acked, "replay counts exactly what the actors saw acknowledged");
    let replay_log = cluster.log("replay-0.log");
    warnings.extend(replay_log.lines().filter(|l| l.contains("WARN") || l.contains("ERROR")).map(|l| format!("replay: {l}\n")));
    assert_eq!(stats.duplicates_total, 0, "a batch was resent without a failure to resend after; warnings:\n{warnings}");
    drop(actors);

    // SIGKILL of one actor: training goes on; the same actor restarted rejoins.
    let mut survivor = actor("grpc-c", Transport::Grpc);
    let mut victim = actor("grpc-d", Transport::Grpc);
    let before = cluster.wait_for_learner("both new actors connected", |s| s.connected_actors == 2).await;
    victim.kill_9();
    cluster.wait_for_learner("training to continue after the kill", |s| s.update_step > before.update_step + 20 && s.connected_actors == 1).await;
    let restarted = actor("grpc-d", Transport::Grpc);
    let s = cluster.wait_for_learner("the restarted actor to rejoin", |s| s.connected_actors == 2).await;
    assert!(s.actors.iter().any(|a| a.actor_id == "grpc-d"));
    survivor.sigterm();
    drop(restarted);
}

/// Every digest an actor's `--acked-log` lists as acknowledged.
fn acked_digests(path: &Path) -> Vec<u64> {
    tests::audit::digests(path, tests::audit::Event::Acked)
}

/// The acceptance test of durable acks, end to end: a learner trains while 4 actors over gRPC and
/// 1 over iceoryx2 stream into a replay server (write-ahead log beside its snapshot, snapshots
/// every 2 s so that the log is truncated under load too) that is `kill -9`ed 10 times at random
/// moments and restarted each time with the same arguments. After every restart the learner
/// trains on. Each actor records every batch it saw acknowledged (`--acked-log`, a digest per
/// transition); at the end the replay server's final snapshot holds each of those transitions
/// exactly once and nothing else from the actors.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn training_goes_on_across_ten_replay_server_kill_9s_and_no_ack_is_lost() {
    use rand::{Rng, SeedableRng};
    let dir = tempfile::tempdir().unwrap();
    let snapshot = dir.path().join("replay.snap").display().to_string();
    let mut cluster = Sandbox::new(TD3FD, dir.path(), "kill-replay")
        .replay_args(&["--snapshot", &snapshot, "--snapshot-interval-s", "2", "--buffer-size", "1000000"])
        .learner_settings(&["imitation_updates=20"])
        // Batches of 8 from one environment: more acks to lose.
        .actor_args(&["--envs", "1", "--batch-transitions", "8"])
        .start()
        .await;
    cluster.wait_for_learner("the reinforcement phase", |s| s.phase == "reinforcement").await;
    let ids = ["grpc-a", "grpc-b", "grpc-c", "grpc-d", "shm-a"];
    let sandbox_dir = dir.path().to_owned();
    let acked_log = |id: &str| sandbox_dir.join(format!("{id}.acked"));
    let mut actors: Vec<Process> = ids
        .iter()
        .map(|id| {
            let transport = if id.starts_with("shm") { Transport::Iceoryx2 } else { Transport::Grpc };
            cluster.spawn_actor(id, transport, &["--acked-log", acked_log(id).to_str().unwrap()])
        })
        .collect();
    cluster.wait_for_learner("env steps from every actor", |s| s.actors.len() == ids.len() && s.env_steps > 100).await;

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(15);
    for kill in 1..=10 {
        let before = cluster.wait_for_learner("the learner to train", |_| true).await;
        // A random moment: mid-sync, mid-snapshot, mid-ack, mid-sample.
        tokio::time::sleep(Duration::from_millis(rng.gen_range(0..1500))).await;
        cluster.kill_9_and_restart_replay(); // SIGKILL; its log is replay-{kill}.log
        cluster
            .wait_for_learner(&format!("training to go on after kill {kill}"), |s| s.update_step > before.update_step + 20 && s.env_steps > before.env_steps)
            .await;
    }

    for (a, id) in actors.iter_mut().zip(ids) {
        let summary: serde_json::Value = serde_json::from_str(a.sigterm().trim()).unwrap();
        assert_eq!(summary["unacked_batches"], 0, "{id}: {summary}");
        let logged = acked_digests(&acked_log(id)).len() as u64;
        assert_eq!(summary["acked_transitions"].as_u64().unwrap(), logged, "{id}: the acked log lists every acknowledged transition");
    }
    let stats = cluster.replay_stats().await;
    assert_eq!(stats.durability, "wal");
    cluster.replay().sigterm(); // the final snapshot holds everything stored

    let (stored, duplicated) = tests::audit::stored_actor_digests(Path::new(&snapshot));
    assert_eq!(duplicated, 0, "{duplicated} actor transitions are stored twice");
    let mut acked: Vec<u64> = ids.iter().flat_map(|id| acked_digests(&acked_log(id))).collect();
    acked.sort_unstable();
    assert!(acked.len() > 500, "only {} transitions acknowledged", acked.len());
    let missing = acked.iter().filter(|d| stored.binary_search(d).is_err()).count();
    assert_eq!(missing, 0, "{missing} of {} acknowledged transitions are not in the buffer", acked.len());
    assert_eq!(stored.len(), acked.len(), "the buffer holds only what was acknowledged");
    let recovered: usize = (1..=10).map(|k| cluster.log(&format!("replay-{k}.log")).contains("replayed the write-ahead log") as usize).sum();
    eprintln!(
        "{} transitions acknowledged to 5 actors across 10 kills, each stored once; {} batches acked as duplicates; {recovered} restarts replayed the log",
        acked.len(),
        stats.duplicates_total
    );
}

/// A learner as an actor sees it, played by the test: it streams the policy versions the test
/// hands it, in order, and keeps every episode report.
struct PlayedLearner {
    policies: tokio::sync::watch::Receiver<Vec<v1::PolicyUpdate>>,
    reports: std::sync::Arc<std::sync::Mutex<Vec<v1::EpisodeReport>>>,
}

#[tonic::async_trait]
impl v1::learner_service_server::LearnerService for PlayedLearner {
    type StreamPolicyStream = std::pin::Pin<Box<dyn tokio_stream::Stream<Item = Result<v1::PolicyUpdate, tonic::Status>> + Send>>;

    async fn stream_policy(&self, _request: tonic::Request<v1::PolicyRequest>) -> Result<tonic::Response<Self::StreamPolicyStream>, tonic::Status> {
        let mut policies = self.policies.clone();
        let (tx, rx) = tokio::sync::mpsc::channel(4);
        tokio::spawn(async move {
            let mut sent = 0;
            loop {
                let all = policies.borrow_and_update().clone();
                for p in &all[sent..] {
                    if tx.send(Ok(p.clone())).await.is_err() {
                        return;
                    }
                }
                sent = all.len();
                if policies.changed().await.is_err() {
                    return;
                }
            }
        });
        Ok(tonic::Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))))
    }

    async fn report_episodes(&self, request: tonic::Request<v1::ReportEpisodesRequest>) -> Result<tonic::Response<v1::ReportEpisodesResponse>, tonic::Status> {
        let episodes = request.into_inner().episodes;
        let accepted = episodes.len() as u32;
        self.reports.lock().unwrap().extend(episodes);
        Ok(tonic::Response::new(v1::ReportEpisodesResponse { accepted }))
    }

    async fn status(&self, _request: tonic::Request<v1::StatusRequest>) -> Result<tonic::Response<v1::LearnerStatus>, tonic::Status> {
        Err(tonic::Status::unimplemented("a played learner"))
    }
}

/// Policy version `version`: the actor network of a fresh agent, with `poison` (NaN or ±∞)
/// written into one entry of one tensor when given.
fn policy_update(version: u64, poison: Option<f64>) -> v1::PolicyUpdate {
    tch::manual_seed(version as i64);
    let agent = learner::agent::Agent::new(learner::agent::UpdateConfig::default(), tch::Device::Cpu).unwrap();
    if let Some(value) = poison {
        let mut names: Vec<String> = agent.actor_vs().variables().into_keys().collect();
        names.sort();
        tch::no_grad(|| {
            let t = agent.actor_vs().variables()[&names[0]].shallow_clone();
            let _ = t.narrow(0, 0, 1).fill_(value);
        });
    }
    let weights = proto::domain::PolicyWeights {
        version,
        update_step: version * 10,
        algorithm: "td3fd".into(),
        safetensors: agent.policy_safetensors().unwrap().into(),
        explore_randomly: false,
    };
    v1::PolicyUpdate::from(&weights)
}

/// A NaN or huge value at each entry point goes nowhere and stops nothing:
/// - **weights**: an actor flying version 1 is sent a version 2 with a NaN weight and a
///   version 3 with an infinite one (by a learner the test plays); it keeps flying version 1,
///   and keeps storing transitions;
/// - **insert**: a client sends NaN and huge rewards, states and actions to the running replay
///   server; each batch is refused naming its field, and nothing of it is stored;
/// - **loss**: a learner whose training diverges at once (`learning_rate = 1e30`) counts and skips
///   every update with a non-finite loss, keeps running, and broadcasts only finite weights.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn poison_at_every_entry_point_goes_nowhere() {
    let dir = tempfile::tempdir().unwrap();
    let d = |name: &str| dir.path().join(name).display().to_string();
    let status = Command::new(TD3FD).args(["record-demos", "--episodes", "2", "--out", &d("demos.safetensors")]).status().unwrap();
    assert!(status.success());
    let replay_port = free_port();
    let replay_url = format!("http://127.0.0.1:{replay_port}");
    let replay_addr = format!("127.0.0.1:{replay_port}");
    let demos = d("demos.safetensors");
    let mut replay = spawn(
        &[
            "replay-server",
            "--addr",
            &replay_addr,
            "--metrics-addr",
            "",
            "--demos",
            &demos,
            "--min-size-to-sample",
            "32",
            "--snapshot-interval-s",
            "0",
            "--samples-per-insert",
            "0",
        ],
        &dir.path().join("replay.log"),
    );

    // Weights: the played learner.
    let (policies, policies_rx) = tokio::sync::watch::channel(vec![policy_update(1, None)]);
    let reports = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let played_url = format!("http://{}", listener.local_addr().unwrap());
    let service = v1::learner_service_server::LearnerServiceServer::new(PlayedLearner { policies: policies_rx, reports: reports.clone() });
    tokio::spawn(tonic::transport::Server::builder().add_service(service).serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener)));
    let mut actor = spawn(
        &["actor", "--id", "flyer", "--replay", &replay_url, "--learner", &played_url, "--envs", "2", "--batch-transitions", "8"],
        &dir.path().join("actor.log"),
    );
    let inserted = |n: u64| {
        let url = replay_url.clone();
        async move {
            let deadline = Instant::now() + Duration::from_secs(120);
            loop {
                let s = replay_stats(&url).await;
                if s.actor_inserts_total >= n {
                    return s.actor_inserts_total;
                }
                assert!(Instant::now() < deadline, "the actor stored only {} transitions, waiting for {n}", s.actor_inserts_total);
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    };
    inserted(16).await;
    policies.send_modify(|p| p.extend([policy_update(2, Some(f64::NAN)), policy_update(3, Some(f64::INFINITY))]));
    // The refusals are logged before anything else the actor does with versions 2 and 3.
    let deadline = Instant::now() + Duration::from_secs(60);
    let refused = || std::fs::read_to_string(dir.path().join("actor.log")).unwrap().matches("policy update not usable").count();
    while refused() < 2 {
        assert!(Instant::now() < deadline, "the actor did not refuse versions 2 and 3:\n{}", std::fs::read_to_string(dir.path().join("actor.log")).unwrap());
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let after_refusal = replay_stats(&replay_url).await.actor_inserts_total;
    inserted(after_refusal + 32).await;
    assert!(actor.alive(), "the actor keeps flying");
    let summary: serde_json::Value = serde_json::from_str(actor.sigterm().trim()).unwrap();
    assert_eq!(summary["policy_version"], 1, "the actor flew only version 1: {summary}");
    let reported = reports.lock().unwrap().clone();
    assert!(
        !reported.is_empty() && reported.iter().all(|r| r.policy_version == 1),
        "episodes reported with versions {:?}",
        reported.iter().map(|r| r.policy_version).collect::<Vec<_>>()
    );

    // Insert: each poisoned batch is refused by name and stores nothing.
    let before = replay_stats(&replay_url).await;
    let good = || sim::Transition {
        observation: sim::Observation { depth: vec![7; sim::DEPTH_FRAME_BYTES], state: [0.1; sim::STATE_DIM] },
        action: [0.5, 0.0, -0.5],
        reward: -0.1,
        next_observation: sim::Observation { depth: vec![8; sim::DEPTH_FRAME_BYTES], state: [0.2; sim::STATE_DIM] },
        terminated: false,
        truncated: false,
        is_demo: false,
    };
    let poisons: [(&str, fn(&mut sim::Transition)); 6] = [
        ("reward", |t| t.reward = f32::NAN),
        ("reward", |t| t.reward = 3e38),
        ("observation.state", |t| t.observation.state[2] = 1e30),
        ("next_observation.state", |t| t.next_observation.state[0] = f32::INFINITY),
        ("action", |t| t.action[1] = f32::NAN),
        ("action", |t| t.action[0] = 7.0),
    ];
    for (k, (field, poison)) in poisons.iter().enumerate() {
        let mut bad = good();
        poison(&mut bad);
        let batch =
            proto::domain::InsertBatch { actor_id: format!("hostile-{k}"), incarnation: 1, sequence: 1, policy_version: 1, transitions: vec![good(), bad] };
        let mut client = proto::clients::replay(&replay_url, &proto::security::Credentials::none()).await.unwrap();
        let result = client.insert(tokio_stream::iter([v1::InsertRequest::from(batch)])).await;
        let status = match result {
            Ok(response) => tokio_stream::StreamExt::next(&mut response.into_inner()).await.expect("an answer").expect_err("a poisoned batch is refused"),
            Err(status) => status,
        };
        assert_eq!(status.code(), tonic::Code::InvalidArgument, "{field}: {status:?}");
        assert!(status.message().contains(field), "the refusal names {field}: {}", status.message());
    }
    let after = replay_stats(&replay_url).await;
    assert_eq!((after.size, after.actor_inserts_total), (before.size, before.actor_inserts_total), "nothing of a poisoned batch is stored");

    // Loss: a learner that diverges at its first update.
    let learner_port = free_port();
    let learner_url = format!("http://127.0.0.1:{learner_port}");
    let learner_addr = format!("127.0.0.1:{learner_port}");
    let run_dir = d("run");
    let mut learner_args = vec!["learner", "--addr", &learner_addr, "--metrics-addr", "", "--replay", &replay_url, "--run-dir", &run_dir];
    for setting in SMALL_BUDGETS.iter().chain(&["learning_rate=1e30", "imitation_updates=40"]) {
        learner_args.extend(["--set", setting]);
    }
    let _learner = spawn(&learner_args, &dir.path().join("learner.log"));
    let mut stream = loop {
        if let Ok(mut c) = proto::clients::learner(&learner_url, &proto::security::Credentials::none()).await
            && let Ok(s) = c.stream_policy(v1::PolicyRequest { actor_id: "auditor".into(), have_version: 0 }).await
        {
            break s.into_inner();
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    let s = wait_for(&learner_url, "the diverging learner to finish imitation", |s| s.phase == "reinforcement").await;
    assert!(s.skipped_updates > 0, "non-finite updates were skipped and counted: {s:?}");
    assert!(s.update_step >= 40, "{s:?}");
    let log = std::fs::read_to_string(dir.path().join("learner.log")).unwrap();
    assert!(log.contains("non-finite loss or gradient"), "the skips are logged");
    // The broadcasts since the stream opened (the latest one each time the learner published).
    let mut versions = 0;
    while versions < 10
        && let Ok(Ok(Some(update))) = tokio::time::timeout(Duration::from_secs(5), stream.message()).await
    {
        let weights = proto::domain::PolicyWeights::try_from(update).unwrap();
        if !weights.explore_randomly {
            policy::LoadedPolicy::from_broadcast(weights.version, weights.explore_randomly, &weights.safetensors, tch::Device::Cpu)
                .unwrap_or_else(|e| panic!("version {} broadcast non-finite weights: {e:#}", weights.version));
        }
        versions += 1;
    }
    assert_eq!(versions, 10, "the diverging learner goes on broadcasting (finite) policies");
    assert!(replay.alive(), "the replay server runs on");
    replay.sigterm();
}
