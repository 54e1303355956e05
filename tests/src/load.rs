//! A load run against one replay server and one learner (`td3fd replay-server` and `td3fd
//! learner` processes): many writers, each on its own thread with its own connection (gRPC) or
//! its own iceoryx2 port and frame arena, as actor processes have them, each also holding a
//! policy stream from the learner, as actors do; the learner samples and trains as fast as it
//! can (TD3, one thread: the rate limiter is off) and broadcasts its policy every 20 updates.
//! Every writer sends a 64-transition batch and waits for its ack before the next (one batch in
//! flight: the ack latency is the round trip under the load of all the others), at a paced
//! rate. At the end it flushes, and the server's counts are checked against the acks.
//! Without the learner (`LoadSpec::learner` false) a `SampleStream` reader stands in for it.
//!
//! Used by `td3fd/tests/load.rs` (16 writers, in CI) and `cargo bench -p td3fd --bench load`
//! (64 + 8 writers for minutes; RELIABILITY.md has its figures).

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use contracts::{DEPTH_FRAME_BYTES, Observation, STATE_DIM};
use proto::security::Credentials;
use proto::v1;
use replay_client::{PendingSteps, Writer};

use crate::process::{Process, free_addr, replay_stats, wait_until_listening};

/// What to run.
#[derive(Debug, Clone)]
pub struct LoadSpec {
    /// Writers over gRPC.
    pub grpc_writers: usize,
    /// Writers over iceoryx2.
    pub shm_writers: usize,
    /// How long the writers insert.
    pub duration: Duration,
    /// Batches per second each writer sends at most.
    pub batches_per_s: f64,
    /// The replay server's buffer capacity (the run inserts more, so eviction is part of it).
    pub buffer_size: usize,
    /// Run a learner (it samples, trains and streams its policy to every writer); otherwise a
    /// `SampleStream` reader stands in for it.
    pub learner: bool,
}

/// What a load run measured.
#[derive(Debug, Clone)]
pub struct LoadReport {
    /// Writers that ran, in all.
    pub writers: usize,
    /// Wall-clock of the inserting.
    pub seconds: f64,
    /// Transitions the writers saw acknowledged.
    pub acked: u64,
    /// Transitions the server counts as inserted by actors.
    pub stored: u64,
    /// Batches the server acknowledged as already stored.
    pub duplicates: u64,
    /// Rejected transitions, by field, as the server counts them.
    pub rejects: u64,
    /// Batches the sampler received (with a learner: its updates).
    pub sampled_batches: u64,
    /// With a learner: policy broadcasts each writer received, fewest and most.
    pub policies_received: Option<(u64, u64)>,
    /// With a learner: its resident memory, the largest seen.
    pub learner_rss_mib: Option<f64>,
    /// Ack latency percentiles (one batch in flight per writer), milliseconds.
    pub ack_ms_p50: f64,
    /// 99th percentile.
    pub ack_ms_p99: f64,
    /// Largest.
    pub ack_ms_max: f64,
    /// The server's resident memory: at the start (after loading), the largest seen, at the end.
    pub rss_mib: (f64, f64, f64),
}

impl LoadReport {
    /// Acknowledged transitions per second, all writers together.
    pub fn acked_per_s(&self) -> f64 {
        self.acked as f64 / self.seconds
    }

    /// One Markdown table row: writers, seconds, acked/s, p50, p99, max, RSS start/max/end,
    /// acked, stored, duplicates, then the learner's updates (or the sampler's batches), the
    /// policies each writer received (fewest–most) and the learner's largest RSS.
    pub fn markdown_row(&self, label: &str) -> String {
        let policies = self.policies_received.map_or("–".to_string(), |(lo, hi)| format!("{lo}–{hi}"));
        let learner_rss = self.learner_rss_mib.map_or("–".to_string(), |m| format!("{m:.0}"));
        format!(
            "| {label} | {} | {:.0} | {:.0} | {:.1} | {:.1} | {:.1} | {:.0} / {:.0} / {:.0} | {} | {} | {} | {} | {policies} | {learner_rss} |",
            self.writers,
            self.seconds,
            self.acked_per_s(),
            self.ack_ms_p50,
            self.ack_ms_p99,
            self.ack_ms_max,
            self.rss_mib.0,
            self.rss_mib.1,
            self.rss_mib.2,
            self.acked,
            self.stored,
            self.duplicates,
            self.sampled_batches,
        )
    }

