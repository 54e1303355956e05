//! Learner checkpoints: networks, targets, optimiser moments and the schedule's counters in one
//! safetensors file, written atomically.
//!
//! The file is ordinary safetensors (PyTorch's `safetensors.torch.load_file` opens it): tensors
//! named as in [`Agent::state`](crate::agent::Agent::state), and the counters as JSON under the
//! metadata key `td3fd` ([`CheckpointMeta`]). safetensors checks the header and every tensor's
//! extent when it parses; the metadata's `format` and `version` reject foreign files.
//!
//! Writing goes through [`sim::files::write_atomic`]: a crash or `kill -9` at any point leaves
//! the previous checkpoint whole.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{Context, Result, ensure};
use policy::weights::{tensor_from, to_safetensors};
use safetensors::SafeTensors;
use serde::{Deserialize, Serialize};
use tch::Tensor;

/// `format` of every checkpoint this crate writes.
pub const FORMAT: &str = "td3fd-checkpoint";
/// Checkpoint layout version this build writes and reads.
pub const VERSION: u32 = 1;

/// The schedule's position, stored beside the tensors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    /// Always [`FORMAT`].
    pub format: String,
    /// Always [`VERSION`] when written by this build.
    pub version: u32,
    /// `td3fd`, `td3` or `bc`.
    pub algorithm: String,
    /// Phase at the checkpoint (`imitation`, `warmup`, `reinforcement`, `finished`).
    pub phase: String,
    /// Updates done (the agent's own counter is in the tensors as well).
    pub update_step: u64,
    /// Updates done in the reinforcement phase (λ's `t`).
    pub reinforcement_updates: u64,
    /// Environment steps the replay server had counted.
    pub env_steps: u64,
    /// λ at the checkpoint.
    pub bc_lambda: f64,
    /// Last policy version broadcast.
    pub policy_version: u64,
    /// The training configuration, as TOML.
    pub config: String,
    /// Wall-clock time of writing, ms since the Unix epoch.
    pub written_unix_ms: u64,
}

/// Writes `path` atomically ([`sim::files::write_atomic`]); the error names the file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<u64> {
    sim::files::write_atomic(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// Writes a checkpoint of `tensors` with `meta` to `path`; returns the bytes written.
pub fn save(path: &Path, tensors: &[(String, Tensor)], meta: &CheckpointMeta) -> Result<u64> {
    let metadata = HashMap::from([("td3fd".to_string(), serde_json::to_string(meta)?)]);
    write_atomic(path, &to_safetensors(tensors, Some(metadata))?)
}

/// A checkpoint read back: its metadata and the raw file (tensors are parsed on demand).
#[derive(Debug)]
pub struct Checkpoint {
    /// The schedule's position.
    pub meta: CheckpointMeta,
    bytes: Vec<u8>,
}

impl Checkpoint {
    /// Reads and checks `path`: a file that is not a checkpoint of this format and version is an
    /// error naming the file and what is wrong.
    pub fn read(path: &Path) -> Result<Checkpoint> {
        let bytes = std::fs::read(path).with_context(|| format!("reading checkpoint {}", path.display()))?;
        let meta = Self::parse_meta(&bytes).with_context(|| format!("{} is not a usable learner checkpoint", path.display()))?;
        Ok(Checkpoint { meta, bytes })
    }

    fn parse_meta(bytes: &[u8]) -> Result<CheckpointMeta> {
        let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| anyhow::anyhow!("not a safetensors file ({e:?})"))?;
        SafeTensors::deserialize(bytes).map_err(|e| anyhow::anyhow!("tensor data is damaged ({e:?})"))?;
        let json = header.metadata().as_ref().and_then(|m| m.get("td3fd")).context("metadata key `td3fd` is missing")?;
        let meta: CheckpointMeta = serde_json::from_str(json).context("metadata `td3fd` is malformed")?;
        ensure!(meta.format == FORMAT, "format is {:?}, expected {FORMAT:?}", meta.format);
        ensure!(meta.version == VERSION, "checkpoint version {} cannot be read by this build (reads {VERSION})", meta.version);
        Ok(meta)
    }

    /// Looks up one tensor by name (a CPU tensor).
    pub fn tensor(&self, name: &str) -> Result<Tensor> {
        let st = SafeTensors::deserialize(&self.bytes).map_err(|e| anyhow::anyhow!("{e:?}"))?;
        tensor_from(&st, name)
    }
}

