//! The TD3fD update (He et al., §IV-B, Algorithm 1), on the networks of [`crate::networks`].
//!
//! One call to [`Agent::update`] is one line of Algorithm 1's loops:
//! - **Critics** (both phases): target action with smoothing, eq. (1)
//!   `a' = clip(π_targ(s') + clip(ε, −c, c), −1, 1)`, ε ~ N(0, σ); clipped double-Q target, eq. (2)
//!   `y = r + γ (1 − terminated) min(Q₁,targ, Q₂,targ)(s', a')` — `truncated` steps bootstrap; one
//!   gradient step on `Σᵢ mean (Qᵢ(s, a) − y)²`, eq. (3).
//! - **Actor** every `policy_delay` updates: gradient ascent on `Q₁(s, π(s)) − λ·w·L_BC`, eq. (6)
//!   in the imitation phase (λ = 1) and eq. (7) after it with λ = max(0, 1 − t/N_decay); L_BC =
//!   (a − π(s))² on demonstration transitions (or on all, as the authors' code does, by option).
//!   Then the targets move by Polyak averaging with τ.
//! - `td3` is the same update with w = 0; `bc` trains the actor on L_BC alone.

use tch::nn;
use tch::{Device, Kind, Tensor};

use crate::adam::Adam;
use crate::flat::FlatParameters;
use crate::networks::{Actor, Critic, DepthEncoder};

/// Hyper-parameters, named as Stable-Baselines3 users know them (paper's values by default).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Td3fdConfig {
    /// Discount γ.
    pub gamma: f64,
    /// Polyak coefficient τ.
    pub tau: f64,
    /// Critic updates per actor (and target) update.
    pub policy_delay: u64,
    /// σ of the target policy smoothing noise.
    pub target_policy_noise: f64,
    /// c, the clip of that noise.
    pub target_noise_clip: f64,
    /// Adam learning rate (actor and critics).
    pub learning_rate: f64,
    /// w, the weight of the behaviour-cloning loss.
    pub bc_weight: f64,
    /// N_decay: reinforcement updates over which λ falls from 1 to 0.
    pub bc_decay_steps: u64,
    /// Apply L_BC to every sampled transition, not only demonstrations (the authors' code).
    pub bc_on_all_transitions: bool,
}

impl Default for Td3fdConfig {
    fn default() -> Self {
        Td3fdConfig {
            gamma: 0.99,
            tau: 0.005,
            policy_delay: 2,
            target_policy_noise: 0.2,
            target_noise_clip: 0.5,
            learning_rate: 3e-4,
            bc_weight: 20.0,
            bc_decay_steps: 5000,
            bc_on_all_transitions: false,
        }
    }
}

/// λ of eq. (7): `max(0, 1 − t / N)` after `t` reinforcement-phase updates.
pub fn bc_lambda(t: u64, decay_steps: u64) -> f64 {
    if decay_steps == 0 {
        return 0.0;
    }
    (1.0 - t as f64 / decay_steps as f64).max(0.0)
}

/// Eq. (1): smoothed target action from the target policy's action and a noise sample.
pub fn smoothed_target_action(target_action: &Tensor, noise: &Tensor, noise_clip: f64) -> Tensor {
    (target_action + noise.clamp(-noise_clip, noise_clip)).clamp(-1.0, 1.0)
}

/// Eq. (2): `r + γ (1 − terminated) min(q1, q2)`; all `[B, 1]`.
pub fn td_target(reward: &Tensor, terminated: &Tensor, q1: &Tensor, q2: &Tensor, gamma: f64) -> Tensor {
    reward + (1.0 - terminated) * gamma * q1.minimum(q2)
}

/// Mean behaviour-cloning loss `(a − π(s))²` over the rows selected by `mask` (`[B, 1]`, 0/1);
/// 0 when no row is selected.
pub fn bc_loss(policy_action: &Tensor, action: &Tensor, mask: &Tensor) -> Tensor {
    let per_row = (policy_action - action).square().sum_dim_intlist(1, true, Kind::Float);
    (per_row * mask).sum(Kind::Float) / mask.sum(Kind::Float).clamp_min(1.0)
}

