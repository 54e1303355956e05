//! The environment: a kinematic multirotor with a depth camera in a [`World`], behind a
//! Gymnasium-like API (`reset(seed) -> obs`, `step(action) -> StepResult`).
//!
//! - **Commands** are body-frame velocities at 5 Hz: the action in [-1, 1]^3 maps to forward
//!   speed 0…3 m/s, climb rate −1…1 m/s and yaw rate −60…60 °/s.
//! - **Dynamics**: the vehicle tracks the commanded velocity with a 2 m/s² limit on the change of
//!   its velocity vector and a 90 °/s² limit on yaw acceleration, integrated in 10 sub-steps per
//!   0.2 s step. Each sub-step's motion is shape-cast (parry3d, exact time of impact) against
//!   nearby obstacles, so a 0.4 m sphere cannot tunnel through a thin wall at any speed.
//! - **Reward** (paper §IV-D): +10 on success; otherwise −(d_t − d_{t−1}) − C with d the
//!   Euclidean distance to the goal and C = 0.1. No crash penalty.
//! - **End**: `terminated` on success (within 2 m of the goal) or crash (contact with an obstacle
//!   or the ground, above the 15 m ceiling, or beyond the goal distance + 15 m horizontally);
//!   `truncated` after 400 steps. Exactly one of the two is set on the last step.
//!
//! Same world, same seed ⇒ the same episode, bit for bit: the seed draws the goal and the initial
//! heading, and, when [`EnvConfig::randomisation`] switches it on, the take-off pose, the goal
//! distance and each frame's depth error and holes ([`crate::randomise`]); nothing else is random.

use std::sync::Arc;

use nalgebra::{Isometry3, Vector3};
use parry3d::query::{ShapeCastOptions, cast_shapes};
use parry3d::shape::Ball;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::camera::{CameraConfig, DepthCamera};
use crate::math::{Real, Vec3, wrap_angle};
use crate::randomise::Randomisation;
use crate::transition::{ACTION_DIM, Action, EpisodeOutcome, Observation, STATE_DIM};
use crate::world::{GoalSpec, World};

/// Physical and task parameters of the environment (the paper's defaults).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvConfig {
    /// Control period, seconds (5 Hz).
    pub dt: Real,
    /// Integration sub-steps per control period.
    pub substeps: u32,
    /// Steps after which an episode is truncated.
    pub max_steps: u32,
    /// Distance to the goal that counts as success, metres.
    pub success_radius: Real,
    /// Reward on success.
    pub success_reward: Real,
    /// Time penalty C per step.
    pub time_penalty: Real,
    /// Subtracted from the reward of a crashing step. The paper uses none ("to reduce the
    /// variance"); 0 by default. Without one, a crash that ends an episode early can be worth
    /// more than a detour that first moves away from the goal (−Δd < 0 on every step of it).
    pub crash_penalty: Real,
    /// Take-off and goal altitude, metres.
    pub takeoff_altitude: Real,
    /// Flying above this is leaving the workspace, metres.
    pub ceiling: Real,
    /// Flying farther than goal distance + this (horizontally, from take-off) is leaving it, metres.
    pub workspace_margin: Real,
    /// Collision sphere radius, metres.
    pub vehicle_radius: Real,
    /// Forward speed at action +1, m/s (action −1 is 0 m/s).
    pub max_forward_speed: Real,
    /// Climb rate at action ±1, m/s.
    pub max_climb_rate: Real,
    /// Yaw rate at action ±1, degrees/s.
    pub max_yaw_rate_deg: Real,
    /// Limit on the change of the velocity vector, m/s².
    pub max_acceleration: Real,
    /// Limit on the change of yaw rate, degrees/s².
    pub max_yaw_acceleration_deg: Real,
    /// Initial heading is the goal bearing plus a uniform offset within ± this, degrees.
    pub initial_heading_spread_deg: Real,
    /// The depth camera.
    pub camera: CameraConfig,
    /// Domain randomisation of each episode (none by default).
    pub randomisation: Randomisation,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig {
            dt: 0.2,
            substeps: 10,
            max_steps: 400,
            success_radius: 2.0,
            success_reward: 10.0,
            time_penalty: 0.1,
            crash_penalty: 0.0,
            takeoff_altitude: 5.0,
            ceiling: 15.0,
            workspace_margin: 15.0,
            vehicle_radius: 0.4,
            max_forward_speed: 3.0,
            max_climb_rate: 1.0,
            max_yaw_rate_deg: 60.0,
            max_acceleration: 2.0,
            max_yaw_acceleration_deg: 90.0,
            initial_heading_spread_deg: 45.0,
            camera: CameraConfig::default(),
            randomisation: Randomisation::default(),
        }
    }
}

