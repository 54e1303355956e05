//! Replay-server throughput: inserts from 1 and 4 client processes over gRPC and over iceoryx2,
//! with `--durability snapshot` (ack once in memory) and `--durability wal` (ack once in the
//! synced write-ahead log), the disk's own limit for synced writes of the same sizes, and
//! mini-batches of 128 per second on the streaming sample path.
//!
//! `cargo bench -p replay-server --bench replay` prints one JSON line. The server runs in its own
//! process (the `replay-server` binary, rate limiter off), as Reverb's does in its peer
//! (`bench/peers/reverb_replay.py`). Each transition is s and s' (100 × 80 u8 frame + 6 floats
//! each), 3 action floats, reward and flags. Every client does what the actor does, step by step:
//! a new observation per step, recorded with `Writer::record` (gRPC: a transition whose s' is a
//! copy; iceoryx2: the frame copied once into the writer's arena, s the previous s' frame itself)
//! and sent in batches of 64 with `send_pending`. The frames are real depth images: 512 of them,
//! rendered by the simulator along expert flights in world1 (the log compresses them, so a
//! constant frame would flatter it), one after another.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use replay_client::{PendingSteps, Writer};
use sim::{DEPTH_FRAME_BYTES, Observation, STATE_DIM};

const SECONDS: f64 = 5.0;
/// Each client writes this long before it counts (connections made, an iceoryx2 writer's arena
/// pages backed: first-touch page faults are a once-per-process cost), alike for every transport.
const WARMUP_SECONDS: f64 = 2.0;

/// Depth frames the simulator renders along expert flights in world1.
fn rendered_frames(n: usize) -> Vec<Vec<u8>> {
    use sim::Policy;
    let world = std::sync::Arc::new(sim::World::generate(sim::WorldKind::World1, 0));
    let mut env = sim::Env::new(world, sim::EnvConfig::default());
    let mut expert = sim::Expert::default();
    let mut frames = Vec::with_capacity(n);
    for seed in 0.. {
        let mut observation = env.reset(seed);
        expert.reset(&env);
        loop {
            frames.push(observation.depth.clone());
            if frames.len() == n {
                return frames;
            }
            let result = env.step(&expert.act(&env, &observation));
            if result.terminated || result.truncated {
                break;
            }
            observation = result.observation;
        }
    }
    unreachable!()
}

/// The observation of step `k`: a fresh copy of a rendered frame, as the simulator's step returns.
fn observation(frames: &[Vec<u8>], k: u64) -> Observation {
    Observation { depth: frames[k as usize % frames.len()].clone(), state: [(k % 100) as f32 * 0.01; STATE_DIM] }
}