/// The Q-filter's mask: 1 where the recorded action's value beats the policy's, `[B, 1]`.
pub fn q_filter(q_recorded: &Tensor, q_policy: &Tensor) -> Tensor {
    q_recorded.gt_tensor(q_policy).to_kind(Kind::Float)
}

/// A mini-batch as tensors on the learner's device.
#[derive(Debug)]
pub struct Batch {
    /// s depth as floats in [0, 1] (the u8 frame / 255) `[B, 1, H, W]`: converted once per batch
    /// rather than in each of the seven encoder passes of an update.
    pub depth: Tensor,
    /// s state `[B, 6]`.
    pub state: Tensor,
    /// a `[B, 3]`.
    pub action: Tensor,
    /// r `[B, 1]`.
    pub reward: Tensor,
    /// s' depth.
    pub next_depth: Tensor,
    /// s' state.
    pub next_state: Tensor,
    /// 1 where the step was terminal `[B, 1]`.
    pub terminated: Tensor,
    /// 1 for demonstration rows `[B, 1]`.
    pub is_demo: Tensor,
}

impl Batch {
    /// Tensors from a sampled batch.
    pub fn from_sample(b: &sim::SampleBatch, device: Device) -> Batch {
        let n = b.len() as i64;
        let (h, w) = (sim::DEPTH_HEIGHT as i64, sim::DEPTH_WIDTH as i64);
        // One kernel: dividing the u8 tensor by a float scalar gives floats (type promotion).
        let normalised = |frames: &[u8]| Tensor::from_slice(frames).reshape([n, 1, h, w]).to(device) / 255.0;
        let flag = |v: &[bool]| Tensor::from_slice(&v.iter().map(|&x| f32::from(u8::from(x))).collect::<Vec<f32>>()).reshape([n, 1]);
        Batch {
            depth: normalised(&b.depth),
            state: Tensor::from_slice(&b.state).reshape([n, sim::STATE_DIM as i64]).to(device),
            action: Tensor::from_slice(&b.action).reshape([n, sim::ACTION_DIM as i64]).to(device),
            reward: Tensor::from_slice(&b.reward).reshape([n, 1]).to(device),
            next_depth: normalised(&b.next_depth),
            next_state: Tensor::from_slice(&b.next_state).reshape([n, sim::STATE_DIM as i64]).to(device),
            terminated: flag(&b.terminated).to(device),
            is_demo: flag(&b.is_demo).to(device),
        }
    }
}

/// Scalars of one update.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Losses {
    /// Sum of both critics' mean squared TD errors.
    pub critic: f64,
    /// Actor objective as a loss (−Q₁ + λ w L_BC), when the actor was updated.
    pub actor: Option<f64>,
    /// L_BC on the batch, when the actor was updated.
    pub bc: Option<f64>,
    /// Mean Q₁(s, a) on the batch.
    pub mean_q: f64,
    /// Gradient steps of this update skipped because a loss or gradient was not finite (the
    /// networks are unchanged by them).
    pub skipped: u32,
}

/// Networks, targets and optimisers.
pub struct Agent {
    config: Td3fdConfig,
    /// Actor parameters (`actor.*`).
    pub actor_vs: nn::VarStore,
    /// Critic parameters (`critic1.*`, `critic2.*`).
    pub critic_vs: nn::VarStore,
    /// Target actor (`actor.*`, same names as the actor).
    pub actor_target_vs: nn::VarStore,
    /// Target critics.
    pub critic_target_vs: nn::VarStore,
    actor: Actor,
    actor_target: Actor,
    critic1: Critic,
    critic2: Critic,
    critic1_target: Critic,
    critic2_target: Critic,
    actor_opt: Adam,
    critic_opt: Adam,
    /// The targets' parameters packed like the optimisers' (same names, same order), so
    /// Polyak averaging is one operation per store.
    actor_target_params: FlatParameters,
    critic_target_params: FlatParameters,
    updates: u64,
    /// Whether L_BC is Q-filtered ([`Agent::set_q_filter`]).
    q_filter: bool,
}

