//! Domain randomisation: what changes from episode to episode (the camera's noise and holes,
//! the take-off pose, the goal distance) and from layout to layout (obstacle size and density)
//! when a policy is trained to fly in worlds it has not seen. Every switch is off by default,
//! which is the paper's environment bit for bit.
//!
//! - [`Randomisation`] is part of [`EnvConfig`](crate::EnvConfig): the environment draws its
//!   episode's take-off pose and goal distance, and each frame's noise, from a generator seeded
//!   by the episode seed (apart from the one that draws the goal and heading, so switching
//!   randomisation on leaves those draws as they were).
//! - [`ObstacleVariation`] belongs to a pool of layouts ([`LayoutPool`](crate::suite::LayoutPool)):
//!   each layout of the pool gets its own obstacle scale and thinning, drawn from its seed.
//!
//! The depth model follows what a stereo or time-of-flight camera gives: a relative error that
//! grows with distance, and holes — patches of pixels with no return, which the u8 encoding
//! reports as 0, the same as "nothing within range".

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::camera::CameraConfig;
use crate::math::Real;
use crate::shapes::{Obstacle, ObstacleSpec};
use crate::world::{CLEAR_RADIUS, World, take_off_clearance};

/// Side of the square patches of pixels a hole covers.
pub const HOLE_SIZE: usize = 4;

/// Per-episode randomisation of an environment; zero everywhere (the default) is none.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Randomisation {
    /// σ of the depth error relative to the true depth: each pixel reads d·(1 + σ·n), n ~ N(0, 1)
    /// (so the error at 10 m is ten times that at 1 m, as with stereo and ToF cameras).
    pub depth_noise: Real,
    /// Probability that a [`HOLE_SIZE`]² patch of the image reads "no return" (0).
    pub depth_dropout: Real,
    /// The take-off point is uniform in a disc of this radius around the world centre, metres
    /// (at most [`Randomisation::MAX_TAKEOFF_OFFSET`], inside the clear disc every world keeps).
    pub takeoff_offset: Real,
    /// The take-off altitude is uniform within ± this of the configured one, metres (the goal
    /// keeps its altitude).
    pub takeoff_altitude_spread: Real,
    /// A goal on a circle lies at radius × U(1 − s, 1 + s); fixed goals do not move.
    pub goal_distance_spread: Real,
}

impl Randomisation {
    /// The largest take-off offset: the vehicle starts at least 2 m inside the clear disc.
    pub const MAX_TAKEOFF_OFFSET: Real = CLEAR_RADIUS - 2.0;

    /// Whether any switch is on.
    pub fn is_active(&self) -> bool {
        *self != Randomisation::default()
    }

    /// Whether anything changes the depth image.
    pub fn touches_depth(&self) -> bool {
        self.depth_noise > 0.0 || self.depth_dropout > 0.0
    }

    /// Checks every field's range; the error names the field.
    pub fn validate(&self, takeoff_altitude: Real) -> Result<(), String> {
        let check = |name: &str, value: Real, max: Real| {
            if value.is_finite() && (0.0..=max).contains(&value) { Ok(()) } else { Err(format!("{name} must be within 0…{max}, got {value}")) }
        };
        check("depth_noise", self.depth_noise, 0.5)?;
        check("depth_dropout", self.depth_dropout, 0.5)?;
        check("takeoff_offset", self.takeoff_offset, Self::MAX_TAKEOFF_OFFSET)?;
        check("takeoff_altitude_spread", self.takeoff_altitude_spread, (takeoff_altitude - 1.5).max(0.0))?;
        check("goal_distance_spread", self.goal_distance_spread, 0.5)
    }

