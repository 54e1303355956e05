//! The training configuration (the `[learner]` section of the cluster file, one for all three
//! algorithms) and the schedule it implies (Algorithm 1's phases and λ).
//!
//! Names follow Stable-Baselines3 where SB3 has the knob (`learning_rate`, `learning_starts`,
//! `batch_size`, `tau`, `gamma`, `gradient_steps`, `policy_delay`, `target_policy_noise`,
//! `target_noise_clip`, `total_timesteps`, `seed`, `device`); the demonstration terms take the
//! paper's names. Defaults are the paper's table. Every key is one the learner reads:
//! the replay capacity is the replay server's (`[replay] buffer_size`), the exploration noise and
//! reward shaping the actors' (`[actor] action_noise_sigma`, `crash_penalty`). Unknown keys are
//! errors that name the key; `--set key=value` overrides any key.

use std::path::Path;

use anyhow::{Context, Result, bail, ensure};
use serde::{Deserialize, Serialize};

use crate::agent::{BcMean, UpdateConfig, bc_lambda};

/// Most episodes one evaluation during training flies.
pub const MAX_EVAL_EPISODES: usize = 1000;

/// Which learner runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Algorithm {
    /// Imitation phase on the demonstrations, then TD3 with a decaying BC term (the paper).
    Td3fd,
    /// Plain TD3: no demonstrations, uniform random actions for `learning_starts` env steps.
    Td3,
    /// Behaviour cloning on the demonstrations only.
    Bc,
}

impl Algorithm {
    /// The name used on the wire and in files.
    pub fn name(self) -> &'static str {
        match self {
            Algorithm::Td3fd => "td3fd",
            Algorithm::Td3 => "td3",
            Algorithm::Bc => "bc",
        }
    }

    /// Whether the replay server is preloaded with demonstrations for this algorithm.
    pub fn uses_demonstrations(self) -> bool {
        self != Algorithm::Td3
    }
}

/// Keys the learner's configuration once carried for other services, and where they are now.
const MOVED_KEYS: [(&str, &str); 3] = [("buffer_size", "replay"), ("action_noise_sigma", "actor"), ("crash_penalty", "actor")];

/// One `key=value` override: the key, and the value in TOML syntax (a bare word is a string).
pub fn parse_override(o: &str) -> Result<(String, toml::Value)> {
    let (key, value) = o.split_once('=').with_context(|| format!("override {o:?} is not key=value"))?;
    let value = value.trim();
    let parsed = format!("v = {value}").parse::<toml::Table>().ok().and_then(|mut t| t.remove("v")).unwrap_or_else(|| toml::Value::String(value.to_string()));
    Ok((key.trim().to_string(), parsed))
}

