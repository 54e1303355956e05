//! Writes the format fixtures in `tests/fixtures/formats/`: one small file (or directory) of each
//! format td3fd keeps on disk, as this build writes it. They are checked in once per format
//! version and never rewritten: `tests/tests/format_fixtures.rs` reads them with the current
//! build, so a change that would make a release unable to read its predecessor's data fails
//! there. A new format version adds its own fixtures beside the old ones.
//!
//! `cargo run -p tests --example format_fixtures -- tests/fixtures/formats`

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, Result};
use contracts::{DEPTH_FRAME_BYTES, Demonstrations, Observation, STATE_DIM, Transition};
use learner::checkpoint::{self, CheckpointMeta};
use learner::config::TrainConfig;
use proto::domain::InsertBatch;
use replay_server::{Durability, Replay, ReplayConfig};

/// `len` chained transitions whose frames carry `(tag, step)` in their first bytes.
fn steps(tag: u8, len: u32, is_demo: bool) -> Vec<Transition> {
    let frame = |k: u32| {
        let mut f = vec![tag.wrapping_mul(31); DEPTH_FRAME_BYTES];
        f[0] = tag;
        f[1..5].copy_from_slice(&k.to_le_bytes());
        f
    };
    (0..len)
        .map(|k| Transition {
            observation: Observation { depth: frame(k), state: [0.1 * k as f32; STATE_DIM] },
            action: [0.5, -0.25, 0.0],
            reward: 0.5 + k as f32,
            next_observation: Observation { depth: frame(k + 1), state: [0.1 * (k + 1) as f32; STATE_DIM] },
            terminated: is_demo && k + 1 == len,
            truncated: false,
            is_demo,
        })
        .collect()
}

#[tokio::main(flavor = "current_thread")]
async fn main() -> Result<()> {
    let out = std::env::args().nth(1).context("usage: format_fixtures <directory>")?;
    let out = Path::new(&out);
    if out.read_dir().is_ok_and(|mut entries| entries.next().is_some()) {
        anyhow::bail!("{} is not empty: fixtures are written once per format version, never over earlier ones", out.display());
    }
    std::fs::create_dir_all(out)?;

    // Demonstrations, format_version 1: one episode of 3 steps.
    let demos = out.join("demos-v1.safetensors");
    let metadata = HashMap::from([("world".to_string(), "world1".to_string()), ("episodes".to_string(), "1".to_string())]);
    Demonstrations { transitions: steps(1, 3, true), episode: vec![0; 3], metadata }.save(&demos)?;

    // Replay snapshot, version 2, and write-ahead log (batch records, kind 1): the demonstrations
    // and one actor batch of 2 in the snapshot, a second batch of 2 in the log only.
    let replay_dir = out.join("replay-v2");
    std::fs::create_dir_all(&replay_dir)?;
    let config = ReplayConfig {
        snapshot_path: Some(replay_dir.join("snapshot.bin")),
        demos: Some(demos.clone()),
        durability: Durability::Wal,
        ..ReplayConfig::default()
    };
    {
        let replay = Replay::open(config)?;
        let batch =
            |sequence, tag| InsertBatch { actor_id: "fixture-actor".into(), incarnation: 7, sequence, policy_version: 3, transitions: steps(tag, 2, false) };
        replay.insert(&batch(1, 2), None).await?;
        replay.snapshot().await?;
        replay.insert(&batch(2, 3), None).await?;
    }
    let _ = std::fs::remove_file(replay_dir.join("snapshot.bin.lock"));

    // Learner checkpoint, version 1, and a policy file (format_version 1) of the same agent.
    let config = TrainConfig::default();
    let agent = learner::agent::Agent::new(config.update_config(), tch::Device::Cpu)?;
    let meta = CheckpointMeta {
        format: checkpoint::FORMAT.into(),
        version: checkpoint::VERSION,
        algorithm: config.algorithm.name().into(),
        phase: "imitation".into(),
        update_step: agent.updates(),
        reinforcement_updates: 0,
        env_steps: 0,
        bc_lambda: 1.0,
        policy_version: 1,
        config: config.to_toml(),
        written_unix_ms: 0,
    };
    checkpoint::save(&out.join("checkpoint-v1.safetensors"), &agent.state(), &meta)?;
    std::fs::write(out.join("policy-v1.safetensors"), agent.policy_safetensors()?)?;
    println!("wrote the format fixtures to {}", out.display());
    Ok(())
}