    /// The generator of an episode's randomisation, apart from the one that draws its goal.
    pub fn episode_rng(seed: u64) -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(crate::suite::splitmix64(seed ^ 0xD0_5A11_DA7A))
    }

    /// The take-off point's horizontal offset and altitude change for one episode.
    pub fn draw_takeoff(&self, rng: &mut ChaCha8Rng) -> (Real, Real, Real) {
        let (mut x, mut y, mut dz) = (0.0, 0.0, 0.0);
        if self.takeoff_offset > 0.0 {
            let r = self.takeoff_offset * rng.gen_range(0.0..1.0 as Real).sqrt();
            let a = rng.gen_range(0.0..std::f32::consts::TAU);
            (x, y) = (r * a.cos(), r * a.sin());
        }
        if self.takeoff_altitude_spread > 0.0 {
            dz = rng.gen_range(-self.takeoff_altitude_spread..=self.takeoff_altitude_spread);
        }
        (x, y, dz)
    }

    /// The factor of one episode's goal circle radius.
    pub fn draw_goal_scale(&self, rng: &mut ChaCha8Rng) -> Real {
        let s = self.goal_distance_spread;
        if s > 0.0 { rng.gen_range(1.0 - s..=1.0 + s) } else { 1.0 }
    }

    /// Adds the camera's error and holes to one frame of metric depth (`depth_m`, row-major,
    /// `camera.width` × `camera.height`). A pixel with no return stays at or beyond the range.
    pub fn corrupt_depth(&self, rng: &mut ChaCha8Rng, camera: &CameraConfig, depth_m: &mut [Real]) {
        let max = camera.max_range;
        if self.depth_noise > 0.0 {
            for d in depth_m.iter_mut().filter(|d| **d < max) {
                *d = (*d * (1.0 + self.depth_noise * standard_normal(rng))).clamp(0.0, max);
            }
        }
        if self.depth_dropout > 0.0 {
            let (w, h) = (camera.width, camera.height);
            for top in (0..h).step_by(HOLE_SIZE) {
                for left in (0..w).step_by(HOLE_SIZE) {
                    if rng.gen_bool(self.depth_dropout as f64) {
                        for row in top..(top + HOLE_SIZE).min(h) {
                            depth_m[row * w + left..row * w + (left + HOLE_SIZE).min(w)].fill(max);
                        }
                    }
                }
            }
        }
    }
}

/// A standard normal draw (Box–Muller).
fn standard_normal(rng: &mut ChaCha8Rng) -> Real {
    let u1: Real = rng.gen_range(Real::EPSILON..1.0);
    let u2: Real = rng.gen_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// Per-layout variation of the obstacles; zero (the default) is none.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObstacleVariation {
    /// Each layout's obstacles are scaled horizontally (about their own centres) by
    /// U(1 − s, 1 + s): thicker trunks, longer walls, narrower gaps. Heights stay.
    pub size_spread: Real,
    /// Each layout keeps every obstacle with probability U(1 − t, 1): up to a share t of them
    /// removed (an obstacle and what stands on it — a roof, a crown — go together).
    pub thinning: Real,
}

impl ObstacleVariation {
    /// Whether any switch is on.
    pub fn is_active(&self) -> bool {
        *self != ObstacleVariation::default()
    }

    /// Checks both ranges; the error names the field.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.size_spread.is_finite() && (0.0..=0.5).contains(&self.size_spread)) {
            return Err(format!("obstacle_size_spread must be within 0…0.5, got {}", self.size_spread));
        }
        if !(self.thinning.is_finite() && (0.0..=0.9).contains(&self.thinning)) {
            return Err(format!("obstacle_thinning must be within 0…0.9, got {}", self.thinning));
        }
        Ok(())
    }

    /// `world` varied as the layout of `seed` (unchanged when nothing is switched on): the same
    /// seed gives the same variant. An obstacle that a larger scale would push into the take-off
    /// disc keeps its size.
    pub fn apply(&self, world: World, seed: u64) -> World {
        if !self.is_active() {
            return world;
        }
        let mut rng = ChaCha8Rng::seed_from_u64(crate::suite::splitmix64(seed ^ 0x0B57_AC1E));
        let scale = if self.size_spread > 0.0 { rng.gen_range(1.0 - self.size_spread..=1.0 + self.size_spread) } else { 1.0 };
        let keep = if self.thinning > 0.0 { rng.gen_range(1.0 - self.thinning..=1.0) } else { 1.0 };
        // Obstacles that share a footprint centre (a house and its roof, a trunk and its crown)
        // are one group: kept or removed together.
        let mut groups: Vec<((i64, i64), bool)> = Vec::new();
        let mut specs = Vec::with_capacity(world.obstacles().len());
        for o in world.obstacles() {
            let (x, y, _) = o.footprint();
            let key = ((x * 100.0).round() as i64, (y * 100.0).round() as i64);
            let kept = match groups.iter().find(|(k, _)| *k == key) {
                Some((_, kept)) => *kept,
                None => {
                    let kept = rng.gen_bool(keep as f64);
                    groups.push((key, kept));
                    kept
                }
            };
            if !kept {
                continue;
            }
            let scaled = scaled(o.spec(), scale);
            let fits = Obstacle::new(scaled.clone()).is_ok_and(|s| take_off_clearance(&s) >= CLEAR_RADIUS.min(take_off_clearance(o)));
            specs.push(if fits { scaled } else { o.spec().clone() });
        }
        let mut scene = world.to_scene();
        scene.obstacles = specs;
        World::from_scene(scene).expect("a varied world keeps valid shapes")
    }
}