    /// The header of [`markdown_row`](Self::markdown_row).
    pub const MARKDOWN_HEADER: &'static str = "| run | writers | seconds | acked transitions/s | ack p50 ms | ack p99 ms | ack max ms | server RSS MiB start / max / end | acked | stored | duplicates | learner updates (sampler batches) | policies received per writer | learner RSS MiB max |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|";
}

fn rss_mib(pid: u32) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap_or_default();
    status.lines().find_map(|l| l.strip_prefix("VmRSS:")).and_then(|v| v.split_whitespace().next()?.parse::<f64>().ok()).map_or(0.0, |kib| kib / 1024.0)
}

/// Frames that are not all alike (the log compresses them), cheap to make.
fn frames() -> Vec<Vec<u8>> {
    (0..64u32).map(|k| (0..DEPTH_FRAME_BYTES as u32).map(|i| ((i * 31 + k * 97) ^ (i >> 5)) as u8).collect()).collect()
}

fn observation(frames: &[Vec<u8>], k: u64) -> Observation {
    Observation { depth: frames[k as usize % frames.len()].clone(), state: [(k % 100) as f32 * 0.01; STATE_DIM] }
}

/// An actor's policy stream from the learner at `url`, reopened whenever it ends, until `stop`:
/// counts the policies received.
async fn follow_policy(url: String, actor_id: String, stop: Arc<AtomicBool>, received: Arc<AtomicU64>) {
    let mut have = 0;
    while !stop.load(Ordering::Relaxed) {
        let request = v1::PolicyRequest { actor_id: actor_id.clone(), have_version: have };
        let opened = async { proto::clients::learner(&url, &Credentials::none()).await?.stream_policy(request).await.map_err(anyhow::Error::from) };
        let Ok(stream) = opened.await else {
            tokio::time::sleep(Duration::from_millis(200)).await;
            continue;
        };
        let mut stream = stream.into_inner();
        while let Some(Ok(policy)) = tokio_stream::StreamExt::next(&mut stream).await {
            have = policy.version;
            received.fetch_add(1, Ordering::Relaxed);
            if stop.load(Ordering::Relaxed) {
                return;
            }
        }
    }
}

/// One writer's loop on its own thread: paced batches, each waited for (and, with a learner,
/// its policy stream followed beside them); returns acked transitions and the ack latencies (ms).
fn writer_thread(
    mut writer: Writer,
    spec: LoadSpec,
    start_at: Instant,
    stop: Arc<AtomicBool>,
    policy: Option<(String, String, Arc<AtomicU64>)>,
) -> (u64, Vec<f64>) {
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().expect("a runtime");
    if let Some((url, id, received)) = policy {
        rt.spawn(follow_policy(url, id, stop.clone(), received));
    }
    rt.block_on(async move {
        let frames = frames();
        let mut pending = PendingSteps::default();
        let mut k = 0u64;
        writer.begin(&mut pending, observation(&frames, k));
        let mut latencies = Vec::new();
        let period = Duration::from_secs_f64(1.0 / spec.batches_per_s);
        tokio::time::sleep_until(start_at.into()).await;
        let mut next = Instant::now();
        while !stop.load(Ordering::Relaxed) {
            for _ in 0..64 {
                k += 1;
                writer.record(&mut pending, [0.5, 0.0, -0.5], -0.1, observation(&frames, k), false, false);
            }
            let sent = Instant::now();
            writer.send_pending(&mut pending, 0).await;
            writer.flush().await;
            latencies.push(sent.elapsed().as_secs_f64() * 1e3);
            next += period;
            tokio::time::sleep_until(next.max(Instant::now()).into()).await;
        }
        writer.flush().await;
        (writer.acked_transitions(), latencies)
    })
}

