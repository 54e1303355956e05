//! The nemesis run (in the spirit of Jepsen's nemesis and FoundationDB's simulation tests): a
//! local cluster trains — a learner, a replay server whose snapshot and write-ahead log live on
//! a small disk of the test's own, 6 actors over gRPC through a TCP proxy the test owns and 2
//! over iceoryx2 — while a seeded scheduler injects one fault after another, each for 0.5–3 s:
//! `kill -9` of the replay server, of the learner or of an actor (each restarted at once),
//! SIGSTOP/SIGCONT stalls of each, a network partition between the gRPC actors and the replay
//! server, and the replay server's disk full to the last byte.
//!
//! Then a checker reads every actor's `--acked-log` (each batch when sent and when
//! acknowledged) and the replay server's final snapshot and verifies: every acknowledged
//! transition is stored exactly once, nothing is stored that no actor sent, the policy versions
//! each actor flew only went up, every restarted learner resumed from its checkpoint with that
//! checkpoint's update count (and its policy versions went on from the last one broadcast),
//! something was stored after the last fault, and the run finished its schedule. Faults stop
//! at the window's end or at 80 % of the schedule, whichever comes first, so that recovery is
//! tested on a fast machine too.
//!
//! The short form runs in the test suite (`cargo test -p td3fd --test nemesis`: at least 20
//! faults in 100 s, about 3.5 minutes in all on 2 cores). The long form is the same test with a
//! longer window (`bench/nemesis.sh`: `NEMESIS_SECONDS`, `NEMESIS_FAULTS`, `NEMESIS_ENV_STEPS`,
//! `NEMESIS_SNAPSHOT_INTERVAL_S`, `NEMESIS_SEED`, and `NEMESIS_REPORT`, a JSON file the figures
//! are written to before they are checked). The small disk, sized to hold every transition of
//! the schedule twice, is a tmpfs, which needs root (CI runs as root; `TD3FD_SKIP_ROOT_TESTS=1` leaves
//! the test out).

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::Path;
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use tests::audit::{self, Event};
use tests::faults::{FaultProxy, SmallDisk, root_tests_skipped};
use tests::process::{Process, wait_until_listening};
use tests::sandbox::{Cluster, Sandbox, Transport};

const TD3FD: &str = env!("CARGO_BIN_EXE_td3fd");

/// What the scheduler can do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Fault {
    KillReplay,
    KillLearner,
    KillActor,
    StallReplay,
    StallLearner,
    StallActor,
    Partition,
    DiskFull,
}

const FAULTS: [Fault; 8] =
    [Fault::KillReplay, Fault::KillLearner, Fault::KillActor, Fault::StallReplay, Fault::StallLearner, Fault::StallActor, Fault::Partition, Fault::DiskFull];

impl Fault {
    fn name(self) -> &'static str {
        match self {
            Fault::KillReplay => "kill -9 replay server",
            Fault::KillLearner => "kill -9 learner",
            Fault::KillActor => "kill -9 actor",
            Fault::StallReplay => "SIGSTOP replay server",
            Fault::StallLearner => "SIGSTOP learner",
            Fault::StallActor => "SIGSTOP actor",
            Fault::Partition => "partition actors | replay server",
            Fault::DiskFull => "replay server's disk full",
        }
    }
}

/// The run's size, from the environment (defaults: the short form).
struct Settings {
    /// Least seconds of faults.
    seconds: u64,
    /// Least faults.
    faults: u32,
    /// The learner's `total_timesteps`.
    env_steps: u64,
    /// The replay server's `--snapshot-interval-s`.
    snapshot_interval_s: u64,
    seed: u64,
    /// Where the figures go as JSON, if anywhere.
    report: Option<std::path::PathBuf>,
}

impl Settings {
    /// The replay server's small disk: room for two snapshots of every transition the schedule
    /// inserts (the new one is written beside the old) and the log, at least 512 MiB. The buffer
    /// never evicts, so the checker can look for every acknowledged transition.
    fn disk_bytes(&self) -> u64 {
        let snapshot = (self.env_steps + 10_000) * (sim::DEPTH_FRAME_BYTES as u64 + 400);
        (2 * snapshot + (256 << 20)).max(512 << 20)
    }

    fn from_env() -> Settings {
        let number = |name: &str, default: u64| std::env::var(name).ok().map_or(default, |v| v.parse().unwrap_or_else(|e| panic!("{name}={v}: {e}")));
        Settings {
            seconds: number("NEMESIS_SECONDS", 100),
            faults: number("NEMESIS_FAULTS", 20) as u32,
            env_steps: number("NEMESIS_ENV_STEPS", 10_000),
            snapshot_interval_s: number("NEMESIS_SNAPSHOT_INTERVAL_S", 5),
            seed: number("NEMESIS_SEED", 1),
            report: std::env::var_os("NEMESIS_REPORT").map(Into::into),
        }
    }
}

