//! The replay service over real gRPC on 127.0.0.1:0: acks and dedupe, validation, auth,
//! sampling, snapshots, and a `kill -9` in the middle of a snapshot.

use std::sync::Arc;
use std::time::Duration;

use contracts::{DEPTH_FRAME_BYTES, Observation, STATE_DIM, Transition};
use proto::auth::AttachBearer;
use proto::domain::InsertBatch;
use proto::security::{Credentials, ServerSecurity};
use proto::v1;
use proto::v1::replay_service_client::ReplayServiceClient;
use replay_server::{RateLimiterConfig, Replay, ReplayConfig};
use tests::process::{Process, free_addr, run_bounded, wait_until_listening};
use tokio_stream::StreamExt;
use tonic::Code;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;

const TOKEN: &str = "test-token";

type Client = ReplayServiceClient<InterceptedService<Channel, AttachBearer>>;

fn episode(tag: u8, len: usize) -> Vec<Transition> {
    let frame = |k: usize| vec![tag.wrapping_mul(17).wrapping_add(k as u8); DEPTH_FRAME_BYTES];
    (0..len)
        .map(|k| Transition {
            observation: Observation { depth: frame(k), state: [0.1; STATE_DIM] },
            action: [0.5, 0.0, -0.5],
            reward: -0.1,
            next_observation: Observation { depth: frame(k + 1), state: [0.2; STATE_DIM] },
            terminated: k + 1 == len,
            truncated: false,
            is_demo: false,
        })
        .collect()
}

fn request(actor: &str, sequence: u64, tag: u8, len: usize) -> v1::InsertRequest {
    v1::InsertRequest::from(&InsertBatch { actor_id: actor.into(), incarnation: 7, sequence, policy_version: 1, transitions: episode(tag, len) })
}

struct Server {
    addr: std::net::SocketAddr,
    replay: Arc<Replay>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<anyhow::Result<()>>,
}

impl Server {
    async fn start(config: ReplayConfig) -> Server {
        Server::start_on("127.0.0.1:0".parse().unwrap(), config).await
    }

    async fn start_on(addr: std::net::SocketAddr, config: ReplayConfig) -> Server {
        let listener = tokio::net::TcpListener::bind(addr).await.unwrap();
        let addr = listener.local_addr().unwrap();
        let replay = Arc::new(Replay::open(config).unwrap());
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let task =
            tokio::spawn(replay_server::serve(listener, None, replay.clone(), ServerSecurity::with_token(Some(TOKEN.into())), Default::default(), async {
                stopped.await.ok();
            }));
        Server { addr, replay, stop: Some(stop), task }
    }

    async fn client(&self, token: Option<&str>) -> Client {
        let channel = Channel::from_shared(format!("http://{}", self.addr)).unwrap().connect().await.unwrap();
        ReplayServiceClient::with_interceptor(channel, AttachBearer::new(token).unwrap())
            .max_decoding_message_size(proto::serve::MAX_MESSAGE_BYTES)
            .max_encoding_message_size(proto::serve::MAX_MESSAGE_BYTES)
    }

    async fn stop(mut self) {
        self.stop.take().unwrap().send(()).unwrap();
        self.task.await.unwrap().unwrap();
    }
}

/// Starts the `replay-server` binary on a free loopback port with `args` (metrics off) and waits
/// until it accepts connections.
async fn spawn_replay_server(args: &[&str], token: Option<&str>) -> (Process, std::net::SocketAddr) {
    let addr = free_addr();
    (spawn_replay_server_at(addr, args, token).await, addr)
}

/// The `replay-server` command on `addr` with `args`, logging warnings to the test's stderr.
fn replay_server_command(addr: std::net::SocketAddr, args: &[&str], token: Option<&str>) -> std::process::Command {
    let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_replay-server"));
    command.args(["--addr", &addr.to_string(), "--metrics-addr", ""]).args(args).env("RUST_LOG", "warn");
    if let Some(token) = token {
        command.env("TD3FD_TOKEN", token);
    }
    command
}

/// [`spawn_replay_server`] on a given address (a restart where the writers expect it).
async fn spawn_replay_server_at(addr: std::net::SocketAddr, args: &[&str], token: Option<&str>) -> Process {
    let process = Process::start("replay-server", replay_server_command(addr, args, token));
    wait_until_listening(addr, Duration::from_secs(10)).await;
    process
}

fn open_config() -> ReplayConfig {
    ReplayConfig {
        rate_limiter: RateLimiterConfig { min_size_to_sample: 1, samples_per_insert: 0.0, error_buffer: 0.0, ..Default::default() },
        default_timeout: Duration::from_secs(5),
        ..ReplayConfig::default()
    }
}

async fn insert_all(client: &mut Client, requests: Vec<v1::InsertRequest>) -> Result<Vec<v1::InsertAck>, tonic::Status> {
    let mut acks = client.insert(tokio_stream::iter(requests)).await?.into_inner();
    let mut out = Vec::new();
    while let Some(ack) = acks.next().await {
        out.push(ack?);
    }
    Ok(out)
}

