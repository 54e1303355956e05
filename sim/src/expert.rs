//! The expert: a local planner of the PX4-Avoidance / 3DVFH* family.
//!
//! It sees only what the depth camera sees — each frame is back-projected to a point cloud
//! using the vehicle's odometry — plus a short memory of recent points (a 0.5 m voxel set, a few
//! seconds old at most, near the vehicle). It never reads the world's obstacles.
//!
//! Each step:
//! 1. **Polar histogram** around a position: points within `histogram_range` binned into
//!    6° × 6° cells (azimuth × elevation), each cell holding the mean distance of its points.
//! 2. **Cost of a direction** (cell centre): `obstacle_cost_param · closeness` (closeness
//!    = 1 − distance / range of the cell, smoothed over neighbouring cells with a max filter that
//!    fades with angular distance) + `yaw_cost · Δyaw²` + `pitch_cost · Δpitch²` towards the goal +
//!    a smoothness term `velocity_cost / 1000 · (1 − cos θ)` for turning away from the previous
//!    direction. Angles are in radians; `velocity_cost` keeps PX4's default (6000), scaled
//!    by 1/1000 because PX4 applies it to a speed-normalised term of that order.
//! 3. **Star search**: from the current position, A*-like expansion (40 expansions, the 8 best
//!    children of a node, 2 m apart) where a child is kept only if the segment to it keeps
//!    `safety_distance` from every remembered point and stays inside the altitude band. A node's
//!    priority is its path cost plus `heuristic_weight · distance-to-goal / node_distance`.
//! 4. **Command**: the first waypoint on the path to the best node becomes a body-velocity
//!    command in the policy's action space (yaw towards it, climb towards its altitude, forward
//!    speed limited so the vehicle can always brake before the nearest point ahead).

use std::collections::HashMap;

use crate::env::Env;
use crate::episode::Policy;
use crate::math::{Real, Vec3, wrap_angle};
use crate::transition::{Action, Observation};

/// Planner parameters (PX4-Avoidance names and defaults where they exist).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExpertConfig {
    /// Histogram cell size, degrees (azimuth and elevation).
    pub cell_deg: Real,
    /// Weight of the obstacle term (PX4 `obstacle_cost_param`).
    pub obstacle_cost_param: Real,
    /// Weight of the smoothness term (PX4 `velocity_cost_param`), applied ÷ 1000.
    pub velocity_cost: Real,
    /// Weight of the goal-yaw term (PX4 `yaw_cost_param`).
    pub yaw_cost: Real,
    /// Weight of the goal-pitch term (PX4 `pitch_cost_param`).
    pub pitch_cost: Real,
    /// Node expansions per plan (PX4 `max_expansions`... `tree_node_distance` below).
    pub tree_expansions: usize,
    /// Children generated per expanded node.
    pub children_per_node: usize,
    /// Distance between a node and its children, metres (PX4 `tree_node_distance`).
    pub node_distance: Real,
    /// Weight of the distance-to-goal heuristic (PX4 `tree_heuristic_weight`).
    pub heuristic_weight: Real,
    /// Points farther than this from a node do not enter its histogram, metres.
    pub histogram_range: Real,
    /// Minimum distance between a path segment and any remembered point, metres.
    pub safety_distance: Real,
    /// Remembered points expire after this many steps.
    pub memory_steps: u32,
    /// Remembered points farther than this from the vehicle are dropped, metres.
    pub memory_radius: Real,
    /// Voxel size of the point memory, metres.
    pub voxel: Real,
    /// Every n-th pixel (in both directions) is back-projected.
    pub pixel_stride: usize,
    /// Cruise speed, m/s.
    pub cruise_speed: Real,
    /// Lowest and highest altitude the planner flies at, metres.
    pub altitude_band: (Real, Real),
    /// Steps without getting 1 m closer to the goal after which the planner commits to a detour.
    pub stall_steps: u32,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        ExpertConfig {
            cell_deg: 6.0,
            obstacle_cost_param: 8.5,
            velocity_cost: 6000.0,
            yaw_cost: 3.0,
            pitch_cost: 25.0,
            tree_expansions: 40,
            children_per_node: 8,
            node_distance: 2.0,
            heuristic_weight: 35.0,
            histogram_range: 10.0,
            safety_distance: 1.3,
            memory_steps: 75,
            memory_radius: 20.0,
            voxel: 0.5,
            pixel_stride: 2,
            cruise_speed: 3.0,
            altitude_band: (1.5, 13.5),
            stall_steps: 15,
        }
    }
}

/// A node of the star search.
#[derive(Debug, Clone, Copy)]
struct Node {
    position: Vec3,
    /// Unit direction from the parent (for the root: the current flight direction).
    direction: Vec3,
    parent: usize,
    cost: Real,
    priority: Real,
    expanded: bool,
}

