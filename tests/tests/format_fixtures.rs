//! Data outlives a release: the files in `tests/fixtures/formats/` were written by an earlier
//! build (`tests/examples/format_fixtures.rs`, one set per format version, never rewritten), and
//! the current build reads each of them — demonstrations, a replay snapshot with its
//! write-ahead log, a learner checkpoint, a policy — or refuses a version it does not read by
//! name, with the version it found and the versions it reads.

use std::path::{Path, PathBuf};

use contracts::Demonstrations;
use learner::checkpoint::Checkpoint;
use learner::config::TrainConfig;
use policy::LoadedPolicy;
use replay_server::{Durability, Replay, ReplayConfig};
use tch::Device;

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/formats").join(name)
}

/// A safetensors file's bytes with one metadata entry replaced (the tensors as they were).
fn with_metadata(bytes: &[u8], key: &str, value: &str) -> Vec<u8> {
    let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes).unwrap();
    let mut metadata = header.metadata().clone().unwrap_or_default();
    metadata.insert(key.into(), value.into());
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = st.tensors();
    safetensors::serialize(views, &Some(metadata)).unwrap()
}

#[test]
fn demonstrations_of_format_1_read_back() {
    let demos = Demonstrations::load(&fixture("demos-v1.safetensors")).unwrap();
    assert_eq!(demos.transitions.len(), 3);
    assert!(demos.transitions.iter().all(|t| t.is_demo));
    assert_eq!(demos.transitions[2].next_observation.depth[..5], [1, 3, 0, 0, 0], "the frames as written");
    assert_eq!(demos.metadata["world"], "world1");

    let dir = tempfile::tempdir().unwrap();
    let newer = dir.path().join("demos-v2.safetensors");
    std::fs::write(&newer, with_metadata(&std::fs::read(fixture("demos-v1.safetensors")).unwrap(), "format_version", "2")).unwrap();
    let e = Demonstrations::load(&newer).unwrap_err().to_string();
    assert!(e.contains("format_version") && e.contains('2') && e.contains("reads 1"), "{e}");
}

/// Copies the fixture's replay directory (snapshot, log) somewhere writable.
fn replay_copy() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let from = fixture("replay-v2");
    for entry in walk(&from) {
        let to = dir.path().join(entry.strip_prefix(&from).unwrap());
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(&entry, &to).unwrap();
    }
    let snapshot = dir.path().join("snapshot.bin");
    (dir, snapshot)
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut files = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() { files.extend(walk(&path)) } else { files.push(path) }
    }
    files
}

fn open(snapshot: &Path) -> Result<Replay, replay_server::ReplayError> {
    Replay::open(ReplayConfig { snapshot_path: Some(snapshot.to_owned()), durability: Durability::Wal, ..ReplayConfig::default() })
}

/// Why `snapshot` cannot be opened (it must not open).
fn refusal(snapshot: &Path) -> String {
    match open(snapshot) {
        Ok(_) => panic!("{} opened", snapshot.display()),
        Err(e) => e.to_string(),
    }
}

#[tokio::test]
async fn a_replay_snapshot_of_version_2_and_its_log_read_back() {
    let (_dir, snapshot) = replay_copy();
    let (buffer, counters) = replay_server::snapshot::read(&snapshot, 1_000, true).unwrap();
    assert_eq!((buffer.len(), buffer.demos_held(), counters.wal_lsn), (5, 3, 1), "3 demonstrations and the first batch of 2, through LSN 1");
    let replay = open(&snapshot).unwrap();
    let stats = replay.stats();
    assert_eq!(stats.size, 7, "and the second batch of 2 from the log");
    drop(replay);

    let (_dir, snapshot) = replay_copy();
    let mut bytes = std::fs::read(&snapshot).unwrap();
    bytes[8..12].copy_from_slice(&3u32.to_le_bytes());
    std::fs::write(&snapshot, bytes).unwrap();
    let e = refusal(&snapshot);
    assert!(e.contains("snapshot version 3 is not supported (this build reads 1 to 2)"), "{e}");
}

/// A log record whose body is of a kind this build does not know (what a newer build's batch
/// format would be) is refused by number, not misread.
#[tokio::test]
async fn a_log_record_of_an_unknown_kind_is_refused_by_number() {
    let (dir, snapshot) = replay_copy();
    let segment = walk(dir.path()).into_iter().find(|p| p.extension().is_some_and(|e| e == "wal")).expect("a log segment");
    let mut bytes = std::fs::read(&segment).unwrap();
    // record := length u32 · crc32 u32 (of lsn and body) · lsn u64 · body; body[0] is the kind.
    let length = u32::from_le_bytes(bytes[0..4].try_into().unwrap()) as usize;
    bytes[16] = 2;
    let crc = crc32fast::hash(&bytes[8..8 + length]);
    bytes[4..8].copy_from_slice(&crc.to_le_bytes());
    std::fs::write(&segment, bytes).unwrap();
    let e = refusal(&snapshot);
    assert!(e.contains("record kind 2 is not one this build reads (it reads 1"), "{e}");
}

#[test]
fn a_checkpoint_of_version_1_restores_an_agent() {
    let checkpoint = Checkpoint::read(&fixture("checkpoint-v1.safetensors")).unwrap();
    assert_eq!((checkpoint.meta.version, checkpoint.meta.phase.as_str(), checkpoint.meta.policy_version), (1, "imitation", 1));
    let mut agent = learner::agent::Agent::new(TrainConfig::default().update_config(), Device::Cpu).unwrap();
    agent.load_state(&|name| checkpoint.tensor(name)).expect("every tensor of the agent is there, with its shape");

    let dir = tempfile::tempdir().unwrap();
    let newer = dir.path().join("checkpoint-v2.safetensors");
    let bytes = std::fs::read(fixture("checkpoint-v1.safetensors")).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let mut meta: serde_json::Value = serde_json::from_str(&header.metadata().as_ref().unwrap()["td3fd"]).unwrap();
    meta["version"] = 2.into();
    std::fs::write(&newer, with_metadata(&bytes, "td3fd", &meta.to_string())).unwrap();
    let e = format!("{:#}", Checkpoint::read(&newer).unwrap_err());
    assert!(e.contains("checkpoint version 2 cannot be read by this build (reads 1)"), "{e}");
}

#[test]
fn policies_of_format_1_and_from_before_the_field_fly() {
    let observation = contracts::Observation { depth: vec![128; contracts::DEPTH_FRAME_BYTES], state: [0.0; contracts::STATE_DIM] };
    let current = LoadedPolicy::from_file(&fixture("policy-v1.safetensors"), Device::Cpu).unwrap();
    assert!(current.act_batch(&[&observation]).unwrap()[0].iter().all(|a| a.is_finite() && a.abs() <= 1.0));
    // A policy of the paper's table, written before policies said their format.
    let legacy = Path::new(env!("CARGO_MANIFEST_DIR")).join("../results/raw/pool-demos500/runs/td3fd-seed0/policy.safetensors");
    let (_, header) = safetensors::SafeTensors::read_metadata(&std::fs::read(&legacy).unwrap()).unwrap();
    assert!(header.metadata().as_ref().is_none_or(|m| !m.contains_key("format")), "a file from before the field");
    LoadedPolicy::from_file(&legacy, Device::Cpu).unwrap();

    let newer = with_metadata(&std::fs::read(fixture("policy-v1.safetensors")).unwrap(), "format", "td3fd-policy/v2");
    let e = format!("{:#}", LoadedPolicy::from_bytes(&newer, Device::Cpu).unwrap_err());
    assert!(e.contains("policy format version 2 is not one this build reads (it reads 1)"), "{e}");
}