impl std::fmt::Debug for Agent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Agent").field("config", &self.config).field("updates", &self.updates).finish()
    }
}

impl Agent {
    /// Fresh networks on `device`; targets start as copies (Algorithm 1, line 2).
    pub fn new(config: Td3fdConfig, device: Device) -> Result<Agent, tch::TchError> {
        let actor_vs = nn::VarStore::new(device);
        let critic_vs = nn::VarStore::new(device);
        let mut actor_target_vs = nn::VarStore::new(device);
        let mut critic_target_vs = nn::VarStore::new(device);
        let actor = Actor::new(&(actor_vs.root() / "actor"));
        let critic1 = Critic::new(&(critic_vs.root() / "critic1"));
        let critic2 = Critic::new(&(critic_vs.root() / "critic2"));
        let actor_target = Actor::new(&(actor_target_vs.root() / "actor"));
        let critic1_target = Critic::new(&(critic_target_vs.root() / "critic1"));
        let critic2_target = Critic::new(&(critic_target_vs.root() / "critic2"));
        actor_target_vs.copy(&actor_vs)?;
        critic_target_vs.copy(&critic_vs)?;
        actor_target_vs.freeze();
        critic_target_vs.freeze();
        let actor_opt = Adam::new(&actor_vs, config.learning_rate);
        let critic_opt = Adam::new(&critic_vs, config.learning_rate);
        let actor_target_params = FlatParameters::pack(&actor_target_vs);
        let critic_target_params = FlatParameters::pack(&critic_target_vs);
        debug_assert_eq!(actor_target_params.names(), actor_opt.parameters().names());
        debug_assert_eq!(critic_target_params.names(), critic_opt.parameters().names());
        Ok(Agent {
            config,
            actor_vs,
            critic_vs,
            actor_target_vs,
            critic_target_vs,
            actor,
            actor_target,
            critic1,
            critic2,
            critic1_target,
            critic2_target,
            actor_opt,
            critic_opt,
            actor_target_params,
            critic_target_params,
            updates: 0,
            q_filter: false,
        })
    }

    /// Q-filter L_BC from now on (Nair et al., 2018: clone a row's action only where the critic
    /// values it above the policy's own, `Q₁(s, a) > Q₁(s, π(s))`; not in the paper). The
    /// trainer turns it on for the reinforcement phase only: during imitation the critic has
    /// seen nothing but the demonstrations.
    pub fn set_q_filter(&mut self, on: bool) {
        self.q_filter = on;
    }

    /// Updates performed.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The policy network.
    pub fn actor(&self) -> &Actor {
        &self.actor
    }

    /// One TD3fD update with BC weight factor `lambda` (1 in the imitation phase; eq. (7)'s λ
    /// after; pass 0 for plain TD3): [`Agent::critic_step`], then every `policy_delay` updates
    /// [`Agent::actor_step`].
    pub fn update(&mut self, batch: &Batch, lambda: f64) -> Losses {
        let mut losses = self.critic_step(batch);
        if self.actor_due() {
            let (actor, bc, stepped) = self.actor_step(batch, lambda);
            losses.actor = Some(actor);
            losses.bc = Some(bc);
            losses.skipped += u32::from(!stepped);
        }
        losses
    }

