//! Replay-server throughput: inserts from 1 and 4 client processes over gRPC and over iceoryx2,
//! and mini-batches of 128 per second on the streaming sample path.
//!
//! `cargo bench -p replay-server --bench replay` prints one JSON line. The server runs in its own
//! process (the `replay-server` binary, rate limiter off), as Reverb's does in its peer
//! (`bench/peers/reverb_replay.py`). Each transition is s and s' (100 × 80 u8 frame + 6 floats
//! each), 3 action floats, reward and flags. Every client does what the actor does, step by step:
//! a new observation per step (a fresh frame, as the simulator returns one), recorded with
//! `Writer::record` (gRPC: a transition whose s' is a copy; iceoryx2: the frame copied once into
//! the writer's arena, s the previous s' frame itself) and sent in batches of 64 with `send_pending`.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use replay_server::client::{PendingSteps, Writer};
use sim::{DEPTH_FRAME_BYTES, Observation, STATE_DIM};

const SECONDS: f64 = 5.0;
/// Each client writes this long before it counts (connections made, an iceoryx2 writer's arena
/// pages backed: first-touch page faults are a once-per-process cost), alike for every transport.
const WARMUP_SECONDS: f64 = 2.0;

/// The observation of step `k`: a fresh frame, as the simulator's step returns.
fn observation(k: u64) -> Observation {
    Observation { depth: vec![(7u64.wrapping_mul(31).wrapping_add(k) % 251) as u8; DEPTH_FRAME_BYTES], state: [k as f32 * 0.01; STATE_DIM] }
}

/// Client role: insert for SECONDS after WARMUP_SECONDS, print the acknowledged transitions and
/// the seconds they took. `url` is a gRPC URL or `iceoryx2:<service name>`.
fn client(url: &str, id: &str) {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let mut writer = match url.strip_prefix("iceoryx2:") {
            Some(name) => Writer::Iceoryx2(replay_server::shm::ShmWriter::new(name, id).unwrap()),
            None => Writer::Grpc(replay_server::client::ReplayWriter::new(url, None, id).unwrap()),
        };
        let mut pending = PendingSteps::default();
        let mut k = 0u64;
        writer.begin(&mut pending, observation(k));
        let mut start = Instant::now();
        let mut warm = false;
        let mut acked_before = 0;
        loop {
            for _ in 0..64 {
                k += 1;
                writer.record(&mut pending, [0.5, 0.0, -0.5], -0.1, observation(k), false, false);
            }
            writer.send_pending(&mut pending, 0).await;
            if !warm && start.elapsed().as_secs_f64() >= WARMUP_SECONDS {
                writer.flush().await;
                (warm, acked_before, start) = (true, writer.acked_transitions(), Instant::now());
            }
            if warm && start.elapsed().as_secs_f64() >= SECONDS {
                break;
            }
        }
        writer.flush().await;
        println!("{} {}", writer.acked_transitions() - acked_before, start.elapsed().as_secs_f64());
    });
}