/// One actor process and how often it was started.
struct Actor {
    id: String,
    transport: Transport,
    process: Process,
    starts: u32,
}

const GRPC_ACTORS: usize = 6;
const SHM_ACTORS: usize = 2;

fn spawn_actor(cluster: &Cluster, proxy_url: &str, id: &str, transport: Transport, start: u32) -> Process {
    let acked_log = cluster.path(&format!("{id}.acked"));
    // A new seed per start: a restarted actor must not send its previous process's episodes
    // again, which would be the same transitions under a new incarnation.
    let seed = (start as u64) << 32 | u64::from(id.bytes().map(u32::from).sum::<u32>());
    let extra = ["--acked-log", acked_log.to_str().unwrap(), "--seed", &seed.to_string()];
    cluster.spawn_actor_at(id, transport, proxy_url, &extra, &format!("{id}-{start}.log"))
}

/// The learner's status, waiting for it to answer (a restarted learner loads libtorch first).
async fn learner_status(cluster: &Cluster) -> proto::v1::LearnerStatus {
    cluster.wait_for_learner("the learner to answer", |_| true).await
}

/// What a learner restart must show: the checkpoint it resumed from and the versions it had
/// broadcast before the kill.
struct LearnerRestart {
    checkpoint_update_step: u64,
    resumed_update_step: Option<u64>,
    version_before: u64,
    version_after: u64,
}

