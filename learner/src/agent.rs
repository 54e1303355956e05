//! The TD3fD update (He et al., §IV-B, Algorithm 1), on the networks of [`policy::networks`].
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

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::nn;
use tch::{Device, Kind, Tensor};

use crate::adam::Adam;
use crate::flat::FlatParameters;
use policy::{ActorNetwork, CriticNetwork, DepthEncoder};

/// Hyper-parameters, named as Stable-Baselines3 users know them (paper's values by default).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UpdateConfig {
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
    /// What the summed L_BC is divided by ([`BcMean`]).
    pub bc_mean_over: BcMean,
    /// A LayerNorm before each hidden ReLU of the critics ([`policy::CriticNetwork::with_layer_norm`]).
    pub critic_layer_norm: bool,
    /// Bound the TD target from below by each row's `return_bound` ([`bounded_td_target`]).
    pub demo_return_bound: bool,
    /// Keep the actor of the end of imitation, frozen, beside the RL actor once
    /// [`Agent::freeze_imitation_policy`] is called (IBRL, Hu et al. 2023): the TD target
    /// bootstraps from whichever of the two actions the target critics value higher
    /// ([`mixed_td_target`]), and the broadcast policy flies whichever critic 1 values higher
    /// ([`policy::choose_by_q`]).
    pub ibrl: bool,
    /// With `ibrl`, the broadcast policy also holds critic 2 and chooses by min(Q₁, Q₂)
    /// ([`policy::LoadedPolicy`]).
    pub ibrl_clipped_choice: bool,
    /// α of the calibrated conservative penalty on demonstration rows ([`calibrated_penalty`];
    /// Cal-QL, Nakamoto et al. 2023); 0: none.
    pub cal_ql_alpha: f64,
    /// α of TD3+BC's normalisation of the actor's Q term (Fujimoto & Gu 2021): the term is
    /// `α / mean |Q₁(s, π(s))|` times mean Q₁(s, π(s)), the mean taken over the batch without
    /// a gradient ([`normalised_q_scale`]), so that λ·w weighs L_BC against Q on a fixed scale
    /// whatever the rewards; 0: the raw Q of eq. (6)–(7).
    pub td3bc_alpha: f64,
}

/// The denominator of L_BC = Σ (a − π(s))² over the cloned rows of a batch B.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BcMean {
    /// The cloned rows: the BC term's weight is w whatever share of the batch they are.
    DemoRows,
    /// |B|, as the paper writes eq. (6)–(7): the term's weight is w times the cloned rows'
    /// share of the batch.
    Batch,
}