/// The whole training configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// `td3fd`, `td3` or `bc`.
    pub algorithm: Algorithm,
    /// Mini-batch size.
    pub batch_size: usize,
    /// Discount γ.
    pub gamma: f64,
    /// Adam learning rate (actor and critics).
    pub learning_rate: f64,
    /// Polyak coefficient τ.
    pub tau: f64,
    /// Critic updates per actor and target update.
    pub policy_delay: u64,
    /// σ of the target policy smoothing noise.
    pub target_policy_noise: f64,
    /// Clip of that noise.
    pub target_noise_clip: f64,
    /// `td3`: env steps of uniform random actions before the first update.
    pub learning_starts: u64,
    /// N_imitation: updates on the demonstrations before interaction (`bc`: all its updates).
    pub imitation_updates: u64,
    /// w, the weight of the behaviour-cloning loss.
    pub bc_weight: f64,
    /// N_decay: reinforcement-phase updates over which λ falls from 1 to 0.
    pub bc_decay_steps: u64,
    /// Apply L_BC to every sampled transition (the authors' code) instead of demos only.
    pub bc_on_all_transitions: bool,
    /// Q-filter L_BC (Nair et al., 2018): clone a demonstrated action only where the critic
    /// values it above the policy's own. Not in the paper (false).
    pub bc_q_filter: bool,
    /// λ never falls below this: the BC term stays at `bc_lambda_min · w` after N_decay. Not in
    /// the paper (0).
    pub bc_lambda_min: f64,
    /// What L_BC's sum is divided by: `demo_rows` (the cloned rows) or `batch` (|B|, as the
    /// paper writes eq. (6)–(7), so that the term's weight follows the demos' share of the batch).
    pub bc_mean_over: BcMean,
    /// Share of every batch drawn from the demonstrations held, the rest from the actors'
    /// transitions (RLPD's symmetric sampling); 0: uniform over everything held (the paper).
    pub demo_share: f64,
    /// A LayerNorm before each hidden ReLU of both critics (RLPD). Not in the paper (false).
    pub critic_layer_norm: bool,
    /// Bound the critics' TD target from below by the discounted return the demonstrator got
    /// from each demonstration step on (the replay server computes it with `gamma`). Not in the
    /// paper (false).
    pub demo_return_bound: bool,
    /// Keep the actor of the end of imitation, frozen, and mix it in (IBRL, Hu et al. 2023):
    /// the TD target bootstraps from whichever of its action and the RL actor's the target
    /// critics value higher, and the actors and evaluations fly whichever critic 1 values
    /// higher. Not in the paper (false); `td3fd` only.
    pub ibrl: bool,
    /// With `ibrl`: the actors and evaluations choose by the smaller of the two critics' values
    /// (TD3's clipped double-Q, which the bootstrap uses too) instead of critic 1's, which the
    /// RL actor climbs and so over-rates its own actions. Not in IBRL (false).
    pub ibrl_clipped_choice: bool,
    /// α of Cal-QL's calibrated conservative penalty on the demonstration rows of every critic
    /// step: `α · Σ (max(Q(s, π(s)), G) − Q(s, a))`, G the demonstrator's return-to-go (sampled
    /// with `demo_return_bound`'s return discount). Not in the paper (0: none).
    pub cal_ql_alpha: f64,
    /// α of TD3+BC's normalised actor loss (Fujimoto & Gu 2021): the actor's Q term is scaled to
    /// `α / mean |Q|` of the batch, so that λ·w (with `bc_lambda_min`, the weight L_BC keeps)
    /// weighs imitation against Q on a fixed scale whatever the rewards. Not in the paper (0:
    /// the raw Q of eq. (6)–(7)).
    pub td3bc_alpha: f64,
    /// DrQ's random shift of every sampled frame (s and s', each its own offset) by up to this
    /// many pixels, edges repeated ([`crate::augment`]); 0: none (the paper).
    pub random_shift: u32,
    /// Critic updates per actor and target update during the imitation phase (0: `policy_delay`);
    /// 1 lets the critic's targets follow every critic step while nothing interacts.
    pub imitation_policy_delay: u64,
    /// Reinforcement-phase updates at its start during which only the critics learn: the actor
    /// stays at its imitation weights (the targets still follow the critics), so that the critic
    /// has fitted the actors' own data before the actor climbs it; λ's decay starts after them.
    /// Not in the paper (0: none).
    pub critic_warmup_updates: u64,
    /// Env steps of the reinforcement phase (training ends when the actors have taken them).
    pub total_timesteps: u64,
    /// Updates per env step (the replay server's samples-per-insert ratio).
    pub gradient_steps: f64,
    /// Updates between policy broadcasts to the actors.
    pub policy_broadcast_interval: u64,
    /// Updates between checkpoints (0: only at phase changes and on shutdown).
    pub checkpoint_interval: u64,
    /// Updates between logged scalars (TensorBoard, CSV).
    pub log_interval: u64,
    /// The run's one seed: the networks' initialisation and the learner's noise, the replay
    /// sampler, the actors' episodes and noise (`td3fd train`), and the evaluation episodes.
    pub seed: u64,
    /// The training world (built-in name: world1, world2, rocks, neighborhood); the evaluation
    /// during training flies in it, and `td3fd train` starts its actors in it.
    pub world: String,
    /// Seed the training world is generated from.
    pub world_seed: u64,
    /// Env steps between evaluations of the noiseless policy during training (0: none). The
    /// policy is evaluated at env step 0 (after imitation), every `eval_interval` env steps and
    /// when the budget is spent; each evaluated policy is kept under `policies/`.
    pub eval_interval: u64,
    /// Fixed-seed episodes of each evaluation during training.
    pub eval_episodes: usize,
    /// `cpu`, `cuda` or `cuda:N`.
    pub device: String,
    /// CPU threads an update runs on (0: one per core): on the CPU each batch is cut into this
    /// many parts, computed side by side with one libtorch thread each (`Agent::set_threads`);
    /// with a GPU, libtorch's intra-op threads.
    pub threads: usize,
}

