//! A policy version ready to fly: the actor network (batched, no_grad inference) or,
//! during TD3's warm-up, uniform random actions. Actors, `td3fd eval` and the evaluation during
//! training all load policies here.

use crate::Actor;
use anyhow::{Context, Result};
use proto::domain::PolicyWeights;
use sim::{ACTION_DIM, Action, DEPTH_HEIGHT, DEPTH_WIDTH, Env, Observation, STATE_DIM};
use tch::{Device, Kind, Tensor, nn};

/// One policy version, ready to act.
pub struct LoadedPolicy {
    /// Version the learner gave it.
    pub version: u64,
    network: Option<(nn::VarStore, Actor)>,
}

impl std::fmt::Debug for LoadedPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LoadedPolicy").field("version", &self.version).field("random", &self.network.is_none()).finish()
    }
}

impl LoadedPolicy {
    /// Builds the network from broadcast weights (or the random-exploration marker).
    pub fn from_weights(weights: &PolicyWeights, device: Device) -> Result<LoadedPolicy> {
        if weights.explore_randomly {
            return Ok(LoadedPolicy { version: weights.version, network: None });
        }
        Ok(LoadedPolicy { version: weights.version, network: Some(load_network(&weights.safetensors, device)?) })
    }

    /// Loads a policy file written by the learner (`policy.safetensors` in a run directory, or
    /// one of its `policies/`).
    pub fn from_file(path: &std::path::Path, device: Device) -> Result<LoadedPolicy> {
        let bytes = std::fs::read(path).with_context(|| format!("reading policy weights {}", path.display()))?;
        LoadedPolicy::from_bytes(&bytes, device).with_context(|| format!("{} is not a td3fd policy", path.display()))
    }

    /// Loads the actor network from safetensors bytes (what the learner broadcasts).
    pub fn from_bytes(bytes: &[u8], device: Device) -> Result<LoadedPolicy> {
        Ok(LoadedPolicy { version: 0, network: Some(load_network(bytes, device)?) })
    }

    /// Whether this version explores uniformly at random.
    pub fn is_random(&self) -> bool {
        self.network.is_none()
    }

    /// Deterministic actions for a batch of observations (`None` for the random policy).
    pub fn act_batch(&self, observations: &[&Observation]) -> Option<Vec<Action>> {
        let (vs, actor) = self.network.as_ref()?;
        let n = observations.len() as i64;
        let device = vs.device();
        let depth: Vec<u8> = observations.iter().flat_map(|o| o.depth.iter().copied()).collect();
        let state: Vec<f32> = observations.iter().flat_map(|o| o.state).collect();
        let out = tch::no_grad(|| {
            let depth = Tensor::from_slice(&depth).reshape([n, 1, DEPTH_HEIGHT as i64, DEPTH_WIDTH as i64]).to(device).to_kind(Kind::Float) / 255.0;
            let state = Tensor::from_slice(&state).reshape([n, STATE_DIM as i64]).to(device);
            actor.forward(&depth, &state).to_device(Device::Cpu)
        });
        let mut flat = Vec::<f32>::try_from(out.flatten(0, -1)).expect("float actions");
        // Weights are checked finite at load, but finite weights can still overflow on an odd
        // input: such an action entry becomes 0 (the middle of its range), never a NaN command.
        let bad = flat.iter().filter(|a| !a.is_finite()).count();
        if bad > 0 {
            tracing::warn!(version = self.version, entries = bad, "the policy network gave non-finite actions; using 0 for them");
            flat.iter_mut().filter(|a| !a.is_finite()).for_each(|a| *a = 0.0);
        }
        Some(flat.chunks_exact(ACTION_DIM).map(|c| [c[0], c[1], c[2]]).collect())
    }
}

fn load_network(bytes: &[u8], device: Device) -> Result<(nn::VarStore, Actor)> {
    let mut vs = nn::VarStore::new(device);
    let actor = Actor::new(&(vs.root() / "actor"));
    crate::weights::load_safetensors(&vs, bytes)?;
    // Inference only: untracked parameters also pick the inference form of the first convolution.
    vs.freeze();
    // One NaN or infinite weight makes every action NaN: refuse the file, naming the tensor.
    let mut variables: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    variables.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, tensor) in variables {
        let non_finite = tch::no_grad(|| tensor.isfinite().logical_not().sum(Kind::Int64).int64_value(&[]));
        anyhow::ensure!(non_finite == 0, "tensor {name} has {non_finite} non-finite values (NaN or infinite)");
    }
    Ok((vs, actor))
}

/// A learned policy as a [`sim::Policy`] (no noise), for `td3fd eval` and evaluations.
#[derive(Debug)]
pub struct NetworkPolicy {
    policy: LoadedPolicy,
    name: String,
}

impl NetworkPolicy {
    /// Wraps a loaded network under `name` (shown in tables).
    pub fn new(policy: LoadedPolicy, name: impl Into<String>) -> NetworkPolicy {
        NetworkPolicy { policy, name: name.into() }
    }
}

impl sim::Policy for NetworkPolicy {
    fn name(&self) -> &str {
        &self.name
    }

    fn act(&mut self, _env: &Env, observation: &Observation) -> Action {
        self.policy.act_batch(&[observation]).and_then(|a| a.into_iter().next()).expect("a network policy acts")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A policy file with one NaN tensor is refused, naming the tensor (it used to load and make
    /// `td3fd eval` panic on the first NaN action).
    #[test]
    fn a_policy_with_a_non_finite_tensor_is_refused_by_name() {
        tch::manual_seed(1);
        let vs = nn::VarStore::new(Device::Cpu);
        let _actor = Actor::new(&(vs.root() / "actor"));
        let weights = || crate::weights::export_safetensors(&vs).unwrap();
        assert!(LoadedPolicy::from_bytes(&weights(), Device::Cpu).is_ok());
        let mut names: Vec<String> = vs.variables().into_keys().collect();
        names.sort();
        let poisoned = &names[names.len() / 2];
        tch::no_grad(|| {
            let t = vs.variables()[poisoned].shallow_clone();
            let _ = t.narrow(0, 0, 1).fill_(f64::NAN);
        });
        let e = LoadedPolicy::from_bytes(&weights(), Device::Cpu).unwrap_err();
        assert!(format!("{e:#}").contains(poisoned.as_str()) && format!("{e:#}").contains("non-finite"), "{e:#}");
    }
}