impl Default for UpdateConfig {
    fn default() -> Self {
        UpdateConfig {
            gamma: 0.99,
            tau: 0.005,
            policy_delay: 2,
            target_policy_noise: 0.2,
            target_noise_clip: 0.5,
            learning_rate: 3e-4,
            bc_weight: 20.0,
            bc_decay_steps: 5000,
            bc_on_all_transitions: false,
            bc_mean_over: BcMean::DemoRows,
            critic_layer_norm: false,
            demo_return_bound: false,
            ibrl: false,
            ibrl_clipped_choice: false,
            cal_ql_alpha: 0.0,
            td3bc_alpha: 0.0,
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

/// The factor of the actor's mean Q term under TD3+BC's normalisation: `alpha / mean |Q|`,
/// with `abs_q_sum` = Σ |Q₁(s, π(s))| over the batch's `rows` (the mean floored at 1e-6 so that
/// a critic at zero does not blow the step up); 1 when `alpha` is 0 (no normalisation).
pub fn normalised_q_scale(alpha: f64, abs_q_sum: f64, rows: f64) -> f64 {
    if alpha == 0.0 {
        return 1.0;
    }
    alpha / (abs_q_sum / rows.max(1.0)).max(1e-6)
}

/// Eq. (1): smoothed target action from the target policy's action and a noise sample.
pub fn smoothed_target_action(target_action: &Tensor, noise: &Tensor, noise_clip: f64) -> Tensor {
    (target_action + noise.clamp(-noise_clip, noise_clip)).clamp(-1.0, 1.0)
}

/// ε of eq. (1) for every row of one update's batch: `rows × dims` draws of N(0, σ²), a
/// function of `seed` and the update's number `update` alone (ChaCha8 stream `update` of the
/// seed, Box–Muller). An update is then the same however many threads compute it and whatever
/// else in the process draws from libtorch's one generator, and a run resumed from a
/// checkpoint draws what the uninterrupted run would have.
pub fn target_policy_noise(seed: u64, update: u64, rows: i64, dims: i64, sigma: f64, device: Device) -> Tensor {
    let count = (rows * dims).max(0) as usize;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(update);
    let mut draws = Vec::with_capacity(count + 1);
    while draws.len() < count {
        // u₁ in (0, 1]: ln u₁ is finite.
        let (u1, u2) = (1.0 - rng.r#gen::<f64>(), rng.r#gen::<f64>());
        let radius = (-2.0 * u1.ln()).sqrt() * sigma;
        let angle = std::f64::consts::TAU * u2;
        draws.extend([(radius * angle.cos()) as f32, (radius * angle.sin()) as f32]);
    }
    draws.truncate(count);
    Tensor::from_slice(&draws).reshape([rows, dims]).to_device(device)
}

/// Eq. (2): `r + γ (1 − terminated) min(q1, q2)`; all `[B, 1]`.
pub fn td_target(reward: &Tensor, terminated: &Tensor, q1: &Tensor, q2: &Tensor, gamma: f64) -> Tensor {
    reward + (1.0 - terminated) * gamma * q1.minimum(q2)
}

/// The TD target bounded from below, `max(y, G)`, with `G` a lower bound of Q(s, a) per row
/// (−∞ where there is none): for a demonstration that reached its episode's end, the return
/// the demonstrator achieved from (s, a) on, which the optimal Q is at least (the calibration
/// of Cal-QL, Nakamoto et al. 2023, applied to the target as in lower-bound Q-learning). A
/// critic that has not yet propagated the demonstrations' returns back through its own
/// bootstrapping then values their actions at least as high as they paid.
pub fn bounded_td_target(y: &Tensor, bound: &Tensor) -> Tensor {
    y.maximum(bound)
}

/// Cal-QL's regulariser on the rows selected by `mask` (`[B, 1]`, 0/1), summed over them:
/// `Σ mask · (max(Q(s, π(s)), G) − Q(s, a))`. Minimised, it pulls down the value of the policy's
/// own action where it is above the demonstrator's return G (CQL's conservatism, calibrated so
/// that it never goes below a value the data showed), and pushes up the recorded action's.
/// The bound carries no gradient; where Q(s, π(s)) < G the first term is constant.
pub fn calibrated_penalty(q_policy: &Tensor, q_data: &Tensor, bound: &Tensor, mask: &Tensor) -> Tensor {
    ((q_policy.maximum(bound) - q_data) * mask).sum(Kind::Float)
}

/// IBRL's TD target: `max(y_rl, y_il)`, the targets of eq. (2) for the target policy's smoothed
/// action and for the frozen imitation actor's action at s'. Each is `r + γ(1 − d)·min(Q₁', Q₂')`
/// with γ(1 − d) ≥ 0, so the larger target is the one of the action with the larger clipped
/// double-Q value: the bootstrap takes whichever proposal the target critics value higher.
pub fn mixed_td_target(y_rl: &Tensor, y_il: &Tensor) -> Tensor {
    y_rl.maximum(y_il)
}

/// Mean behaviour-cloning loss `(a − π(s))²` over the rows selected by `mask` (`[B, 1]`, 0/1);
/// 0 when no row is selected.
pub fn bc_loss(policy_action: &Tensor, action: &Tensor, mask: &Tensor) -> Tensor {
    bc_loss_sum(policy_action, action, mask) / mask.sum(Kind::Float).clamp_min(1.0)
}

/// `Σ (a − π(s))²` over the rows selected by `mask`: [`bc_loss`] before the division by the
/// selected rows, so that parts of a batch add up to the whole's.
fn bc_loss_sum(policy_action: &Tensor, action: &Tensor, mask: &Tensor) -> Tensor {
    ((policy_action - action).square().sum_dim_intlist(1, true, Kind::Float) * mask).sum(Kind::Float)
}

/// The Q-filter's mask: 1 where the recorded action's value beats the policy's, `[B, 1]`.
pub fn q_filter(q_recorded: &Tensor, q_policy: &Tensor) -> Tensor {
    q_recorded.gt_tensor(q_policy).to_kind(Kind::Float)
}

/// A mini-batch as tensors on the learner's device.
#[derive(Debug)]
pub struct Batch {
    /// s depth as floats in [0, 1] (the u8 frame / 255), in 4×4 pixel blocks, channels-last
    /// (`[B, 16, H/4, W/4]`, [`policy::networks::frames_in_blocks`]; the encoders also take
    /// plain `[B, 1, H, W]` frames): converted once per batch rather than in each of the
    /// encoder passes of an update.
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
    /// A lower bound of Q(s, a) per row `[B, 1]` (−∞ where none is known; all −∞ when the
    /// sample carried none).
    pub return_bound: Tensor,
}

impl Batch {
    /// Rows (transitions) in the batch.
    pub fn rows(&self) -> i64 {
        self.reward.size()[0]
    }

    /// Rows `start..start + len` (views, no copy).
    pub fn rows_range(&self, start: i64, len: i64) -> Batch {
        let cut = |t: &Tensor| t.narrow(0, start, len);
        Batch {
            depth: cut(&self.depth),
            state: cut(&self.state),
            action: cut(&self.action),
            reward: cut(&self.reward),
            next_depth: cut(&self.next_depth),
            next_state: cut(&self.next_state),
            terminated: cut(&self.terminated),
            is_demo: cut(&self.is_demo),
            return_bound: cut(&self.return_bound),
        }
    }

    /// Tensors from a sampled batch.
    pub fn from_sample(b: &sim::SampleBatch, device: Device) -> Batch {
        let n = b.len() as i64;
        // Floats in 4×4 blocks, channels-last: the encoders' quickest input (same features).
        let in_blocks = |frames: &[u8]| policy::networks::frames_in_blocks(frames, b.len()).to(device);
        let flag = |v: &[bool]| Tensor::from_slice(&v.iter().map(|&x| f32::from(u8::from(x))).collect::<Vec<f32>>()).reshape([n, 1]);
        Batch {
            depth: in_blocks(&b.depth),
            state: Tensor::from_slice(&b.state).reshape([n, sim::STATE_DIM as i64]).to(device),
            action: Tensor::from_slice(&b.action).reshape([n, sim::ACTION_DIM as i64]).to(device),
            reward: Tensor::from_slice(&b.reward).reshape([n, 1]).to(device),
            next_depth: in_blocks(&b.next_depth),
            next_state: Tensor::from_slice(&b.next_state).reshape([n, sim::STATE_DIM as i64]).to(device),
            terminated: flag(&b.terminated).to(device),
            is_demo: flag(&b.is_demo).to(device),
            return_bound: if b.return_bound.len() == b.len() {
                Tensor::from_slice(&b.return_bound).reshape([n, 1]).to(device)
            } else {
                Tensor::full([n, 1], f64::NEG_INFINITY, (tch::Kind::Float, device))
            },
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

/// The six networks with their parameters packed per store ([`FlatParameters`]): the agent's
/// own, or a replica on a helper thread ([`Agent::set_threads`]) whose parameters are
/// views into the agent's buffers, so that it always computes with the current networks.
struct Networks {
    config: UpdateConfig,
    actor_vs: nn::VarStore,
    critic_vs: nn::VarStore,
    actor_target_vs: nn::VarStore,
    critic_target_vs: nn::VarStore,
    actor: ActorNetwork,
    actor_target: ActorNetwork,
    critic1: CriticNetwork,
    critic2: CriticNetwork,
    critic1_target: CriticNetwork,
    critic2_target: CriticNetwork,
    /// The imitation phase's actor, frozen (IBRL; built only when `config.ibrl`). Its store
    /// has the actor's names (`actor.*`); files name it under [`policy::IMITATION_PREFIX`].
    imitation: Option<(nn::VarStore, ActorNetwork, FlatParameters)>,
    /// Packed alike (same names, same order) online and target: Polyak averaging is one
    /// operation per store, and gradients come back as one tensor per store.
    actor_params: FlatParameters,
    critic_params: FlatParameters,
    actor_target_params: FlatParameters,
    critic_target_params: FlatParameters,
}

/// One part of a batch's share in a gradient step (the part's rows over the whole batch's):
/// the gradient of its share of the loss (absent when that share is not finite), the share itself, and its share of one statistic (mean Q₁ or L_BC).
struct Contribution {
    gradient: Option<Tensor>,
    loss: f64,
    statistic: f64,
}

impl Contribution {
    fn of(parameters: &FlatParameters, loss: &Tensor, statistic: f64) -> Contribution {
        let value = loss.double_value(&[]);
        // The optimiser checks the summed gradient's entries; a non-finite loss needs no gradient.
        let gradient = value.is_finite().then(|| parameters.gradient(loss));
        Contribution { gradient, loss: value, statistic }
    }

    /// The whole batch's: shares summed, the gradient absent if any part's is.
    fn total(parts: Vec<Contribution>) -> Contribution {
        let loss = parts.iter().map(|p| p.loss).sum();
        let statistic = parts.iter().map(|p| p.statistic).sum();
        let gradients: Option<Vec<Tensor>> = parts.into_iter().map(|p| p.gradient).collect();
        let gradient = gradients.and_then(|g| tch::no_grad(|| g.into_iter().reduce(|a, b| a + b)));
        Contribution { gradient, loss, statistic }
    }
}

impl Networks {
    /// The six networks built on `device`, each store's parameters packed by `pack` (called
    /// for the actor, critic, target actor and target critic stores, in that order).
    fn build(config: UpdateConfig, device: Device, pack: impl Fn(usize, &nn::VarStore) -> FlatParameters) -> Networks {
        let actor_vs = nn::VarStore::new(device);
        let critic_vs = nn::VarStore::new(device);
        let mut actor_target_vs = nn::VarStore::new(device);
        let mut critic_target_vs = nn::VarStore::new(device);
        let actor = ActorNetwork::new(&(actor_vs.root() / "actor"));
        let critic = |vs: &nn::VarStore, name: &str| CriticNetwork::with_layer_norm(&(vs.root() / name), config.critic_layer_norm);
        let critic1 = critic(&critic_vs, "critic1");
        let critic2 = critic(&critic_vs, "critic2");
        let actor_target = ActorNetwork::new(&(actor_target_vs.root() / "actor"));
        let critic1_target = critic(&critic_target_vs, "critic1");
        let critic2_target = critic(&critic_target_vs, "critic2");
        actor_target_vs.freeze();
        critic_target_vs.freeze();
        let actor_params = pack(0, &actor_vs);
        let critic_params = pack(1, &critic_vs);
        let actor_target_params = pack(2, &actor_target_vs);
        let critic_target_params = pack(3, &critic_target_vs);
        let imitation = config.ibrl.then(|| {
            let mut vs = nn::VarStore::new(device);
            let actor = ActorNetwork::new(&(vs.root() / "actor"));
            vs.freeze();
            let params = pack(4, &vs);
            (vs, actor, params)
        });
        debug_assert_eq!(actor_target_params.names(), actor_params.names());
        debug_assert_eq!(critic_target_params.names(), critic_params.names());
        Networks {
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
            actor_params,
            critic_params,
            actor_target_params,
            critic_target_params,
            imitation,
        }
    }

    /// Fresh networks; targets start as copies (Algorithm 1, line 2).
    fn new(config: UpdateConfig, device: Device) -> Result<Networks, tch::TchError> {
        let mut networks = Networks::build(config, device, |_, vs| FlatParameters::pack(vs));
        networks.actor_target_vs.copy(&networks.actor_vs)?;
        networks.critic_target_vs.copy(&networks.critic_vs)?;
        Ok(networks)
    }

    /// The same networks again, their parameters views into this one's buffers.
    fn replica(&self) -> Networks {
        let imitation = self.imitation.as_ref().map(|(_, _, params)| params);
        let shared = [Some(&self.actor_params), Some(&self.critic_params), Some(&self.actor_target_params), Some(&self.critic_target_params), imitation];
        Networks::build(self.config, self.actor_vs.device(), |i, vs| shared[i].expect("a store in both").share_into(vs))
    }

    /// Eq. (1)–(3) on a part of a batch of `rows`, with the part's rows of the target policy
    /// noise ε: its share of `Σᵢ mean (Qᵢ(s, a) − y)²`, and of mean Q₁(s, a). With `mixed`, the
    /// target also considers the frozen imitation actor's action ([`mixed_td_target`]).
    fn critic_contribution(&self, part: &Batch, noise: &Tensor, rows: f64, mixed: bool) -> Contribution {
        let y = self.td_targets(part, noise, mixed);
        let [q1_features, q2_features]: [Tensor; 2] =
            DepthEncoder::forward_together(&[self.critic1.encoder(), self.critic2.encoder()], &part.depth, &part.state).try_into().expect("two encoders");
        let q1 = self.critic1.q_from_features(&q1_features, &part.action);
        let q2 = self.critic2.q_from_features(&q2_features, &part.action);
        let mut loss = ((&q1 - &y).square() + (&q2 - &y).square()).sum(Kind::Float) / rows;
        if self.config.cal_ql_alpha > 0.0 {
            // The online actor's action at s, as a constant: this step trains the critics only.
            let pi = tch::no_grad(|| self.actor.forward(&part.depth, &part.state));
            let penalty = calibrated_penalty(&self.critic1.q_from_features(&q1_features, &pi), &q1, &part.return_bound, &part.is_demo)
                + calibrated_penalty(&self.critic2.q_from_features(&q2_features, &pi), &q2, &part.return_bound, &part.is_demo);
            loss += penalty * (self.config.cal_ql_alpha / rows);
        }
        let mean_q = tch::no_grad(|| q1.sum(Kind::Float).double_value(&[])) / rows;
        Contribution::of(&self.critic_params, &loss, mean_q)
    }

    /// The TD targets y of a part (eq. (1)–(2), no graph): from the smoothed target action, or
    /// with `mixed` from the better of it and the frozen imitation actor's action; bounded
    /// below by the demonstrations' returns with `demo_return_bound`.
    fn td_targets(&self, part: &Batch, noise: &Tensor, mixed: bool) -> Tensor {
        let c = self.config;
        let imitation = self.imitation.as_ref().filter(|_| mixed).map(|(_, actor, _)| actor);
        // The target networks see the same s' (the critics, in `critic_contribution`, the same
        // s): their encoders run as one pass (`DepthEncoder::forward_together`).
        tch::no_grad(|| {
            let mut encoders = vec![self.actor_target.encoder(), self.critic1_target.encoder(), self.critic2_target.encoder()];
            encoders.extend(imitation.map(ActorNetwork::encoder));
            let features = DepthEncoder::forward_together(&encoders, &part.next_depth, &part.next_state);
            let (q1_features, q2_features) = (&features[1], &features[2]);
            let target = |action: &Tensor| {
                let q1 = self.critic1_target.q_from_features(q1_features, action);
                let q2 = self.critic2_target.q_from_features(q2_features, action);
                td_target(&part.reward, &part.terminated, &q1, &q2, c.gamma)
            };
            let pi = self.actor_target.action_from_features(&features[0]);
            let y = target(&smoothed_target_action(&pi, noise, c.target_noise_clip));
            let y = match imitation {
                Some(actor) => mixed_td_target(&y, &target(&actor.action_from_features(&features[3]))),
                None => y,
            };
            if c.demo_return_bound { bounded_td_target(&y, &part.return_bound) } else { y }
        })
    }

    /// The first half of an actor step on a part of a batch: π(s) with its graph, critic 1's
    /// features of s, and the part's L_BC mask — `base_mask`, Q-filtered when `filtered` is set
    /// ([`q_filter`]: the critic on the recorded actions and on π(s), its encoder once). Each
    /// part's mask is needed before any part's loss: L_BC is a mean over the whole batch's
    /// masked rows.
    fn actor_pass(&self, part: &Batch, base_mask: &Tensor, filtered: bool) -> ActorPass {
        let pi = self.actor.forward(&part.depth, &part.state);
        // The critic's encoder does not see the action: its features of s need no graph.
        let critic_features = tch::no_grad(|| self.critic1.encoder().forward(&part.depth, &part.state));
        let abs_q_sum = if self.config.td3bc_alpha > 0.0 {
            tch::no_grad(|| self.critic1.q_from_features(&critic_features, &pi.detach()).abs().sum(Kind::Float).double_value(&[]))
        } else {
            0.0
        };
        let mask = if filtered {
            tch::no_grad(|| {
                let recorded = self.critic1.q_from_features(&critic_features, &part.action);
                base_mask * q_filter(&recorded, &self.critic1.q_from_features(&critic_features, &pi.detach()))
            })
        } else {
            base_mask.shallow_clone()
        };
        ActorPass { pi, critic_features, mask, abs_q_sum }
    }

    /// Eq. (6)/(7) on a part of a batch of `rows`, after its [`Networks::actor_pass`]: its
    /// share of `−q_scale·mean Q₁(s, π(s)) + λw·L_BC`, with L_BC over the masked rows of the
    /// whole batch (`bc_rows` of them, at least 1), and of L_BC; `q_scale` is 1 but under
    /// TD3+BC's normalisation ([`normalised_q_scale`]).
    fn actor_contribution(&mut self, part: &Batch, pass: &ActorPass, step: ActorWeights) -> Contribution {
        let ActorWeights { lambda_w, rows, bc_rows, q_scale } = step;
        // The actor step must not move the critics: with their parameters untracked, the
        // gradient flows through critic 1's MLP to the action only.
        self.critic_vs.freeze();
        let q = self.critic1.q_from_features(&pass.critic_features, &pass.pi).sum(Kind::Float) / rows;
        let bc = bc_loss_sum(&pass.pi, &part.action, &pass.mask) / bc_rows;
        let loss = -q * q_scale + &bc * lambda_w;
        let contribution = Contribution::of(&self.actor_params, &loss, bc.double_value(&[]));
        self.critic_vs.unfreeze();
        contribution
    }
}

/// What [`Networks::actor_pass`] computed on a part, kept for its [`Networks::actor_contribution`].
struct ActorPass {
    pi: Tensor,
    critic_features: Tensor,
    mask: Tensor,
    /// Σ |Q₁(s, π(s))| over the part's rows when TD3+BC's normalisation is on, else 0.
    abs_q_sum: f64,
}

impl ActorPass {
    /// What the whole batch's actor step needs from this part: its cloned rows and Σ |Q|.
    fn totals(&self) -> PassTotals {
        PassTotals { masked_rows: self.mask.sum(Kind::Float).double_value(&[]), abs_q_sum: self.abs_q_sum }
    }
}

/// The sums over a part of a batch that weigh every part's actor loss alike.
#[derive(Debug, Clone, Copy, Default)]
struct PassTotals {
    masked_rows: f64,
    abs_q_sum: f64,
}

impl std::ops::Add for PassTotals {
    type Output = PassTotals;
    fn add(self, other: PassTotals) -> PassTotals {
        PassTotals { masked_rows: self.masked_rows + other.masked_rows, abs_q_sum: self.abs_q_sum + other.abs_q_sum }
    }
}

/// The weights of one actor step's terms, the same for every part of its batch.
#[derive(Debug, Clone, Copy)]
struct ActorWeights {
    /// λ·w.
    lambda_w: f64,
    /// The batch's rows (the Q term's mean).
    rows: f64,
    /// L_BC's denominator ([`BcMean`]).
    bc_rows: f64,
    /// The Q term's factor ([`normalised_q_scale`]).
    q_scale: f64,
}

/// Work for a helper thread: one part of a batch.
enum Job {
    Critic {
        part: Batch,
        noise: Tensor,
        rows: f64,
        mixed: bool,
    },
    /// The first half of an actor step ([`Networks::actor_pass`]); the helper keeps the pass.
    ActorPass {
        part: Batch,
        base_mask: Tensor,
        filtered: bool,
    },
    /// The second half, on the pass kept.
    Actor(ActorWeights),
}

/// A helper's answer to a job.
enum Answer {
    Contribution(Contribution),
    /// After an actor pass: the part's sums.
    Pass(PassTotals),
}

/// A thread that computes one part of every update's gradients on a replica of the networks
/// ([`Agent::set_threads`]). It works only between a job and its answer, while the
/// agent's own thread works on another part and writes no parameter.
struct Helper {
    jobs: Option<std::sync::mpsc::Sender<Job>>,
    answers: std::sync::mpsc::Receiver<Answer>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Helper {
    fn spawn(index: usize, mut replica: Networks) -> std::io::Result<Helper> {
        let (jobs, inbox) = std::sync::mpsc::channel::<Job>();
        let (outbox, answers) = std::sync::mpsc::channel();
        let thread = std::thread::Builder::new().name(format!("update-{index}")).spawn(move || {
            // One intra-op thread: the parts are the parallelism.
            tch::set_num_threads(1);
            let mut kept: Option<(Batch, ActorPass)> = None;
            while let Ok(job) = inbox.recv() {
                let answer = match job {
                    Job::Critic { part, noise, rows, mixed } => Answer::Contribution(replica.critic_contribution(&part, &noise, rows, mixed)),
                    Job::ActorPass { part, base_mask, filtered } => {
                        let pass = replica.actor_pass(&part, &base_mask, filtered);
                        let totals = pass.totals();
                        kept = Some((part, pass));
                        Answer::Pass(totals)
                    }
                    Job::Actor(weights) => {
                        let (part, pass) = kept.take().expect("an actor pass before its step");
                        Answer::Contribution(replica.actor_contribution(&part, &pass, weights))
                    }
                };
                if outbox.send(answer).is_err() {
                    break;
                }
            }
        })?;
        Ok(Helper { jobs: Some(jobs), answers, thread: Some(thread) })
    }

    fn send(&self, job: Job) {
        self.jobs.as_ref().expect("jobs open until drop").send(job).expect("an update helper thread stopped (it panicked; see above)");
    }

    fn answer(&self) -> Answer {
        self.answers.recv().expect("an update helper thread stopped (it panicked; see above)")
    }

    fn contribution(&self) -> Contribution {
        match self.answer() {
            Answer::Contribution(c) => c,
            Answer::Pass(_) => unreachable!("a contribution answers a critic or actor job"),
        }
    }

    fn pass_totals(&self) -> PassTotals {
        match self.answer() {
            Answer::Pass(totals) => totals,
            Answer::Contribution(_) => unreachable!("sums answer an actor pass"),
        }
    }
}

impl Drop for Helper {
    fn drop(&mut self) {
        self.jobs = None;
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

/// Networks, targets and optimisers.
pub struct Agent {
    config: UpdateConfig,
    networks: Networks,
    actor_opt: Adam,
    critic_opt: Adam,
    updates: u64,
    /// Seed of the target policy noise ([`Agent::seed_target_noise`]).
    noise_seed: u64,
    /// Whether L_BC is Q-filtered ([`Agent::set_q_filter`]).
    q_filter: bool,
    /// Critic updates per actor and target update now ([`Agent::set_policy_delay`]).
    policy_delay: u64,
    /// Whether the imitation actor has been frozen ([`Agent::freeze_imitation_policy`]).
    imitation_frozen: bool,
    /// Whether the actor is held where it is ([`Agent::hold_actor`]).
    actor_held: bool,
    /// Threads computing the other parts of each batch on the CPU ([`Agent::set_threads`]).
    helpers: Vec<Helper>,
}

impl std::fmt::Debug for Agent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Agent").field("config", &self.config).field("updates", &self.updates).field("update_threads", &(1 + self.helpers.len())).finish()
    }
}

impl Agent {
    /// Fresh networks on `device`; targets start as copies (Algorithm 1, line 2).
    pub fn new(config: UpdateConfig, device: Device) -> Result<Agent, tch::TchError> {
        let networks = Networks::new(config, device)?;
        let actor_opt = Adam::new(networks.actor_params.shallow_clone(), config.learning_rate);
        let critic_opt = Adam::new(networks.critic_params.shallow_clone(), config.learning_rate);
        Ok(Agent {
            config,
            networks,
            actor_opt,
            critic_opt,
            updates: 0,
            noise_seed: 0,
            q_filter: false,
            policy_delay: config.policy_delay,
            imitation_frozen: false,
            actor_held: false,
            helpers: Vec::new(),
        })
    }

    /// Seeds the target policy noise (0 until called): update `k`'s ε is
    /// [`target_policy_noise`]`(seed, k, …)`, drawn on this thread for the whole batch.
    pub fn seed_target_noise(&mut self, seed: u64) {
        self.noise_seed = seed;
    }

    /// Runs every update on `threads` CPU threads (0: one per core). On the CPU, each batch is
    /// cut into that many parts of consecutive rows; this thread and `threads − 1` helper
    /// threads each compute one part's share of the losses and their gradients, with one
    /// libtorch thread each, and the shares' sum — the whole batch's gradient — makes the one
    /// Adam step here. The update is the same up to the order of floating-point sums (the
    /// target noise is drawn for the whole batch, [`target_policy_noise`]). Every operation of
    /// an update runs on all threads this way, where libtorch's own intra-op threads leave its
    /// many small operations on one core (2-core VM: 1.07× libtorch's two threads alone, and
    /// more beside the rest of a cluster; BENCHMARKS.md). On a GPU, `threads` is libtorch's
    /// intra-op thread count for what runs on the CPU, and an update is one part. libtorch's
    /// thread count is per process: this sets it.
    pub fn set_threads(&mut self, threads: usize) -> std::io::Result<()> {
        let threads = if threads == 0 { std::thread::available_parallelism().map_or(1, usize::from) } else { threads };
        self.helpers.clear();
        if self.networks.actor_vs.device() != Device::Cpu {
            tch::set_num_threads(threads as i32);
            return Ok(());
        }
        tch::set_num_threads(1);
        for index in 1..threads {
            self.helpers.push(Helper::spawn(index, self.networks.replica())?);
        }
        Ok(())
    }

    /// Threads each update runs on.
    pub fn update_threads(&self) -> usize {
        1 + self.helpers.len()
    }

    /// Q-filter L_BC from now on (Nair et al., 2018: clone a row's action only where the critic
    /// values it above the policy's own, `Q₁(s, a) > Q₁(s, π(s))`; not in the paper). The
    /// trainer turns it on for the reinforcement phase only: during imitation the critic has
    /// seen nothing but the demonstrations.
    pub fn set_q_filter(&mut self, on: bool) {
        self.q_filter = on;
    }

    /// While `held`, [`Agent::update`] steps the critics only: where an actor step is due, the
    /// targets still take their Polyak step (so the critics' TD targets keep following them),
    /// but the actor does not move (a critic warm-up).
    pub fn hold_actor(&mut self, held: bool) {
        self.actor_held = held;
    }

    /// Moves the actor and the targets every `delay` updates from now on (the configuration's
    /// `policy_delay` until called): the trainer sets the imitation phase's own delay, so that
    /// the critic's targets can follow every critic step while there is no interaction.
    pub fn set_policy_delay(&mut self, delay: u64) {
        self.policy_delay = delay.max(1);
    }

    /// IBRL: keeps a frozen copy of the actor as it is now (the end of imitation) and, from
    /// the next update on, bootstraps from it and broadcasts the mixed policy. Nothing
    /// happens unless the configuration has `ibrl`, or when a copy is already kept (a resumed
    /// run keeps the one of its checkpoint). Returns whether it froze one now.
    pub fn freeze_imitation_policy(&mut self) -> bool {
        let Some((_, _, params)) = &self.networks.imitation else { return false };
        if self.imitation_frozen {
            return false;
        }
        debug_assert_eq!(params.names(), self.networks.actor_params.names());
        tch::no_grad(|| params.buffer().shallow_clone().copy_(self.networks.actor_params.buffer()));
        self.imitation_frozen = true;
        true
    }

    /// Whether the imitation actor is frozen and mixed in (IBRL).
    pub fn mixes_imitation_policy(&self) -> bool {
        self.imitation_frozen
    }

    /// Updates performed.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// The policy network.
    pub fn actor(&self) -> &ActorNetwork {
        &self.networks.actor
    }

    /// Actor parameters (`actor.*`).
    pub fn actor_vs(&self) -> &nn::VarStore {
        &self.networks.actor_vs
    }

    /// Critic parameters (`critic1.*`, `critic2.*`).
    pub fn critic_vs(&self) -> &nn::VarStore {
        &self.networks.critic_vs
    }

    /// Target actor parameters (`actor.*`, the actor's names).
    pub fn actor_target_vs(&self) -> &nn::VarStore {
        &self.networks.actor_target_vs
    }

    /// Target critic parameters.
    pub fn critic_target_vs(&self) -> &nn::VarStore {
        &self.networks.critic_target_vs
    }

    /// One TD3fD update with BC weight factor `lambda` (1 in the imitation phase; eq. (7)'s λ
    /// after; pass 0 for plain TD3): [`Agent::critic_step`], then every `policy_delay` updates
    /// [`Agent::actor_step`] (only the targets' Polyak step while [`Agent::hold_actor`]).
    pub fn update(&mut self, batch: &Batch, lambda: f64) -> Losses {
        let mut losses = self.critic_step(batch);
        if self.actor_due() && self.actor_held {
            self.soft_update();
        } else if self.actor_due() {
            let (actor, bc, stepped) = self.actor_step(batch, lambda);
            losses.actor = Some(actor);
            losses.bc = Some(bc);
            losses.skipped += u32::from(!stepped);
        }
        losses
    }

    /// `batch` cut into one part per update thread (fewer if it has fewer rows), with
    /// `alongside` (one row per batch row: the target noise, the L_BC mask) cut alike.
    fn parts(&self, batch: &Batch, alongside: Option<&Tensor>) -> Vec<(Batch, Option<Tensor>)> {
        let rows = batch.rows();
        let count = (1 + self.helpers.len() as i64).min(rows).max(1);
        (0..count)
            .map(|i| {
                let (start, end) = (rows * i / count, rows * (i + 1) / count);
                (batch.rows_range(start, end - start), alongside.map(|t| t.narrow(0, start, end - start)))
            })
            .collect()
    }

    /// Eq. (1)–(3): one gradient step of both critics towards the clipped double-Q target.
    /// Counts as an update.
    pub fn critic_step(&mut self, batch: &Batch) -> Losses {
        let rows = batch.rows() as f64;
        let (seed, sigma) = (self.noise_seed, self.config.target_policy_noise);
        let noise = target_policy_noise(seed, self.updates, batch.rows(), sim::ACTION_DIM as i64, sigma, batch.action.device());
        let mut parts = self.parts(batch, Some(&noise)).into_iter();
        let (own, own_noise) = parts.next().expect("a batch has a part");
        let helpers = parts.len();
        let mixed = self.imitation_frozen;
        for ((part, noise), helper) in parts.zip(&self.helpers) {
            helper.send(Job::Critic { part, noise: noise.expect("cut alike"), rows, mixed });
        }
        let mut contributions = vec![self.networks.critic_contribution(&own, &own_noise.expect("cut alike"), rows, mixed)];
        contributions.extend(self.helpers[..helpers].iter().map(Helper::contribution));
        let total = Contribution::total(contributions);
        let stepped = total.gradient.as_ref().is_some_and(|g| self.critic_opt.step_if_finite(g));
        self.updates += 1;
        Losses { critic: total.loss, mean_q: total.statistic, skipped: u32::from(!stepped), ..Default::default() }
    }

    /// Whether the update just counted is one that also moves the actor (policy delay).
    pub fn actor_due(&self) -> bool {
        self.updates.is_multiple_of(self.policy_delay)
    }

    /// Eq. (6)/(7): one actor step on −Q₁(s, π(s)) + λ·w·L_BC, then Polyak averaging of the
    /// targets. Returns (actor loss, L_BC, whether the step was taken: not when the loss or a
    /// gradient was non-finite; the targets do not move then either).
    pub fn actor_step(&mut self, batch: &Batch, lambda: f64) -> (f64, f64, bool) {
        let c = self.config;
        let base_mask = if c.bc_on_all_transitions { batch.is_demo.ones_like() } else { batch.is_demo.shallow_clone() };
        let filtered = self.q_filter && lambda > 0.0;
        let (rows, lambda_w) = (batch.rows() as f64, lambda * c.bc_weight);
        // Two rounds: every part's π(s) and mask (L_BC's denominator counts the whole batch's
        // masked rows), then every part's loss and gradient.
        let mut parts = self.parts(batch, Some(&base_mask)).into_iter();
        let (own, own_mask) = parts.next().expect("a batch has a part");
        let helpers = parts.len();
        for ((part, base_mask), helper) in parts.zip(&self.helpers) {
            helper.send(Job::ActorPass { part, base_mask: base_mask.expect("cut alike"), filtered });
        }
        let own_pass = self.networks.actor_pass(&own, &own_mask.expect("cut alike"), filtered);
        let totals = self.helpers[..helpers].iter().map(Helper::pass_totals).fold(own_pass.totals(), |a, b| a + b);
        let bc_rows = match c.bc_mean_over {
            BcMean::DemoRows => totals.masked_rows.max(1.0),
            BcMean::Batch => rows,
        };
        let weights = ActorWeights { lambda_w, rows, bc_rows, q_scale: normalised_q_scale(c.td3bc_alpha, totals.abs_q_sum, rows) };
        for helper in &self.helpers[..helpers] {
            helper.send(Job::Actor(weights));
        }
        let mut contributions = vec![self.networks.actor_contribution(&own, &own_pass, weights)];
        contributions.extend(self.helpers[..helpers].iter().map(Helper::contribution));
        let total = Contribution::total(contributions);
        let stepped = total.gradient.as_ref().is_some_and(|g| self.actor_opt.step_if_finite(g));
        if stepped {
            self.soft_update();
        }
        (total.loss, total.statistic, stepped)
    }

    /// Pure behaviour cloning on `batch` (the `bc` baseline): one actor step on L_BC.
    pub fn bc_update(&mut self, batch: &Batch) -> f64 {
        let pi = self.networks.actor.forward(&batch.depth, &batch.state);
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
        tch::no_grad(|| self.networks.actor_vs.variables().values().all(|t| t.isfinite().all().int64_value(&[]) != 0))
    }

    /// The policy's weights as safetensors bytes, named as in ARCHITECTURE.md
    /// (`actor.encoder.conv1.weight`, …); once the imitation actor is frozen (IBRL), the mixed
    /// policy: also `imitation.actor.*` and critic 1 (`critic1.*`), which chooses between them
    /// (with `ibrl_clipped_choice`, critic 2 too: they choose by the smaller value).
    pub fn policy_safetensors(&self) -> anyhow::Result<Vec<u8>> {
        let n = &self.networks;
        match &n.imitation {
            Some((vs, _, _)) if self.imitation_frozen => {
                let mut tensors: Vec<(String, Tensor)> = n.actor_vs.variables().into_iter().collect();
                tensors.extend(vs.variables().into_iter().map(|(name, t)| (format!("{}.{name}", policy::IMITATION_PREFIX), t)));
                let choosers: &[&str] = if self.config.ibrl_clipped_choice { &["critic1.", "critic2."] } else { &["critic1."] };
                tensors.extend(n.critic_vs.variables().into_iter().filter(|(name, _)| choosers.iter().any(|c| name.starts_with(c))));
                policy::weights::policy_bytes(&tensors)
            }
            _ => policy::weights::policy_bytes(&n.actor_vs.variables().into_iter().collect::<Vec<_>>()),
        }
    }

    fn stores(&self) -> Vec<(String, &nn::VarStore)> {
        let n = &self.networks;
        let mut stores =
            vec![(String::new(), &n.actor_vs), (String::new(), &n.critic_vs), ("target.".into(), &n.actor_target_vs), ("target.".into(), &n.critic_target_vs)];
        stores.extend(n.imitation.as_ref().map(|(vs, _, _)| (format!("{}.", policy::IMITATION_PREFIX), vs)));
        stores
    }

    /// Everything a resumed learner needs, as named tensors: the networks (`actor.*`,
    /// `critic1.*`, `critic2.*`), the targets (`target.…`), with IBRL the imitation actor
    /// (`imitation.actor.*`) and whether it is frozen (`imitation_frozen`), both optimisers'
    /// moments and steps (`adam.actor.…`, `adam.critic.…`) and the update counter (`updates`).
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = vec![("updates".to_string(), Tensor::from_slice(&[self.updates as i64]))];
        if self.networks.imitation.is_some() {
            out.push(("imitation_frozen".to_string(), Tensor::from_slice(&[i64::from(self.imitation_frozen)])));
        }
        for (prefix, vs) in self.stores() {
            out.extend(vs.variables().into_iter().map(|(name, t)| (format!("{prefix}{name}"), t)));
        }
        out.extend(self.actor_opt.state("adam.actor"));
        out.extend(self.critic_opt.state("adam.critic"));
        out
    }

    /// Restores what [`Agent::state`] wrote; `get` looks a tensor up by name.
    pub fn load_state(&mut self, get: &dyn Fn(&str) -> anyhow::Result<Tensor>) -> anyhow::Result<()> {
        self.updates = crate::checkpoint::counter(&get("updates")?, "updates")?;
        if self.networks.imitation.is_some() {
            self.imitation_frozen = crate::checkpoint::counter(&get("imitation_frozen")?, "imitation_frozen")? != 0;
        }
        tch::no_grad(|| {
            for (prefix, vs) in self.stores() {
                for (name, mut var) in vs.variables() {
                    let full = format!("{prefix}{name}");
                    let value = get(&full)?;
                    anyhow::ensure!(value.size() == var.size(), "{full} has shape {:?}, expected {:?}", value.size(), var.size());
                    crate::checkpoint::ensure_finite(&value, &full)?;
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
        let n = &self.networks;
        tch::no_grad(|| {
            for (online, target) in [(&n.actor_params, &n.actor_target_params), (&n.critic_params, &n.critic_target_params)] {
                let _ = target.buffer().shallow_clone().lerp_(online.buffer(), tau);
            }
        });
    }
}

#[cfg(test)]
mod tests {
    use approx::assert_relative_eq;

    use super::*;
    use policy::LoadedPolicy;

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
            return_bound: Tensor::full([n, 1], f64::NEG_INFINITY, opts),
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
        // The target noise is a function of the seed and the update counter: tests drawing from
        // libtorch's generator beside this one cannot change it.
        let config = UpdateConfig::default();
        let mut original = Agent::new(config, Device::Cpu).unwrap();
        let b = batch(8);
        for _ in 0..5 {
            original.update(&b, 0.5);
        }
        let bytes = policy::weights::to_safetensors(&original.state(), None).unwrap();
        tch::manual_seed(99);
        let mut restored = Agent::new(config, Device::Cpu).unwrap();
        assert!(!same(&snapshot(restored.actor_vs()), &snapshot(original.actor_vs())));
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        restored.load_state(&|name| policy::weights::tensor_from(&st, name)).unwrap();
        assert_eq!(restored.updates(), 5);
        for _ in 0..2 {
            original.update(&b, 0.5);
            restored.update(&b, 0.5);
        }
        for (a, r) in [
            (original.actor_vs(), restored.actor_vs()),
            (original.critic_vs(), restored.critic_vs()),
            (original.actor_target_vs(), restored.actor_target_vs()),
            (original.critic_target_vs(), restored.critic_target_vs()),
        ] {
            assert!(same(&snapshot(a), &snapshot(r)), "parameters diverged after the restore");
        }
        // A checkpoint without the optimiser moments is refused, naming what is missing.
        tch::manual_seed(99);
        let mut fresh_moments = Agent::new(config, Device::Cpu).unwrap();
        let mut state = original.state();
        state.retain(|(name, _)| !name.starts_with("adam."));
        let partial = policy::weights::to_safetensors(&state, None).unwrap();
        let st = safetensors::SafeTensors::deserialize(&partial).unwrap();
        assert!(fresh_moments.load_state(&|name| policy::weights::tensor_from(&st, name)).unwrap_err().to_string().contains("adam."));
    }

    #[test]
    fn policy_delay_and_polyak_step() {
        tch::manual_seed(1);
        let config = UpdateConfig { tau: 0.25, ..Default::default() };
        let mut agent = Agent::new(config, Device::Cpu).unwrap();
        let b = batch(8);
        let actor0 = snapshot(agent.actor_vs());
        let critic0 = snapshot(agent.critic_vs());
        let target0 = snapshot(agent.actor_target_vs());
        assert!(same(&actor0, &target0), "targets start as copies");

        let first = agent.update(&b, 1.0);
        assert!(first.actor.is_none());
        assert!(same(&snapshot(agent.actor_vs()), &actor0), "actor waits for the policy delay");
        assert!(same(&snapshot(agent.actor_target_vs()), &target0), "targets wait too");
        assert!(!same(&snapshot(agent.critic_vs()), &critic0), "critics learn every update");

        let critic_before_actor_step = snapshot(agent.critic_vs());
        let actor_before = snapshot(agent.actor_vs());
        let target_before = snapshot(agent.actor_target_vs());
        let second = agent.update(&b, 1.0);
        assert!(second.actor.is_some() && second.bc.is_some());
        let actor_after = snapshot(agent.actor_vs());
        assert!(!same(&actor_after, &actor_before), "actor updated at step 2");
        // θ_targ ← τ θ + (1 − τ) θ_targ, with θ the actor after its step.
        for ((name, targ_old), ((_, src), (_, targ_new))) in target_before.iter().zip(actor_after.iter().zip(snapshot(agent.actor_target_vs()).iter())) {
            let expected = src * 0.25 + targ_old * 0.75;
            assert!(targ_new.allclose(&expected, 1e-6, 1e-6, false), "{name}");
        }
        assert!(!same(&snapshot(agent.critic_vs()), &critic_before_actor_step), "critic step of update 2");
    }

    /// A held actor stays put through updates where its step is due, while the critics learn
    /// and the critic targets take their Polyak step towards them.
    #[test]
    fn a_held_actor_does_not_move_and_the_critic_targets_follow() {
        tch::manual_seed(3);
        let mut agent = Agent::new(UpdateConfig { tau: 0.25, policy_delay: 1, ..Default::default() }, Device::Cpu).unwrap();
        let b = batch(8);
        agent.hold_actor(true);
        let (actor0, critic_target0) = (snapshot(agent.actor_vs()), snapshot(agent.critic_target_vs()));
        let losses = agent.update(&b, 1.0);
        assert!(losses.actor.is_none(), "no actor loss while held");
        assert!(same(&snapshot(agent.actor_vs()), &actor0), "held actor unchanged");
        let critic = snapshot(agent.critic_vs());
        for ((name, old), ((_, online), (_, new))) in critic_target0.iter().zip(critic.iter().zip(snapshot(agent.critic_target_vs()).iter())) {
            assert!(new.allclose(&(online * 0.25 + old * 0.75), 1e-6, 1e-6, false), "{name}");
        }
        agent.hold_actor(false);
        assert!(agent.update(&b, 1.0).actor.is_some());
        assert!(!same(&snapshot(agent.actor_vs()), &actor0), "released actor moves");
    }

    /// An update on two threads (the batch in two parts) moves every network as the same update
    /// on one thread does, to float rounding: the target noise is the whole batch's, whoever
    /// computes which part.
    #[test]
    fn the_batch_in_parts_gives_the_same_update() {
        let config = UpdateConfig::default();
        tch::manual_seed(6);
        let b = batch(16);
        let _ = b.is_demo.narrow(0, 0, 5).fill_(0.0);
        tch::manual_seed(11);
        let start = policy::weights::to_safetensors(&Agent::new(config, Device::Cpu).unwrap().state(), None).unwrap();
        let start = safetensors::SafeTensors::deserialize(&start).unwrap();
        let run = |threads: usize, q_filter: bool| {
            let mut agent = Agent::new(config, Device::Cpu).unwrap();
            agent.load_state(&|name| policy::weights::tensor_from(&start, name)).unwrap();
            agent.set_threads(threads).unwrap();
            agent.set_q_filter(q_filter);
            let losses: Vec<Losses> = (0..4).map(|_| agent.update(&b, 0.5)).collect();
            let stores = [agent.actor_vs(), agent.critic_vs(), agent.actor_target_vs(), agent.critic_target_vs()].map(snapshot);
            (agent.update_threads(), losses, stores)
        };
        for q_filter in [false, true] {
            let (one, losses1, stores1) = run(1, q_filter);
            let (two, losses2, stores2) = run(2, q_filter);
            assert_eq!((one, two), (1, 2));
            for (a, b) in losses1.iter().zip(&losses2) {
                assert_relative_eq!(a.critic, b.critic, max_relative = 1e-5);
                assert_relative_eq!(a.mean_q, b.mean_q, max_relative = 1e-5, epsilon = 1e-7);
                assert_eq!(a.actor.is_some(), b.actor.is_some());
                if let (Some(x), Some(y)) = (a.actor, b.actor) {
                    assert_relative_eq!(x, y, max_relative = 1e-5, epsilon = 1e-7);
                    assert_relative_eq!(a.bc.unwrap(), b.bc.unwrap(), max_relative = 1e-5, epsilon = 1e-7);
                }
            }
            for (s1, s2) in stores1.iter().zip(&stores2) {
                for ((name, x), (_, y)) in s1.iter().zip(s2) {
                    assert!(x.allclose(y, 1e-5, 1e-6, false), "{name} differs (q_filter {q_filter})");
                }
            }
            // And the updates did move them.
            let mut fresh = Agent::new(config, Device::Cpu).unwrap();
            fresh.load_state(&|name| policy::weights::tensor_from(&start, name)).unwrap();
            assert!(!same(&stores1[0], &snapshot(fresh.actor_vs())));
        }
    }

    /// max(y, G): rows with a bound above the target take the bound, the others keep y; −∞
    /// changes nothing.
    #[test]
    fn the_return_bound_lifts_only_targets_below_it() {
        let y = t(&[1.0, 5.0, -2.0], 3);
        let bound = t(&[3.0, 4.0, f32::NEG_INFINITY], 3);
        assert_eq!(values(&bounded_td_target(&y, &bound)), vec![3.0, 5.0, -2.0]);
    }

    /// The calibrated penalty: max(Q(s, π(s)), G) − Q(s, a) over the masked rows; its gradient
    /// reaches Q(s, π(s)) only where that is above G, and Q(s, a) on every masked row.
    #[test]
    fn the_calibrated_penalty_stops_at_the_demonstrators_return() {
        let q_policy = t(&[5.0, 1.0, 4.0, 9.0], 4).set_requires_grad(true);
        let q_data = t(&[2.0, 2.0, 2.0, 2.0], 4).set_requires_grad(true);
        let bound = t(&[3.0, 3.0, f32::NEG_INFINITY, 3.0], 4);
        let mask = t(&[1.0, 1.0, 1.0, 0.0], 4);
        let penalty = calibrated_penalty(&q_policy, &q_data, &bound, &mask);
        // (5 − 2) + (3 − 2) + (4 − 2); the unmasked row counts nothing.
        assert_relative_eq!(penalty.double_value(&[]), 6.0);
        penalty.backward();
        assert_eq!(values(&q_policy.grad()), vec![1.0, 0.0, 1.0, 0.0]);
        assert_eq!(values(&q_data.grad()), vec![-1.0, -1.0, -1.0, 0.0]);
    }

    /// With α > 0 critic steps on demonstration rows lower Q(s, π(s)) relative to Q(s, a).
    #[test]
    fn the_calibrated_penalty_makes_the_critic_prefer_the_recorded_action() {
        let gap = |alpha: f64| {
            tch::manual_seed(8);
            let mut agent = Agent::new(UpdateConfig { cal_ql_alpha: alpha, ..UpdateConfig::default() }, Device::Cpu).unwrap();
            let b = batch(16);
            for _ in 0..100 {
                agent.critic_step(&b);
            }
            let n = &agent.networks;
            tch::no_grad(|| {
                let pi = n.actor.forward(&b.depth, &b.state);
                (n.critic1.forward(&b.depth, &b.state, &b.action) - n.critic1.forward(&b.depth, &b.state, &pi)).mean(Kind::Float).double_value(&[])
            })
        };
        let (without, with) = (gap(0.0), gap(5.0));
        assert!(with > without + 0.5, "Q(s, a) − Q(s, π(s)): {without} without the penalty, {with} with it");
    }

    /// IBRL's target takes, per row, the larger of the two proposals' targets.
    #[test]
    fn the_mixed_target_bootstraps_from_the_better_proposal() {
        let y_rl = t(&[1.0, 5.0, -2.0], 3);
        let y_il = t(&[3.0, 4.0, -2.0], 3);
        assert_eq!(values(&mixed_td_target(&y_rl, &y_il)), vec![3.0, 5.0, -2.0]);
    }

    /// With IBRL, freezing keeps the actor as it was: later actor steps leave the copy alone;
    /// the TD target is then the larger of the RL actor's and the copy's (computed here from
    /// the target networks directly); the broadcast is the mixed policy (`imitation.actor.*`,
    /// `critic1.*`) and the checkpoint restores the copy and that it is frozen. Without IBRL
    /// nothing is frozen and the broadcast is the actor alone.
    #[test]
    fn ibrl_freezes_the_imitation_actor_and_bootstraps_from_the_better_action() {
        tch::manual_seed(9);
        let mut plain = Agent::new(UpdateConfig::default(), Device::Cpu).unwrap();
        assert!(!plain.freeze_imitation_policy() && !plain.mixes_imitation_policy());
        assert!(!LoadedPolicy::from_bytes(&plain.policy_safetensors().unwrap(), Device::Cpu).unwrap().is_mixed());

        let config = UpdateConfig { ibrl: true, policy_delay: 1, ..UpdateConfig::default() };
        let mut agent = Agent::new(config, Device::Cpu).unwrap();
        let b = batch(32);
        for _ in 0..20 {
            agent.update(&b, 1.0);
        }
        assert!(!LoadedPolicy::from_bytes(&agent.policy_safetensors().unwrap(), Device::Cpu).unwrap().is_mixed(), "not before freezing");
        assert!(agent.freeze_imitation_policy() && agent.mixes_imitation_policy());
        assert!(!agent.freeze_imitation_policy(), "frozen once");
        let frozen = |agent: &Agent| {
            let (vs, _, _) = agent.networks.imitation.as_ref().unwrap();
            policy::weights::export_safetensors(vs).unwrap()
        };
        let at_freeze = frozen(&agent);
        assert_eq!(at_freeze, policy::weights::export_safetensors(agent.actor_vs()).unwrap(), "a copy of the actor");
        for _ in 0..20 {
            agent.update(&b, 0.0);
        }
        assert_eq!(frozen(&agent), at_freeze, "the copy does not train");
        assert_ne!(policy::weights::export_safetensors(agent.actor_vs()).unwrap(), at_freeze, "the RL actor does");

        let noise = target_policy_noise(1, 0, 32, sim::ACTION_DIM as i64, 0.2, Device::Cpu);
        let n = &agent.networks;
        let (y_rl, y_mixed) = (n.td_targets(&b, &noise, false), n.td_targets(&b, &noise, true));
        let y_il = tch::no_grad(|| {
            let a_il = n.imitation.as_ref().unwrap().1.forward(&b.next_depth, &b.next_state);
            let q1 = n.critic1_target.forward(&b.next_depth, &b.next_state, &a_il);
            let q2 = n.critic2_target.forward(&b.next_depth, &b.next_state, &a_il);
            td_target(&b.reward, &b.terminated, &q1, &q2, config.gamma)
        });
        let (y_rl, y_il, y_mixed) = (values(&y_rl), values(&y_il), values(&y_mixed));
        for k in 0..32 {
            assert!((y_mixed[k] - y_rl[k].max(y_il[k])).abs() < 1e-4, "row {k}: {} vs max({}, {})", y_mixed[k], y_rl[k], y_il[k]);
        }
        assert!((0..32).any(|k| y_il[k] > y_rl[k] + 1e-4), "the imitation action is the better one somewhere: {y_rl:?} {y_il:?}");

        let bytes = agent.policy_safetensors().unwrap();
        let names: Vec<String> = safetensors::SafeTensors::deserialize(&bytes).unwrap().names().into_iter().cloned().collect();
        assert!(names.iter().any(|n| n.starts_with("imitation.actor.")) && names.iter().any(|n| n.starts_with("critic1.")));
        assert!(!names.iter().any(|n| n.starts_with("critic2.")), "critic 1 chooses: {names:?}");
        assert!(LoadedPolicy::from_bytes(&bytes, Device::Cpu).unwrap().is_mixed());

        let state = policy::weights::to_safetensors(&agent.state(), None).unwrap();
        let st = safetensors::SafeTensors::deserialize(&state).unwrap();
        let mut restored = Agent::new(config, Device::Cpu).unwrap();
        restored.load_state(&|name| policy::weights::tensor_from(&st, name)).unwrap();
        assert!(restored.mixes_imitation_policy());
        let (vs, _, _) = restored.networks.imitation.as_ref().unwrap();
        assert_eq!(policy::weights::export_safetensors(vs).unwrap(), at_freeze);
        assert_eq!(restored.policy_safetensors().unwrap(), bytes);

        // Choosing by the clipped double-Q value: the broadcast holds critic 2 as well.
        let mut clipped = Agent::new(UpdateConfig { ibrl_clipped_choice: true, ..config }, Device::Cpu).unwrap();
        assert!(clipped.freeze_imitation_policy());
        let bytes = clipped.policy_safetensors().unwrap();
        let names: Vec<String> = safetensors::SafeTensors::deserialize(&bytes).unwrap().names().into_iter().cloned().collect();
        assert!(names.iter().any(|n| n.starts_with("critic1.")) && names.iter().any(|n| n.starts_with("critic2.")), "both critics choose: {names:?}");
        assert!(LoadedPolicy::from_bytes(&bytes, Device::Cpu).unwrap().is_mixed());
    }

    /// With the bound on, a critic step moves Q(s, a) towards G where G is above the target.
    #[test]
    fn the_critic_learns_the_return_bound() {
        tch::manual_seed(6);
        let config = UpdateConfig { demo_return_bound: true, ..UpdateConfig::default() };
        let mut agent = Agent::new(config, Device::Cpu).unwrap();
        let mut b = batch(16);
        b.return_bound = Tensor::full([16, 1], 50.0, (Kind::Float, Device::Cpu));
        let q = |agent: &Agent, b: &Batch| tch::no_grad(|| agent.networks.critic1.forward(&b.depth, &b.state, &b.action).mean(Kind::Float).double_value(&[]));
        let before = q(&agent, &b);
        for _ in 0..200 {
            agent.critic_step(&b);
        }
        let after = q(&agent, &b);
        assert!(after > before + 20.0, "Q went from {before} to {after}, the bound is 50");
    }

    /// A fresh agent's state (libtorch seeded `seed`), as bytes to start other agents from: tests
    /// beside this one draw from libtorch's one generator too, so two agents built from the same
    /// seed need not be the same.
    fn start_state(seed: i64) -> Vec<u8> {
        tch::manual_seed(seed);
        policy::weights::to_safetensors(&Agent::new(UpdateConfig::default(), Device::Cpu).unwrap().state(), None).unwrap()
    }

    /// An agent of `config` that starts from `state` ([`start_state`]).
    fn agent_from(config: UpdateConfig, state: &[u8]) -> Agent {
        let state = safetensors::SafeTensors::deserialize(state).unwrap();
        let mut agent = Agent::new(config, Device::Cpu).unwrap();
        agent.load_state(&|name| policy::weights::tensor_from(&state, name)).unwrap();
        agent
    }

    /// One actor step with weight factor `lambda` of an agent (`config`) started from `state`,
    /// on `threads` update threads: (actor loss, L_BC, stepped).
    fn actor_step_of(config: UpdateConfig, state: &[u8], threads: usize, b: &Batch, lambda: f64) -> (f64, f64, bool) {
        let mut agent = agent_from(config, state);
        agent.set_threads(threads).unwrap();
        agent.actor_step(b, lambda)
    }

    /// L_BC over the batch (the paper's 1/|B| Σ) is L_BC over the demonstration rows times
    /// their share of the batch, computed by the actor step itself, on one thread or two.
    #[test]
    fn bc_mean_over_the_batch_is_the_demo_rows_mean_times_their_share() {
        let mut b = batch(8);
        b.is_demo = t(&[1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0], 8);
        let state = start_state(4);
        let expected_sum = tch::no_grad(|| {
            let agent = agent_from(UpdateConfig::default(), &state);
            let pi = agent.actor().forward(&b.depth, &b.state);
            ((pi - &b.action).square().sum_dim_intlist(1, true, Kind::Float) * &b.is_demo).sum(Kind::Float).double_value(&[])
        });
        for threads in [1, 2] {
            let bc = |mean_over| actor_step_of(UpdateConfig { bc_mean_over: mean_over, ..UpdateConfig::default() }, &state, threads, &b, 1.0).1;
            assert_relative_eq!(bc(BcMean::DemoRows), expected_sum / 2.0, max_relative = 1e-5);
            assert_relative_eq!(bc(BcMean::Batch), expected_sum / 8.0, max_relative = 1e-5);
        }
    }

    /// TD3+BC's normalisation: the actor's Q term is α · mean Q / mean |Q| over the whole
    /// batch, on one thread or two (each part's |Q| is summed before any part's loss); off, it
    /// is the raw mean Q. λ = 0, so the loss is the Q term alone.
    #[test]
    fn td3bc_alpha_scales_the_q_term_by_the_batch_mean_of_its_magnitude() {
        assert_eq!(normalised_q_scale(0.0, 123.0, 4.0), 1.0, "off: the raw Q");
        assert_relative_eq!(normalised_q_scale(2.5, 20.0, 4.0), 0.5);
        assert!(normalised_q_scale(2.5, 0.0, 4.0).is_finite(), "a critic at zero");
        let b = batch(8);
        let state = start_state(6);
        let q = tch::no_grad(|| {
            let agent = agent_from(UpdateConfig::default(), &state);
            let n = &agent.networks;
            n.critic1.forward(&b.depth, &b.state, &n.actor.forward(&b.depth, &b.state))
        });
        let (mean, mean_abs) = (q.mean(Kind::Float).double_value(&[]), q.abs().mean(Kind::Float).double_value(&[]));
        for threads in [1, 2] {
            let loss = |alpha| actor_step_of(UpdateConfig { td3bc_alpha: alpha, ..UpdateConfig::default() }, &state, threads, &b, 0.0).0;
            assert_relative_eq!(loss(0.0), -mean, max_relative = 1e-4);
            assert_relative_eq!(loss(2.5), -2.5 * mean / mean_abs, max_relative = 1e-4);
        }
    }

    /// The policy delay set for a phase decides which updates move the actor and the targets.
    #[test]
    fn the_policy_delay_can_change_between_phases() {
        tch::manual_seed(5);
        let mut agent = Agent::new(UpdateConfig::default(), Device::Cpu).unwrap();
        let b = batch(4);
        agent.set_policy_delay(1);
        let moved: Vec<bool> = (0..3).map(|_| agent.update(&b, 1.0).actor.is_some()).collect();
        assert_eq!(moved, [true, true, true]);
        agent.set_policy_delay(2);
        let moved: Vec<bool> = (0..4).map(|_| agent.update(&b, 1.0).actor.is_some()).collect();
        assert_eq!(moved, [true, false, true, false], "updates 4…7 with a delay of 2");
    }

    /// ε of eq. (1): the same for the same seed and update, another for another update or
    /// seed, N(0, σ²) in distribution.
    #[test]
    fn target_policy_noise_is_a_function_of_seed_and_update() {
        let noise = |seed, update| target_policy_noise(seed, update, 255, 3, 0.2, Device::Cpu);
        assert_eq!(noise(7, 3).size(), [255, 3]);
        assert!(noise(7, 3).equal(&noise(7, 3)));
        assert!(!noise(7, 3).equal(&noise(7, 4)));
        assert!(!noise(7, 3).equal(&noise(8, 3)));
        let many = target_policy_noise(1, 0, 100_000, 3, 0.2, Device::Cpu);
        let (mean, std) = (many.mean(Kind::Float).double_value(&[]), many.std(true).double_value(&[]));
        assert!(mean.abs() < 0.002 && (std - 0.2).abs() < 0.002, "mean {mean}, std {std}");
        // About 4.55 % of N(0, 1) lies beyond 2σ.
        let beyond = many.abs().gt(0.4).to_kind(Kind::Float).mean(Kind::Float).double_value(&[]);
        assert!((beyond - 0.0455).abs() < 0.003, "{beyond} beyond 2σ");
        assert!(many.isfinite().all().int64_value(&[]) != 0);
    }

    #[test]
    fn bc_drives_the_policy_towards_demonstrated_actions() {
        tch::manual_seed(2);
        let mut agent = Agent::new(UpdateConfig::default(), Device::Cpu).unwrap();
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
        let mut agent = Agent::new(UpdateConfig { policy_delay: 1, ..UpdateConfig::default() }, Device::Cpu).unwrap();
        let before = agent.policy_safetensors().unwrap();
        let critics = snapshot(agent.critic_vs());
        // A NaN reward poisons the critics' loss only.
        let mut poisoned = batch(8);
        let _ = poisoned.reward.fill_(f64::NAN);
        let l = agent.update(&poisoned, 0.5);
        assert_eq!(l.skipped, 1, "the critic step is skipped");
        assert!(!l.critic.is_finite());
        assert!(snapshot(agent.critic_vs()).iter().zip(&critics).all(|((_, a), (_, b))| a.equal(b)), "the critics are unchanged");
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
        let agent = Agent::new(UpdateConfig::default(), Device::Cpu).unwrap();
        let bytes = agent.policy_safetensors().unwrap();
        let other = nn::VarStore::new(Device::Cpu);
        let actor = ActorNetwork::new(&(other.root() / "actor"));
        policy::weights::load_safetensors(&other, &bytes).unwrap();
        let b = batch(4);
        assert!(actor.forward(&b.depth, &b.state).equal(&agent.actor().forward(&b.depth, &b.state)));
        let wrong = nn::VarStore::new(Device::Cpu);
        let _critic = CriticNetwork::new(&(wrong.root() / "critic1"));
        assert!(policy::weights::load_safetensors(&wrong, &bytes).unwrap_err().to_string().contains("missing"));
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
        assert_eq!(b.depth.size(), [2, 16, 20, 25]);
        assert_eq!(b.depth.stride()[1], 1, "channels-last");
        assert_eq!(b.depth.kind(), Kind::Float);
        assert!((b.depth.max().double_value(&[]) - 3.0 / 255.0).abs() < 1e-7, "u8 / 255");
        assert_eq!(values(&b.terminated), vec![1.0, 0.0]);
        assert_eq!(values(&b.is_demo), vec![1.0, 0.0]);
        assert_eq!(values(&b.action.get(0)), vec![1.0, 0.0, -1.0]);
    }
}
