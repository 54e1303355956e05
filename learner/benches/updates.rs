//! Learner updates per second at batch 128, against Stable-Baselines3's TD3 with an identical
//! network, the same torch (the venv's 2.15.0) and the same thread count, side by side.
//!
//! `cargo bench -p learner --bench updates` (after `scripts/setup-peers.sh` for the SB3 side)
//! prints a table and one JSON line. Both sides sample from an in-memory replay of 5 000 random
//! transitions (ours: gathered into a `SampleBatch` as the replay server's buffer does, each
//! frame copied out once; SB3: its `DictReplayBuffer`) and time each update split into sampling (to tensors), the critic step,
//! and the actor step with the Polyak update (every `policy_delay` = 2 updates, so its time is
//! per actor step and its share per update is half). Set `BENCH_UPDATES` (default 300),
//! `BENCH_THREADS` (default 2) and `BENCH_BATCH` (default 128, the paper's); `BENCH_DEVICE=cuda`
//! times ours on a GPU.
//!
//! Our rows also give the process's CPU time per update and the hypervisor's steal over the
//! timed updates: on a shared VM, where steal comes and goes, two builds' CPU ms per update
//! compare where their updates/s do not (our parts wait for each other blocking, not spinning).
//!
//! Ours runs with the allocator settings the learner makes at start-up
//! ([`learner::memory::keep_freed_memory`]); SB3 runs twice, as installed and with the same
//! settings given through `GLIBC_TUNABLES`, so the table shows what they contribute.

use std::process::Command;
use std::time::Instant;

use learner::agent::{Agent, Batch, UpdateConfig};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use service_runtime::machine::MachineTicks;
use sim::{DEPTH_FRAME_BYTES, Observation, STATE_DIM, SampleBatch, Transition};

const FILL: usize = 5000;
/// The paper's batch size, the default of `BENCH_BATCH`.
const BATCH: usize = 128;

#[derive(Debug, Default, Clone, Copy)]
struct Split {
    sample_ms: f64,
    critic_ms: f64,
    actor_ms: f64,
    updates_per_second: f64,
    /// This process's CPU time (user + system, every thread) per update: unlike the wall-clock
    /// figures it does not grow when the hypervisor takes a core away (steal) or a thread
    /// blocks at a barrier; spinning waits (libtorch's intra-op threads) do count.
    cpu_ms: Option<f64>,
    /// The hypervisor's share of the machine's time over the timed updates (`/proc/stat`).
    steal: Option<f64>,
}

/// CPU time of this process so far, user + system, in seconds.
fn process_cpu_seconds() -> Option<f64> {
    let mut usage = std::mem::MaybeUninit::<libc::rusage>::uninit();
    // SAFETY: getrusage writes a whole `rusage` into the pointer it is given and returns 0 on success.
    #[allow(unsafe_code)]
    let usage = unsafe { (libc::getrusage(libc::RUSAGE_SELF, usage.as_mut_ptr()) == 0).then(|| usage.assume_init())? };
    let seconds = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    Some(seconds(usage.ru_utime) + seconds(usage.ru_stime))
}