/// A counter of a checkpoint (`updates`, an optimiser's `step`): one non-negative i64, as
/// [`save`] writes it; anything else is an error naming it.
pub fn counter(value: &Tensor, name: &str) -> Result<u64> {
    ensure!(value.kind() == tch::Kind::Int64 && value.numel() == 1, "{name} is {:?} {:?}, expected one Int64", value.kind(), value.size());
    let v = value.f_int64_value(&[0]).map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
    u64::try_from(v).map_err(|_| anyhow::anyhow!("{name} is negative ({v})"))
}

/// Refuses a tensor with a NaN or infinite entry (a learner resumed from it would train on
/// garbage and broadcast it), naming it.
pub fn ensure_finite(value: &Tensor, name: &str) -> Result<()> {
    let finite = value.f_isfinite().and_then(|f| f.f_all()).and_then(|a| a.f_int64_value(&[])).map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
    ensure!(finite != 0, "{name} has a NaN or infinite entry");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta() -> CheckpointMeta {
        CheckpointMeta {
            format: FORMAT.into(),
            version: VERSION,
            algorithm: "td3fd".into(),
            phase: "imitation".into(),
            update_step: 7,
            reinforcement_updates: 0,
            env_steps: 0,
            bc_lambda: 1.0,
            policy_version: 1,
            config: String::new(),
            written_unix_ms: 1,
        }
    }

    #[test]
    fn round_trip_and_foreign_files() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ckpt.safetensors");
        let tensors = vec![("a".to_string(), Tensor::from_slice(&[1.5f32, -2.0])), ("n".to_string(), Tensor::from_slice(&[42i64]))];
        save(&path, &tensors, &meta()).unwrap();
        let c = Checkpoint::read(&path).unwrap();
        assert_eq!(c.meta, meta());
        assert_eq!(Vec::<f32>::try_from(c.tensor("a").unwrap()).unwrap(), vec![1.5, -2.0]);
        assert_eq!(c.tensor("n").unwrap().int64_value(&[0]), 42);
        assert!(c.tensor("missing").unwrap_err().to_string().contains("missing"));
        assert!(!sim::files::staging_path(&path).exists());

        // Truncated, foreign and future files are refused with the reason.
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 3]).unwrap();
        let e = format!("{:#}", Checkpoint::read(&path).unwrap_err());
        assert!(e.contains("not a usable learner checkpoint"), "{e}");
        std::fs::write(&path, b"hello").unwrap();
        assert!(format!("{:#}", Checkpoint::read(&path).unwrap_err()).contains("not a safetensors file"));
        let mut future = meta();
        future.version = VERSION + 1;
        save(&path, &tensors, &future).unwrap();
        assert!(format!("{:#}", Checkpoint::read(&path).unwrap_err()).contains("cannot be read by this build"));
    }

    #[test]
    fn counters_and_values_read_back_are_checked() {
        assert_eq!(counter(&Tensor::from_slice(&[42i64]), "updates").unwrap(), 42);
        for (bad, why) in [
            (Tensor::from_slice::<i64>(&[]), "expected one Int64"),
            (Tensor::from_slice(&[1i64, 2]), "expected one Int64"),
            (Tensor::from_slice(&[1.0f32]), "expected one Int64"),
            (Tensor::from_slice(&[-1i64]), "negative"),
        ] {
            let e = counter(&bad, "updates").unwrap_err().to_string();
            assert!(e.starts_with("updates") && e.contains(why), "{e}");
        }
        ensure_finite(&Tensor::from_slice(&[1.0f32, -2.0]), "w").unwrap();
        for bad in [f32::NAN, f32::INFINITY] {
            assert!(ensure_finite(&Tensor::from_slice(&[1.0f32, bad]), "w").unwrap_err().to_string().contains("w has a NaN or infinite entry"));
        }
    }
}
