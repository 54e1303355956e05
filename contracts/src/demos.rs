//! Demonstration files: every expert transition, in a safetensors file Python reads in two lines
//! (`sim::demos` records them).
//!
//! ```python
//! from safetensors.numpy import load_file
//! demos = load_file("demos.safetensors")   # dict of numpy arrays, shapes below
//! ```
//!
//! | tensor | dtype | shape | meaning |
//! |---|---|---|---|
//! | `depth` | uint8 | [N, 80, 100] | s: depth frame (255 = nearest, 0 = nothing within 20 m) |
//! | `state` | float32 | [N, 6] | s: state vector |
//! | `action` | float32 | [N, 3] | a: expert action in [-1, 1] |
//! | `reward` | float32 | [N] | r |
//! | `next_depth` | uint8 | [N, 80, 100] | s': depth frame |
//! | `next_state` | float32 | [N, 6] | s': state vector |
//! | `terminated` | uint8 | [N] | 1 on success or crash |
//! | `truncated` | uint8 | [N] | 1 when cut by the step limit |
//! | `episode` | int32 | [N] | index of the episode the transition belongs to |
//!
//! The safetensors header's `__metadata__` holds `format` (`td3fd-demonstrations`),
//! `format_version` (`1`), `world`, `episodes`, `transitions`, `seeds` (comma-separated),
//! `policy` and `success_rate`. Readers must check `format` and `format_version`.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};

use crate::transition::{ACTION_DIM, DEPTH_FRAME_BYTES, DEPTH_HEIGHT, DEPTH_WIDTH, Observation, STATE_DIM, Transition};

/// Value of the `format` metadata key.
pub const FORMAT: &str = "td3fd-demonstrations";
/// Version of the layout above that this build writes and reads.
pub const FORMAT_VERSION: u32 = 1;

/// Transitions and where they came from.
#[derive(Debug, Clone, PartialEq)]
pub struct Demonstrations {
    /// Every transition, `is_demo` set.
    pub transitions: Vec<Transition>,
    /// Episode index of each transition.
    pub episode: Vec<u32>,
    /// Free-form provenance (world, seeds, policy, success rate...).
    pub metadata: HashMap<String, String>,
}

/// Why a demonstration file could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    /// Reading or writing the file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The file is not a (valid) demonstration file.
    #[error("{path}: {message}")]
    Invalid {
        /// The file.
        path: String,
        /// What is wrong, naming the tensor or key.
        message: String,
    },
}