    /// Eq. (1)–(3): one gradient step of both critics towards the clipped double-Q target.
    /// Counts as an update.
    pub fn critic_step(&mut self, batch: &Batch) -> Losses {
        let c = self.config;
        // The three target networks see the same s', and the two critics the same s: each
        // group's encoders run as one pass (`DepthEncoder::forward_together`).
        let y = tch::no_grad(|| {
            let encoders = [self.actor_target.encoder(), self.critic1_target.encoder(), self.critic2_target.encoder()];
            let [pi_features, q1_features, q2_features]: [Tensor; 3] =
                DepthEncoder::forward_together(&encoders, &batch.next_depth, &batch.next_state).try_into().expect("three encoders");
            let pi = self.actor_target.action_from_features(&pi_features);
            let noise = pi.randn_like() * c.target_policy_noise;
            let next_action = smoothed_target_action(&pi, &noise, c.target_noise_clip);
            let q1 = self.critic1_target.q_from_features(&q1_features, &next_action);
            let q2 = self.critic2_target.q_from_features(&q2_features, &next_action);
            td_target(&batch.reward, &batch.terminated, &q1, &q2, c.gamma)
        });
        let [q1_features, q2_features]: [Tensor; 2] =
            DepthEncoder::forward_together(&[self.critic1.encoder(), self.critic2.encoder()], &batch.depth, &batch.state).try_into().expect("two encoders");
        let q1 = self.critic1.q_from_features(&q1_features, &batch.action);
        let q2 = self.critic2.q_from_features(&q2_features, &batch.action);
        let critic_loss = (&q1 - &y).square().mean(Kind::Float) + (&q2 - &y).square().mean(Kind::Float);
        let stepped = self.critic_opt.backward_step(&critic_loss);
        self.updates += 1;
        Losses { critic: critic_loss.double_value(&[]), mean_q: q1.mean(Kind::Float).double_value(&[]), skipped: u32::from(!stepped), ..Default::default() }
    }

    /// Whether the update just counted is one that also moves the actor (policy delay).
    pub fn actor_due(&self) -> bool {
        self.updates.is_multiple_of(self.config.policy_delay.max(1))
    }

    /// Eq. (6)/(7): one actor step on −Q₁(s, π(s)) + λ·w·L_BC, then Polyak averaging of the
    /// targets. Returns (actor loss, L_BC, whether the step was taken: not when the loss or a
    /// gradient was non-finite; the targets do not move then either).
    pub fn actor_step(&mut self, batch: &Batch, lambda: f64) -> (f64, f64, bool) {
        let c = self.config;
        // The actor step must not move the critics. With their parameters untracked for this
        // pass, autograd also skips the critic encoder's backward (its input is data).
        self.critic_vs.freeze();
        let pi = self.actor.forward(&batch.depth, &batch.state);
        let q = self.critic1.forward(&batch.depth, &batch.state, &pi).mean(Kind::Float);
        let mask = if c.bc_on_all_transitions { batch.is_demo.ones_like() } else { batch.is_demo.shallow_clone() };
        // A new tensor, never in place: `mask` may share the batch's `is_demo` storage.
        let mask = if self.q_filter && lambda > 0.0 {
            let better = tch::no_grad(|| {
                q_filter(&self.critic1.forward(&batch.depth, &batch.state, &batch.action), &self.critic1.forward(&batch.depth, &batch.state, &pi.detach()))
            });
            mask * better
        } else {
            mask
        };
        let bc = bc_loss(&pi, &batch.action, &mask);
        let actor_loss = -q + &bc * (lambda * c.bc_weight);
        let stepped = self.actor_opt.backward_step(&actor_loss);
        self.critic_vs.unfreeze();
        if stepped {
            self.soft_update();
        }
        (actor_loss.double_value(&[]), bc.double_value(&[]), stepped)
    }

    /// Pure behaviour cloning on `batch` (the `bc` baseline): one actor step on L_BC.
    pub fn bc_update(&mut self, batch: &Batch) -> f64 {
        let pi = self.actor.forward(&batch.depth, &batch.state);
        let mask = if self.config.bc_on_all_transitions { batch.is_demo.ones_like() } else { batch.is_demo.shallow_clone() };
        let loss = bc_loss(&pi, &batch.action, &mask);
        let stepped = self.actor_opt.backward_step(&loss);
        self.updates += 1;
        if !stepped {
            tracing::warn!(update = self.updates, "behaviour-cloning loss or gradient not finite; step skipped");
        }
        loss.double_value(&[])
    }

    /// Whether every actor parameter is finite (checked before a broadcast).
    pub fn policy_is_finite(&self) -> bool {
        tch::no_grad(|| self.actor_vs.variables().values().all(|t| t.isfinite().all().int64_value(&[]) != 0))
    }

    /// The policy's weights as safetensors bytes, named as in ARCHITECTURE.md (`actor.encoder.conv1.weight`, …).
    pub fn policy_safetensors(&self) -> anyhow::Result<Vec<u8>> {
        export_safetensors(&self.actor_vs)
    }