/// Runs `spec` against a fresh replay server and (with [`LoadSpec::learner`]) learner: `td3fd
/// replay-server` and `td3fd learner` processes of the binary at `td3fd`, files in `dir`, the
/// write-ahead log on (every ack is a synced one). Panics if a writer cannot start.
pub fn run(td3fd: &Path, dir: &Path, spec: &LoadSpec) -> LoadReport {
    let addr = free_addr();
    let service = format!("td3fd-load/{}/{}", std::process::id(), addr.port());
    let mut command = std::process::Command::new(td3fd);
    command
        .arg("replay-server")
        .args(["--addr", &addr.to_string(), "--metrics-addr", "", "--samples-per-insert", "0", "--min-size-to-sample", "256", "--snapshot-interval-s", "0"])
        .args(["--buffer-size", &spec.buffer_size.to_string(), "--iceoryx2", &service, "--max-writers", "4096"])
        .arg("--snapshot")
        .arg(dir.join("load.snapshot"))
        .env("RUST_LOG", "warn");
    let server = Process::start("replay-server", command);
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().expect("a runtime");
    rt.block_on(wait_until_listening(addr, Duration::from_secs(30)));
    let url = format!("http://{addr}");
    let rss_start = rss_mib(server.id());

    let learner = spec.learner.then(|| start_learner(td3fd, dir, &url, &rt));

    let stop = Arc::new(AtomicBool::new(false));
    let start_at = Instant::now() + Duration::from_secs(2);
    let mut threads = Vec::new();
    let mut received = Vec::new();
    for k in 0..spec.grpc_writers + spec.shm_writers {
        let (url, service, stop, spec) = (url.clone(), service.clone(), stop.clone(), spec.clone());
        let id = format!("load-{k}");
        let policy = learner.as_ref().map(|(_, learner_url)| {
            let count = Arc::new(AtomicU64::new(0));
            received.push(count.clone());
            (learner_url.clone(), id.clone(), count)
        });
        // Writers are made on their own thread (iceoryx2 ports stay on the thread that made them).
        threads.push(std::thread::spawn(move || {
            let writer = if k < spec.grpc_writers {
                Writer::Grpc(replay_client::ReplayWriter::new(&url, Credentials::none(), &id).expect("a gRPC writer"))
            } else {
                Writer::Iceoryx2(replay_client::ShmWriter::new(&service, &id).expect("an iceoryx2 writer"))
            };
            writer_thread(writer, spec, start_at, stop, policy)
        }));
    }

    // Without a learner, a sampler in its place.
    let sampled = Arc::new(AtomicU64::new(0));
    let sampler = (!spec.learner).then(|| rt.spawn(sample_until(url.clone(), sampled.clone(), stop.clone())));

    std::thread::sleep(start_at.saturating_duration_since(Instant::now()));
    let started = Instant::now();
    let mut rss_max = rss_start;
    let mut learner_rss = 0f64;
    while started.elapsed() < spec.duration {
        std::thread::sleep(Duration::from_millis(500));
        rss_max = rss_max.max(rss_mib(server.id()));
        if let Some((process, _)) = &learner {
            learner_rss = learner_rss.max(rss_mib(process.id()));
        }
    }
    stop.store(true, Ordering::Relaxed);
    let mut acked = 0;
    let mut latencies = Vec::new();
    for t in threads {
        let (a, l) = t.join().expect("a writer thread");
        acked += a;
        latencies.extend(l);
    }
    let seconds = started.elapsed().as_secs_f64();
    if let Some(sampler) = sampler {
        rt.block_on(async {
            let _ = tokio::time::timeout(Duration::from_secs(10), sampler).await;
        });
    }
    let updates = learner
        .as_ref()
        .map(|(_, learner_url)| rt.block_on(crate::process::learner_status(learner_url, &Credentials::none())).expect("the learner's status").update_step);
    let stats = rt.block_on(replay_stats(&url, &Credentials::none())).expect("the replay server's stats");
    let rss_end = rss_mib(server.id());
    rss_max = rss_max.max(rss_end);
    latencies.sort_by(f64::total_cmp);
    let pct = |p: f64| latencies.get(((latencies.len() as f64 - 1.0) * p).round() as usize).copied().unwrap_or(f64::NAN);
    let counts: Vec<u64> = received.iter().map(|c| c.load(Ordering::Relaxed)).collect();
    drop(learner);
    drop(server);
    LoadReport {
        writers: spec.grpc_writers + spec.shm_writers,
        seconds,
        acked,
        stored: stats.actor_inserts_total,
        duplicates: stats.duplicates_total,
        rejects: stats.rejects.iter().map(|r| r.count).sum(),
        sampled_batches: updates.unwrap_or_else(|| sampled.load(Ordering::Relaxed)),
        policies_received: spec.learner.then(|| (counts.iter().copied().min().unwrap_or(0), counts.iter().copied().max().unwrap_or(0))),
        learner_rss_mib: spec.learner.then_some(learner_rss),
        ack_ms_p50: pct(0.5),
        ack_ms_p99: pct(0.99),
        ack_ms_max: latencies.last().copied().unwrap_or(f64::NAN),
        rss_mib: (rss_start, rss_max, rss_end),
    }
}