/// Where the vehicle is and how it moves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleState {
    /// Position, metres (z up).
    pub position: Vec3,
    /// Velocity in the world frame, m/s.
    pub velocity: Vec3,
    /// Heading, radians from +x towards +y.
    pub yaw: Real,
    /// Yaw rate, radians/s.
    pub yaw_rate: Real,
}

/// What a step reports beyond the observation and reward.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepInfo {
    /// How the episode ended, on its last step.
    pub outcome: Option<EpisodeOutcome>,
    /// Euclidean distance to the goal after the step, metres.
    pub distance_to_goal: Real,
    /// Distance flown since reset, metres.
    pub path_length: Real,
    /// Steps since reset.
    pub steps: u32,
}

/// The result of [`Env::step`], Gymnasium's five-tuple.
#[derive(Debug, Clone, PartialEq)]
pub struct StepResult {
    /// s'.
    pub observation: Observation,
    /// r.
    pub reward: Real,
    /// Success or crash: no bootstrapping past this step.
    pub terminated: bool,
    /// Step limit reached.
    pub truncated: bool,
    /// Outcome, distance, path length.
    pub info: StepInfo,
}

/// One environment instance. Cheap to clone the world into many: it is shared.
#[derive(Debug, Clone)]
pub struct Env {
    world: Arc<World>,
    config: EnvConfig,
    camera: DepthCamera,
    depth_m: Vec<Real>,
    vehicle: VehicleState,
    goal: Vec3,
    /// Horizontal distance from take-off to the goal: normalises the state and bounds the workspace.
    goal_distance: Real,
    previous_distance: Real,
    steps: u32,
    path_length: Real,
    done: bool,
    seed: u64,
    /// Draws the episode's randomisation ([`Randomisation::episode_rng`]).
    randomisation_rng: ChaCha8Rng,
}

impl Env {
    /// An environment in `world`; call [`Env::reset`] before stepping.
    pub fn new(world: Arc<World>, config: EnvConfig) -> Self {
        let camera = DepthCamera::new(config.camera);
        let pixels = config.camera.width * config.camera.height;
        let start = Vec3::new(0.0, 0.0, config.takeoff_altitude);
        Env {
            world,
            config,
            camera,
            depth_m: vec![0.0; pixels],
            vehicle: VehicleState { position: start, velocity: Vec3::zeros(), yaw: 0.0, yaw_rate: 0.0 },
            goal: start,
            goal_distance: 1.0,
            previous_distance: 0.0,
            steps: 0,
            path_length: 0.0,
            done: true,
            seed: 0,
            randomisation_rng: Randomisation::episode_rng(0),
        }
    }

    /// The world this environment flies in (shared, never changed by an episode).
    pub fn world(&self) -> &Arc<World> {
        &self.world
    }

    /// Moves the environment to another world (a layout drawn from a pool); takes effect at the
    /// next [`Env::reset`], which must come before the next step.
    pub fn set_world(&mut self, world: Arc<World>) {
        self.world = world;
        self.done = true;
    }

    /// The parameters.
    pub fn config(&self) -> &EnvConfig {
        &self.config
    }

    /// The vehicle's true state (for the expert's odometry, plots and tests; not part of the
    /// policy's observation).
    pub fn vehicle(&self) -> &VehicleState {
        &self.vehicle
    }

    /// The current goal.
    pub fn goal(&self) -> Vec3 {
        self.goal
    }

    /// The seed of the current episode.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// The camera (intrinsics, pixel directions, depth decoding).
    pub fn camera(&self) -> &DepthCamera {
        &self.camera
    }