impl Default for TrainConfig {
    fn default() -> Self {
        let t = UpdateConfig::default();
        TrainConfig {
            algorithm: Algorithm::Td3fd,
            batch_size: 128,
            gamma: t.gamma,
            learning_rate: t.learning_rate,
            tau: t.tau,
            policy_delay: t.policy_delay,
            target_policy_noise: t.target_policy_noise,
            target_noise_clip: t.target_noise_clip,
            learning_starts: 1000,
            imitation_updates: 5000,
            bc_weight: t.bc_weight,
            bc_decay_steps: t.bc_decay_steps,
            bc_on_all_transitions: t.bc_on_all_transitions,
            bc_q_filter: false,
            bc_lambda_min: 0.0,
            bc_mean_over: t.bc_mean_over,
            demo_share: 0.0,
            critic_layer_norm: t.critic_layer_norm,
            demo_return_bound: t.demo_return_bound,
            ibrl: t.ibrl,
            ibrl_clipped_choice: t.ibrl_clipped_choice,
            cal_ql_alpha: t.cal_ql_alpha,
            td3bc_alpha: t.td3bc_alpha,
            random_shift: 0,
            imitation_policy_delay: 0,
            critic_warmup_updates: 0,
            total_timesteps: 50_000,
            gradient_steps: 1.0,
            policy_broadcast_interval: 100,
            checkpoint_interval: 1000,
            log_interval: 50,
            seed: 0,
            world: "world1".into(),
            world_seed: 0,
            eval_interval: 2500,
            eval_episodes: 20,
            device: "cpu".into(),
            threads: 0,
        }
    }
}

impl TrainConfig {
    /// The `[learner]` section of the cluster file at `path` (none: every key its default), with
    /// `overrides` (`key=value`, the value in TOML syntax or a bare string) on top.
    pub fn load(path: Option<&Path>, overrides: &[String]) -> Result<TrainConfig> {
        let (table, shown) = match path {
            Some(p) => {
                let cluster = service_runtime::config::ClusterConfig::read(p)?;
                (cluster.section("learner"), format!("{} [learner]", cluster.shown()))
            }
            None => (toml::Table::new(), "the configuration".to_string()),
        };
        TrainConfig::from_section(table, overrides, &shown)
    }

    /// The configuration of a `[learner]` section (shown as `shown` in errors) with `overrides`.
    pub fn from_section(mut table: toml::Table, overrides: &[String], shown: &str) -> Result<TrainConfig> {
        for o in overrides.iter().filter(|o| !o.trim().is_empty()) {
            let (key, value) = parse_override(o)?;
            table.insert(key, value);
        }
        for (key, section) in MOVED_KEYS {
            if table.contains_key(key) {
                bail!("{shown}: `{key}` is not the learner's: it is [{section}] {key} (`td3fd train --set {section}.{key}=…`)");
            }
        }
        let config: TrainConfig = toml::Value::Table(table).try_into().map_err(|e: toml::de::Error| anyhow::anyhow!("{shown}: {}", e.message()))?;
        config.validate().with_context(|| format!("{shown} is not usable"))?;
        Ok(config)
    }

