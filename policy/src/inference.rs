//! A policy version ready to fly: the actor network (batched, no_grad inference) or,
//! during TD3's warm-up, uniform random actions. Actors, `td3fd eval` and the evaluation during
//! training all load policies here.
//!
//! A policy file that also holds a frozen imitation actor (`imitation.actor.*`) and the first
//! critic (`critic1.*`) is a mixed policy (IBRL, Hu et al. 2023): in every state it flies
//! whichever of the two actors' actions the critic values higher ([`choose_by_q`]), so the
//! imitation policy is never thrown away while the RL actor is still worse than it. A file that
//! holds the second critic too (`critic2.*`) values each action by the smaller of the two
//! critics' values (TD3's clipped double-Q estimate), which the RL actor, fitted to critic 1
//! alone, cannot inflate.

use crate::{ActorNetwork, CriticNetwork, DepthEncoder};
use anyhow::{Context, Result};
use contracts::{ACTION_DIM, Action, DEPTH_HEIGHT, DEPTH_WIDTH, Observation, STATE_DIM};
use tch::{Device, Kind, Tensor, nn};

/// One policy version, ready to act.
pub struct LoadedPolicy {
    /// Version the learner gave it.
    pub version: u64,
    network: Option<Network>,
}

/// The networks of a loaded policy (one store holds them all).
struct Network {
    vs: nn::VarStore,
    actor: ActorNetwork,
    /// The frozen imitation actor and the critics (one or two) that choose between the two
    /// actors (a mixed policy).
    imitation: Option<(ActorNetwork, Vec<CriticNetwork>)>,
}

/// Where the mixed policy's imitation actor lives in a policy file (`imitation.actor.*`).
pub const IMITATION_PREFIX: &str = "imitation";

/// Per row of a batch, the RL actor's action where the critic values it at least as high as
/// the imitation actor's, else the imitation actor's: `a_rl` / `a_il` are `[B, A]`, `q_rl` /
/// `q_il` their values `[B, 1]` (IBRL's greedy choice between the two proposals).
pub fn choose_by_q(a_rl: &Tensor, q_rl: &Tensor, a_il: &Tensor, q_il: &Tensor) -> Tensor {
    a_rl.where_self(&q_rl.ge_tensor(q_il), a_il)
}

impl std::fmt::Debug for LoadedPolicy {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LoadedPolicy").field("version", &self.version).field("random", &self.network.is_none()).field("mixed", &self.is_mixed()).finish()
    }
}