    /// Starts an episode: hover at take-off altitude over the world centre, goal and heading drawn
    /// from `seed` (and, with [`EnvConfig::randomisation`], the take-off pose and goal distance).
    pub fn reset(&mut self, seed: u64) -> Observation {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        self.randomisation_rng = Randomisation::episode_rng(seed);
        let randomisation = self.config.randomisation;
        let (dx, dy, dz) = randomisation.draw_takeoff(&mut self.randomisation_rng);
        let goal_scale = randomisation.draw_goal_scale(&mut self.randomisation_rng);
        let start = Vec3::new(dx, dy, self.config.takeoff_altitude + dz);
        self.goal = match self.world.goals() {
            GoalSpec::Circle { radius } => self.clear_goal_on_circle(&mut rng, *radius * goal_scale),
            GoalSpec::Fixed { points } => Vec3::from(points[rng.gen_range(0..points.len())]),
        };
        let to_goal = self.goal - start;
        let spread = self.config.initial_heading_spread_deg.to_radians();
        let heading_offset = if spread > 0.0 { rng.gen_range(-spread..=spread) } else { 0.0 };
        self.vehicle = VehicleState { position: start, velocity: Vec3::zeros(), yaw: wrap_angle(to_goal.y.atan2(to_goal.x) + heading_offset), yaw_rate: 0.0 };
        self.goal_distance = to_goal.xy().norm().max(1.0);
        self.previous_distance = to_goal.norm();
        self.steps = 0;
        self.path_length = 0.0;
        self.done = false;
        self.seed = seed;
        self.observe()
    }

    /// A goal on the circle at a random bearing, at least the vehicle radius + 1 m from every
    /// obstacle (so the goal can be reached); if 64 draws find none, the draw with the most room.
    fn clear_goal_on_circle(&self, rng: &mut ChaCha8Rng, radius: Real) -> Vec3 {
        let wanted = self.config.vehicle_radius + 1.0;
        let z = self.config.takeoff_altitude;
        let mut best = (Real::NEG_INFINITY, Vec3::zeros());
        for _ in 0..64 {
            let bearing: Real = rng.gen_range(0.0..std::f32::consts::TAU);
            let goal = Vec3::new(radius * bearing.cos(), radius * bearing.sin(), z);
            let room = self
                .world
                .obstacles()
                .iter()
                .filter(|o| {
                    let (x, y, r) = o.footprint();
                    (x - goal.x).hypot(y - goal.y) < r + wanted
                })
                .map(|o| o.distance_to_point(&goal))
                .fold(Real::INFINITY, Real::min);
            if room >= wanted {
                return goal;
            }
            if room > best.0 {
                best = (room, goal);
            }
        }
        best.1
    }