#[tokio::test]
async fn acks_in_order_and_retries_are_stored_once() {
    let server = Server::start(open_config()).await;
    let mut c = server.client(Some(TOKEN)).await;
    let acks = insert_all(&mut c, vec![request("actor-1", 1, 1, 10), request("actor-1", 2, 2, 5), request("actor-1", 2, 2, 5)]).await.unwrap();
    assert_eq!(acks.iter().map(|a| (a.acked_sequence, a.stored, a.duplicate)).collect::<Vec<_>>(), vec![(1, 10, false), (2, 5, false), (2, 0, true)]);
    // A reconnecting actor resends its unacknowledged tail, overlapping what was stored.
    let acks = insert_all(&mut c, vec![request("actor-1", 2, 2, 5), request("actor-1", 3, 3, 4)]).await.unwrap();
    assert_eq!(acks.iter().map(|a| a.duplicate).collect::<Vec<_>>(), vec![true, false]);
    let stats = c.stats(v1::StatsRequest {}).await.unwrap().into_inner();
    assert_eq!(stats.size, 19);
    assert_eq!(stats.inserts_total, 19);
    assert_eq!(stats.duplicates_total, 2);
    let frame = DEPTH_FRAME_BYTES as f64;
    assert!(stats.bytes_per_transition <= 1.2 * frame + 100.0, "{} bytes per transition", stats.bytes_per_transition);
    server.stop().await;
}

#[tokio::test]
async fn malformed_input_is_rejected_naming_the_field_and_changes_nothing() {
    let server = Server::start(open_config()).await;
    let mut c = server.client(Some(TOKEN)).await;
    insert_all(&mut c, vec![request("actor-1", 1, 1, 6)]).await.unwrap();
    let before = c.stats(v1::StatsRequest {}).await.unwrap().into_inner();

    let mut nan = request("actor-1", 2, 2, 3);
    nan.transitions[1].observation.as_mut().unwrap().state[2] = f32::NAN;
    let mut wide = request("actor-1", 2, 2, 3);
    wide.transitions[2].action[0] = 1.5;
    let mut shape = request("actor-1", 2, 2, 3);
    shape.transitions[0].next_observation.as_mut().unwrap().depth = bytes::Bytes::from(vec![0u8; 100]);
    let mut nobody = request("actor-1", 2, 2, 3);
    nobody.actor_id.clear();
    // Finite but not what any real environment gives.
    let mut huge_reward = request("actor-1", 2, 2, 3);
    huge_reward.transitions[0].reward = 3e38;
    let mut huge_state = request("actor-1", 2, 2, 3);
    huge_state.transitions[2].next_observation.as_mut().unwrap().state[0] = 1e30;
    for (bad, field) in [
        (nan, "transitions[1].observation.state"),
        (wide, "transitions[2].action"),
        (shape, "transitions[0].next_observation.depth"),
        (nobody, "actor_id"),
        (huge_reward, "transitions[0].reward"),
        (huge_state, "transitions[2].next_observation.state"),
    ] {
        let status = insert_all(&mut c, vec![bad]).await.unwrap_err();
        assert_eq!(status.code(), Code::InvalidArgument);
        assert!(status.message().starts_with(field), "{:?} should name {field}", status.message());
    }
    let status = c.sample(v1::SampleRequest { batch_size: 0, ..Default::default() }).await.unwrap_err();
    assert_eq!(status.code(), Code::InvalidArgument);
    assert!(status.message().starts_with("batch_size"));

    let after = c.stats(v1::StatsRequest {}).await.unwrap().into_inner();
    assert_eq!(after.size, before.size);
    assert_eq!(after.inserts_total, before.inserts_total);
    let rejects: u64 = after.rejects.iter().map(|r| r.count).sum();
    assert_eq!(rejects, 7);
    assert!(after.rejects.iter().any(|r| r.reason == "transitions.action"));
    server.stop().await;
}

#[tokio::test]
async fn missing_or_wrong_token_is_unauthenticated() {
    let server = Server::start(open_config()).await;
    for token in [None, Some("wrong")] {
        let mut c = server.client(token).await;
        assert_eq!(c.stats(v1::StatsRequest {}).await.unwrap_err().code(), Code::Unauthenticated);
        assert_eq!(insert_all(&mut c, vec![request("a", 1, 1, 2)]).await.unwrap_err().code(), Code::Unauthenticated);
    }
    assert_eq!(server.replay.stats().size, 0);
    server.stop().await;
}

#[tokio::test]
async fn unary_and_streaming_sampling() {
    let server = Server::start(open_config()).await;
    let mut c = server.client(Some(TOKEN)).await;
    insert_all(&mut c, vec![request("a", 1, 1, 50)]).await.unwrap();
    let batch = c.sample(v1::SampleRequest { batch_size: 128, ..Default::default() }).await.unwrap().into_inner();
    let batch = contracts::SampleBatch::try_from(batch).unwrap();
    assert_eq!(batch.len(), 128);
    let mut stream = c
        .sample_stream(v1::SampleStreamRequest { batch_size: 64, prefetch: 4, max_batches: 10, imitation: true, ..Default::default() })
        .await
        .unwrap()
        .into_inner();
    let mut n = 0;
    while let Some(b) = stream.next().await {
        assert_eq!(contracts::SampleBatch::try_from(b.unwrap()).unwrap().len(), 64);
        n += 1;
    }
    assert_eq!(n, 10);
    assert_eq!(server.replay.stats().samples_total, 11);
    server.stop().await;
}