    /// Checks ranges; the error names the key.
    pub fn validate(&self) -> Result<()> {
        let positive = [
            ("batch_size", self.batch_size as f64),
            ("learning_rate", self.learning_rate),
            ("gradient_steps", self.gradient_steps),
            ("policy_broadcast_interval", self.policy_broadcast_interval as f64),
            ("log_interval", self.log_interval as f64),
            ("policy_delay", self.policy_delay as f64),
        ];
        for (key, v) in positive {
            ensure!(v.is_finite() && v > 0.0, "{key} must be positive, got {v}");
        }
        ensure!((0.0..=1.0).contains(&self.gamma), "gamma must be in [0, 1], got {}", self.gamma);
        ensure!(self.tau > 0.0 && self.tau <= 1.0, "tau must be in (0, 1], got {}", self.tau);
        ensure!((0.0..=1.0).contains(&self.bc_lambda_min), "bc_lambda_min must be in [0, 1], got {}", self.bc_lambda_min);
        ensure!((0.0..=1.0).contains(&self.demo_share), "demo_share must be in [0, 1], got {}", self.demo_share);
        ensure!(self.cal_ql_alpha.is_finite() && self.cal_ql_alpha >= 0.0, "cal_ql_alpha must be ≥ 0, got {}", self.cal_ql_alpha);
        ensure!(self.td3bc_alpha.is_finite() && self.td3bc_alpha >= 0.0, "td3bc_alpha must be ≥ 0, got {}", self.td3bc_alpha);
        ensure!(self.random_shift <= 16, "random_shift must be at most 16 pixels, got {}", self.random_shift);
        ensure!(
            self.critic_warmup_updates == 0 || self.algorithm == Algorithm::Td3fd,
            "critic_warmup_updates holds the actor at its imitation weights: only td3fd has them (algorithm = {})",
            self.algorithm.name()
        );
        ensure!(self.ibrl || !self.ibrl_clipped_choice, "ibrl_clipped_choice chooses between IBRL's two actors: it needs ibrl = true");
        for (key, v) in [("target_policy_noise", self.target_policy_noise), ("target_noise_clip", self.target_noise_clip), ("bc_weight", self.bc_weight)] {
            ensure!(v.is_finite() && v >= 0.0, "{key} must be ≥ 0, got {v}");
        }
        ensure!(self.batch_size <= proto::domain::MAX_SAMPLE_BATCH, "batch_size must be ≤ {}, got {}", proto::domain::MAX_SAMPLE_BATCH, self.batch_size);
        self.world_kind()?;
        ensure!(
            self.eval_episodes > 0 && self.eval_episodes <= MAX_EVAL_EPISODES,
            "eval_episodes must be in 1..={MAX_EVAL_EPISODES}, got {}",
            self.eval_episodes
        );
        if self.algorithm == Algorithm::Bc {
            ensure!(self.imitation_updates > 0, "imitation_updates must be positive for bc (they are all its updates)");
        }
        if !(self.device == "cpu" || self.device == "cuda" || self.device.strip_prefix("cuda:").is_some_and(|n| n.parse::<usize>().is_ok())) {
            bail!("device must be cpu, cuda or cuda:N, got {:?}", self.device);
        }
        Ok(())
    }

    /// The training world's kind.
    pub fn world_kind(&self) -> Result<sim::WorldKind> {
        self.world.parse::<sim::WorldKind>().map_err(|e| anyhow::anyhow!("world: {e}"))
    }

    /// The seed of evaluation episode `k` during training: fixed for the run (every evaluation
    /// flies the same episodes), apart from the demonstration seeds (0…), `td3fd eval`'s
    /// (10 000…) and other runs' seeds.
    pub fn eval_episode_seed(&self, k: usize) -> u64 {
        20_000u64.wrapping_add(self.seed.wrapping_mul(MAX_EVAL_EPISODES as u64)).wrapping_add(k as u64)
    }

