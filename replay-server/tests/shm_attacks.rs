//! Hostile same-host processes against a running `replay-server` over its iceoryx2 intake: each
//! attack of the trust model (ARCHITECTURE.md, "The iceoryx2 intake's trust model") is made
//! while honest writers keep sending, and the server must refuse what it should, keep serving
//! everyone else, and lose nothing it acknowledged.

use std::io::{Read, Write};
use std::time::{Duration, Instant};

use contracts::{DEPTH_FRAME_BYTES, Observation, STATE_DIM, Transition};
use iceoryx2::prelude::*;
use proto::auth::AttachBearer;
use proto::security::Credentials;
use proto::v1;
use proto::v1::replay_service_client::ReplayServiceClient;
use replay_client::arena::{ARENA_DIR, ARENA_PREFIX, ClientArena, ShmFrame};
use replay_client::shm::{ShmAck, ShmTransition, open_service};
use tests::process::{Process, free_addr, wait_until_listening};
use tonic::transport::Channel;

const TOKEN: &str = "shm-attack-token";

/// A process's own iceoryx2 client of the intake, sending whatever bytes it is given.
struct RawClient {
    client: iceoryx2::port::client::Client<ipc::Service, [u8], (), ShmAck, ()>,
    _service: replay_client::shm::IntakeService,
    _node: Node<ipc::Service>,
}

impl RawClient {
    fn new(name: &str) -> RawClient {
        let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
        let service = open_service(&node, name).unwrap();
        let client = service.client_builder().initial_max_slice_len(1 << 16).create().unwrap();
        RawClient { client, _service: service, _node: node }
    }

    /// Sends `bytes` as one batch and returns the server's answer.
    fn send(&self, bytes: &[u8]) -> ShmAck {
        let request = self.client.loan_slice_uninit(bytes.len()).unwrap().write_from_slice(bytes);
        let pending = request.send().unwrap();
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            if let Some(response) = pending.receive().unwrap() {
                return *response.payload();
            }
            assert!(Instant::now() < deadline, "no answer from the intake");
            std::thread::sleep(Duration::from_millis(1));
        }
    }
}

/// A one-transition batch (layout in `replay_client::shm`) from `actor`, naming `arena` and with
/// both frames in `slot` of it.
fn crafted(actor: &str, sequence: u64, arena: &str, slot: u32) -> Vec<u8> {
    let pad = |b: &mut Vec<u8>| b.resize(b.len().div_ceil(8) * 8, 0);
    let mut b = Vec::new();
    b.extend_from_slice(b"TDSH");
    b.extend_from_slice(&3u16.to_le_bytes());
    b.extend_from_slice(&(actor.len() as u16).to_le_bytes());
    b.extend_from_slice(&1u32.to_le_bytes());
    b.extend_from_slice(&(arena.len() as u16).to_le_bytes());
    b.extend_from_slice(&0u16.to_le_bytes());
    b.extend_from_slice(&sequence.to_le_bytes());
    b.extend_from_slice(&1u64.to_le_bytes()); // policy version
    b.extend_from_slice(&77u64.to_le_bytes()); // incarnation
    b.extend_from_slice(actor.as_bytes());
    pad(&mut b);
    b.extend_from_slice(arena.as_bytes());
    pad(&mut b);
    b.extend_from_slice(&[16 | 32, 0, 0, 0]); // s' and s in slots
    for v in [[0.1f32; STATE_DIM].as_slice(), &[0.5, 0.0, -0.5], &[-0.1], &[0.2; STATE_DIM]] {
        for x in v {
            b.extend_from_slice(&x.to_le_bytes());
        }
    }
    for _ in 0..2 {
        b.extend_from_slice(&slot.to_le_bytes());
        b.extend_from_slice(&0u32.to_le_bytes());
    }
    b
}