/// The 3DVFH*-style expert. One instance per environment (it remembers points).
#[derive(Debug, Clone)]
pub struct Expert {
    config: ExpertConfig,
    /// Voxel key → (point, step it was last seen).
    memory: HashMap<(i32, i32, i32), (Vec3, u32)>,
    step: u32,
    /// The direction the last plan chose (smoothness reference).
    last_direction: Option<Vec3>,
    /// Closest the vehicle has come to the goal, and the step it got there.
    best_distance: (Real, u32),
    /// Set when progress stalled (a local minimum, e.g. a long wall between vehicle and goal):
    /// the plan then weighs direction continuity far more and the goal heuristic less, so the
    /// vehicle keeps following the obstacle instead of oscillating in front of it.
    detour: bool,
    points: Vec<Vec3>,
    nodes: Vec<Node>,
    azimuth_cells: usize,
    elevation_cells: usize,
    sums: Vec<Real>,
    counts: Vec<u32>,
    closeness: Vec<Real>,
    smoothed: Vec<Real>,
    /// Candidate directions (cells within ±45° elevation): (cell, azimuth, elevation, unit vector),
    /// computed once.
    candidates: Vec<(usize, Real, Real, Vec3)>,
}

impl Expert {
    /// A planner with `config`.
    pub fn new(config: ExpertConfig) -> Self {
        let azimuth_cells = (360.0 / config.cell_deg).round() as usize;
        let elevation_cells = (180.0 / config.cell_deg).round() as usize;
        let cells = azimuth_cells * elevation_cells;
        let cell = config.cell_deg.to_radians();
        let max_elevation = 45.0f32.to_radians();
        let candidates = (0..cells)
            .filter_map(|index| {
                let (i, j) = (index % azimuth_cells, index / azimuth_cells);
                let az = -std::f32::consts::PI + (i as Real + 0.5) * cell;
                let el = -std::f32::consts::FRAC_PI_2 + (j as Real + 0.5) * cell;
                (el.abs() <= max_elevation).then(|| (index, az, el, Vec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin())))
            })
            .collect();
        Expert {
            config,
            memory: HashMap::new(),
            step: 0,
            last_direction: None,
            best_distance: (Real::INFINITY, 0),
            detour: false,
            points: Vec::new(),
            nodes: Vec::new(),
            azimuth_cells,
            elevation_cells,
            sums: vec![0.0; cells],
            counts: vec![0; cells],
            closeness: vec![0.0; cells],
            smoothed: vec![0.0; cells],
            candidates,
        }
    }

    /// Adds the current frame to the point memory and forgets old or distant points.
    fn remember(&mut self, env: &Env, observation: &Observation) {
        let v = env.vehicle();
        let camera = env.camera();
        let (w, h) = (camera.config().width, camera.config().height);
        let stride = self.config.pixel_stride.max(1);
        for row in (0..h).step_by(stride) {
            for col in (0..w).step_by(stride) {
                let Some(depth) = camera.decode(observation.depth[row * w + col]) else { continue };
                let p = v.position + camera.pixel_direction(v.yaw, col, row) * depth;
                // The ground is handled by the altitude band, not as an obstacle.
                if p.z < 0.3 {
                    continue;
                }
                let key = ((p.x / self.config.voxel).floor() as i32, (p.y / self.config.voxel).floor() as i32, (p.z / self.config.voxel).floor() as i32);
                self.memory.insert(key, (p, self.step));
            }
        }
        let (now, max_age, radius) = (self.step, self.config.memory_steps, self.config.memory_radius);
        self.memory.retain(|_, (p, seen)| now - *seen <= max_age && (*p - v.position).norm() <= radius);
        self.points.clear();
        self.points.extend(self.memory.values().map(|(p, _)| *p));
        // HashMap order is random per process: sort so that the plan is deterministic.
        self.points.sort_unstable_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)).then(a.z.total_cmp(&b.z)));
    }

    fn cell_of(&self, d: &Vec3, dist: Real) -> usize {
        let az = d.y.atan2(d.x);
        let el = (d.z / dist).clamp(-1.0, 1.0).asin();
        let cell = self.config.cell_deg.to_radians();
        let i = (((az + std::f32::consts::PI) / cell) as usize).min(self.azimuth_cells - 1);
        let j = (((el + std::f32::consts::FRAC_PI_2) / cell) as usize).min(self.elevation_cells - 1);
        j * self.azimuth_cells + i
    }

    /// Builds the smoothed closeness histogram around `at`.
    fn histogram(&mut self, at: &Vec3) {
        self.sums.iter_mut().for_each(|s| *s = 0.0);
        self.counts.iter_mut().for_each(|c| *c = 0);
        let range = self.config.histogram_range;
        for k in 0..self.points.len() {
            let d = self.points[k] - at;
            let dist = d.norm();
            if dist > range || dist < 1e-3 {
                continue;
            }
            let c = self.cell_of(&d, dist);
            self.sums[c] += dist;
            self.counts[c] += 1;
        }
        for c in 0..self.sums.len() {
            self.closeness[c] = if self.counts[c] > 0 { 1.0 - self.sums[c] / self.counts[c] as Real / range } else { 0.0 };
        }
        // Max filter over ±2 cells, fading by a quarter per cell of offset; only the rows that hold
        // candidate directions are read, so only those are filtered.
        let (na, ne) = (self.azimuth_cells as i32, self.elevation_cells as i32);
        let first_row = self.candidates.first().map_or(0, |c| c.0 as i32 / na);
        let last_row = self.candidates.last().map_or(-1, |c| c.0 as i32 / na);
        for j in first_row..=last_row {
            for i in 0..na {
                let mut best: Real = 0.0;
                for dj in -2..=2 {
                    let jj = j + dj;
                    if jj < 0 || jj >= ne {
                        continue;
                    }
                    for di in -2..=2 {
                        let ii = (i + di).rem_euclid(na);
                        let fade = 1.0 - 0.25 * (di.abs().max(dj.abs())) as Real;
                        best = best.max(self.closeness[(jj * na + ii) as usize] * fade);
                    }
                }
                self.smoothed[(j * na + i) as usize] = best;
            }
        }
    }

    /// Whether the segment `from → to` keeps the safety distance from every remembered point.
    /// A point already inside the safety distance at `from` (after an overshoot) only requires
    /// that the segment does not get closer to it, so the planner can always back out.
    fn segment_is_clear(&self, near: &[Vec3], from: &Vec3, to: &Vec3) -> bool {
        let seg = to - from;
        let len2 = seg.norm_squared().max(1e-9);
        let safety2 = self.config.safety_distance * self.config.safety_distance;
        near.iter().all(|p| {
            let t = ((p - from).dot(&seg) / len2).clamp(0.0, 1.0);
            let closest2 = (from + seg * t - p).norm_squared();
            let start2 = (from - p).norm_squared();
            closest2 >= safety2 || (start2 < safety2 && closest2 >= start2 - 1e-4)
        })
    }

    /// Plans from the vehicle's position; returns the first waypoint.
    fn plan(&mut self, env: &Env) -> Option<Vec3> {
        let v = *env.vehicle();
        let goal = env.goal();
        let c = self.config;
        let heading = Vec3::new(v.yaw.cos(), v.yaw.sin(), 0.0);
        let start_direction = self.last_direction.unwrap_or(heading);
        let (smoothness, heuristic_weight) =
            if self.detour { (c.velocity_cost / 1000.0 * 8.0, c.heuristic_weight * 0.3) } else { (c.velocity_cost / 1000.0, c.heuristic_weight) };
        let heuristic = |p: &Vec3| heuristic_weight * (goal - p).norm() / c.node_distance;
        self.nodes.clear();
        self.nodes.push(Node {
            position: v.position,
            direction: start_direction,
            parent: usize::MAX,
            cost: 0.0,
            priority: heuristic(&v.position),
            expanded: false,
        });
        let mut near: Vec<Vec3> = Vec::new();
        let mut scored: Vec<(Real, usize)> = Vec::new();
        for _ in 0..c.tree_expansions {
            let Some(index) =
                (0..self.nodes.len()).filter(|&i| !self.nodes[i].expanded).min_by(|&a, &b| self.nodes[a].priority.total_cmp(&self.nodes[b].priority))
            else {
                break;
            };
            self.nodes[index].expanded = true;
            let node = self.nodes[index];
            if (goal - node.position).norm() < c.node_distance {
                break;
            }
            self.histogram(&node.position);
            near.clear();
            let reach = c.node_distance + c.safety_distance;
            near.extend(self.points.iter().filter(|p| (*p - node.position).norm() <= reach).copied());
            let to_goal = goal - node.position;
            let goal_az = to_goal.y.atan2(to_goal.x);
            let goal_el = to_goal.z.atan2(to_goal.xy().norm());
            scored.clear();
            for (k, &(cell, az, el, dir)) in self.candidates.iter().enumerate() {
                let cost = c.obstacle_cost_param * self.smoothed[cell]
                    + c.yaw_cost * wrap_angle(az - goal_az).powi(2)
                    + c.pitch_cost * (el - goal_el).powi(2)
                    + smoothness * (1.0 - dir.dot(&node.direction));
                scored.push((cost, k));
            }
            scored.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
            let mut children = 0;
            for &(cost, k) in scored.iter() {
                if children == c.children_per_node {
                    break;
                }
                let dir = self.candidates[k].3;
                let child = node.position + dir * c.node_distance;
                if child.z < c.altitude_band.0 || child.z > c.altitude_band.1 {
                    continue;
                }
                if !self.segment_is_clear(&near, &node.position, &child) {
                    continue;
                }
                children += 1;
                let path_cost = node.cost + cost;
                self.nodes.push(Node {
                    position: child,
                    direction: dir,
                    parent: index,
                    cost: path_cost,
                    priority: path_cost + heuristic(&child),
                    expanded: false,
                });
            }
        }
        // The best node is the one with the lowest priority; walk back to the root's child.
        let best = (1..self.nodes.len()).min_by(|&a, &b| self.nodes[a].priority.total_cmp(&self.nodes[b].priority))?;
        let mut k = best;
        while self.nodes[k].parent != 0 {
            k = self.nodes[k].parent;
        }
        self.last_direction = Some(self.nodes[k].direction);
        Some(self.nodes[k].position)
    }
}