#[tokio::test]
async fn snapshot_on_request_and_at_shutdown_restores_everything() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("replay.snap");
    let config = ReplayConfig { snapshot_path: Some(path.clone()), snapshot_interval: None, ..open_config() };
    let server = Server::start(config.clone()).await;
    let mut c = server.client(Some(TOKEN)).await;
    insert_all(&mut c, vec![request("a", 1, 1, 30), request("b", 1, 2, 20)]).await.unwrap();
    let reply = c.snapshot(v1::SnapshotRequest {}).await.unwrap().into_inner();
    assert_eq!(reply.transitions, 50);
    insert_all(&mut c, vec![request("a", 2, 3, 5)]).await.unwrap();
    server.stop().await; // writes the final snapshot

    let server = Server::start(config).await;
    let mut c = server.client(Some(TOKEN)).await;
    let stats = c.stats(v1::StatsRequest {}).await.unwrap().into_inner();
    assert_eq!(stats.size, 55);
    // Dedupe state survived: a resent batch is still a duplicate.
    let acks = insert_all(&mut c, vec![request("a", 2, 3, 5)]).await.unwrap();
    assert!(acks[0].duplicate);
    server.stop().await;
}

#[tokio::test]
async fn snapshot_without_a_path_is_a_failed_precondition() {
    let server = Server::start(open_config()).await;
    let mut c = server.client(Some(TOKEN)).await;
    assert_eq!(c.snapshot(v1::SnapshotRequest {}).await.unwrap_err().code(), Code::FailedPrecondition);
    server.stop().await;
}

/// `kill -9` of the server process while it writes a snapshot: the previous snapshot still loads.
#[tokio::test]
async fn kill_9_during_a_snapshot_leaves_the_previous_one_loadable() {
    let dir = tempfile::tempdir().unwrap();
    let snap = dir.path().join("replay.snap");
    // A large demonstration preload makes each snapshot take a while to write.
    let demos_path = dir.path().join("demos.safetensors");
    let transitions: Vec<Transition> = (0..40u8).flat_map(|e| episode(e, 100)).map(|t| Transition { is_demo: true, ..t }).collect();
    contracts::Demonstrations { episode: vec![0; transitions.len()], transitions, metadata: Default::default() }.save(&demos_path).unwrap();

    let demos_arg = demos_path.to_str().unwrap();
    let (mut child, addr) = spawn_replay_server(&["--snapshot-interval-s", "0", "--demos", demos_arg, "--snapshot", snap.to_str().unwrap()], Some(TOKEN)).await;
    let channel = Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
    let mut c = ReplayServiceClient::with_interceptor(channel, AttachBearer::new(Some(TOKEN)).unwrap());
    let first = c.snapshot(v1::SnapshotRequest {}).await.unwrap().into_inner();
    assert_eq!(first.transitions, 4000);
    insert_all(&mut c, vec![request("a", 1, 200, 10)]).await.unwrap();

    // Ask for another snapshot and kill the process as soon as its staging file appears; if a
    // write finishes before the poll sees it, ask again.
    let mut killed_mid_write = false;
    for _attempt in 0..10 {
        let mut client = c.clone();
        let pending = tokio::spawn(async move { client.snapshot(v1::SnapshotRequest {}).await });
        while !pending.is_finished() {
            if !contracts::files::staging_files(&snap).is_empty() {
                killed_mid_write = true;
                break;
            }
            tokio::time::sleep(Duration::from_micros(100)).await;
        }
        if killed_mid_write {
            break;
        }
    }
    child.kill_9();
    assert!(killed_mid_write, "never caught the server while it wrote a snapshot");

    let (buffer, _) = replay_server::snapshot::read(&snap, 50_000, false).expect("the snapshot on disk is whole");
    assert!(buffer.len() == 4000 || buffer.len() == 4010, "{} transitions", buffer.len());
}

/// The writer keeps unacknowledged batches across a server restart and resends them; every
/// transition it counts as acknowledged is counted by the (restored) server exactly once.
#[tokio::test]
async fn writer_survives_a_server_restart_without_loss_or_duplicates() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("replay.snap");
    let config = ReplayConfig { snapshot_path: Some(path.clone()), snapshot_interval: None, ..open_config() };
    let server = Server::start(config.clone()).await;
    let addr = server.addr;
    let mut writer = replay_client::ReplayWriter::new(&format!("http://{addr}"), Credentials::with_token(Some(TOKEN.into())), "actor-7").unwrap();
    for k in 0..20u8 {
        writer.send(episode(k, 5), 1).await;
    }
    writer.flush().await;
    assert_eq!(writer.acked_transitions(), 100);
    server.stop().await;

    // While the server is down the writer keeps what it cannot deliver.
    let resend = tokio::spawn(async move {
        for k in 20..30u8 {
            writer.send(episode(k, 5), 1).await;
        }
        writer.flush().await;
        writer
    });
    tokio::time::sleep(Duration::from_millis(300)).await;
    let server = Server::start_on(addr, config).await;
    let writer = tokio::time::timeout(Duration::from_secs(30), resend).await.unwrap().unwrap();
    assert_eq!(writer.acked_transitions(), 150);
    assert_eq!(writer.unacked(), 0);
    let stats = server.replay.stats();
    assert_eq!(stats.inserts_total, 150);
    assert_eq!(stats.size, 150);
    server.stop().await;
}