impl Demonstrations {
    /// Writes the file atomically (a temporary file renamed into place).
    pub fn save(&self, path: &Path) -> Result<(), DemoError> {
        let shown = path.display().to_string();
        let n = self.transitions.len();
        let t = &self.transitions;
        let mut columns: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
        let floats = |f: &dyn Fn(&Transition) -> Vec<f32>| -> Vec<u8> { t.iter().flat_map(f).flat_map(f32::to_le_bytes).collect() };
        columns.push(("depth", Dtype::U8, vec![n, DEPTH_HEIGHT, DEPTH_WIDTH], t.iter().flat_map(|x| x.observation.depth.iter().copied()).collect()));
        columns.push(("state", Dtype::F32, vec![n, STATE_DIM], floats(&|x| x.observation.state.to_vec())));
        columns.push(("action", Dtype::F32, vec![n, ACTION_DIM], floats(&|x| x.action.to_vec())));
        columns.push(("reward", Dtype::F32, vec![n], floats(&|x| vec![x.reward])));
        columns.push(("next_depth", Dtype::U8, vec![n, DEPTH_HEIGHT, DEPTH_WIDTH], t.iter().flat_map(|x| x.next_observation.depth.iter().copied()).collect()));
        columns.push(("next_state", Dtype::F32, vec![n, STATE_DIM], floats(&|x| x.next_observation.state.to_vec())));
        columns.push(("terminated", Dtype::U8, vec![n], t.iter().map(|x| u8::from(x.terminated)).collect()));
        columns.push(("truncated", Dtype::U8, vec![n], t.iter().map(|x| u8::from(x.truncated)).collect()));
        columns.push(("episode", Dtype::I32, vec![n], self.episode.iter().flat_map(|e| (*e as i32).to_le_bytes()).collect()));
        let views: Vec<(&str, TensorView<'_>)> = columns
            .iter()
            .map(|(name, dtype, shape, data)| (*name, TensorView::new(*dtype, shape.clone(), data).expect("column sizes match their shapes")))
            .collect();
        let mut metadata = self.metadata.clone();
        metadata.insert("format".into(), FORMAT.into());
        metadata.insert("format_version".into(), FORMAT_VERSION.to_string());
        metadata.insert("transitions".into(), n.to_string());
        let bytes = safetensors::serialize(views, &Some(metadata))
            .map_err(|e| DemoError::Invalid { path: shown.clone(), message: format!("cannot serialise: {e:?}") })?;
        crate::files::write_atomic(path, &bytes).map(|_| ()).map_err(|source| DemoError::Io { path: shown.clone(), source })
    }

    /// Reads and validates a file written by [`Demonstrations::save`] (or by anyone following the
    /// documented layout). Nothing is returned unless every transition is valid.
    pub fn load(path: &Path) -> Result<Self, DemoError> {
        let shown = path.display().to_string();
        let invalid = |message: String| DemoError::Invalid { path: shown.clone(), message };
        let bytes = std::fs::read(path).map_err(|source| DemoError::Io { path: shown.clone(), source })?;
        let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| invalid(format!("not a safetensors file ({e:?})")))?;
        let metadata = header.metadata().clone().unwrap_or_default();
        match metadata.get("format") {
            Some(f) if f == FORMAT => {}
            other => return Err(invalid(format!("metadata format is {other:?}, expected {FORMAT:?}"))),
        }
        match metadata.get("format_version").map(|v| v.parse::<u32>()) {
            Some(Ok(FORMAT_VERSION)) => {}
            other => return Err(invalid(format!("format_version {other:?} is not supported (this build reads {FORMAT_VERSION})"))),
        }
        let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| invalid(format!("not a safetensors file ({e:?})")))?;
        let n = st.tensor("reward").map_err(|_| invalid("tensor reward is missing".into()))?.shape().first().copied().unwrap_or(0);
        let tensor = |name: &str, dtype: Dtype, shape: &[usize]| -> Result<Vec<u8>, DemoError> {
            let t = st.tensor(name).map_err(|_| invalid(format!("tensor {name} is missing")))?;
            if t.dtype() != dtype || t.shape() != shape {
                return Err(invalid(format!("tensor {name} is {:?} {:?}, expected {dtype:?} {shape:?}", t.dtype(), t.shape())));
            }
            Ok(t.data().to_vec())
        };
        let f32s = |b: Vec<u8>| -> Vec<f32> { b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect() };
        let depth = tensor("depth", Dtype::U8, &[n, DEPTH_HEIGHT, DEPTH_WIDTH])?;
        let next_depth = tensor("next_depth", Dtype::U8, &[n, DEPTH_HEIGHT, DEPTH_WIDTH])?;
        let state = f32s(tensor("state", Dtype::F32, &[n, STATE_DIM])?);
        let next_state = f32s(tensor("next_state", Dtype::F32, &[n, STATE_DIM])?);
        let action = f32s(tensor("action", Dtype::F32, &[n, ACTION_DIM])?);
        let reward = f32s(tensor("reward", Dtype::F32, &[n])?);
        let terminated = tensor("terminated", Dtype::U8, &[n])?;
        let truncated = tensor("truncated", Dtype::U8, &[n])?;
        let episode: Vec<u32> =
            tensor("episode", Dtype::I32, &[n])?.chunks_exact(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]).max(0) as u32).collect();
        let flag = |v: u8, name: &str, k: usize| match v {
            0 => Ok(false),
            1 => Ok(true),
            other => Err(invalid(format!("{name}[{k}] is {other}, expected 0 or 1"))),
        };
        let mut transitions = Vec::with_capacity(n);
        for k in 0..n {
            let frame = k * DEPTH_FRAME_BYTES..(k + 1) * DEPTH_FRAME_BYTES;
            let s = k * STATE_DIM..(k + 1) * STATE_DIM;
            let t = Transition {
                observation: Observation { depth: depth[frame.clone()].to_vec(), state: state[s.clone()].try_into().expect("sized") },
                action: action[k * ACTION_DIM..(k + 1) * ACTION_DIM].try_into().expect("sized"),
                reward: reward[k],
                next_observation: Observation { depth: next_depth[frame].to_vec(), state: next_state[s].try_into().expect("sized") },
                terminated: flag(terminated[k], "terminated", k)?,
                truncated: flag(truncated[k], "truncated", k)?,
                is_demo: true,
            };
            t.validate().map_err(|e| invalid(format!("transition {k}: {e}")))?;
            transitions.push(t);
        }
        Ok(Demonstrations { transitions, episode, metadata })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Demonstrations {
        let t = |k: u8| Transition {
            observation: Observation { depth: vec![k; DEPTH_FRAME_BYTES], state: [0.1 * f32::from(k); STATE_DIM] },
            action: [0.5, -0.25, 1.0],
            reward: -0.05 * f32::from(k),
            next_observation: Observation { depth: vec![k + 1; DEPTH_FRAME_BYTES], state: [0.2; STATE_DIM] },
            terminated: k == 2,
            truncated: false,
            is_demo: true,
        };
        Demonstrations { transitions: vec![t(0), t(1), t(2)], episode: vec![0, 0, 0], metadata: HashMap::from([("world".to_string(), "world1".to_string())]) }
    }

    #[test]
    fn round_trip() {
        let dir = std::env::temp_dir().join(format!("td3fd-demos-{}", std::process::id()));
        let path = dir.join("d.safetensors");
        let demos = sample();
        demos.save(&path).unwrap();
        let back = Demonstrations::load(&path).unwrap();
        assert_eq!(back.transitions, demos.transitions);
        assert_eq!(back.episode, demos.episode);
        assert_eq!(back.metadata["world"], "world1");
        assert_eq!(back.metadata["format_version"], "1");
        std::fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn foreign_or_broken_files_are_rejected_with_a_reason() {
        let dir = std::env::temp_dir().join(format!("td3fd-demos-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let garbage = dir.join("garbage.safetensors");
        std::fs::write(&garbage, b"hello").unwrap();
        assert!(Demonstrations::load(&garbage).unwrap_err().to_string().contains("not a safetensors file"));

        let foreign = dir.join("foreign.safetensors");
        let data = [0u8; 4];
        let view = TensorView::new(Dtype::U8, vec![4], &data).unwrap();
        std::fs::write(&foreign, safetensors::serialize([("x", view)], &None).unwrap()).unwrap();
        assert!(Demonstrations::load(&foreign).unwrap_err().to_string().contains("metadata format"));

        let mut bad = sample();
        bad.transitions[1].action[0] = 3.0;
        let out_of_range = dir.join("range.safetensors");
        bad.save(&out_of_range).unwrap();
        let message = Demonstrations::load(&out_of_range).unwrap_err().to_string();
        assert!(message.contains("transition 1: action"), "{message}");
        std::fs::remove_dir_all(dir).ok();
    }
}