/// `update_step=N` of the learner log's "resumed from checkpoint" line, if it has one.
fn resumed_update_step(log: &str) -> Option<u64> {
    let line = log.lines().find(|l| l.contains("resumed from checkpoint"))?;
    let at = line.find("update_step=")? + "update_step=".len();
    line[at..].split(|c: char| !c.is_ascii_digit()).next()?.parse().ok()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_training_cluster_under_random_faults_loses_nothing_and_finishes_its_schedule() {
    if root_tests_skipped() {
        eprintln!("TD3FD_SKIP_ROOT_TESTS=1: left out (the replay server's small disk is a tmpfs)");
        return;
    }
    let settings = Settings::from_env();
    let dir = tempfile::tempdir().unwrap();
    let disk = SmallDisk::mount(&dir.path().join("disk"), settings.disk_bytes());
    let snapshot = disk.path().join("replay.snap").display().to_string();
    let buffer_size = (2 * settings.env_steps).max(1_000_000).to_string();
    let total_timesteps = format!("total_timesteps={}", settings.env_steps);
    let mut cluster = Sandbox::new(TD3FD, dir.path(), "nemesis")
        // The paper's one batch per transition: the rate limiter is part of what must recover.
        .replay_args(&[
            "--snapshot",
            &snapshot,
            "--snapshot-interval-s",
            &settings.snapshot_interval_s.to_string(),
            "--buffer-size",
            &buffer_size,
            "--samples-per-insert",
            "1",
            "--error-buffer",
            "2000",
        ])
        .learner_settings(&["imitation_updates=20", &total_timesteps, "checkpoint_interval=100"])
        .actor_args(&["--envs", "1", "--batch-transitions", "8"])
        .start()
        .await;
    let replay_addr: SocketAddr = cluster.replay_url.trim_start_matches("http://").parse().unwrap();
    let proxy = FaultProxy::start(replay_addr).await;
    let proxy_url = format!("http://{}", proxy.addr());
    let mut actors: Vec<Actor> = (0..GRPC_ACTORS + SHM_ACTORS)
        .map(|k| {
            let (id, transport) = if k < GRPC_ACTORS { (format!("grpc-{k}"), Transport::Grpc) } else { (format!("shm-{k}"), Transport::Iceoryx2) };
            let process = spawn_actor(&cluster, &proxy_url, &id, transport, 0);
            Actor { id, transport, process, starts: 1 }
        })
        .collect();
    cluster
        .wait_for_learner("every actor flying in the reinforcement phase", |s| {
            s.phase == "reinforcement" && s.actors.len() == actors.len() && s.env_steps > 200
        })
        .await;

    // Throughput without faults, then with them.
    let quiet = Duration::from_secs(10);
    let before = cluster.replay_stats().await.actor_inserts_total;
    tokio::time::sleep(quiet).await;
    let inserts_per_s_quiet = (cluster.replay_stats().await.actor_inserts_total - before) as f64 / quiet.as_secs_f64();

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(settings.seed);
    let mut injected: BTreeMap<Fault, u32> = BTreeMap::new();
    let mut learner_restarts: Vec<LearnerRestart> = Vec::new();
    let window = Instant::now();
    let at_window_start = cluster.replay_stats().await.actor_inserts_total;
    // Faults stop at the window's end or at 80 % of the schedule, whichever comes first, so
    // that on a fast machine too the last fifth of the run tests recovery.
    let last_fault_at_env_steps = settings.env_steps * 4 / 5;
    while (window.elapsed() < Duration::from_secs(settings.seconds) || injected.values().sum::<u32>() < settings.faults)
        && learner_status(&cluster).await.env_steps < last_fault_at_env_steps
    {
        let fault = FAULTS[rng.gen_range(0..FAULTS.len())];
        let hold = Duration::from_millis(rng.gen_range(500..3000));
        match fault {
            Fault::KillReplay => {
                cluster.kill_9_and_restart_replay();
                wait_until_listening(replay_addr, Duration::from_secs(60)).await;
            }
            Fault::KillLearner => {
                let version_before = learner_status(&cluster).await.policy_version;
                cluster.learner().kill_9();
                let checkpoint = learner::checkpoint::Checkpoint::read(&cluster.learner_checkpoint()).expect("a checkpoint to resume from");
                cluster.restart_learner();
                // Its first broadcast after resuming (status says version 0 until then).
                let status = cluster.wait_for_learner("the restarted learner's first broadcast", |s| s.policy_version > 0).await;
                assert!(
                    status.update_step >= checkpoint.meta.update_step,
                    "restart {}: the learner answered at update {}, its checkpoint has {}",
                    learner_restarts.len() + 1,
                    status.update_step,
                    checkpoint.meta.update_step
                );
                let log = cluster.log(&format!("learner-{}.log", learner_restarts.len() + 1));
                learner_restarts.push(LearnerRestart {
                    checkpoint_update_step: checkpoint.meta.update_step,
                    resumed_update_step: resumed_update_step(&log),
                    version_before,
                    version_after: status.policy_version,
                });
            }
            Fault::KillActor => {
                let actor = &mut actors[rng.gen_range(0..GRPC_ACTORS + SHM_ACTORS)];
                actor.process.kill_9();
                actor.process = spawn_actor(&cluster, &proxy_url, &actor.id, actor.transport, actor.starts);
                actor.starts += 1;
            }
            Fault::StallReplay => {
                cluster.replay().pause();
                tokio::time::sleep(hold).await;
                cluster.replay().resume();
            }
            Fault::StallLearner => {
                cluster.learner().pause();
                tokio::time::sleep(hold).await;
                cluster.learner().resume();
            }
            Fault::StallActor => {
                let actor = &actors[rng.gen_range(0..GRPC_ACTORS + SHM_ACTORS)];
                actor.process.pause();
                tokio::time::sleep(hold).await;
                actor.process.resume();
            }
            Fault::Partition => {
                proxy.partition();
                tokio::time::sleep(hold).await;
                proxy.heal();
            }
            Fault::DiskFull => {
                disk.fill();
                tokio::time::sleep(hold).await;
                disk.free();
            }
        }
        *injected.entry(fault).or_default() += 1;
        eprintln!("[nemesis] {:6.1} s  fault {:3}: {} ({} ms)", window.elapsed().as_secs_f64(), injected.values().sum::<u32>(), fault.name(), hold.as_millis());
        tokio::time::sleep(Duration::from_millis(rng.gen_range(200..2000))).await;
    }
    let fault_seconds = window.elapsed().as_secs_f64();
    let at_window_end = cluster.replay_stats().await.actor_inserts_total;
    let status = learner_status(&cluster).await;
    assert_ne!(
        status.phase,
        "finished",
        "the schedule ended inside the fault window ({fault_seconds:.0} s, {} faults): raise NEMESIS_ENV_STEPS (now {}) so that recovery after the faults is tested too",
        injected.values().sum::<u32>(),
        settings.env_steps
    );
    let inserts_per_s_faults = at_window_end.saturating_sub(at_window_start) as f64 / fault_seconds;

    eprintln!("[nemesis] {fault_seconds:.0} s of faults; waiting for the schedule to finish");
    // Everything is healed: the run must finish its schedule.
    let finish_limit = Duration::from_secs(600 + settings.seconds);
    let finished =
        tests::process::wait_for_learner(&cluster.learner_url, &cluster.credentials(), "the schedule to finish", finish_limit, |s| s.phase == "finished").await;
    // A finished learner samples no more, so the rate limiter holds the actors' last batches:
    // what they still hold at shutdown was never acknowledged (and is counted, not checked).
    // The learner's last updates sampled batches inserted after the faults: intake recovered.
    let inserted_after_the_faults = cluster.replay_stats().await.actor_inserts_total.saturating_sub(at_window_end);
    for actor in &actors {
        actor.process.terminate();
    }
    let mut unacked_at_shutdown = 0;
    for actor in &mut actors {
        let summary: serde_json::Value = serde_json::from_str(actor.process.wait_for_exit().trim()).unwrap();
        unacked_at_shutdown += summary["unacked_batches"].as_u64().unwrap();
    }
    cluster.replay().sigterm(); // the final snapshot holds everything stored

    // The checker.
    let (stored, duplicated) = audit::stored_actor_digests(Path::new(&snapshot));
    let logs: Vec<Vec<audit::Entry>> = actors.iter().map(|a| audit::read(&cluster.path(&format!("{}.acked", a.id)))).collect();
    let mut acked: Vec<u64> = logs.iter().flatten().filter(|e| e.event == Event::Acked).flat_map(|e| e.digests.iter().copied()).collect();
    acked.sort_unstable();
    acked.dedup();
    let mut sent: Vec<u64> = logs.iter().flatten().filter(|e| e.event == Event::Sent).flat_map(|e| e.digests.iter().copied()).collect();
    sent.sort_unstable();
    let lost = acked.iter().filter(|d| stored.binary_search(d).is_err()).count();
    let never_sent = stored.iter().filter(|d| sent.binary_search(d).is_err()).count();
    // Per process (incarnations follow each other in one actor's log), in the order sent.
    let mut version_regressions = Vec::new();
    for (actor, log) in actors.iter().zip(&logs) {
        let mut last: BTreeMap<&str, u64> = BTreeMap::new();
        for e in log.iter().filter(|e| e.event == Event::Sent) {
            let previous = last.insert(&e.incarnation, e.policy_version).unwrap_or(0);
            if e.policy_version < previous {
                version_regressions.push(format!("{} incarnation {}: version {} after {previous}", actor.id, e.incarnation, e.policy_version));
            }
        }
    }
    let restarts = |name: &str| (1..).take_while(|k| cluster.path(&format!("{name}-{k}.log")).exists()).count();
    let report = serde_json::json!({
        "seed": settings.seed,
        "fault_seconds": fault_seconds,
        "faults": injected.iter().map(|(f, n)| (f.name().to_owned(), *n)).collect::<BTreeMap<_, _>>(),
        "faults_total": injected.values().sum::<u32>(),
        "replay_server_restarts": restarts("replay"),
        "learner_restarts": learner_restarts.len(),
        "actor_restarts": actors.iter().map(|a| a.starts - 1).sum::<u32>(),
        "acked_transitions": acked.len(),
        "stored_transitions": stored.len() + duplicated,
        "lost": lost,
        "duplicated": duplicated,
        "stored_never_sent": never_sent,
        "unacked_batches_at_shutdown": unacked_at_shutdown,
        "inserted_after_the_faults": inserted_after_the_faults,
        "policy_version_regressions": version_regressions.len(),
        "inserts_per_s_without_faults": inserts_per_s_quiet,
        "inserts_per_s_during_faults": inserts_per_s_faults,
        "final_update_step": finished.update_step,
        "final_env_steps": finished.env_steps,
    });
    eprintln!("{}", serde_json::to_string_pretty(&report).unwrap());
    if let Some(path) = &settings.report {
        std::fs::write(path, serde_json::to_string_pretty(&report).unwrap()).unwrap();
    }

    assert!(
        injected.values().sum::<u32>() >= settings.faults,
        "{injected:?}: {} faults before the schedule reached 80 % (this machine trains faster than the fault rate): raise NEMESIS_ENV_STEPS (now {})",
        injected.values().sum::<u32>(),
        settings.env_steps
    );
    assert!(inserted_after_the_faults > 0, "nothing was stored after the last fault: intake did not recover");
    assert!(acked.len() > 1000, "only {} transitions acknowledged", acked.len());
    assert_eq!(lost, 0, "{lost} of {} acknowledged transitions are not in the buffer", acked.len());
    assert_eq!(duplicated, 0, "{duplicated} transitions are stored twice");
    assert_eq!(never_sent, 0, "{never_sent} stored transitions were never sent by an actor");
    assert!(version_regressions.is_empty(), "policy versions went down: {version_regressions:?}");
    for (k, r) in learner_restarts.iter().enumerate() {
        assert_eq!(
            r.resumed_update_step,
            Some(r.checkpoint_update_step),
            "learner restart {}: resumed from update {:?}, its checkpoint had {}",
            k + 1,
            r.resumed_update_step,
            r.checkpoint_update_step
        );
        assert!(
            r.version_after >= r.version_before,
            "learner restart {}: policy version {} after {} before the kill",
            k + 1,
            r.version_after,
            r.version_before
        );
    }
    assert!(finished.update_step >= finished.total_updates_planned, "{finished:?}");
}