    /// What the replay server's rate limiter must know of the schedule (see
    /// `replay_server::limiter`): the actor inserts it does not count (`td3`'s random warm-up:
    /// the learner takes no batch for them) and the rate-limited batches the learner draws in
    /// all (after the last one, nothing is held).
    pub fn rate_limiter_schedule(&self) -> (u64, u64) {
        let uncounted = if self.algorithm == Algorithm::Td3 { self.learning_starts } else { 0 };
        (uncounted, self.planned_reinforcement_updates())
    }

    /// Updates of the reinforcement phase: one per env step after the warm-up (× `gradient_steps`).
    pub fn planned_reinforcement_updates(&self) -> u64 {
        match self.algorithm {
            Algorithm::Bc => 0,
            Algorithm::Td3 => ((self.total_timesteps.saturating_sub(self.learning_starts)) as f64 * self.gradient_steps) as u64,
            Algorithm::Td3fd => (self.total_timesteps as f64 * self.gradient_steps) as u64,
        }
    }

    /// The update's hyper-parameters (w = 0 for `td3`).
    pub fn update_config(&self) -> UpdateConfig {
        UpdateConfig {
            gamma: self.gamma,
            tau: self.tau,
            policy_delay: self.policy_delay,
            target_policy_noise: self.target_policy_noise,
            target_noise_clip: self.target_noise_clip,
            learning_rate: self.learning_rate,
            bc_weight: if self.algorithm == Algorithm::Td3 { 0.0 } else { self.bc_weight },
            bc_decay_steps: self.bc_decay_steps,
            bc_on_all_transitions: self.bc_on_all_transitions,
            bc_mean_over: self.bc_mean_over,
            critic_layer_norm: self.critic_layer_norm,
            demo_return_bound: self.demo_return_bound && self.algorithm.uses_demonstrations(),
            ibrl: self.ibrl && self.algorithm == Algorithm::Td3fd,
            ibrl_clipped_choice: self.ibrl_clipped_choice,
            cal_ql_alpha: if self.algorithm.uses_demonstrations() { self.cal_ql_alpha } else { 0.0 },
            td3bc_alpha: if self.algorithm.uses_demonstrations() { self.td3bc_alpha } else { 0.0 },
        }
    }

    /// The configuration as TOML (what run directories and checkpoints keep).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("the configuration serialises")
    }

    /// Where the schedule stands after `updates` updates (`reinforcement_updates` of them in the
    /// reinforcement phase) with `env_steps` actor transitions stored.
    pub fn phase(&self, updates: u64, env_steps: u64) -> Phase {
        match self.algorithm {
            Algorithm::Td3fd if updates < self.imitation_updates => Phase::Imitation,
            Algorithm::Bc if updates < self.imitation_updates => Phase::Imitation,
            Algorithm::Bc => Phase::Finished,
            Algorithm::Td3 if env_steps < self.learning_starts => Phase::Warmup,
            // The budget is spent when the actors have taken `total_timesteps` steps and the
            // learner has made its update for each of them.
            _ if env_steps < self.total_timesteps || updates < self.planned_updates() => Phase::Reinforcement,
            _ => Phase::Finished,
        }
    }

    /// λ of eq. (7) for the actor update in `phase` after `reinforcement_updates`.
    pub fn lambda(&self, phase: Phase, reinforcement_updates: u64) -> f64 {
        match (self.algorithm, phase) {
            (Algorithm::Td3, _) => 0.0,
            (_, Phase::Imitation) => 1.0,
            (Algorithm::Bc, _) => 1.0,
            _ => bc_lambda(reinforcement_updates.saturating_sub(self.critic_warmup_updates), self.bc_decay_steps).max(self.bc_lambda_min),
        }
    }

    /// Whether the actor is held at its imitation weights for the update after
    /// `reinforcement_updates` (`critic_warmup_updates`).
    pub fn actor_held(&self, phase: Phase, reinforcement_updates: u64) -> bool {
        phase == Phase::Reinforcement && self.algorithm == Algorithm::Td3fd && reinforcement_updates < self.critic_warmup_updates
    }

    /// Critic updates per actor and target update in `phase`.
    pub fn policy_delay_in(&self, phase: Phase) -> u64 {
        match phase {
            Phase::Imitation if self.imitation_policy_delay > 0 => self.imitation_policy_delay,
            _ => self.policy_delay,
        }
    }

    /// γ of the return bound the learner asks the replay server for (0: none).
    pub fn return_discount(&self) -> f64 {
        let wanted = self.demo_return_bound || self.cal_ql_alpha > 0.0;
        if wanted && self.algorithm.uses_demonstrations() { self.gamma } else { 0.0 }
    }

    /// The demonstrations' share of every sampled batch (`td3` has none to draw).
    pub fn sampled_demo_share(&self) -> f64 {
        if self.algorithm.uses_demonstrations() { self.demo_share } else { 0.0 }
    }

    /// Updates the schedule plans: imitation updates plus one per reinforcement env step.
    pub fn planned_updates(&self) -> u64 {
        let imitation = if self.algorithm.uses_demonstrations() { self.imitation_updates } else { 0 };
        imitation + self.planned_reinforcement_updates()
    }
}