/// A TD3 learner sampling from the replay server at `url` as fast as it can (no evaluation, no
/// checkpoints to speak of), in `dir/learner`: (its process, its URL).
fn start_learner(td3fd: &Path, dir: &Path, url: &str, rt: &tokio::runtime::Runtime) -> (Process, String) {
    let learner_addr = free_addr();
    let mut command = std::process::Command::new(td3fd);
    command
        .arg("learner")
        .args(["--addr", &learner_addr.to_string(), "--metrics-addr", "", "--replay", url])
        .arg("--run-dir")
        .arg(dir.join("learner"))
        .env("RUST_LOG", "warn");
    for setting in [
        "algorithm=td3",
        "threads=1",
        "batch_size=128",
        "learning_starts=256",
        "policy_broadcast_interval=20",
        "eval_interval=0",
        "checkpoint_interval=1000000",
        "total_timesteps=1000000000",
        "log_interval=1000",
    ] {
        command.args(["--set", setting]);
    }
    let process = Process::start("learner", command);
    rt.block_on(wait_until_listening(learner_addr, Duration::from_secs(60)));
    (process, format!("http://{learner_addr}"))
}

/// Samples batches of 128 from the replay server at `url` until `stop`, counting them in
/// `sampled`, reconnecting (not busily) while the server is unreachable.
async fn sample_until(url: String, sampled: Arc<AtomicU64>, stop: Arc<AtomicBool>) {
    while !stop.load(Ordering::Relaxed) {
        let request = v1::SampleStreamRequest { batch_size: 128, prefetch: 4, imitation: true, ..Default::default() };
        let opened = async { proto::clients::replay(&url, &Credentials::none()).await?.sample_stream(request).await.map_err(anyhow::Error::from) };
        let Ok(stream) = opened.await else {
            // Not a busy loop while the server is unreachable.
            tokio::time::sleep(Duration::from_millis(100)).await;
            continue;
        };
        let mut stream = stream.into_inner();
        while let Some(Ok(_)) = tokio_stream::StreamExt::next(&mut stream).await {
            sampled.fetch_add(1, Ordering::Relaxed);
            if stop.load(Ordering::Relaxed) {
                return;
            }
        }
    }
}