fn env_or<T: std::str::FromStr>(key: &str, default: T) -> T {
    std::env::var(key).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// An in-memory replay of `FILL` random transitions in 100-step episodes (half of them
/// demonstrations), sampled uniformly with replacement into a [`SampleBatch`] as the replay
/// server's buffer does (each frame copied out once).
struct Replay(Vec<Transition>);

impl Replay {
    fn filled() -> Replay {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut frame = || (0..DEPTH_FRAME_BYTES).map(|_| rng.r#gen::<u8>()).collect::<Vec<u8>>();
        let mut transitions = Vec::with_capacity(FILL);
        for e in 0..FILL / 100 {
            let frames: Vec<Vec<u8>> = (0..=100).map(|_| frame()).collect();
            transitions.extend((0..100).map(|k| Transition {
                observation: Observation { depth: frames[k].clone(), state: [0.1; STATE_DIM] },
                action: [0.2, -0.3, 0.1],
                reward: -0.05,
                next_observation: Observation { depth: frames[k + 1].clone(), state: [0.2; STATE_DIM] },
                terminated: k == 99,
                truncated: false,
                is_demo: e % 2 == 0,
            }));
        }
        Replay(transitions)
    }

    fn sample(&self, n: usize, rng: &mut ChaCha8Rng) -> SampleBatch {
        let mut batch = SampleBatch::with_capacity(n);
        for _ in 0..n {
            batch.push(&self.0[rng.gen_range(0..self.0.len())]);
        }
        batch
    }
}

/// Ours with `threads` as the learner runs them (`Agent::set_threads`: on the CPU the batch in
/// that many parts), or, with `intra_op`, one part on libtorch's `threads` intra-op threads.
fn ours(updates: usize, batch_size: usize, threads: i32, device: tch::Device, intra_op: bool) -> Split {
    tch::manual_seed(0);
    let buffer = Replay::filled();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut agent = Agent::new(UpdateConfig::default(), device).unwrap();
    agent.set_threads(if intra_op { 1 } else { threads as usize }).unwrap();
    if intra_op {
        tch::set_num_threads(threads);
    }
    let warmup = 20;
    let (mut sample, mut critic, mut actor, mut actor_steps) = (0.0, 0.0, 0.0, 0usize);
    let start = Instant::now();
    let (mut timed_start, mut cpu_start, mut ticks_start) = (start, None, None);
    for i in 0..warmup + updates {
        if i == warmup {
            timed_start = Instant::now();
            cpu_start = process_cpu_seconds();
            ticks_start = MachineTicks::now();
        }
        let t0 = Instant::now();
        let batch = Batch::from_sample(&buffer.sample(batch_size, &mut rng), device);
        let t1 = Instant::now();
        agent.critic_step(&batch);
        let t2 = Instant::now();
        if agent.actor_due() {
            agent.actor_step(&batch, 0.5);
        }
        let t3 = Instant::now();
        if i >= warmup {
            sample += (t1 - t0).as_secs_f64();
            critic += (t2 - t1).as_secs_f64();
            if agent.actor_due() {
                actor += (t3 - t2).as_secs_f64();
                actor_steps += 1;
            }
        }
    }
    let total = timed_start.elapsed().as_secs_f64();
    let n = updates as f64;
    let cpu_ms = cpu_start.zip(process_cpu_seconds()).map(|(a, b)| 1e3 * (b - a) / n);
    let steal = ticks_start.zip(MachineTicks::now()).and_then(|(start, end)| end.steal_share(&start));
    Split {
        sample_ms: 1e3 * sample / n,
        critic_ms: 1e3 * critic / n,
        actor_ms: 1e3 * actor / actor_steps.max(1) as f64,
        updates_per_second: n / total,
        cpu_ms,
        steal,
    }
}

/// SB3's numbers; `tunables` gives it the allocator settings our learner makes for itself.
fn sb3(updates: usize, batch_size: usize, threads: i32, tunables: bool) -> Option<Split> {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let python = root.join(".venv/bin/python");
    let script = root.join("bench/peers/sb3_td3.py");
    let mut command = Command::new(&python);
    let (updates, threads, fill, batch) = (updates.to_string(), threads.to_string(), FILL.to_string(), batch_size.to_string());
    command.arg(&script).args(["--updates", &updates, "--threads", &threads, "--fill", &fill, "--batch", &batch]);
    if tunables {
        command.env("GLIBC_TUNABLES", learner::memory::GLIBC_TUNABLES);
    }
    let out = command.output().ok()?;
    if !out.status.success() {
        eprintln!("SB3 peer failed (run scripts/setup-peers.sh):\n{}", String::from_utf8_lossy(&out.stderr));
        return None;
    }
    let v: serde_json::Value = serde_json::from_slice(out.stdout.split(|&b| b == b'\n').rfind(|l| !l.is_empty())?).ok()?;
    Some(Split {
        sample_ms: v["sample_ms"].as_f64()?,
        critic_ms: v["critic_ms"].as_f64()?,
        actor_ms: v["actor_ms"].as_f64()?,
        updates_per_second: v["updates_per_second"].as_f64()?,
        cpu_ms: None,
        steal: None,
    })
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    let updates = env_or("BENCH_UPDATES", 300usize);
    let threads = env_or("BENCH_THREADS", 2i32);
    let batch_size = env_or("BENCH_BATCH", BATCH).max(1);
    let device = match std::env::var("BENCH_DEVICE").as_deref() {
        Ok("cuda") => tch::Device::Cuda(0),
        _ => tch::Device::Cpu,
    };
    // What the learner binary does at start-up (`learner::memory`).
    learner::memory::keep_freed_memory();
    let cpu = device == tch::Device::Cpu;
    let peer = if cpu { sb3(updates, batch_size, threads, false) } else { None };
    let peer_tuned = if cpu { sb3(updates, batch_size, threads, true) } else { None };
    let us = ours(updates, batch_size, threads, device, false);
    let intra_op = (cpu && threads > 1).then(|| ours(updates, batch_size, threads, device, true));
    println!(
        "| learner (batch {batch_size}, {threads} threads, {device:?}) | updates/s | sample ms | critic ms | actor ms (per actor step) | CPU ms per update | steal |"
    );
    println!("|---|---|---|---|---|---|---|");
    let or_dash = |v: Option<f64>, f: &dyn Fn(f64) -> String| v.map_or("–".to_string(), f);
    let row = |name: &str, s: &Split| {
        let (cpu, steal) = (or_dash(s.cpu_ms, &|v| format!("{v:.1}")), or_dash(s.steal, &|v| format!("{:.0} %", 100.0 * v)));
        println!("| {name} | {:.1} | {:.2} | {:.2} | {:.2} | {cpu} | {steal} |", s.updates_per_second, s.sample_ms, s.critic_ms, s.actor_ms)
    };
    row("td3fd (tch)", &us);
    if let Some(i) = &intra_op {
        row("td3fd (tch), the batch in one part on libtorch's intra-op threads", i);
    }
    if let Some(p) = &peer {
        row("Stable-Baselines3 TD3", p);
    }
    if let Some(p) = &peer_tuned {
        row("Stable-Baselines3 TD3, our allocator settings (GLIBC_TUNABLES)", p);
    }
    if let Some(p) = &peer {
        println!("ratio: {:.2}x", us.updates_per_second / p.updates_per_second);
    }
    if let Some(p) = &peer_tuned {
        println!("ratio against SB3 with our allocator settings: {:.2}x", us.updates_per_second / p.updates_per_second);
    }
    println!(
        "{}",
        serde_json::json!({
            "updates": updates, "batch_size": batch_size, "threads": threads, "device": format!("{device:?}"),
            "ours": {"updates_per_second": us.updates_per_second, "sample_ms": us.sample_ms, "critic_ms": us.critic_ms, "actor_ms": us.actor_ms, "cpu_ms": us.cpu_ms, "steal": us.steal},
            "ours_intra_op": intra_op.map(|i| serde_json::json!({"updates_per_second": i.updates_per_second, "sample_ms": i.sample_ms, "critic_ms": i.critic_ms, "actor_ms": i.actor_ms, "cpu_ms": i.cpu_ms, "steal": i.steal})),
            "sb3": peer.map(|p| serde_json::json!({"updates_per_second": p.updates_per_second, "sample_ms": p.sample_ms, "critic_ms": p.critic_ms, "actor_ms": p.actor_ms})),
            "sb3_allocator_settings": peer_tuned.map(|p| serde_json::json!({"updates_per_second": p.updates_per_second, "sample_ms": p.sample_ms, "critic_ms": p.critic_ms, "actor_ms": p.actor_ms})),
            "ratio": peer.map(|p| us.updates_per_second / p.updates_per_second),
            "ratio_allocator_settings": peer_tuned.map(|p| us.updates_per_second / p.updates_per_second),
        })
    );
}