/// SIGTERM with a writer still connected: the process closes the stream, writes its snapshot and
/// exits 0.
#[tokio::test]
async fn sigterm_with_a_connected_writer_snapshots_and_exits_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let snap = dir.path().join("replay.snap");
    let (mut child, addr) = spawn_replay_server(&["--samples-per-insert", "0", "--snapshot", snap.to_str().unwrap()], None).await;
    let mut writer = replay_client::ReplayWriter::new(&format!("http://{addr}"), Credentials::none(), "actor-1").unwrap();
    for k in 0..5u8 {
        writer.send(episode(k, 4), 0).await;
    }
    writer.flush().await;
    let exited = tokio::task::spawn_blocking(move || child.sigterm_status()).await.unwrap();
    assert!(exited.success(), "{exited:?}");
    let (buffer, _) = replay_server::snapshot::read(&snap, 50_000, false).unwrap();
    assert_eq!(buffer.len(), 20);
}

/// Same-host actors over iceoryx2 shared memory and remote ones over gRPC fill one buffer, each
/// batch acknowledged once (malformed shared-memory batches: `shm::tests`).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn iceoryx2_and_grpc_feed_one_buffer() {
    let name = format!("td3fd-test/{}/grpc-and-shm", std::process::id());
    let server = Server::start(ReplayConfig { iceoryx2_service: Some(name.clone()), ..open_config() }).await;
    let mut grpc = replay_client::ReplayWriter::new(&format!("http://{}", server.addr), Credentials::with_token(Some(TOKEN.into())), "grpc-actor").unwrap();
    let mut shm = replay_client::ShmWriter::new(&name, "shm-actor").unwrap();
    for k in 0..5u8 {
        grpc.send(episode(k, 20), 1).await;
        shm.send(episode(100 + k, 30), 1).await;
    }
    grpc.flush().await;
    shm.flush().await;
    assert_eq!((grpc.acked_transitions(), shm.acked_transitions()), (100, 150));
    let stats = server.replay.stats();
    assert_eq!((stats.size, stats.actor_inserts_total, stats.duplicates_total), (250, 250, 0));
    // Frames are still stored once per step over shared memory: ≈ one frame per transition.
    assert!(stats.bytes_per_transition < 1.2 * DEPTH_FRAME_BYTES as f64 + 200.0, "{}", stats.bytes_per_transition);
    server.stop().await;
}

/// `batches` in-place batches of `len` steps from `writer`, chained on `previous` (the last s'),
/// each frame filled with its step number `k` (so s' of a step holds s's byte + 1).
async fn send_in_place(writer: &mut replay_client::ShmWriter, previous: &mut replay_client::arena::ShmFrame, k: &mut u8, batches: usize, len: usize) {
    for _ in 0..batches {
        let mut batch = Vec::new();
        for _ in 0..len {
            *k = k.wrapping_add(1);
            let mut frame = writer.frame();
            frame.fill(*k);
            let next = frame.freeze();
            batch.push(replay_client::shm::ShmTransition {
                depth: std::mem::replace(previous, next.clone()),
                state: [0.1; STATE_DIM],
                action: [0.5, 0.0, -0.5],
                reward: -0.1,
                next_depth: next,
                next_state: [0.2; STATE_DIM],
                terminated: false,
                truncated: false,
                is_demo: false,
            });
        }
        writer.send_frames(batch, 1).await;
    }
    writer.flush().await;
}

/// Every sampled transition's frames are the ones its actor wrote: s' = s + 1, byte for byte.
async fn assert_frames_intact(replay: &Replay) {
    let batch =
        replay.sample(proto::domain::SampleSpec { batch_size: 256, timeout: None, imitation: true, demo_share: 0.0, return_discount: 0.0 }).await.unwrap();
    for (s, next) in batch.depth.chunks_exact(DEPTH_FRAME_BYTES).zip(batch.next_depth.chunks_exact(DEPTH_FRAME_BYTES)) {
        assert!(s.iter().all(|&b| b == s[0]) && next.iter().all(|&b| b == next[0]), "a frame was overwritten");
        assert_eq!(next[0], s[0].wrapping_add(1), "s' is the step after s");
    }
}

/// Frames written in place into an actor's arena are stored there without a copy, held while the
/// buffer keeps them, and survive a replay-server restart: the old server's snapshot has them,
/// the new server frees the slots the old one held, and nothing is overwritten.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn iceoryx2_frames_in_place_survive_a_server_restart() {
    let dir = tempfile::tempdir().unwrap();
    let name = format!("td3fd-test/{}/in-place", std::process::id());
    let config = || ReplayConfig { iceoryx2_service: Some(name.clone()), snapshot_path: Some(dir.path().join("replay.snapshot")), ..open_config() };
    const SLOTS: usize = 256;
    let mut writer = replay_client::ShmWriter::with_arena_slots(&name, "in-place-actor", SLOTS as u32).unwrap();
    let arena = writer.arena().expect("an arena in /dev/shm").clone();
    let mut previous = {
        let mut first = writer.frame();
        first.fill(0);
        first.freeze()
    };
    let mut k = 0u8;

    let first = Server::start(config()).await;
    send_in_place(&mut writer, &mut previous, &mut k, 3, 20).await;
    assert_eq!(writer.acked_transitions(), 60);
    assert_eq!(first.replay.stats().size, 60);
    assert_frames_intact(&first.replay).await;
    assert_eq!(arena.free_slots(), SLOTS - 61, "the buffer holds the 61 frames of 60 chained steps");
    first.stop().await; // final snapshot

    let second = Server::start(config()).await;
    assert_eq!(second.replay.stats().size, 60, "restored from the snapshot");
    send_in_place(&mut writer, &mut previous, &mut k, 2, 20).await;
    assert_eq!(writer.acked_transitions(), 100);
    assert_eq!(second.replay.stats().size, 100);
    assert_frames_intact(&second.replay).await;
    // The restarted server holds its 41 frames (40 new s' and the s they start from); what the
    // old one held is free again (its frames were restored from the snapshot).
    assert_eq!(arena.free_slots(), SLOTS - 41);
    second.stop().await;
}