impl Default for Expert {
    fn default() -> Self {
        Expert::new(ExpertConfig::default())
    }
}

impl Policy for Expert {
    fn name(&self) -> &str {
        "expert"
    }

    fn reset(&mut self, _env: &Env) {
        self.memory.clear();
        self.step = 0;
        self.last_direction = None;
        self.best_distance = (Real::INFINITY, 0);
        self.detour = false;
    }

    fn act(&mut self, env: &Env, observation: &Observation) -> Action {
        self.step += 1;
        self.remember(env, observation);
        let v = *env.vehicle();
        let distance = (env.goal() - v.position).norm();
        if distance < self.best_distance.0 - 1.0 {
            self.best_distance = (distance, self.step);
            self.detour = false;
        } else if self.step - self.best_distance.1 > self.config.stall_steps {
            self.detour = true;
        }
        let Some(waypoint) = self.plan(env) else {
            // Boxed in: stop and turn on the spot to look for a way out.
            self.last_direction = None;
            return env.action_for(0.0, 0.0, 1.0);
        };
        let to = waypoint - v.position;
        let error = wrap_angle(to.y.atan2(to.x) - v.yaw);
        let yaw_rate = 2.5 * error;
        // Brake-able speed, v ≤ sqrt(2 a d), for the free distance d along the current heading
        // inside a corridor a little wider than the vehicle.
        let (sin, cos) = v.yaw.sin_cos();
        let corridor = env.config().vehicle_radius + 0.3;
        let nearest_ahead = self
            .points
            .iter()
            .filter_map(|p| {
                let d = p - v.position;
                let along = d.x * cos + d.y * sin;
                let across = (d.x * sin - d.y * cos).abs();
                (along > 0.0 && across < corridor && d.z.abs() < corridor).then_some(along)
            })
            .fold(Real::INFINITY, Real::min);
        let a = env.config().max_acceleration;
        let free = nearest_ahead - corridor - 0.3;
        let brake = (2.0 * a * free.max(0.0)).sqrt();
        let align = if error.abs() < 1.0 { error.cos().powi(4) } else { 0.0 };
        let forward = self.config.cruise_speed.min(brake) * align;
        let climb = (to.z / self.config.node_distance * self.config.cruise_speed.max(1.0)).clamp(-1.0, 1.0);
        env.action_for(forward, climb, yaw_rate)
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::env::EnvConfig;
    use crate::episode::evaluate;
    use crate::world::{World, WorldKind};

    /// Regression guard for the acceptance figures (50 episodes each, reported in BENCHMARKS.md):
    /// 12 episodes per world here, on seeds the demonstrations do not use.
    #[test]
    fn expert_reaches_the_goal_in_every_world() {
        for kind in WorldKind::ALL {
            let mut env = Env::new(Arc::new(World::generate(kind, 0)), EnvConfig::default());
            let report = evaluate(&mut env, &mut Expert::default(), 10_000, 12);
            assert!(report.success_rate >= 11.0 / 12.0, "{}: {}", kind.name(), report.markdown_row());
            assert_eq!(report.crash_rate, 0.0, "{}: {}", kind.name(), report.markdown_row());
        }
    }

    #[test]
    fn expert_is_deterministic() {
        let world = Arc::new(World::generate(WorldKind::Neighborhood, 0));
        let fly = || {
            let mut env = Env::new(world.clone(), EnvConfig::default());
            let r = crate::episode::run_episode(&mut env, &mut Expert::default(), 3, |_, _, _| {});
            r.trajectory.iter().map(|p| p.map(f32::to_bits)).collect::<Vec<_>>()
        };
        assert_eq!(fly(), fly());
    }
}