/// `spec` scaled horizontally by `k` about its own centre.
fn scaled(spec: &ObstacleSpec, k: Real) -> ObstacleSpec {
    match spec {
        ObstacleSpec::Box { center, half_extents, yaw_deg } => {
            ObstacleSpec::Box { center: *center, half_extents: [half_extents[0] * k, half_extents[1] * k, half_extents[2]], yaw_deg: *yaw_deg }
        }
        ObstacleSpec::Cylinder { center, radius, z_min, z_max } => ObstacleSpec::Cylinder { center: *center, radius: radius * k, z_min: *z_min, z_max: *z_max },
        ObstacleSpec::Ball { center, radius } => ObstacleSpec::Ball { center: *center, radius: radius * k },
        ObstacleSpec::Convex { points } => {
            let n = points.len() as Real;
            let (cx, cy) = (points.iter().map(|p| p[0]).sum::<Real>() / n, points.iter().map(|p| p[1]).sum::<Real>() / n);
            ObstacleSpec::Convex { points: points.iter().map(|p| [cx + (p[0] - cx) * k, cy + (p[1] - cy) * k, p[2]]).collect() }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::WorldKind;

    #[test]
    fn nothing_is_randomised_by_default() {
        let r = Randomisation::default();
        assert!(!r.is_active() && !r.touches_depth());
        let mut rng = Randomisation::episode_rng(3);
        assert_eq!(r.draw_takeoff(&mut rng), (0.0, 0.0, 0.0));
        assert_eq!(r.draw_goal_scale(&mut rng), 1.0);
        let camera = CameraConfig::default();
        let mut depth: Vec<Real> = (0..camera.width * camera.height).map(|i| (i % 25) as Real).collect();
        let before = depth.clone();
        r.corrupt_depth(&mut rng, &camera, &mut depth);
        assert_eq!(depth, before);
        let world = World::generate(WorldKind::Forest, 4);
        assert_eq!(ObstacleVariation::default().apply(world.clone(), 9), world);
    }

    #[test]
    fn depth_noise_is_relative_and_unbiased_and_keeps_no_return() {
        let camera = CameraConfig::default();
        let r = Randomisation { depth_noise: 0.05, ..Default::default() };
        let n = camera.width * camera.height;
        let mut rng = Randomisation::episode_rng(1);
        let (mut at_2, mut at_10) = (Vec::new(), Vec::new());
        for _ in 0..20 {
            let mut depth: Vec<Real> = (0..n)
                .map(|i| {
                    if i % 3 == 0 {
                        2.0
                    } else if i % 3 == 1 {
                        10.0
                    } else {
                        camera.max_range
                    }
                })
                .collect();
            r.corrupt_depth(&mut rng, &camera, &mut depth);
            for (i, d) in depth.iter().enumerate() {
                match i % 3 {
                    0 => at_2.push(*d),
                    1 => at_10.push(*d),
                    _ => assert_eq!(*d, camera.max_range, "a pixel with no return gets no depth"),
                }
            }
        }
        let stats = |v: &[Real], truth: Real| {
            let mean = v.iter().sum::<Real>() / v.len() as Real;
            let sd = (v.iter().map(|d| (d - mean).powi(2)).sum::<Real>() / v.len() as Real).sqrt();
            ((mean - truth) / truth, sd / truth)
        };
        let (bias_2, rel_sd_2) = stats(&at_2, 2.0);
        let (bias_10, rel_sd_10) = stats(&at_10, 10.0);
        for (bias, rel_sd) in [(bias_2, rel_sd_2), (bias_10, rel_sd_10)] {
            assert!(bias.abs() < 0.003, "bias {bias}");
            assert!((rel_sd - 0.05).abs() < 0.003, "relative σ {rel_sd}");
        }
    }

    #[test]
    fn dropout_makes_whole_patches_of_no_return_at_the_asked_rate() {
        let camera = CameraConfig::default();
        let r = Randomisation { depth_dropout: 0.2, ..Default::default() };
        let (w, h) = (camera.width, camera.height);
        let mut rng = Randomisation::episode_rng(2);
        let (mut holes, mut patches) = (0usize, 0usize);
        for _ in 0..50 {
            let mut depth = vec![5.0; w * h];
            r.corrupt_depth(&mut rng, &camera, &mut depth);
            for top in (0..h).step_by(HOLE_SIZE) {
                for left in (0..w).step_by(HOLE_SIZE) {
                    let patch: Vec<Real> = (top..top + HOLE_SIZE).flat_map(|row| depth[row * w + left..row * w + left + HOLE_SIZE].to_vec()).collect();
                    let empty = patch.iter().filter(|d| **d >= camera.max_range).count();
                    assert!(empty == 0 || empty == patch.len(), "a hole covers its whole patch");
                    holes += usize::from(empty > 0);
                    patches += 1;
                }
            }
        }
        let rate = holes as f64 / patches as f64;
        assert!((rate - 0.2).abs() < 0.02, "hole rate {rate}");
    }

    #[test]
    fn take_off_and_goal_draws_stay_in_their_ranges() {
        let r = Randomisation { takeoff_offset: 3.0, takeoff_altitude_spread: 1.0, goal_distance_spread: 0.25, ..Default::default() };
        assert!(r.validate(5.0).is_ok());
        for seed in 0..500 {
            let mut rng = Randomisation::episode_rng(seed);
            let (x, y, dz) = r.draw_takeoff(&mut rng);
            assert!(x.hypot(y) <= 3.0 && dz.abs() <= 1.0);
            let k = r.draw_goal_scale(&mut rng);
            assert!((0.75..=1.25).contains(&k));
        }
        let mut a = Randomisation::episode_rng(7);
        let mut b = Randomisation::episode_rng(7);
        assert_eq!(r.draw_takeoff(&mut a), r.draw_takeoff(&mut b), "same seed, same draw");
        for bad in [
            Randomisation { takeoff_offset: Randomisation::MAX_TAKEOFF_OFFSET + 0.1, ..Default::default() },
            Randomisation { depth_noise: -0.1, ..Default::default() },
            Randomisation { depth_dropout: Real::NAN, ..Default::default() },
            Randomisation { takeoff_altitude_spread: 4.0, ..Default::default() },
        ] {
            let e = bad.validate(5.0).unwrap_err();
            assert!(e.contains("must be within"), "{e}");
        }
    }

    #[test]
    fn obstacle_variation_is_deterministic_scales_thins_and_keeps_take_off_clear() {
        let v = ObstacleVariation { size_spread: 0.3, thinning: 0.5 };
        assert!(v.validate().is_ok());
        assert!(ObstacleVariation { size_spread: 0.6, thinning: 0.0 }.validate().is_err());
        for kind in WorldKind::ALL {
            let world = World::generate(kind, 5);
            // A variant never comes closer to take-off than the layout it varies.
            let clear = world.obstacles().iter().map(take_off_clearance).fold(CLEAR_RADIUS, Real::min);
            assert_eq!(v.apply(world.clone(), 11), v.apply(world.clone(), 11), "{kind:?}: same seed, same variant");
            let counts: Vec<usize> = (0..8).map(|seed| v.apply(world.clone(), seed).obstacles().len()).collect();
            assert!(counts.iter().all(|&c| c <= world.obstacles().len()), "{kind:?}: thinning adds nothing");
            assert!(counts.iter().any(|&c| c < world.obstacles().len()), "{kind:?}: some layout is thinned");
            for seed in 0..8 {
                for o in v.apply(world.clone(), seed).obstacles() {
                    assert!(take_off_clearance(o) >= clear - 1e-3, "{kind:?} seed {seed}: an obstacle in the take-off disc");
                }
            }
        }
        // Scaling alone keeps every obstacle and changes their widths by one factor per layout.
        let world = World::generate(WorldKind::Poles, 5);
        let sized = ObstacleVariation { size_spread: 0.3, thinning: 0.0 }.apply(world.clone(), 3);
        assert_eq!(sized.obstacles().len(), world.obstacles().len());
        // (Those near the take-off disc may keep their size.)
        let far = |o: &&Obstacle| o.footprint().0.hypot(o.footprint().1) > CLEAR_RADIUS + 2.0;
        let ratios: Vec<Real> =
            world.obstacles().iter().zip(sized.obstacles()).filter(|(a, _)| far(a)).map(|(a, b)| b.footprint().2 / a.footprint().2).collect();
        assert!(ratios.iter().all(|k| (k - ratios[0]).abs() < 1e-4 && (0.7..=1.3).contains(k)), "{:?}", &ratios[..4]);
    }
}