/// A depth frame carrying `(writer, step)` in its first five bytes, so that every stored
/// transition names who sent it and which step it was.
fn tagged_frame(writer: u8, step: u32) -> Vec<u8> {
    let mut frame = vec![writer.wrapping_mul(29); DEPTH_FRAME_BYTES];
    frame[0] = writer;
    frame[1..5].copy_from_slice(&step.to_le_bytes());
    frame
}

/// `len` chained steps of `writer` from `start`: step k goes from frame k to frame k + 1.
fn tagged_steps(writer: u8, start: u32, len: u32) -> Vec<Transition> {
    (start..start + len)
        .map(|k| Transition {
            observation: Observation { depth: tagged_frame(writer, k), state: [0.1; STATE_DIM] },
            action: [0.5, 0.0, -0.5],
            reward: -0.1,
            next_observation: Observation { depth: tagged_frame(writer, k + 1), state: [0.2; STATE_DIM] },
            terminated: false,
            truncated: false,
            is_demo: false,
        })
        .collect()
}

/// `(writer, step)` of every transition in a snapshot file.
fn tags_in_snapshot(path: &std::path::Path) -> Vec<(u8, u32)> {
    let (buffer, _) = replay_server::snapshot::read(path, 10_000_000, false).unwrap();
    buffer.transitions().iter().map(|t| (t.next_observation.depth[0], u32::from_le_bytes(t.next_observation.depth[1..5].try_into().unwrap()))).collect()
}

/// The acceptance test of durable acks: 4 writers over gRPC and 1 over iceoryx2 stream into a
/// replay-server process that is `kill -9`ed 10 times at random moments (snapshots every second
/// in between, so the log is truncated under load too) and restarted each time with the same
/// arguments. Writers keep every unacknowledged batch and resend it; at the end each has every
/// batch acknowledged, and the buffer holds each of those transitions exactly once.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn nothing_acknowledged_is_lost_or_doubled_across_ten_kill_9s() {
    use rand::{Rng, SeedableRng};
    let dir = tempfile::tempdir().unwrap();
    let snap = dir.path().join("replay.snap");
    let name = format!("td3fd-test/{}/kill-9", std::process::id());
    let snap_arg = snap.to_str().unwrap().to_string();
    let args = ["--samples-per-insert", "0", "--buffer-size", "1000000", "--snapshot-interval-s", "1", "--snapshot", &snap_arg, "--iceoryx2", &name];
    let (mut child, addr) = spawn_replay_server(&args, None).await;
    let url = format!("http://{addr}");
    let running = Arc::new(std::sync::atomic::AtomicBool::new(true));

    const STEPS: u32 = 8;
    let mut grpc_writers = Vec::new();
    for w in 0..4u8 {
        let (url, running) = (url.clone(), running.clone());
        grpc_writers.push(tokio::spawn(async move {
            let mut writer = replay_client::ReplayWriter::new(&url, Credentials::none(), &format!("grpc-{w}")).unwrap();
            let mut step = 0;
            while running.load(std::sync::atomic::Ordering::Relaxed) {
                writer.send(tagged_steps(w, step, STEPS), 1).await;
                step += STEPS;
                tokio::time::sleep(Duration::from_millis(3)).await;
            }
            writer.flush().await;
            assert_eq!(writer.acked_transitions(), u64::from(step), "grpc-{w}: every batch acknowledged in the end");
            (w, step)
        }));
    }
    let shm_writer = {
        let (name, running) = (name.clone(), running.clone());
        std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
            rt.block_on(async move {
                let mut writer = replay_client::ShmWriter::new(&name, "shm-0").unwrap();
                let mut step = 0;
                while running.load(std::sync::atomic::Ordering::Relaxed) {
                    writer.send(tagged_steps(4, step, STEPS), 1).await;
                    step += STEPS;
                    tokio::time::sleep(Duration::from_millis(3)).await;
                }
                writer.flush().await;
                assert_eq!(writer.acked_transitions(), u64::from(step), "shm-0: every batch acknowledged in the end");
                (4u8, step)
            })
        })
    };

    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for _kill in 0..10 {
        tokio::time::sleep(Duration::from_millis(rng.gen_range(200..1200))).await;
        child.kill_9(); // wherever it is: mid-sync, mid-snapshot, mid-ack
        child = Process::start("replay-server", replay_server_command(addr, &args, None));
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    running.store(false, std::sync::atomic::Ordering::Relaxed);
    let mut sent: Vec<(u8, u32)> = Vec::new();
    let mut finished = Vec::new();
    for h in grpc_writers {
        finished.push(tokio::time::timeout(Duration::from_secs(60), h).await.expect("a gRPC writer finished").unwrap());
    }
    finished.push(tokio::task::spawn_blocking(move || shm_writer.join().unwrap()).await.unwrap());
    for (w, steps) in finished {
        assert!(steps > 10 * STEPS, "writer {w} sent only {steps} steps");
        sent.extend((1..=steps).map(|k| (w, k)));
    }

    // SIGTERM: the final snapshot holds everything.
    assert!(tokio::task::spawn_blocking(move || child.sigterm_status()).await.unwrap().success());
    let mut stored = tags_in_snapshot(&snap);
    stored.sort_unstable();
    let before = stored.len();
    stored.dedup();
    assert_eq!(before, stored.len(), "{} transitions stored twice", before - stored.len());
    sent.sort_unstable();
    let missing: Vec<_> = sent.iter().filter(|t| stored.binary_search(t).is_err()).take(5).collect();
    assert!(missing.is_empty(), "acknowledged but not stored, e.g. {missing:?}");
    assert_eq!(stored.len(), sent.len(), "nothing stored that was not sent");
}

