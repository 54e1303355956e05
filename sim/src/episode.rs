//! Flying episodes: what flies an [`Env`] (the [`Policy`] trait and the scripted baselines), one
//! episode's record, and the evaluation of a policy over many episodes.
//!
//! A [`Policy`] maps the observation (and, for scripted and classical policies, the vehicle's own
//! odometry and the goal, which a real flight stack also has) to an action. The learned policy
//! lives in the learner crate; here are the scripted baselines the worlds are checked against and
//! the [`evaluate`] loop that produces the paper's evaluation table.

use serde::{Deserialize, Serialize};

use crate::env::{Env, StepResult};
use crate::math::{Real, Vec3, wrap_angle};
use crate::transition::{Action, EpisodeOutcome, Observation};

/// Something that chooses actions.
pub trait Policy {
    /// Short name for tables and logs.
    fn name(&self) -> &str;
    /// Called after every [`Env::reset`], before the first action of the episode.
    fn reset(&mut self, _env: &Env) {}
    /// The action for the current step.
    fn act(&mut self, env: &Env, observation: &Observation) -> Action;
}

impl<P: Policy + ?Sized> Policy for Box<P> {
    fn name(&self) -> &str {
        (**self).name()
    }

    fn reset(&mut self, env: &Env) {
        (**self).reset(env);
    }

    fn act(&mut self, env: &Env, observation: &Observation) -> Action {
        (**self).act(env, observation)
    }
}

/// Flies straight at the goal at take-off altitude and full cruise speed, ignoring obstacles.
#[derive(Debug, Default, Clone, Copy)]
pub struct StraightLine;

impl Policy for StraightLine {
    fn name(&self) -> &str {
        "straight-line"
    }

    fn act(&mut self, env: &Env, _observation: &Observation) -> Action {
        let max = env.config().max_forward_speed;
        head_for(env, env.goal(), max)
    }
}

/// Uniform random actions in [-1, 1]³ (what an untrained policy does; TD3's warm-up), seeded.
#[derive(Debug, Clone)]
pub struct UniformRandom {
    rng: rand_chacha::ChaCha8Rng,
}

impl UniformRandom {
    /// A random policy whose action sequence is fixed by `seed`.
    pub fn new(seed: u64) -> Self {
        UniformRandom { rng: rand::SeedableRng::seed_from_u64(seed) }
    }
}

impl Policy for UniformRandom {
    fn name(&self) -> &str {
        "random"
    }

    fn act(&mut self, _env: &Env, _observation: &Observation) -> Action {
        use rand::Rng;
        [self.rng.gen_range(-1.0..=1.0), self.rng.gen_range(-1.0..=1.0), self.rng.gen_range(-1.0..=1.0)]
    }
}

/// Climbs to `altitude` over take-off, flies straight over everything, then descends onto the goal.
#[derive(Debug, Clone, Copy)]
pub struct ClimbThenStraight {
    /// Cruise altitude, metres (just under the 15 m ceiling by default).
    pub altitude: Real,
}

impl Default for ClimbThenStraight {
    fn default() -> Self {
        ClimbThenStraight { altitude: 14.0 }
    }
}

impl Policy for ClimbThenStraight {
    fn name(&self) -> &str {
        "climb-then-straight"
    }

    fn act(&mut self, env: &Env, _observation: &Observation) -> Action {
        let p = env.vehicle().position;
        let goal = env.goal();
        let horizontal = (goal - p).xy().norm();
        if horizontal < 1.0 {
            return head_for(env, goal, 0.0);
        }
        let cruise = Vec3::new(goal.x, goal.y, self.altitude);
        let climbing = p.z < self.altitude - 0.5;
        head_for(env, cruise, if climbing { 0.0 } else { env.config().max_forward_speed })
    }
}

/// A policy with the actors' Gaussian exploration noise ([`add_exploration_noise`]) on every
/// action it returns, seeded: how its noisy twin flies. Recording the expert through it gives
/// demonstrations that also visit the states a small error leads to, each with the expert's way
/// back (DART, Laskey et al. 2017); the recorded action is the one flown, so every transition
/// stays one the simulator produced, and a regression on those actions learns their mean, the
/// expert's own action.
pub struct NoisyPolicy<P> {
    inner: P,
    sigma: f64,
    rng: rand_chacha::ChaCha8Rng,
    name: String,
}

impl<P: Policy> NoisyPolicy<P> {
    /// `inner` with N(0, `sigma`) on each action component, the noise fixed by `seed`.
    pub fn new(inner: P, sigma: f64, seed: u64) -> NoisyPolicy<P> {
        let name = format!("{} + noise σ {sigma}", inner.name());
        NoisyPolicy { inner, sigma, rng: rand::SeedableRng::seed_from_u64(seed), name }
    }
}