fn insert_rate(url: &str, processes: usize) -> f64 {
    let me = std::env::current_exe().unwrap();
    let children: Vec<_> = (0..processes)
        .map(|k| {
            Command::new(&me)
                .env("REPLAY_BENCH_CLIENT", format!("{url} bench-{processes}-{k}"))
                .stdout(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    let mut total = 0.0;
    let mut longest: f64 = 0.0;
    for c in children {
        let out = c.wait_with_output().unwrap();
        let text = String::from_utf8(out.stdout).unwrap();
        let mut parts = text.split_whitespace();
        total += parts.next().unwrap().parse::<f64>().unwrap();
        longest = longest.max(parts.next().unwrap().parse().unwrap());
    }
    total / longest
}

fn main() {
    if let Ok(spec) = std::env::var("REPLAY_BENCH_CLIENT") {
        let (url, id) = spec.split_once(' ').unwrap();
        return client(url, id);
    }
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    drop(listener);
    let shm = format!("td3fd-bench/{}/intake", std::process::id());
    let mut server = Command::new(env!("CARGO_BIN_EXE_replay-server"))
        .args(["--addr", &addr.to_string(), "--metrics-addr", "", "--samples-per-insert", "0", "--snapshot-interval-s", "0", "--iceoryx2", &shm])
        .env("RUST_LOG", "warn")
        .spawn()
        .unwrap();
    let url = format!("http://{addr}");
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().unwrap();
    rt.block_on(async {
        for _ in 0..100 {
            if tokio::net::TcpStream::connect(addr).await.is_ok() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        panic!("replay-server did not start");
    });

    let insert_1 = insert_rate(&url, 1);
    let insert_4 = insert_rate(&url, 4);
    let shm_url = format!("iceoryx2:{shm}");
    let shm_1 = insert_rate(&shm_url, 1);
    let shm_4 = insert_rate(&shm_url, 4);

    let sample_rate = rt.block_on(async {
        use proto::v1;
        use tokio_stream::StreamExt;
        let channel = proto::serve::endpoint(&url).unwrap().connect().await.unwrap();
        let mut c = v1::replay_service_client::ReplayServiceClient::new(channel).max_decoding_message_size(proto::serve::MAX_MESSAGE_BYTES);
        let mut stream = c
            .sample_stream(v1::SampleStreamRequest { batch_size: 128, prefetch: 8, max_batches: 0, imitation: true })
            .await
            .unwrap()
            .into_inner();
        let _ = stream.next().await;
        let start = Instant::now();
        let mut n = 0u64;
        while start.elapsed().as_secs_f64() < SECONDS {
            let batch = stream.next().await.unwrap().unwrap();
            // Decode as the learner does.
            let batch = sim::SampleBatch::try_from(batch).unwrap();
            assert_eq!(batch.len(), 128);
            n += 1;
        }
        n as f64 / start.elapsed().as_secs_f64()
    });
    server.kill().ok();
    server.wait().ok();

    // The peer, in the same run, after ours has released the machine.
    let root = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let python = root.join(".venv-peers/bin/python");
    let reverb: Option<serde_json::Value> = if python.exists() {
        let out = Command::new(&python).arg(root.join("bench/peers/reverb_replay.py")).stderr(Stdio::null()).output().unwrap();
        assert!(out.status.success(), "reverb peer failed");
        let text = String::from_utf8(out.stdout).unwrap();
        Some(serde_json::from_str(text.trim().lines().last().unwrap()).unwrap())
    } else {
        eprintln!("no .venv-peers: run scripts/setup-peers.sh for the Reverb comparison");
        None
    };
    let ratio = |ours: f64, key: &str| {
        reverb.as_ref().and_then(|r| r[key].as_f64()).map(|theirs| (ours / theirs * 100.0).round() / 100.0)
    };
    println!(
        "{}",
        serde_json::json!({
            "bench": "replay",
            "insert_transitions_per_second_1_process": insert_1.round(),
            "insert_transitions_per_second_4_processes": insert_4.round(),
            "sample_batches_of_128_per_second": (sample_rate * 10.0).round() / 10.0,
            "iceoryx2_insert_transitions_per_second_1_publisher": shm_1.round(),
            "iceoryx2_insert_transitions_per_second_4_publishers": shm_4.round(),
            "ratio_iceoryx2_to_grpc_1": (shm_1 / insert_1 * 100.0).round() / 100.0,
            "ratio_iceoryx2_to_grpc_4": (shm_4 / insert_4 * 100.0).round() / 100.0,
            "reverb": reverb,
            "ratio_insert_1_process": ratio(insert_1, "insert_items_per_second_1_process"),
            "ratio_insert_4_processes": ratio(insert_4, "insert_items_per_second_4_processes"),
            "ratio_sample": ratio(sample_rate, "sample_batches_of_128_per_second"),
        })
    );
}