/// Client role: insert for SECONDS after WARMUP_SECONDS, print the acknowledged transitions and
/// the seconds they took. `url` is a gRPC URL or `iceoryx2:<service name>`.
fn client(url: &str, id: &str) {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
    rt.block_on(async {
        let mut writer = match url.strip_prefix("iceoryx2:") {
            Some(name) => Writer::Iceoryx2(replay_client::ShmWriter::new(name, id).unwrap()),
            None => Writer::Grpc(replay_client::ReplayWriter::new(url, proto::security::Credentials::none(), id).unwrap()),
        };
        let frames = rendered_frames(512);
        let mut pending = PendingSteps::default();
        let mut k = 0u64;
        writer.begin(&mut pending, observation(&frames, k));
        let mut start = Instant::now();
        let mut warm = false;
        let mut acked_before = 0;
        loop {
            for _ in 0..64 {
                k += 1;
                writer.record(&mut pending, [0.5, 0.0, -0.5], -0.1, observation(&frames, k), false, false);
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
        .map(|k| Command::new(&me).env("REPLAY_BENCH_CLIENT", format!("{url} bench-{processes}-{k}")).stdout(Stdio::piped()).spawn().unwrap())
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

/// The synced write rate the disk gives in `dir`: records of `record_bytes` appended and
/// `fdatasync`ed `per_sync` at a time (as the log's group commit does), for SECONDS. Bytes/s.
fn disk_limit(dir: &std::path::Path, record_bytes: usize, per_sync: usize) -> f64 {
    use std::io::Write;
    let path = dir.join("disk-limit.bin");
    let mut file = std::fs::OpenOptions::new().create(true).truncate(true).write(true).open(&path).unwrap();
    let record: Vec<u8> = (0..record_bytes).map(|i| (i * 7 % 251) as u8).collect();
    let start = Instant::now();
    let mut written = 0usize;
    while start.elapsed().as_secs_f64() < SECONDS {
        for _ in 0..per_sync {
            file.write_all(&record).unwrap();
        }
        file.sync_data().unwrap();
        written += record_bytes * per_sync;
    }
    let rate = written as f64 / start.elapsed().as_secs_f64();
    drop(file);
    std::fs::remove_file(path).ok();
    rate
}

/// One server process with `durability`; insert rates over both transports, and (snapshot
/// durability only) the sample rate. Returns the JSON fields and the server's log counters.
fn measure(durability: &str, dir: &std::path::Path, with_sampling: bool) -> serde_json::Value {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    drop(listener);
    let shm = format!("td3fd-bench/{}/{durability}", std::process::id());
    let snapshot = dir.join(format!("{durability}.snapshot"));
    let mut server = Command::new(env!("CARGO_BIN_EXE_replay-server"))
        .args(["--addr", &addr.to_string(), "--metrics-addr", "", "--samples-per-insert", "0", "--snapshot-interval-s", "0", "--iceoryx2", &shm])
        .args(["--durability", durability, "--snapshot", snapshot.to_str().unwrap(), "--buffer-size", "50000"])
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

    let (sample_rate, stats) = rt.block_on(async {
        use proto::v1;
        use tokio_stream::StreamExt;
        let channel = proto::security::Credentials::none().endpoint(&url).unwrap().connect().await.unwrap();
        let mut c = v1::replay_service_client::ReplayServiceClient::new(channel).max_decoding_message_size(proto::serve::MAX_MESSAGE_BYTES);
        let stats = c.stats(v1::StatsRequest {}).await.unwrap().into_inner();
        if !with_sampling {
            return (None, stats);
        }
        let mut stream = c
            .sample_stream(v1::SampleStreamRequest { batch_size: 128, prefetch: 8, max_batches: 0, imitation: true, ..Default::default() })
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
        (Some(n as f64 / start.elapsed().as_secs_f64()), stats)
    });
    server.kill().ok();
    server.wait().ok();
    assert_eq!(stats.durability, durability, "the server ran with --durability {durability}");
    let per_record = if stats.wal_records > 0 { stats.wal_bytes as f64 / stats.wal_records as f64 } else { 0.0 };
    serde_json::json!({
        "insert_1": insert_1, "insert_4": insert_4, "shm_1": shm_1, "shm_4": shm_4,
        "sample": sample_rate,
        "wal_records": stats.wal_records, "wal_syncs": stats.wal_syncs, "wal_bytes": stats.wal_bytes,
        "wal_bytes_per_record": per_record,
        "wal_records_per_sync": if stats.wal_syncs > 0 { stats.wal_records as f64 / stats.wal_syncs as f64 } else { 0.0 },
    })
}

fn main() {
    if let Ok(spec) = std::env::var("REPLAY_BENCH_CLIENT") {
        let (url, id) = spec.split_once(' ').unwrap();
        return client(url, id);
    }
    // On the disk the target directory is on (where a server's --snapshot would be).
    let root = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let scratch = root.join("target/bench/replay");
    std::fs::create_dir_all(&scratch).unwrap();
    let dir = tempfile::tempdir_in(&scratch).unwrap();

    let memory = measure("snapshot", dir.path(), true);
    let wal = measure("wal", dir.path(), false);
    // The disk's limit for what the log writes: uncompressed batches of 64 transitions (one
    // 8 000-byte frame each, frames chained) synced one by one, and as many per sync as the
    // log's group commit took.
    let batch_bytes = 64 * (DEPTH_FRAME_BYTES + 80);
    let per_sync = wal["wal_records_per_sync"].as_f64().unwrap_or(1.0).round().max(1.0) as usize;
    let disk_one = disk_limit(dir.path(), batch_bytes, 1);
    let disk_grouped = disk_limit(dir.path(), batch_bytes, per_sync);
    let transitions_per_second = |bytes_per_second: f64| bytes_per_second / (DEPTH_FRAME_BYTES + 80) as f64;
    let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap_or(0.0);
    let insert_1 = f(&memory, "insert_1");
    let insert_4 = f(&memory, "insert_4");
    let shm_1 = f(&memory, "shm_1");
    let shm_4 = f(&memory, "shm_4");
    let sample_rate = f(&memory, "sample");
    let compression = if f(&wal, "wal_bytes_per_record") > 0.0 { batch_bytes as f64 / f(&wal, "wal_bytes_per_record") } else { 0.0 };
    let round2 = |x: f64| (x * 100.0).round() / 100.0;

    // The peer, in the same run, after ours has released the machine.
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
    let ratio = |ours: f64, key: &str| reverb.as_ref().and_then(|r| r[key].as_f64()).map(|theirs| (ours / theirs * 100.0).round() / 100.0);
    println!(
        "{}",
        serde_json::json!({
            "bench": "replay",
            "durability_snapshot": "ack once in memory (the numbers without a prefix)",
            "insert_transitions_per_second_1_process": insert_1.round(),
            "insert_transitions_per_second_4_processes": insert_4.round(),
            "sample_batches_of_128_per_second": (sample_rate * 10.0).round() / 10.0,
            "iceoryx2_insert_transitions_per_second_1_publisher": shm_1.round(),
            "iceoryx2_insert_transitions_per_second_4_publishers": shm_4.round(),
            "ratio_iceoryx2_to_grpc_1": (shm_1 / insert_1 * 100.0).round() / 100.0,
            "ratio_iceoryx2_to_grpc_4": (shm_4 / insert_4 * 100.0).round() / 100.0,
            "wal_insert_transitions_per_second_1_process": f(&wal, "insert_1").round(),
            "wal_insert_transitions_per_second_4_processes": f(&wal, "insert_4").round(),
            "wal_iceoryx2_insert_transitions_per_second_1_publisher": f(&wal, "shm_1").round(),
            "wal_iceoryx2_insert_transitions_per_second_4_publishers": f(&wal, "shm_4").round(),
            "ratio_wal_to_snapshot_grpc_4": round2(f(&wal, "insert_4") / insert_4),
            "ratio_wal_to_snapshot_iceoryx2_4": round2(f(&wal, "shm_4") / shm_4),
            "wal_batches_per_sync": round2(f(&wal, "wal_records_per_sync")),
            "wal_compression": round2(compression),
            "disk_synced_bytes_per_second_one_batch_per_sync": disk_one.round(),
            "disk_synced_bytes_per_second_grouped": disk_grouped.round(),
            "disk_limit_uncompressed_transitions_per_second_one_batch_per_sync": transitions_per_second(disk_one).round(),
            "disk_limit_uncompressed_transitions_per_second_grouped": transitions_per_second(disk_grouped).round(),
            "ratio_wal_grpc_4_to_disk_limit_grouped": round2(f(&wal, "insert_4") / transitions_per_second(disk_grouped)),
            "reverb": reverb,
            "ratio_insert_1_process": ratio(insert_1, "insert_items_per_second_1_process"),
            "ratio_insert_4_processes": ratio(insert_4, "insert_items_per_second_4_processes"),
            "ratio_sample": ratio(sample_rate, "sample_batches_of_128_per_second"),
            "ratio_wal_insert_4_processes_to_reverb": ratio(f(&wal, "insert_4"), "insert_items_per_second_4_processes"),
        })
    );
}