impl LoadedPolicy {
    /// Builds the network of one broadcast policy version from the learner's safetensors bytes;
    /// with `explore_randomly` (TD3's warm-up) there is no network, and the version acts at random.
    pub fn from_broadcast(version: u64, explore_randomly: bool, safetensors: &[u8], device: Device) -> Result<LoadedPolicy> {
        if explore_randomly {
            return Ok(LoadedPolicy { version, network: None });
        }
        Ok(LoadedPolicy { version, network: Some(load_network(safetensors, device)?) })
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

    /// Whether this is a mixed policy (an RL actor, a frozen imitation actor and a critic).
    pub fn is_mixed(&self) -> bool {
        self.network.as_ref().is_some_and(|n| n.imitation.is_some())
    }

    /// The RL actor alone: a mixed policy without its imitation actor and critic (to evaluate
    /// what reinforcement learned by itself); any other policy unchanged.
    pub fn rl_actor_only(mut self) -> LoadedPolicy {
        if let Some(network) = &mut self.network {
            network.imitation = None;
        }
        self
    }

    /// Deterministic actions for a batch of observations (`None` for the random policy).
    pub fn act_batch(&self, observations: &[&Observation]) -> Option<Vec<Action>> {
        let Network { vs, actor, imitation } = self.network.as_ref()?;
        let n = observations.len() as i64;
        let device = vs.device();
        let depth: Vec<u8> = observations.iter().flat_map(|o| o.depth.iter().copied()).collect();
        let state: Vec<f32> = observations.iter().flat_map(|o| o.state).collect();
        let out = tch::no_grad(|| {
            let depth = Tensor::from_slice(&depth).reshape([n, 1, DEPTH_HEIGHT as i64, DEPTH_WIDTH as i64]).to(device).to_kind(Kind::Float) / 255.0;
            let state = Tensor::from_slice(&state).reshape([n, STATE_DIM as i64]).to(device);
            match imitation {
                None => actor.forward(&depth, &state),
                Some((imitation, critics)) => {
                    // The encoders all see the same s: one pass (`forward_together`).
                    let mut encoders = vec![actor.encoder(), imitation.encoder()];
                    encoders.extend(critics.iter().map(|c| c.encoder()));
                    let f = DepthEncoder::forward_together(&encoders, &depth, &state);
                    let (action, imitated) = (actor.action_from_features(&f[0]), imitation.action_from_features(&f[1]));
                    let value = |a: &Tensor| {
                        let mut q = critics.iter().zip(&f[2..]).map(|(c, features)| c.q_from_features(features, a));
                        let first = q.next().expect("a mixed policy has a critic");
                        q.fold(first, |low, q| low.minimum(&q))
                    };
                    choose_by_q(&action, &value(&action), &imitated, &value(&imitated))
                }
            }
            .to_device(Device::Cpu)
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

fn load_network(bytes: &[u8], device: Device) -> Result<Network> {
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes).map_err(|e| anyhow::anyhow!("not a safetensors payload: {e:?}"))?;
    crate::weights::check_policy_format(header.metadata().as_ref())?;
    let names: Vec<String> =
        safetensors::SafeTensors::deserialize(bytes).map_err(|e| anyhow::anyhow!("not a safetensors payload: {e:?}"))?.names().into_iter().cloned().collect();
    let has = |prefix: &str| names.iter().any(|n| n.starts_with(prefix));
    let mut vs = nn::VarStore::new(device);
    let actor = ActorNetwork::new(&(vs.root() / "actor"));
    let imitation = has(&format!("{IMITATION_PREFIX}.actor.")).then(|| {
        let imitation = ActorNetwork::new(&(vs.root() / IMITATION_PREFIX / "actor"));
        let critics = ["critic1", "critic2"].into_iter().filter(|name| *name == "critic1" || has(&format!("{name}.")));
        (imitation, critics.map(|name| CriticNetwork::with_layer_norm(&(vs.root() / name), has(&format!("{name}.mlp.ln1.")))).collect())
    });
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
    Ok(Network { vs, actor, imitation })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Each row takes the action of the proposal the critic values higher; a tie goes to the RL
    /// actor.
    #[test]
    fn the_mixed_policy_flies_the_action_the_critic_values_higher() {
        let _rng = crate::torch_rng();
        let a_rl = Tensor::from_slice(&[1.0f32, 1.0, 2.0, 2.0, 3.0, 3.0]).reshape([3, 2]);
        let a_il = Tensor::from_slice(&[-1.0f32, -1.0, -2.0, -2.0, -3.0, -3.0]).reshape([3, 2]);
        let q_rl = Tensor::from_slice(&[5.0f32, 1.0, 2.0]).reshape([3, 1]);
        let q_il = Tensor::from_slice(&[4.0f32, 3.0, 2.0]).reshape([3, 1]);
        let chosen = Vec::<f32>::try_from(choose_by_q(&a_rl, &q_rl, &a_il, &q_il).flatten(0, -1)).unwrap();
        assert_eq!(chosen, [1.0, 1.0, -2.0, -2.0, 3.0, 3.0]);
    }

    /// A file with `imitation.actor.*` and `critic1.*` loads as a mixed policy whose actions are
    /// the critic's choice between its two actors', row by row (with `critic2.*` too, the choice
    /// by the smaller of the two critics' values); without them, or as the RL actor alone, it
    /// flies the RL actor.
    #[test]
    fn a_file_with_an_imitation_actor_and_a_critic_flies_the_mix() {
        let _rng = crate::torch_rng();
        for (layer_norm, two_critics) in [(false, false), (true, false), (false, true)] {
            tch::manual_seed(3);
            let vs = nn::VarStore::new(Device::Cpu);
            let actor = ActorNetwork::new(&(vs.root() / "actor"));
            let imitation = ActorNetwork::new(&(vs.root() / IMITATION_PREFIX / "actor"));
            let critic = CriticNetwork::with_layer_norm(&(vs.root() / "critic1"), layer_norm);
            let critic2 = two_critics.then(|| CriticNetwork::new(&(vs.root() / "critic2")));
            let bytes = crate::weights::export_safetensors(&vs).unwrap();
            let mixed = LoadedPolicy::from_bytes(&bytes, Device::Cpu).unwrap();
            assert!(mixed.is_mixed());
            let observations: Vec<Observation> = (0..16)
                .map(|k| Observation {
                    depth: (0..DEPTH_HEIGHT * DEPTH_WIDTH).map(|i| ((i * 7 + k * 31) % 256) as u8).collect(),
                    state: std::array::from_fn(|i| ((k + i) as f32 * 0.37).sin()),
                })
                .collect();
            let refs: Vec<&Observation> = observations.iter().collect();
            let got = mixed.act_batch(&refs).unwrap();
            let (depth, state) = {
                let depth: Vec<u8> = observations.iter().flat_map(|o| o.depth.iter().copied()).collect();
                let state: Vec<f32> = observations.iter().flat_map(|o| o.state).collect();
                (
                    Tensor::from_slice(&depth).reshape([16, 1, DEPTH_HEIGHT as i64, DEPTH_WIDTH as i64]).to_kind(Kind::Float) / 255.0,
                    Tensor::from_slice(&state).reshape([16, STATE_DIM as i64]),
                )
            };
            let (rl, il, q_rl, q_il) = tch::no_grad(|| {
                let (rl, il) = (actor.forward(&depth, &state), imitation.forward(&depth, &state));
                let value = |a: &Tensor| {
                    let q = critic.forward(&depth, &state, a);
                    critic2.as_ref().map_or(q.shallow_clone(), |c2| q.minimum(&c2.forward(&depth, &state, a)))
                };
                (rl.shallow_clone(), il.shallow_clone(), value(&rl), value(&il))
            });
            let rows = |t: &Tensor| Vec::<f32>::try_from(t.flatten(0, -1)).unwrap().chunks_exact(ACTION_DIM).map(|c| [c[0], c[1], c[2]]).collect::<Vec<_>>();
            let (rl, il) = (rows(&rl), rows(&il));
            let (q_rl, q_il) = (Vec::<f32>::try_from(q_rl.flatten(0, -1)).unwrap(), Vec::<f32>::try_from(q_il.flatten(0, -1)).unwrap());
            for k in 0..16 {
                let expected = if q_rl[k] >= q_il[k] { rl[k] } else { il[k] };
                for d in 0..ACTION_DIM {
                    assert!((got[k][d] - expected[d]).abs() < 1e-5, "row {k}: {:?}, expected {expected:?}", got[k]);
                }
            }
            let chose_imitation = (0..16).filter(|&k| q_il[k] > q_rl[k]).count();
            assert!(chose_imitation > 0 && chose_imitation < 16, "a random critic prefers each actor somewhere ({chose_imitation} of 16)");
            if two_critics {
                // The second critic changes the choice somewhere, so the test sees it used.
                let by_critic1 = tch::no_grad(|| {
                    critic.forward(&depth, &state, &actor.forward(&depth, &state)).ge_tensor(&critic.forward(
                        &depth,
                        &state,
                        &imitation.forward(&depth, &state),
                    ))
                });
                let by_critic1 = Vec::<bool>::try_from(by_critic1.flatten(0, -1)).unwrap();
                assert!((0..16).any(|k| by_critic1[k] != (q_rl[k] >= q_il[k])), "critic 2 never changes the choice");
            }
            let alone = LoadedPolicy::from_bytes(&bytes, Device::Cpu).unwrap().rl_actor_only();
            assert!(!alone.is_mixed());
            let got_alone = alone.act_batch(&refs).unwrap();
            for k in 0..16 {
                for d in 0..ACTION_DIM {
                    assert!((got_alone[k][d] - rl[k][d]).abs() < 1e-5);
                }
            }
        }
    }

    /// A policy file with one NaN tensor is refused, naming the tensor (it used to load and make
    /// `td3fd eval` panic on the first NaN action).
    #[test]
    fn a_policy_with_a_non_finite_tensor_is_refused_by_name() {
        let _rng = crate::torch_rng();
        tch::manual_seed(1);
        let vs = nn::VarStore::new(Device::Cpu);
        let _actor = ActorNetwork::new(&(vs.root() / "actor"));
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

    /// Policy bytes say their format and version; a version this build does not read, or
    /// another format, is refused naming what was found; bytes without the fields (written
    /// before they existed) read as version 1.
    #[test]
    fn a_policy_of_another_format_version_is_refused_by_name() {
        let _rng = crate::torch_rng();
        use std::collections::HashMap;
        let vs = nn::VarStore::new(Device::Cpu);
        let _actor = ActorNetwork::new(&(vs.root() / "actor"));
        let tensors: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
        let current = crate::weights::policy_bytes(&tensors).unwrap();
        let (_, header) = safetensors::SafeTensors::read_metadata(&current).unwrap();
        assert_eq!(header.metadata().as_ref().unwrap()["format"], "td3fd-policy/v1");
        assert_eq!(crate::weights::policy_bytes(&tensors).unwrap(), current, "the same weights, the same bytes");
        LoadedPolicy::from_bytes(&current, Device::Cpu).unwrap();
        LoadedPolicy::from_bytes(&crate::weights::to_safetensors(&tensors, None).unwrap(), Device::Cpu).expect("no fields: version 1");
        let with = |format: &str| {
            let metadata = HashMap::from([("format".to_string(), format.to_string())]);
            format!("{:#}", LoadedPolicy::from_bytes(&crate::weights::to_safetensors(&tensors, Some(metadata)).unwrap(), Device::Cpu).unwrap_err())
        };
        let e = with("td3fd-policy/v2");
        assert!(e.contains("policy format version 2 is not one this build reads (it reads 1)"), "{e}");
        let e = with("onnx");
        assert!(e.contains("\"onnx\" is not a td3fd policy"), "{e}");
    }
}