/// Sequence 0, incarnation 0, a gap, a jump ahead and a first batch above 1 are refused, naming
/// the field or the expected sequence; none is acknowledged and nothing is stored.
#[tokio::test]
async fn out_of_sequence_and_zero_ids_are_refused_by_name() {
    let server = Server::start(open_config()).await;
    let mut c = server.client(Some(TOKEN)).await;
    let with = |incarnation: u64, sequence: u64| {
        let mut r = request("strict", sequence, sequence as u8, 2);
        r.incarnation = incarnation;
        r
    };
    let e = insert_all(&mut c, vec![with(9, 0)]).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("sequence"), "{e}");
    let e = insert_all(&mut c, vec![with(0, 1)]).await.unwrap_err();
    assert_eq!(e.code(), Code::InvalidArgument);
    assert!(e.message().contains("incarnation"), "{e}");
    let e = insert_all(&mut c, vec![with(9, 5)]).await.unwrap_err();
    assert_eq!(e.code(), Code::FailedPrecondition);
    assert!(e.message().contains("starts at sequence 1"), "{e}");
    let acks = insert_all(&mut c, vec![with(9, 1), with(9, 2)]).await.unwrap();
    assert_eq!(acks.iter().map(|a| a.acked_sequence).collect::<Vec<_>>(), vec![1, 2]);
    for bad in [4, u64::MAX] {
        let e = insert_all(&mut c, vec![with(9, bad)]).await.unwrap_err();
        assert_eq!(e.code(), Code::FailedPrecondition, "sequence {bad}");
        assert!(e.message().contains("the next is 3"), "{e}");
    }
    // After the refusals the real writer goes on where it was.
    let acks = insert_all(&mut c, vec![with(9, 3)]).await.unwrap();
    assert_eq!((acks[0].acked_sequence, acks[0].stored, acks[0].duplicate), (3, 2, false));
    let stats = server.replay.stats();
    assert_eq!((stats.size, stats.duplicates_total), (6, 0));
    server.stop().await;
}

/// Two writer processes under one actor id (a copied `--id`, cloned hosts), and a writer
/// restarted under its id (whatever its clock says): each is its own incarnation, so no batch of
/// either is taken for a duplicate of the other's.
#[tokio::test]
async fn writers_sharing_an_actor_id_or_restarted_lose_nothing() {
    let server = Server::start(open_config()).await;
    let url = format!("http://{}", server.addr);
    let mut a = replay_client::ReplayWriter::new(&url, Credentials::with_token(Some(TOKEN.into())), "copied-id").unwrap();
    let mut b = replay_client::ReplayWriter::new(&url, Credentials::with_token(Some(TOKEN.into())), "copied-id").unwrap();
    assert_ne!(a.incarnation(), b.incarnation());
    for k in 0..10 {
        a.send(tagged_steps(1, k * 4, 4), 1).await;
        b.send(tagged_steps(2, k * 4, 4), 1).await;
    }
    a.flush().await;
    b.flush().await;
    drop(a);
    // The same id again, as after a restart with the clock stepped back: numbering starts at 1
    // under a fresh incarnation.
    let mut again = replay_client::ReplayWriter::new(&url, Credentials::with_token(Some(TOKEN.into())), "copied-id").unwrap();
    for k in 0..5 {
        again.send(tagged_steps(3, k * 4, 4), 1).await;
    }
    again.flush().await;
    assert_eq!((b.acked_transitions(), again.acked_transitions()), (40, 20));
    let stats = server.replay.stats();
    assert_eq!((stats.size, stats.duplicates_total), (100, 0));
    server.stop().await;
}