    /// Everything a resumed learner needs, as named tensors: the networks (`actor.*`,
    /// `critic1.*`, `critic2.*`), the targets (`target.…`), both optimisers' moments and steps
    /// (`adam.actor.…`, `adam.critic.…`) and the update counter (`updates`).
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = vec![("updates".to_string(), Tensor::from_slice(&[self.updates as i64]))];
        for (prefix, vs) in [("", &self.actor_vs), ("", &self.critic_vs), ("target.", &self.actor_target_vs), ("target.", &self.critic_target_vs)] {
            out.extend(vs.variables().into_iter().map(|(name, t)| (format!("{prefix}{name}"), t)));
        }
        out.extend(self.actor_opt.state("adam.actor"));
        out.extend(self.critic_opt.state("adam.critic"));
        out
    }

    /// Restores what [`Agent::state`] wrote; `get` looks a tensor up by name.
    pub fn load_state(&mut self, get: &dyn Fn(&str) -> anyhow::Result<Tensor>) -> anyhow::Result<()> {
        let updates = get("updates")?.to_kind(Kind::Int64).int64_value(&[0]);
        self.updates = u64::try_from(updates).map_err(|_| anyhow::anyhow!("updates is negative"))?;
        tch::no_grad(|| {
            for (prefix, vs) in [("", &self.actor_vs), ("", &self.critic_vs), ("target.", &self.actor_target_vs), ("target.", &self.critic_target_vs)] {
                for (name, mut var) in vs.variables() {
                    let full = format!("{prefix}{name}");
                    let value = get(&full)?;
                    anyhow::ensure!(value.size() == var.size(), "{full} has shape {:?}, expected {:?}", value.size(), var.size());
                    var.copy_(&value.to_device(var.device()));
                }
            }
            anyhow::Ok(())
        })?;
        self.actor_opt.load_state("adam.actor", get)?;
        self.critic_opt.load_state("adam.critic", get)
    }

    /// Polyak averaging of both target sets: θ_targ ← τ θ + (1 − τ) θ_targ, i.e.
    /// θ_targ + τ (θ − θ_targ), on each packed store at once.
    pub fn soft_update(&mut self) {
        let tau = self.config.tau;
        tch::no_grad(|| {
            for (online, target) in [(self.actor_opt.parameters(), &self.actor_target_params), (self.critic_opt.parameters(), &self.critic_target_params)] {
                let _ = target.buffer().shallow_clone().lerp_(online.buffer(), tau);
            }
        });
    }
}

/// Every variable of `vs` as f32 safetensors bytes, sorted by name.
pub fn export_safetensors(vs: &nn::VarStore) -> anyhow::Result<Vec<u8>> {
    let variables: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    crate::checkpoint::to_safetensors(&variables, None)
}