impl<P: Policy> Policy for NoisyPolicy<P> {
    fn name(&self) -> &str {
        &self.name
    }

    fn reset(&mut self, env: &Env) {
        self.inner.reset(env);
    }

    fn act(&mut self, env: &Env, observation: &Observation) -> Action {
        add_exploration_noise(self.inner.act(env, observation), self.sigma, &mut self.rng)
    }
}

/// The actors' exploration: `action` plus N(0, σ) on each component (Box–Muller from two
/// uniforms, so no distribution crate is needed), clipped to [-1, 1].
pub fn add_exploration_noise(action: Action, sigma: f64, rng: &mut impl rand::Rng) -> Action {
    action.map(|x| {
        let u1: f64 = rng.gen_range(f64::EPSILON..1.0);
        let u2: f64 = rng.r#gen();
        let noise = sigma * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
        (x + noise as f32).clamp(-1.0, 1.0)
    })
}

/// Turns towards `target`, flies at up to `speed` once roughly facing it, and holds its altitude.
pub(crate) fn head_for(env: &Env, target: Vec3, speed: Real) -> Action {
    let v = env.vehicle();
    let to = target - v.position;
    let error = wrap_angle(to.y.atan2(to.x) - v.yaw);
    let yaw_rate = 2.0 * error;
    let forward = if error.abs() < 0.5 { speed * error.cos() } else { 0.0 };
    let climb = to.z.clamp(-1.0, 1.0);
    env.action_for(forward, climb, yaw_rate)
}

/// One flown episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRecord {
    /// Seed the episode was reset with.
    pub seed: u64,
    /// The episode's goal, metres.
    pub goal: [Real; 3],
    /// How it ended.
    pub outcome: EpisodeOutcome,
    /// Sum of rewards.
    pub total_reward: Real,
    /// Steps taken.
    pub steps: u32,
    /// Distance flown, metres.
    pub path_length: Real,
    /// Positions after reset and after every step (for trajectory plots).
    #[serde(skip)]
    pub trajectory: Vec<Vec3>,
}

/// Flies one episode of `policy` from `seed`; `on_step` sees every transition (s, a, result).
pub fn run_episode(env: &mut Env, policy: &mut dyn Policy, seed: u64, mut on_step: impl FnMut(&Observation, &Action, &StepResult)) -> EpisodeRecord {
    let mut observation = env.reset(seed);
    policy.reset(env);
    let mut trajectory = vec![env.vehicle().position];
    let mut total_reward = 0.0;
    loop {
        let action = policy.act(env, &observation);
        let result = env.step(&action);
        total_reward += result.reward;
        trajectory.push(env.vehicle().position);
        on_step(&observation, &action, &result);
        if let Some(outcome) = result.info.outcome {
            return EpisodeRecord {
                seed,
                goal: env.goal().into(),
                outcome,
                total_reward,
                steps: result.info.steps,
                path_length: result.info.path_length,
                trajectory,
            };
        }
        observation = result.observation;
    }
}

/// The paper's evaluation table row for one policy in one world.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct EvalReport {
    /// World name.
    pub world: String,
    /// Policy name.
    pub policy: String,
    /// Episodes flown.
    pub episodes: usize,
    /// Mean episode reward.
    pub average_reward: Real,
    /// Fraction of episodes that reached the goal.
    pub success_rate: Real,
    /// Fraction that crashed (obstacle, ground, ceiling, workspace).
    pub crash_rate: Real,
    /// Fraction cut by the step limit.
    pub timeout_rate: Real,
    /// Mean distance flown, metres.
    pub mean_path_length: Real,
    /// Every episode.
    pub records: Vec<EpisodeRecord>,
}

impl EvalReport {
    /// Summarises `records`.
    pub fn new(world: &str, policy: &str, records: Vec<EpisodeRecord>) -> Self {
        let n = records.len().max(1) as Real;
        let rate = |o: EpisodeOutcome| records.iter().filter(|r| r.outcome == o).count() as Real / n;
        EvalReport {
            world: world.into(),
            policy: policy.into(),
            episodes: records.len(),
            average_reward: records.iter().map(|r| r.total_reward).sum::<Real>() / n,
            success_rate: rate(EpisodeOutcome::Success),
            crash_rate: rate(EpisodeOutcome::Crash),
            timeout_rate: rate(EpisodeOutcome::Timeout),
            mean_path_length: records.iter().map(|r| r.path_length).sum::<Real>() / n,
            records,
        }
    }

    /// Header of the markdown table that [`EvalReport::markdown_row`] fills.
    pub const MARKDOWN_HEADER: &'static str =
        "| world | policy | episodes | average reward | success | crash | timeout | mean path (m) |\n|---|---|---|---|---|---|---|---|";