/// An episode whose frames are uniform and never zero (`tag * 17 + step`, tags 1..=9).
fn episode(tag: u8, len: usize) -> Vec<Transition> {
    let frame = |k: usize| vec![tag * 17 + k as u8; DEPTH_FRAME_BYTES];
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

/// `len` steps written in place into `writer`'s arena, frames filled with 1, 2, …
fn in_place(writer: &replay_client::ShmWriter, len: u8) -> Vec<ShmTransition> {
    let frame = |v: u8| -> ShmFrame {
        let mut f = writer.frame();
        assert!(f.in_shared_memory());
        f.fill(v);
        f.freeze()
    };
    let mut previous = frame(1);
    (2..len + 2)
        .map(|v| {
            let next = frame(v);
            ShmTransition {
                depth: std::mem::replace(&mut previous, next.clone()),
                state: [0.1; STATE_DIM],
                action: [0.5, 0.0, -0.5],
                reward: -0.1,
                next_depth: next,
                next_state: [0.2; STATE_DIM],
                terminated: false,
                truncated: false,
                is_demo: false,
            }
        })
        .collect()
}

fn scrape(addr: std::net::SocketAddr) -> String {
    let mut stream = std::net::TcpStream::connect(addr).unwrap();
    stream.set_read_timeout(Some(Duration::from_secs(10))).unwrap();
    stream.write_all(b"GET /metrics HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n").unwrap();
    let mut text = String::new();
    stream.read_to_string(&mut text).unwrap();
    text
}

fn metric(text: &str, name: &str) -> f64 {
    text.lines().find_map(|l| l.strip_prefix(name).and_then(|v| v.trim().parse().ok())).unwrap_or_else(|| panic!("no {name} in {text}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_local_processes_cost_the_server_nothing_but_their_own_frames() {
    let name = format!("td3fd-test/{}/attacks", std::process::id());
    let (addr, metrics) = (free_addr(), free_addr());
    let mut command = std::process::Command::new(env!("CARGO_BIN_EXE_replay-server"));
    command
        .args(["--addr", &addr.to_string(), "--metrics-addr", &metrics.to_string(), "--open-metrics", "--iceoryx2", &name])
        .args(["--samples-per-insert", "0", "--min-size-to-sample", "1"])
        .env("RUST_LOG", "warn")
        .env("TD3FD_TOKEN", TOKEN);
    let mut server = Process::start("replay-server", command);
    wait_until_listening(addr, Duration::from_secs(10)).await;
    let mut honest = replay_client::ShmWriter::new(&name, "honest").unwrap();
    let honest_arena = honest.arena().expect("an arena in /dev/shm").name().to_string();
    let mut remote = replay_client::ReplayWriter::new(&format!("http://{addr}"), Credentials::with_token(Some(TOKEN.into())), "remote").unwrap();
    for tag in 1..=3 {
        honest.send(episode(tag, 20), 1).await;
        remote.send(episode(tag + 3, 20), 1).await;
    }
    honest.flush().await;
    remote.flush().await;
    assert_eq!((honest.acked_transitions(), remote.acked_transitions()), (60, 60));

    let evil = RawClient::new(&name);
    let refused = |ack: ShmAck, what: &str| assert_eq!(ack.error, 1, "{what}: refused as malformed, not stored ({ack:?})");
    // 1. A batch naming another writer's arena (its frames would become the other's).
    refused(evil.send(&crafted("evil", 1, &honest_arena, 0)), "another writer's arena");
    // 2. An arena file of the right name whose header declares 2^32 - 1 slots.
    let huge = format!("{ARENA_PREFIX}evil.{}.1", std::process::id());
    let mut header = vec![0u8; 4096];
    header[..4].copy_from_slice(b"TDFA");
    header[4..8].copy_from_slice(&1u32.to_le_bytes());
    header[8..12].copy_from_slice(&(DEPTH_FRAME_BYTES as u32).to_le_bytes());
    header[12..16].copy_from_slice(&u32::MAX.to_le_bytes());
    let huge_path = std::path::Path::new(ARENA_DIR).join(&huge);
    std::fs::write(&huge_path, &header).unwrap();
    refused(evil.send(&crafted("evil", 1, &huge, 0)), "an arena header out of bounds");
    std::fs::remove_file(&huge_path).unwrap();
    // 3. An arena that does not exist, and a slot past the end of one that does.
    refused(evil.send(&crafted("evil", 1, &format!("{ARENA_PREFIX}evil.1.2"), 0)), "a missing arena");
    let small = ClientArena::create("evil", 4).unwrap();
    refused(evil.send(&crafted("evil", 1, small.name(), 99)), "a slot past the arena's end");
    // 4. Bytes that are not a batch at all.
    refused(evil.send(&[0xA5; 999]), "garbage");
    refused(evil.send(&crafted("evil", 1, small.name(), 0)[..60]), "a truncated batch");

    // 5. A writer that truncates its own arena once the server holds frames in it: reading them
    // would raise SIGBUS in the server.
    let mut shrinker = replay_client::ShmWriter::with_arena_slots(&name, "shrinker", 64).unwrap();
    let shrunk = std::path::Path::new(ARENA_DIR).join(shrinker.arena().unwrap().name());
    shrinker.send_frames(in_place(&shrinker, 20), 1).await;
    shrinker.flush().await;
    assert_eq!(shrinker.acked_transitions(), 20);
    std::fs::OpenOptions::new().write(true).open(&shrunk).unwrap().set_len(0).unwrap();

    // Sampling reads every stored frame, the shrunk arena's included.
    let channel = Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
    let mut client = ReplayServiceClient::with_interceptor(channel, AttachBearer::new(Some(TOKEN)).unwrap()).max_decoding_message_size(64 << 20);
    let mut zero_frames = 0;
    for _ in 0..8 {
        let batch = client.sample(v1::SampleRequest { batch_size: 256, ..Default::default() }).await.expect("the server samples on");
        let batch = contracts::SampleBatch::try_from(batch.into_inner()).unwrap();
        for frame in batch.depth.chunks_exact(DEPTH_FRAME_BYTES).chain(batch.next_depth.chunks_exact(DEPTH_FRAME_BYTES)) {
            assert!(frame.iter().all(|&b| b == frame[0]), "every frame is whole: an actor's, or zeros for the shrunk arena");
            zero_frames += usize::from(frame[0] == 0);
        }
    }
    assert!(zero_frames > 0, "the shrunk arena's frames were sampled (as zeros)");
    assert!(server.alive(), "the server survived reading a shrunk arena");

    // The shrinker's later batches are refused (its arena is gone); everyone else goes on.
    shrinker.send_frames(in_place(&shrinker, 5), 1).await;
    shrinker.flush().await;
    assert_eq!(shrinker.acked_transitions(), 20, "batches naming the shrunk arena are not stored");
    for tag in 7..=8 {
        honest.send(episode(tag, 20), 1).await;
        remote.send(episode(tag, 20), 1).await;
    }
    honest.flush().await;
    remote.flush().await;
    assert_eq!((honest.acked_transitions(), remote.acked_transitions()), (100, 100));

    let text = scrape(metrics);
    assert!(metric(&text, "td3fd_replay_arena_faults_total") >= 1.0, "the fault was taken and counted");
    assert!(metric(&text, "td3fd_replay_rejects_total") >= 7.0, "{text}");
    let stats = client.stats(v1::StatsRequest {}).await.unwrap().into_inner();
    assert_eq!(stats.size, 220, "every acknowledged transition is stored, nothing else");
    assert!(server.sigterm_status().success(), "and it shuts down cleanly");
}