/// Loads safetensors bytes into `vs`: every variable of `vs` must be present with its shape.
pub fn load_safetensors(vs: &nn::VarStore, bytes: &[u8]) -> anyhow::Result<()> {
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| anyhow::anyhow!("not a safetensors payload: {e:?}"))?;
    tch::no_grad(|| {
        for (name, mut var) in vs.variables() {
            let value = crate::checkpoint::tensor_from(&st, &name)?;
            anyhow::ensure!(value.kind() == Kind::Float, "tensor {name} is {:?}, expected F32", value.kind());
            anyhow::ensure!(value.size() == var.size(), "tensor {name} has shape {:?}, expected {:?}", value.size(), var.size());
            var.copy_(&value.to_device(var.device()));
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use approx::assert_relative_eq;

    use super::*;

    fn t(v: &[f32], rows: i64) -> Tensor {
        Tensor::from_slice(v).reshape([rows, -1])
    }

    fn values(x: &Tensor) -> Vec<f32> {
        Vec::<f32>::try_from(x.flatten(0, -1)).unwrap()
    }

    #[test]
    fn target_smoothing_clips_the_noise_and_the_action() {
        let pi = t(&[0.9, -0.2, 0.0], 1);
        let noise = t(&[0.8, -0.1, -3.0], 1);
        // 0.9 + clip(0.8) = 1.4 → 1; −0.2 − 0.1; 0 + clip(−3) = −0.5.
        assert_eq!(values(&smoothed_target_action(&pi, &noise, 0.5)), vec![1.0, -0.3, -0.5]);
    }

    #[test]
    fn td_target_takes_the_min_of_the_twins_and_stops_at_terminal_states() {
        let r = t(&[1.0, 1.0, 1.0], 3);
        let q1 = t(&[5.0, 2.0, 5.0], 3);
        let q2 = t(&[3.0, 4.0, 3.0], 3);
        // Row 3 is terminal; a truncated step is just not terminal and bootstraps like row 1.
        let terminated = t(&[0.0, 0.0, 1.0], 3);
        let y = values(&td_target(&r, &terminated, &q1, &q2, 0.5));
        assert_eq!(y, vec![1.0 + 0.5 * 3.0, 1.0 + 0.5 * 2.0, 1.0]);
    }

    #[test]
    fn lambda_schedule() {
        let n = 5000;
        assert_eq!(bc_lambda(0, n), 1.0);
        assert_eq!(bc_lambda(n / 2, n), 0.5);
        assert_eq!(bc_lambda(n, n), 0.0);
        assert_eq!(bc_lambda(2 * n, n), 0.0);
    }

    #[test]
    fn bc_loss_counts_only_masked_rows() {
        let pi = t(&[0.0, 0.0, 1.0, 1.0], 2);
        let a = t(&[1.0, 1.0, 1.0, 1.0], 2);
        assert_relative_eq!(bc_loss(&pi, &a, &t(&[1.0, 0.0], 2)).double_value(&[]), 2.0);
        assert_relative_eq!(bc_loss(&pi, &a, &t(&[0.0, 1.0], 2)).double_value(&[]), 0.0);
        assert_relative_eq!(bc_loss(&pi, &a, &t(&[1.0, 1.0], 2)).double_value(&[]), 1.0);
        assert_relative_eq!(bc_loss(&pi, &a, &t(&[0.0, 0.0], 2)).double_value(&[]), 0.0);
    }

    #[test]
    fn q_filter_keeps_the_rows_whose_recorded_action_the_critic_prefers() {
        let q_recorded = t(&[2.0, 0.5, 1.0], 3);
        let q_policy = t(&[1.0, 1.0, 1.0], 3);
        // Strictly better only: a tie leaves the policy alone.
        assert_eq!(values(&q_filter(&q_recorded, &q_policy)), vec![1.0, 0.0, 0.0]);
        let pi = t(&[0.0, 0.0, 0.0], 3);
        let a = t(&[1.0, 1.0, 1.0], 3);
        let mask = t(&[1.0, 1.0, 0.0], 3) * q_filter(&q_recorded, &q_policy);
        assert_relative_eq!(bc_loss(&pi, &a, &mask).double_value(&[]), 1.0);
    }

    fn batch(n: i64) -> Batch {
        let opts = (Kind::Float, Device::Cpu);
        let depth = || Tensor::randint(256, [n, 1, sim::DEPTH_HEIGHT as i64, sim::DEPTH_WIDTH as i64], (Kind::Uint8, Device::Cpu));
        Batch {
            depth: depth(),
            state: Tensor::rand([n, 6], opts),
            action: Tensor::rand([n, 3], opts) * 2.0 - 1.0,
            reward: Tensor::rand([n, 1], opts),
            next_depth: depth(),
            next_state: Tensor::rand([n, 6], opts),
            terminated: Tensor::zeros([n, 1], opts),
            is_demo: Tensor::ones([n, 1], opts),
        }
    }

    fn snapshot(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
        let mut v: Vec<_> = vs.variables().into_iter().map(|(k, t)| (k, t.copy())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    fn same(a: &[(String, Tensor)], b: &[(String, Tensor)]) -> bool {
        a.iter().zip(b).all(|((_, x), (_, y))| x.equal(y))
    }

    /// A checkpoint restores networks, targets, optimiser moments and the counter: the next
    /// update from the restored agent is bit-identical to the original's.
    #[test]
    fn restored_state_continues_with_identical_updates() {
        tch::manual_seed(0);
        let config = Td3fdConfig::default();
        let mut original = Agent::new(config, Device::Cpu).unwrap();
        let b = batch(8);
        for _ in 0..5 {
            original.update(&b, 0.5);
        }
        let bytes = crate::checkpoint::to_safetensors(&original.state(), None).unwrap();
        tch::manual_seed(99);
        let mut restored = Agent::new(config, Device::Cpu).unwrap();
        assert!(!same(&snapshot(&restored.actor_vs), &snapshot(&original.actor_vs)));
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        restored.load_state(&|name| crate::checkpoint::tensor_from(&st, name)).unwrap();
        assert_eq!(restored.updates(), 5);
        for _ in 0..2 {
            tch::manual_seed(7);
            original.update(&b, 0.5);
            tch::manual_seed(7);
            restored.update(&b, 0.5);
        }
        for (a, r) in [
            (&original.actor_vs, &restored.actor_vs),
            (&original.critic_vs, &restored.critic_vs),
            (&original.actor_target_vs, &restored.actor_target_vs),
            (&original.critic_target_vs, &restored.critic_target_vs),
        ] {
            assert!(same(&snapshot(a), &snapshot(r)), "parameters diverged after the restore");
        }
        // A checkpoint without the optimiser moments is refused, naming what is missing.
        tch::manual_seed(99);
        let mut fresh_moments = Agent::new(config, Device::Cpu).unwrap();
        let mut state = original.state();
        state.retain(|(name, _)| !name.starts_with("adam."));
        let partial = crate::checkpoint::to_safetensors(&state, None).unwrap();
        let st = safetensors::SafeTensors::deserialize(&partial).unwrap();
        assert!(fresh_moments.load_state(&|name| crate::checkpoint::tensor_from(&st, name)).unwrap_err().to_string().contains("adam."));
    }

    #[test]
    fn policy_delay_and_polyak_step() {
        tch::manual_seed(1);
        let config = Td3fdConfig { tau: 0.25, ..Default::default() };
        let mut agent = Agent::new(config, Device::Cpu).unwrap();
        let b = batch(8);
        let actor0 = snapshot(&agent.actor_vs);
        let critic0 = snapshot(&agent.critic_vs);
        let target0 = snapshot(&agent.actor_target_vs);
        assert!(same(&actor0, &target0), "targets start as copies");

        let first = agent.update(&b, 1.0);
        assert!(first.actor.is_none());
        assert!(same(&snapshot(&agent.actor_vs), &actor0), "actor waits for the policy delay");
        assert!(same(&snapshot(&agent.actor_target_vs), &target0), "targets wait too");
        assert!(!same(&snapshot(&agent.critic_vs), &critic0), "critics learn every update");

        let critic_before_actor_step = snapshot(&agent.critic_vs);
        let actor_before = snapshot(&agent.actor_vs);
        let target_before = snapshot(&agent.actor_target_vs);
        let second = agent.update(&b, 1.0);
        assert!(second.actor.is_some() && second.bc.is_some());
        let actor_after = snapshot(&agent.actor_vs);
        assert!(!same(&actor_after, &actor_before), "actor updated at step 2");
        // θ_targ ← τ θ + (1 − τ) θ_targ, with θ the actor after its step.
        for ((name, targ_old), ((_, src), (_, targ_new))) in target_before.iter().zip(actor_after.iter().zip(snapshot(&agent.actor_target_vs).iter())) {
            let expected = src * 0.25 + targ_old * 0.75;
            assert!(targ_new.allclose(&expected, 1e-6, 1e-6, false), "{name}");
        }
        assert!(!same(&snapshot(&agent.critic_vs), &critic_before_actor_step), "critic step of update 2");
    }

    #[test]
    fn bc_drives_the_policy_towards_demonstrated_actions() {
        tch::manual_seed(2);
        let mut agent = Agent::new(Td3fdConfig::default(), Device::Cpu).unwrap();
        let b = batch(16);
        let before = agent.bc_update(&b);
        let mut after = before;
        for _ in 0..30 {
            after = agent.bc_update(&b);
        }
        assert!(after < before * 0.7, "L_BC {before} -> {after}");
    }

    /// A non-finite loss (here from NaN inputs, which the intake refuses, so only a diverging
    /// run could produce one) skips the step: no parameter changes and nothing non-finite appears.
    #[test]
    fn a_non_finite_loss_skips_the_step_and_changes_nothing() {
        tch::manual_seed(5);
        let mut agent = Agent::new(Td3fdConfig { policy_delay: 1, ..Td3fdConfig::default() }, Device::Cpu).unwrap();
        let before = agent.policy_safetensors().unwrap();
        let critics = snapshot(&agent.critic_vs);
        // A NaN reward poisons the critics' loss only.
        let mut poisoned = batch(8);
        let _ = poisoned.reward.fill_(f64::NAN);
        let l = agent.update(&poisoned, 0.5);
        assert_eq!(l.skipped, 1, "the critic step is skipped");
        assert!(!l.critic.is_finite());
        assert!(snapshot(&agent.critic_vs).iter().zip(&critics).all(|((_, a), (_, b))| a.equal(b)), "the critics are unchanged");
        // A NaN state poisons both.
        let before_actor = agent.policy_safetensors().unwrap();
        assert_ne!(before_actor, before, "the actor stepped on the finite actor loss");
        let mut poisoned = batch(8);
        let _ = poisoned.state.fill_(f64::NAN);
        let l = agent.update(&poisoned, 0.5);
        assert_eq!(l.skipped, 2, "the critic and the actor step are both skipped");
        assert_eq!(agent.policy_safetensors().unwrap(), before_actor, "the policy is unchanged");
        assert!(agent.policy_is_finite());
        let before = before_actor;
        // A good batch afterwards trains as usual.
        let l = agent.update(&batch(8), 0.5);
        assert_eq!(l.skipped, 0);
        assert!(l.critic.is_finite());
        assert_ne!(agent.policy_safetensors().unwrap(), before);
    }

    #[test]
    fn policy_weights_round_trip_through_safetensors() {
        tch::manual_seed(3);
        let agent = Agent::new(Td3fdConfig::default(), Device::Cpu).unwrap();
        let bytes = agent.policy_safetensors().unwrap();
        let other = nn::VarStore::new(Device::Cpu);
        let actor = Actor::new(&(other.root() / "actor"));
        load_safetensors(&other, &bytes).unwrap();
        let b = batch(4);
        assert!(actor.forward(&b.depth, &b.state).equal(&agent.actor().forward(&b.depth, &b.state)));
        let wrong = nn::VarStore::new(Device::Cpu);
        let _critic = Critic::new(&(wrong.root() / "critic1"));
        assert!(load_safetensors(&wrong, &bytes).unwrap_err().to_string().contains("missing"));
    }

    #[test]
    fn batch_tensors_from_a_sample() {
        let t = sim::Transition {
            observation: sim::Observation { depth: vec![3; sim::DEPTH_FRAME_BYTES], state: [0.5; 6] },
            action: [1.0, 0.0, -1.0],
            reward: 2.0,
            next_observation: sim::Observation { depth: vec![4; sim::DEPTH_FRAME_BYTES], state: [0.25; 6] },
            terminated: true,
            truncated: false,
            is_demo: true,
        };
        let mut s = sim::SampleBatch::default();
        s.push(&t);
        s.push(&sim::Transition { terminated: false, is_demo: false, ..t.clone() });
        let b = Batch::from_sample(&s, Device::Cpu);
        assert_eq!(b.depth.size(), [2, 1, 80, 100]);
        assert_eq!(b.depth.kind(), Kind::Float);
        assert!((b.depth.max().double_value(&[]) - 3.0 / 255.0).abs() < 1e-7, "u8 / 255");
        assert_eq!(values(&b.terminated), vec![1.0, 0.0]);
        assert_eq!(values(&b.is_demo), vec![1.0, 0.0]);
        assert_eq!(values(&b.action.get(0)), vec![1.0, 0.0, -1.0]);
    }
}