    /// One markdown table row.
    pub fn markdown_row(&self) -> String {
        format!(
            "| {} | {} | {} | {:.2} | {:.0} % | {:.0} % | {:.0} % | {:.1} |",
            self.world,
            self.policy,
            self.episodes,
            self.average_reward,
            self.success_rate * 100.0,
            self.crash_rate * 100.0,
            self.timeout_rate * 100.0,
            self.mean_path_length
        )
    }
}

/// Flies `episodes` episodes with seeds `first_seed..first_seed + episodes`.
pub fn evaluate(env: &mut Env, policy: &mut dyn Policy, first_seed: u64, episodes: usize) -> EvalReport {
    let records = (0..episodes as u64).map(|k| run_episode(env, policy, first_seed + k, |_, _, _| {})).collect();
    EvalReport::new(env.world().name(), policy.name(), records)
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::env::EnvConfig;
    use crate::world::{GoalSpec, SCENE_FORMAT_VERSION, SceneFile, World};

    /// The worlds are hard enough that avoidance matters (50-episode figures
    /// are in BENCHMARKS.md): flying straight rarely works, and world2's building blocks a climb.
    #[test]
    fn avoidance_matters_in_every_world() {
        use crate::world::WorldKind;
        let mut climb_success = std::collections::HashMap::new();
        for kind in WorldKind::ALL {
            let mut env = Env::new(Arc::new(World::generate(kind, 0)), EnvConfig::default());
            let straight = evaluate(&mut env, &mut StraightLine, 10_000, 50);
            assert!(straight.success_rate <= 0.4, "{}", straight.markdown_row());
            let climb = evaluate(&mut env, &mut ClimbThenStraight::default(), 10_000, 50);
            climb_success.insert(kind, climb.success_rate);
        }
        // At least 5 of the 50 episodes more fail in world2 (the building is in the way).
        assert!(climb_success[&WorldKind::World2] <= climb_success[&WorldKind::World1] - 0.099, "climb-then-straight: {climb_success:?}");
    }

    #[test]
    fn straight_line_reaches_a_goal_in_open_space() {
        let world = World::from_scene(SceneFile {
            format_version: SCENE_FORMAT_VERSION,
            name: "open".into(),
            goals: GoalSpec::Circle { radius: 40.0 },
            obstacles: vec![],
        })
        .unwrap();
        let mut env = Env::new(Arc::new(world), EnvConfig::default());
        let report = evaluate(&mut env, &mut StraightLine, 0, 10);
        assert_eq!(report.success_rate, 1.0, "{report:?}");
        // ≈ 38 m of progress + 10 − 0.1 per step.
        assert!(report.average_reward > 40.0 && report.average_reward < 48.0, "{}", report.average_reward);
        let report = evaluate(&mut env, &mut ClimbThenStraight::default(), 0, 5);
        assert_eq!(report.success_rate, 1.0, "{report:?}");
    }

    /// The noisy twin flies the wrapped policy's action plus zero-mean noise of the σ asked for,
    /// the same for the same seed: what recording the expert through it relies on (the mean
    /// recorded action is the expert's own).
    #[test]
    fn a_noisy_policy_adds_seeded_zero_mean_noise_of_its_sigma() {
        struct Fixed;
        impl Policy for Fixed {
            fn name(&self) -> &str {
                "fixed"
            }
            fn act(&mut self, _env: &Env, _observation: &Observation) -> Action {
                [0.25, -0.5, 0.0]
            }
        }
        let mut env = Env::new(Arc::new(World::generate(crate::world::WorldKind::World1, 0)), EnvConfig::default());
        let observation = env.reset(0);
        let flown = |seed| {
            let mut noisy = NoisyPolicy::new(Fixed, 0.2, seed);
            (0..4000).map(|_| noisy.act(&env, &observation)).collect::<Vec<Action>>()
        };
        let (a, b) = (flown(7), flown(7));
        assert_eq!(a, b, "one seed, one sequence of actions");
        assert_ne!(a, flown(8), "another seed, other noise");
        for (d, want) in [0.25f64, -0.5, 0.0].into_iter().enumerate() {
            let xs: Vec<f64> = a.iter().map(|x| f64::from(x[d])).collect();
            let mean = xs.iter().sum::<f64>() / xs.len() as f64;
            let sd = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64).sqrt();
            assert!((mean - want).abs() < 0.02, "dimension {d}: mean {mean}, the policy's {want}");
            assert!((sd - 0.2).abs() < 0.02, "dimension {d}: σ {sd}");
        }
        assert_eq!(NoisyPolicy::new(Fixed, 0.2, 0).name(), "fixed + noise σ 0.2");
    }
}