    /// Applies `action` for one control period.
    ///
    /// # Panics
    /// If the episode is over (call [`Env::reset`]) or the action is not finite.
    pub fn step(&mut self, action: &Action) -> StepResult {
        assert!(!self.done, "step called on a finished episode: call reset first");
        assert!(action.iter().all(|a| a.is_finite()), "action must be finite, got {action:?}");
        let a = action.map(|x| x.clamp(-1.0, 1.0));
        let c = &self.config;
        let forward = (a[0] + 1.0) / 2.0 * c.max_forward_speed;
        let climb = a[1] * c.max_climb_rate;
        let yaw_rate_cmd = a[2] * c.max_yaw_rate_deg.to_radians();
        let h = c.dt / c.substeps as Real;
        let dv_max = c.max_acceleration * h;
        let dw_max = c.max_yaw_acceleration_deg.to_radians() * h;

        let mut outcome = None;
        for _ in 0..c.substeps {
            let v = &mut self.vehicle;
            let dw = (yaw_rate_cmd - v.yaw_rate).clamp(-dw_max, dw_max);
            v.yaw_rate += dw;
            v.yaw = wrap_angle(v.yaw + v.yaw_rate * h);
            let (s, co) = v.yaw.sin_cos();
            let desired = Vec3::new(forward * co, forward * s, climb);
            let mut dv = desired - v.velocity;
            let n = dv.norm();
            if n > dv_max {
                dv *= dv_max / n;
            }
            v.velocity += dv;
            let motion = v.velocity * h;
            let (fraction, crashed) = self.sweep(&motion);
            self.vehicle.position += motion * fraction;
            self.path_length += motion.norm() * fraction;
            if crashed {
                self.vehicle.velocity = Vec3::zeros();
                outcome = Some(EpisodeOutcome::Crash);
                break;
            }
            if (self.vehicle.position - self.goal).norm() <= c.success_radius {
                outcome = Some(EpisodeOutcome::Success);
                break;
            }
            let p = self.vehicle.position;
            if p.z > c.ceiling || p.xy().norm() > self.goal_distance + c.workspace_margin {
                outcome = Some(EpisodeOutcome::Crash);
                break;
            }
        }
        self.steps += 1;
        let distance = (self.vehicle.position - self.goal).norm();
        let reward = match outcome {
            Some(EpisodeOutcome::Success) => c.success_reward,
            Some(EpisodeOutcome::Crash) => -(distance - self.previous_distance) - c.time_penalty - c.crash_penalty,
            _ => -(distance - self.previous_distance) - c.time_penalty,
        };
        self.previous_distance = distance;
        if outcome.is_none() && self.steps >= c.max_steps {
            outcome = Some(EpisodeOutcome::Timeout);
        }
        self.done = outcome.is_some();
        StepResult {
            observation: self.observe(),
            reward,
            terminated: matches!(outcome, Some(EpisodeOutcome::Success | EpisodeOutcome::Crash)),
            truncated: outcome == Some(EpisodeOutcome::Timeout),
            info: StepInfo { outcome, distance_to_goal: distance, path_length: self.path_length, steps: self.steps },
        }
    }

    /// How much of `motion` the vehicle completes before first contact (1 = all of it), and
    /// whether it made contact (obstacle or ground).
    fn sweep(&self, motion: &Vec3) -> (Real, bool) {
        let r = self.config.vehicle_radius;
        let p = self.vehicle.position;
        let mut first = 1.0;
        let mut hit = false;
        // Ground: the sphere's bottom reaches z = 0.
        let end_z = p.z + motion.z;
        if end_z - r <= 0.0 {
            let t = if motion.z < 0.0 { ((p.z - r) / -motion.z).clamp(0.0, 1.0) } else { 0.0 };
            first = t;
            hit = true;
        }
        let ball = Ball::new(r);
        let pose = Isometry3::translation(p.x, p.y, p.z);
        let reach = motion.norm() + r;
        let velocity: Vector3<Real> = *motion;
        let options = ShapeCastOptions { max_time_of_impact: first, stop_at_penetration: true, ..Default::default() };
        for o in self.world.obstacles() {
            let (x, y, fr) = o.footprint();
            let (lo, hi) = o.z_range();
            if (x - p.x).hypot(y - p.y) > fr + reach || p.z + reach < lo || p.z - reach > hi {
                continue;
            }
            let (obstacle_pose, shape) = o.collider();
            let options = ShapeCastOptions { max_time_of_impact: first, ..options };
            if let Ok(Some(cast)) = cast_shapes(&pose, &velocity, &ball, obstacle_pose, &Vector3::zeros(), shape.as_ref(), options)
                && cast.time_of_impact <= first
            {
                first = cast.time_of_impact;
                hit = true;
            }
        }
        (first, hit)
    }

    /// Renders the camera and builds the observation for the current state.
    fn observe(&mut self) -> Observation {
        let v = self.vehicle;
        self.camera.render(self.world.obstacles(), &v.position, v.yaw, &mut self.depth_m);
        if self.config.randomisation.touches_depth() {
            self.config.randomisation.corrupt_depth(&mut self.randomisation_rng, &self.config.camera, &mut self.depth_m);
        }
        let mut depth = vec![0u8; self.depth_m.len()];
        self.camera.encode(&self.depth_m, &mut depth);
        Observation { depth, state: self.state_vector() }
    }