/// A phase of Algorithm 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// Updates on the demonstrations, no interaction.
    Imitation,
    /// `td3`: actors explore at random; no updates yet.
    Warmup,
    /// Actors interact; updates paced by the samples-per-insert ratio.
    Reinforcement,
    /// The budget is spent.
    Finished,
}

impl Phase {
    /// The name shown in status and logs.
    pub fn name(self) -> &'static str {
        match self {
            Phase::Imitation => "imitation",
            Phase::Warmup => "warmup",
            Phase::Reinforcement => "reinforcement",
            Phase::Finished => "finished",
        }
    }

    /// Parses [`Phase::name`].
    pub fn from_name(name: &str) -> Option<Phase> {
        [Phase::Imitation, Phase::Warmup, Phase::Reinforcement, Phase::Finished].into_iter().find(|p| p.name() == name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers_table() {
        let c = TrainConfig::default();
        assert_eq!((c.batch_size, c.imitation_updates, c.bc_decay_steps, c.total_timesteps), (128, 5000, 5000, 50_000));
        assert_eq!((c.gamma, c.learning_rate, c.tau, c.bc_weight), (0.99, 3e-4, 0.005, 20.0));
        assert_eq!((c.policy_delay, c.target_policy_noise, c.target_noise_clip, c.learning_starts), (2, 0.2, 0.5, 1000));
    }

    #[test]
    fn toml_file_and_overrides() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("td3fd.toml");
        std::fs::write(&path, "[replay]\nbuffer_size = 10\n[learner]\nalgorithm = \"td3\"\nbatch_size = 64\n").unwrap();
        let c = TrainConfig::load(Some(&path), &["batch_size=32".into(), "device=cpu".into(), "bc_on_all_transitions=true".into()]).unwrap();
        assert_eq!((c.algorithm, c.batch_size, c.bc_on_all_transitions), (Algorithm::Td3, 32, true));
        assert_eq!(c.update_config().bc_weight, 0.0, "td3 has no BC term");
        let back: TrainConfig = toml::from_str(&c.to_toml()).unwrap();
        assert_eq!(back, c);

        std::fs::write(&path, "[learner]\nbatch_sise = 64\n").unwrap();
        let e = format!("{:#}", TrainConfig::load(Some(&path), &[]).unwrap_err());
        assert!(e.contains("batch_sise") && e.contains("td3fd.toml [learner]"), "{e}");
        for dead in ["buffer_size", "action_noise_sigma", "crash_penalty"] {
            let e = format!("{:#}", TrainConfig::load(None, &[format!("{dead}=1")]).unwrap_err());
            assert!(e.contains(dead), "`{dead}` is another service's key, not the learner's: {e}");
        }
        std::fs::write(&path, "batch_size = 64\n").unwrap();
        let e = format!("{:#}", TrainConfig::load(Some(&path), &[]).unwrap_err());
        assert!(e.contains("`batch_size`"), "a key outside the sections is refused: {e}");
        let e = format!("{:#}", TrainConfig::load(None, &["gamma=1.5".into()]).unwrap_err());
        assert!(e.contains("gamma"), "{e}");
        let e = format!("{:#}", TrainConfig::load(None, &["ibrl_clipped_choice=true".into()]).unwrap_err());
        assert!(e.contains("ibrl_clipped_choice") && e.contains("ibrl = true"), "{e}");
        assert!(TrainConfig::load(None, &["ibrl_clipped_choice=true".into(), "ibrl=true".into()]).unwrap().update_config().ibrl_clipped_choice);
        let e = format!("{:#}", TrainConfig::load(None, &["algorithm=ppo".into()]).unwrap_err());
        assert!(e.contains("ppo") || e.contains("algorithm"), "{e}");
    }

    #[test]
    fn phases_follow_algorithm_1() {
        let c = TrainConfig { imitation_updates: 10, total_timesteps: 100, learning_starts: 5, ..Default::default() };
        assert_eq!(c.phase(0, 0), Phase::Imitation);
        assert_eq!(c.phase(9, 0), Phase::Imitation);
        assert_eq!(c.phase(10, 0), Phase::Reinforcement);
        assert_eq!(c.phase(500, 100), Phase::Finished);
        assert_eq!(c.phase(100, 100), Phase::Reinforcement, "one update per env step: 10 + 100 planned");
        assert_eq!(c.phase(110, 100), Phase::Finished);
        let td3 = TrainConfig { algorithm: Algorithm::Td3, ..c.clone() };
        assert_eq!(td3.phase(0, 4), Phase::Warmup);
        assert_eq!(td3.phase(0, 5), Phase::Reinforcement);
        assert_eq!(td3.planned_updates(), 95, "no update for the warm-up steps");
        assert_eq!(td3.rate_limiter_schedule(), (5, 95));
        assert_eq!(c.rate_limiter_schedule(), (0, 100));
        let bc = TrainConfig { algorithm: Algorithm::Bc, ..c.clone() };
        assert_eq!(bc.phase(9, 0), Phase::Imitation);
        assert_eq!(bc.phase(10, 0), Phase::Finished);
    }

    #[test]
    fn lambda_schedule_at_0_half_n_and_2n() {
        let c = TrainConfig { bc_decay_steps: 100, ..Default::default() };
        assert_eq!(c.lambda(Phase::Imitation, 0), 1.0);
        let at = |t| c.lambda(Phase::Reinforcement, t);
        assert_eq!((at(0), at(50), at(100), at(200)), (1.0, 0.5, 0.0, 0.0));
        let floor = TrainConfig { bc_lambda_min: 0.25, ..c.clone() };
        assert_eq!((floor.lambda(Phase::Reinforcement, 50), floor.lambda(Phase::Reinforcement, 200)), (0.5, 0.25));
        let td3 = TrainConfig { algorithm: Algorithm::Td3, ..c };
        assert_eq!(td3.lambda(Phase::Reinforcement, 0), 0.0);
    }

    #[test]
    fn a_critic_warmup_holds_the_actor_and_delays_the_decay() {
        let c = TrainConfig { bc_decay_steps: 100, critic_warmup_updates: 40, ..Default::default() };
        let held = |t| c.actor_held(Phase::Reinforcement, t);
        assert_eq!((held(0), held(39), held(40)), (true, true, false));
        assert!(!c.actor_held(Phase::Imitation, 0), "imitation moves the actor");
        let at = |t| c.lambda(Phase::Reinforcement, t);
        assert_eq!((at(0), at(40), at(90), at(140)), (1.0, 1.0, 0.5, 0.0));
        let td3 = TrainConfig { algorithm: Algorithm::Td3, ..c.clone() };
        assert!(td3.validate().unwrap_err().to_string().contains("critic_warmup_updates"));
        assert!(c.validate().is_ok());
    }
}