/// The loss that the write-ahead log prevents: 300 transitions acknowledged after the last snapshot, then
/// `kill -9` and a restart with the same `--snapshot`: all 300 are there (from the log).
#[tokio::test]
async fn acks_after_the_last_snapshot_survive_kill_9() {
    let dir = tempfile::tempdir().unwrap();
    let snap = dir.path().join("replay.snap");
    let snap_arg = snap.to_str().unwrap();
    let args = ["--samples-per-insert", "0", "--snapshot-interval-s", "0", "--snapshot", snap_arg];
    let (mut child, addr) = spawn_replay_server(&args, None).await;
    let mut writer = replay_client::ReplayWriter::new(&format!("http://{addr}"), Credentials::none(), "actor-1").unwrap();
    for k in 0..30 {
        writer.send(tagged_steps(1, k * 10, 10), 1).await;
    }
    writer.flush().await;
    assert_eq!(writer.acked_transitions(), 300);
    child.kill_9();
    assert!(!snap.exists(), "no snapshot was written: only the log has them");
    let mut child = spawn_replay_server_at(addr, &args, None).await;
    let channel = Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
    let mut c = ReplayServiceClient::with_interceptor(channel, AttachBearer::new(None).unwrap());
    let stats = c.stats(v1::StatsRequest {}).await.unwrap().into_inner();
    assert_eq!((stats.size, stats.durability.as_str()), (300, "wal"));
    // The writer resends nothing twice: it goes on under its incarnation after the restart.
    writer.send(tagged_steps(1, 300, 10), 1).await;
    writer.flush().await;
    let stats = c.stats(v1::StatsRequest {}).await.unwrap().into_inner();
    assert_eq!((stats.size, stats.duplicates_total), (310, 0));
    child.kill_9();
}

/// A crash long after the last snapshot does not stall the actors: 10 000 transitions inserted
/// and 10 000 batches drawn at the paper's ratio (one batch per transition, error buffer 256)
/// with no snapshot, then `kill -9`. The log brings the inserts back but not the learner's
/// batches; the restarted server's limiter resumes within its error buffer, so the writer's
/// next batch is stored within seconds instead of after 10 000 more batches.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn actors_insert_again_within_seconds_after_a_crash_10_000_batches_past_the_snapshot() {
    let dir = tempfile::tempdir().unwrap();
    let snap = dir.path().join("replay.snap");
    let args =
        ["--samples-per-insert", "1", "--error-buffer", "256", "--min-size-to-sample", "1", "--snapshot-interval-s", "0", "--snapshot", snap.to_str().unwrap()];
    let (mut child, addr) = spawn_replay_server(&args, None).await;
    let connect = || async move {
        let channel = Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
        ReplayServiceClient::with_interceptor(channel, AttachBearer::new(None).unwrap()).max_decoding_message_size(proto::serve::MAX_MESSAGE_BYTES)
    };
    let mut writer = replay_client::ReplayWriter::new(&format!("http://{addr}"), Credentials::none(), "actor-1").unwrap();
    let mut sampler = connect().await;
    for round in 0..50u32 {
        for k in 0..4 {
            writer.send(tagged_steps(1, round * 200 + k * 50, 50), 1).await;
        }
        writer.flush().await;
        let request = v1::SampleStreamRequest { batch_size: 1, prefetch: 8, max_batches: 200, ..Default::default() };
        let mut batches = sampler.sample_stream(request).await.unwrap().into_inner();
        let mut drawn = 0;
        while let Some(batch) = batches.next().await {
            batch.unwrap();
            drawn += 1;
        }
        assert_eq!(drawn, 200, "round {round}");
    }
    let stats = sampler.stats(v1::StatsRequest {}).await.unwrap().into_inner();
    assert_eq!((stats.size, stats.actor_inserts_total), (10_000, 10_000));
    child.kill_9();
    assert!(!snap.exists(), "no snapshot: the log alone has the 10 000 inserts");

    let mut child = spawn_replay_server_at(addr, &args, None).await;
    let restarted = std::time::Instant::now();
    writer.send(tagged_steps(1, 10_000, 50), 1).await;
    tokio::time::timeout(Duration::from_secs(20), writer.flush())
        .await
        .expect("the writer's next batch is stored within seconds of the restart, not after the learner re-draws 10 000 batches");
    let mut client = connect().await;
    let stats = client.stats(v1::StatsRequest {}).await.unwrap().into_inner();
    assert_eq!(stats.size, 10_050, "everything acknowledged before the crash, and the new batch");
    let diff = stats.rate_limiter.expect("the limiter's state").diff;
    assert!(diff <= 256.0 + 50.0, "the ratio holds within its error buffer (and one batch): diff {diff}");
    eprintln!("stored again {:.1} s after the restart, limiter diff {diff}", restarted.elapsed().as_secs_f64());
    child.kill_9();
}

/// A server whose iceoryx2 intake cannot open (here: a service name iceoryx2 refuses) keeps
/// serving gRPC but tells its probes NOT_SERVING; one whose intake opens is SERVING.
#[tokio::test]
async fn health_follows_the_iceoryx2_intake() {
    let health = |addr: std::net::SocketAddr| async move {
        let channel = Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
        let request = tonic_health::pb::HealthCheckRequest { service: "td3fd.v1.ReplayService".into() };
        tonic_health::pb::health_client::HealthClient::new(channel).check(request).await.unwrap().into_inner().status
    };
    let (serving, not_serving) =
        (tonic_health::pb::health_check_response::ServingStatus::Serving as i32, tonic_health::pb::health_check_response::ServingStatus::NotServing as i32);

    let broken = Server::start(ReplayConfig { iceoryx2_service: Some("x".repeat(300)), ..open_config() }).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_eq!(health(broken.addr).await, not_serving, "a server without its intake is not healthy");
    broken.client(Some(TOKEN)).await.stats(v1::StatsRequest {}).await.expect("gRPC is served all the same");
    broken.stop().await;

    let name = format!("td3fd-test/{}/health", std::process::id());
    let working = Server::start(ReplayConfig { iceoryx2_service: Some(name), ..open_config() }).await;
    tests::process::wait_for("the intake to open", Duration::from_secs(20), || async {
        if health(working.addr).await == serving { Ok(()) } else { Err("NOT_SERVING".to_string()) }
    })
    .await;
    working.stop().await;
}