    /// The normalised state vector (the paper's six inputs).
    fn state_vector(&self) -> [f32; STATE_DIM] {
        let v = &self.vehicle;
        let c = &self.config;
        let to_goal = self.goal - v.position;
        let bearing = to_goal.y.atan2(to_goal.x);
        let (s, co) = v.yaw.sin_cos();
        let forward_speed = v.velocity.x * co + v.velocity.y * s;
        [
            to_goal.xy().norm() / self.goal_distance,
            to_goal.z / (c.ceiling - c.takeoff_altitude),
            wrap_angle(bearing - v.yaw) / std::f32::consts::PI,
            forward_speed / c.max_forward_speed,
            v.velocity.z / c.max_climb_rate,
            v.yaw_rate / c.max_yaw_rate_deg.to_radians(),
        ]
    }

    /// The action that commands `forward` m/s, `climb` m/s and `yaw_rate` rad/s (clamped).
    pub fn action_for(&self, forward: Real, climb: Real, yaw_rate: Real) -> Action {
        let c = &self.config;
        let a: Action = [forward / c.max_forward_speed * 2.0 - 1.0, climb / c.max_climb_rate, yaw_rate / c.max_yaw_rate_deg.to_radians()];
        let mut out = [0.0; ACTION_DIM];
        for (o, x) in out.iter_mut().zip(a) {
            *o = x.clamp(-1.0, 1.0);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use approx::assert_relative_eq;

    use super::*;
    use crate::shapes::ObstacleSpec;
    use crate::world::{SCENE_FORMAT_VERSION, SceneFile, WorldKind};

    fn open_world(obstacles: Vec<ObstacleSpec>) -> Arc<World> {
        Arc::new(
            World::from_scene(SceneFile {
                format_version: SCENE_FORMAT_VERSION,
                name: "test".into(),
                goals: GoalSpec::Fixed { points: vec![[30.0, 0.0, 5.0]] },
                obstacles,
            })
            .unwrap(),
        )
    }

    fn straight_env(obstacles: Vec<ObstacleSpec>) -> Env {
        let config = EnvConfig { initial_heading_spread_deg: 0.0, ..Default::default() };
        Env::new(open_world(obstacles), config)
    }

    #[test]
    fn same_seed_same_episode_bit_for_bit() {
        let world = Arc::new(World::generate(WorldKind::World1, 0));
        let run = |seed| {
            let mut env = Env::new(world.clone(), EnvConfig::default());
            let mut frames = vec![env.reset(seed)];
            for k in 0..60 {
                let a = [((k * 7) % 11) as f32 / 5.0 - 1.0, 0.1, ((k * 3) % 5) as f32 / 2.0 - 1.0];
                let r = env.step(&a);
                frames.push(r.observation.clone());
                if r.terminated || r.truncated {
                    break;
                }
            }
            (frames, env.vehicle().position.map(f32::to_bits))
        };
        assert_eq!(run(11), run(11));
        assert_ne!(run(11).1, run(12).1);
    }

    /// r = −(d_t − d_{t−1}) − C on every step but the successful one, which gives +10.
    #[test]
    fn reward_follows_the_paper() {
        let mut env = straight_env(vec![]);
        env.reset(0);
        let mut previous = (env.goal() - env.vehicle().position).norm();
        let full = env.action_for(3.0, 0.0, 0.0);
        loop {
            let r = env.step(&full);
            let d = (env.goal() - env.vehicle().position).norm();
            if r.info.outcome == Some(EpisodeOutcome::Success) {
                assert_eq!(r.reward, 10.0);
                assert!(r.terminated && !r.truncated);
                assert!(d <= 2.0);
                break;
            }
            assert_relative_eq!(r.reward, -(d - previous) - 0.1, epsilon = 1e-5);
            previous = d;
            assert!(!r.terminated && !r.truncated);
        }
    }

    #[test]
    fn hovering_is_truncated_not_terminated() {
        let mut env = straight_env(vec![]);
        env.reset(0);
        let hover = env.action_for(0.0, 0.0, 0.0);
        for step in 1..=400 {
            let r = env.step(&hover);
            assert_eq!(r.truncated, step == 400, "step {step}");
            assert!(!r.terminated);
            if step == 400 {
                assert_eq!(r.info.outcome, Some(EpisodeOutcome::Timeout));
            }
        }
    }

    #[test]
    fn crashes_terminate() {
        // Into a wall.
        let wall = ObstacleSpec::Box { center: [10.0, 0.0, 5.0], half_extents: [0.5, 20.0, 10.0], yaw_deg: 0.0 };
        let mut env = straight_env(vec![wall]);
        env.reset(0);
        let full = env.action_for(3.0, 0.0, 0.0);
        let last = (0..100).map(|_| env.step(&full)).find(|r| r.terminated).unwrap();
        assert_eq!(last.info.outcome, Some(EpisodeOutcome::Crash));
        assert!(!last.truncated);
        assert_relative_eq!(env.vehicle().position.x, 9.5 - 0.4, epsilon = 5e-3);
        // Into the ground.
        let mut env = straight_env(vec![]);
        env.reset(0);
        let down = env.action_for(0.0, -1.0, 0.0);
        let last = (0..100).map(|_| env.step(&down)).find(|r| r.terminated).unwrap();
        assert_eq!(last.info.outcome, Some(EpisodeOutcome::Crash));
        assert_relative_eq!(env.vehicle().position.z, 0.4, epsilon = 1e-3);
        // The same crash with a crash penalty: only the crashing step's reward changes.
        let penalised = |penalty: Real| {
            let config = EnvConfig { initial_heading_spread_deg: 0.0, crash_penalty: penalty, ..Default::default() };
            let mut env = Env::new(open_world(vec![]), config);
            env.reset(0);
            let down = env.action_for(0.0, -1.0, 0.0);
            let mut rewards = Vec::new();
            while rewards.len() < 100 {
                let r = env.step(&down);
                rewards.push(r.reward);
                if r.terminated {
                    break;
                }
            }
            rewards
        };
        let (free, penalised) = (penalised(0.0), penalised(10.0));
        assert_eq!(free.len(), penalised.len());
        assert_eq!(free[..free.len() - 1], penalised[..free.len() - 1]);
        assert_relative_eq!(free[free.len() - 1] - penalised[free.len() - 1], 10.0, epsilon = 1e-4);
        // Through the ceiling.
        let mut env = straight_env(vec![]);
        env.reset(0);
        let up = env.action_for(0.0, 1.0, 0.0);
        let last = (0..100).map(|_| env.step(&up)).find(|r| r.terminated).unwrap();
        assert_eq!(last.info.outcome, Some(EpisodeOutcome::Crash));
        assert!(env.vehicle().position.z > 15.0);
    }

    /// A 0.2 m wall stops the vehicle at full speed, even with a single integration sub-step per
    /// 0.2 s (0.6 m of motion, more than the wall and the sphere's radius together).
    #[test]
    fn no_tunnelling_through_a_thin_wall() {
        for substeps in [1, 10] {
            let wall = ObstacleSpec::Box { center: [8.0, 0.0, 5.0], half_extents: [0.1, 10.0, 10.0], yaw_deg: 0.0 };
            let config = EnvConfig { substeps, initial_heading_spread_deg: 0.0, max_acceleration: 100.0, ..Default::default() };
            let mut env = Env::new(open_world(vec![wall]), config);
            env.reset(0);
            let full = env.action_for(3.0, 0.0, 0.0);
            let last = (0..100).map(|_| env.step(&full)).find(|r| r.terminated).expect("episode ends");
            assert_eq!(last.info.outcome, Some(EpisodeOutcome::Crash), "substeps {substeps}");
            assert!(env.vehicle().position.x < 7.9 - 0.4 + 1e-3, "passed the wall: {:?}", env.vehicle().position);
        }
    }

    #[test]
    fn leaving_the_workspace_is_a_crash() {
        let mut env = straight_env(vec![]);
        env.reset(0);
        // Turn around and fly away from the goal: beyond 30 + 15 m from take-off.
        let away = env.action_for(3.0, 0.0, 0.0);
        env.vehicle.yaw = std::f32::consts::PI;
        let last = (0..400).map(|_| env.step(&away)).find(|r| r.terminated || r.truncated).unwrap();
        assert_eq!(last.info.outcome, Some(EpisodeOutcome::Crash));
        assert!(env.vehicle().position.xy().norm() > 45.0);
    }

    #[test]
    fn state_vector_is_normalised() {
        let mut env = straight_env(vec![]);
        let obs = env.reset(0);
        assert_relative_eq!(obs.state[0], 1.0);
        assert_relative_eq!(obs.state[1], 0.0);
        assert_relative_eq!(obs.state[2], 0.0);
        let r = env.step(&env.action_for(3.0, 1.0, 1.0));
        assert!(r.observation.state.iter().all(|x| x.abs() <= 1.0), "{:?}", r.observation.state);
        assert!(r.observation.state[3] > 0.0 && r.observation.state[4] > 0.0 && r.observation.state[5] > 0.0);
    }

    #[test]
    fn goals_avoid_obstacles() {
        let world = Arc::new(World::generate(WorldKind::World1, 0));
        let mut env = Env::new(world.clone(), EnvConfig::default());
        let mut bearings = Vec::new();
        for seed in 0..200 {
            env.reset(seed);
            let g = env.goal();
            bearings.push(g.y.atan2(g.x));
            assert_relative_eq!(g.xy().norm(), 40.0, epsilon = 1e-3);
            for o in world.obstacles() {
                assert!(o.distance_to_point(&g) >= 1.4 - 1e-4, "seed {seed}: goal {g:?} near {:?}", o.spec());
            }
        }
        // Bearings spread over the circle: every 30° sector gets goals, none an outsized share
        // (uniform: 16.7 of 200).
        let counts: Vec<usize> = (0..12)
            .map(|sector| {
                let lo = -std::f32::consts::PI + sector as Real * std::f32::consts::PI / 6.0;
                bearings.iter().filter(|b| (lo..lo + std::f32::consts::PI / 6.0).contains(*b)).count()
            })
            .collect();
        assert!(counts.iter().all(|&n| n >= 5), "{counts:?}");
        assert!(counts.iter().all(|&n| n <= 35), "{counts:?}");
    }

    #[test]
    fn randomised_episodes_are_seeded_and_leave_the_goal_draw_alone() {
        let world = Arc::new(World::generate(WorldKind::World1, 0));
        let randomisation =
            Randomisation { depth_noise: 0.05, depth_dropout: 0.1, takeoff_offset: 3.0, takeoff_altitude_spread: 1.0, goal_distance_spread: 0.25 };
        let mut plain = Env::new(world.clone(), EnvConfig::default());
        let mut varied = Env::new(world.clone(), EnvConfig { randomisation, ..Default::default() });
        let mut twin = Env::new(world, EnvConfig { randomisation, ..Default::default() });
        let forward = plain.action_for(2.0, 0.0, 0.1);
        let (mut moved, mut scaled) = (0, 0);
        for seed in 0..20 {
            let (p, v, t) = (plain.reset(seed), varied.reset(seed), twin.reset(seed));
            assert_eq!(v, t, "seed {seed}: same seed, same observation");
            assert_ne!(p.depth, v.depth, "seed {seed}: the camera's error shows");
            // The goal keeps its bearing and altitude; its distance and the take-off point move.
            let (g0, g1) = (plain.goal(), varied.goal());
            assert_relative_eq!(g0.z, g1.z);
            let (r0, r1) = (g0.xy().norm(), g1.xy().norm());
            assert!((30.0..=50.0).contains(&r1), "seed {seed}: goal at {r1} m");
            scaled += usize::from((r1 - r0).abs() > 0.5);
            let start = varied.vehicle().position;
            assert!(start.xy().norm() <= 3.0 && (start.z - 5.0).abs() <= 1.0);
            moved += usize::from(start.xy().norm() > 0.1);
            for _ in 0..5 {
                assert_eq!(varied.step(&forward), twin.step(&forward), "seed {seed}");
            }
        }
        assert!(moved >= 18 && scaled >= 15, "moved {moved}, scaled {scaled}");
    }
}