/// One replay server per snapshot: a second one on the same path is refused at start, naming
/// the snapshot and the first one's PID, and touches nothing; once the first is killed with
/// SIGKILL, the kernel frees the lock and a new server starts on the same data.
#[tokio::test]
async fn a_second_server_on_one_snapshot_is_refused_until_the_first_is_killed() {
    let dir = tempfile::tempdir().unwrap();
    let snapshot = dir.path().join("replay.snap");
    let args = ["--snapshot", snapshot.to_str().unwrap()];
    let (mut first, _) = spawn_replay_server(&args, None).await;
    let second = run_bounded(replay_server_command(free_addr(), &args, None), Duration::from_secs(30), "a second replay server");
    let stderr = String::from_utf8_lossy(&second.stderr);
    assert!(!second.status.success(), "the second server must not start: {stderr}");
    assert!(stderr.contains(&format!("the replay snapshot {} is in use", snapshot.display())), "{stderr}");
    assert!(stderr.contains(&format!("PID {}", first.id())), "{stderr}");
    first.kill_9();
    let (_third, _) = spawn_replay_server(&args, None).await;
}

/// A full disk refuses batches, loses nothing and heals by itself: on a 16 MiB tmpfs filled to
/// the last byte, an insert fails with UNAVAILABLE naming the log and "No space left on device"
/// (nothing stored, and a snapshot fails without leaving a staged copy behind); once the space
/// is back the same batch is stored without a restart, and after `kill -9` every acknowledged
/// batch is there once. Needs root for the tmpfs (`TD3FD_SKIP_ROOT_TESTS=1` leaves it out).
#[tokio::test]
async fn a_full_disk_refuses_batches_and_intake_resumes_when_space_returns() {
    if tests::faults::root_tests_skipped() {
        eprintln!("TD3FD_SKIP_ROOT_TESTS=1: left out");
        return;
    }
    // Large enough that its log record needs new pages of the tmpfs even compressed (a small one
    // can fit in the unused end of the segment's last page).
    const BIG: usize = 300;
    let dir = tempfile::tempdir().unwrap();
    let disk = tests::faults::SmallDisk::mount(&dir.path().join("disk"), 16 << 20);
    let snap = disk.path().join("replay.snap");
    let args = ["--snapshot", snap.to_str().unwrap(), "--snapshot-interval-s", "0", "--samples-per-insert", "0"];
    let (mut child, addr) = spawn_replay_server(&args, None).await;
    let connect = || async move {
        let channel = Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
        ReplayServiceClient::with_interceptor(channel, AttachBearer::new(None).unwrap()).max_decoding_message_size(proto::serve::MAX_MESSAGE_BYTES)
    };
    let mut c = connect().await;
    insert_all(&mut c, vec![request("actor-1", 1, 1, 10)]).await.expect("a batch before the disk fills");

    let ballast = disk.fill();
    assert!(ballast > 0, "the ballast took the free space");
    for attempt in 0..2 {
        let refused = insert_all(&mut c, vec![request("actor-1", 2, 2, BIG)]).await.expect_err("no space: the batch is refused");
        assert_eq!(refused.code(), Code::Unavailable, "attempt {attempt}: {refused:?}");
        assert!(
            refused.message().contains("No space left on device") && refused.message().contains("write-ahead log"),
            "attempt {attempt}: {}",
            refused.message()
        );
    }
    let snapshot = c.snapshot(v1::SnapshotRequest {}).await.expect_err("no space for a snapshot either");
    assert!(snapshot.message().contains("No space left on device"), "{}", snapshot.message());
    assert_eq!(contracts::files::staging_files(&snap), Vec::<std::path::PathBuf>::new(), "no staged snapshot left on the full disk");
    assert_eq!(c.stats(v1::StatsRequest {}).await.unwrap().into_inner().size, 10, "nothing refused is stored");

    disk.free();
    let acks =
        insert_all(&mut c, vec![request("actor-1", 2, 2, BIG), request("actor-1", 3, 3, 10)]).await.expect("space is back: intake resumes without a restart");
    assert_eq!(acks.iter().map(|a| (a.acked_sequence, a.duplicate)).collect::<Vec<_>>(), vec![(2, false), (3, false)]);
    c.snapshot(v1::SnapshotRequest {}).await.expect("a snapshot once there is space");
    insert_all(&mut c, vec![request("actor-1", 4, 4, 10)]).await.unwrap();
    child.kill_9();

    let (mut child, addr) = spawn_replay_server(&args, None).await;
    let channel = Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
    let mut c = ReplayServiceClient::with_interceptor(channel, AttachBearer::new(None).unwrap());
    let stats = c.stats(v1::StatsRequest {}).await.unwrap().into_inner();
    assert_eq!((stats.size, stats.duplicates_total), (30 + BIG as u64, 0), "the four acknowledged batches, each once");
    let acks = insert_all(&mut c, vec![request("actor-1", 2, 2, BIG)]).await.unwrap();
    assert!(acks[0].duplicate, "the batch stored after the disk was freed is not stored again");
    child.kill_9();
}
