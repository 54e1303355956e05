//! The forward depth camera: 100 × 80 pixels, 90° horizontal field of view, 20 m range.
//!
//! Depth is planar (distance along the optical axis, as depth cameras and AirSim's
//! `DepthPlanar` report it), rendered by casting one ray per pixel centre against the ground
//! plane and the obstacles.
//!
//! Why it is fast: the camera is level (the vehicle is a kinematic multirotor; the camera does
//! not pitch or roll), so every pixel of an image column lies in one vertical plane. Per frame
//! the renderer culls obstacles to the view wedge; per column it intersects that plane's
//! horizontal ray with the obstacles' bounding circles, which gives each candidate an entry
//! distance and the band of rows it can occupy; per pixel it tests only those candidates, nearest
//! first, and stops as soon as the next candidate starts beyond the current hit. The per-pixel
//! test is the exact analytic ray cast of [`Obstacle::ray_entry`].

use crate::math::{Real, Vec3};
use crate::shapes::Obstacle;

/// Camera intrinsics and range.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraConfig {
    /// Image width, pixels.
    pub width: usize,
    /// Image height, pixels.
    pub height: usize,
    /// Horizontal field of view, degrees.
    pub hfov_deg: Real,
    /// Depth at and beyond which a pixel reads "nothing" (0), metres.
    pub max_range: Real,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig { width: crate::DEPTH_WIDTH, height: crate::DEPTH_HEIGHT, hfov_deg: 90.0, max_range: 20.0 }
    }
}

/// A candidate obstacle for one image column.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    /// Depth at which the column's plane enters the obstacle's bounding cylinder.
    t_enter: Real,
    index: u32,
    first_row: u16,
    last_row: u16,
}

/// A level pinhole depth camera with reusable scratch buffers.
#[derive(Debug, Clone)]
pub struct DepthCamera {
    config: CameraConfig,
    /// Horizontal image-plane coordinate of each column centre at unit depth (tan of its azimuth).
    xs: Vec<Real>,
    /// Vertical image-plane coordinate of each row centre at unit depth (+ = up).
    ys: Vec<Real>,
    /// Focal length, pixels.
    focal: Real,
    visible: Vec<u32>,
    candidates: Vec<Candidate>,
}

impl DepthCamera {
    /// A camera with `config`'s intrinsics.
    pub fn new(config: CameraConfig) -> Self {
        let focal = (config.width as Real / 2.0) / (config.hfov_deg.to_radians() / 2.0).tan();
        let cx = config.width as Real / 2.0;
        let cy = config.height as Real / 2.0;
        DepthCamera {
            xs: (0..config.width).map(|u| (u as Real + 0.5 - cx) / focal).collect(),
            ys: (0..config.height).map(|v| (cy - (v as Real + 0.5)) / focal).collect(),
            focal,
            config,
            visible: Vec::new(),
            candidates: Vec::new(),
        }
    }

    /// The intrinsics.
    pub fn config(&self) -> &CameraConfig {
        &self.config
    }

    /// Direction of pixel `(u, v)` for a camera at `yaw`, scaled so its forward component is 1
    /// (a point at depth `d` is `eye + d * dir`).
    pub fn pixel_direction(&self, yaw: Real, u: usize, v: usize) -> Vec3 {
        let (s, c) = yaw.sin_cos();
        let (x, y) = (self.xs[u], self.ys[v]);
        Vec3::new(c + x * s, s - x * c, y)
    }

    /// Renders planar depth in metres into `out` (row-major, `width * height`); pixels that see
    /// nothing within range read `max_range`.
    pub fn render(&mut self, obstacles: &[Obstacle], eye: &Vec3, yaw: Real, out: &mut [Real]) {
        let CameraConfig { width, height, max_range, .. } = self.config;
        assert_eq!(out.len(), width * height, "depth buffer has the wrong size");
        let (sin, cos) = yaw.sin_cos();
        let forward = (cos, sin);
        let right = (sin, -cos);
        let half_fov = (self.config.hfov_deg.to_radians() / 2.0).min(std::f32::consts::FRAC_PI_2);
        // Farthest horizontal distance a pixel can reach: max_range at the edge column.
        let reach = max_range * (1.0 + self.xs[0] * self.xs[0]).sqrt();

        self.visible.clear();
        for (i, o) in obstacles.iter().enumerate() {
            let (cx, cy, r) = o.footprint();
            let (dx, dy) = (cx - eye.x, cy - eye.y);
            let dist = (dx * dx + dy * dy).sqrt();
            if dist - r > reach {
                continue;
            }
            if dist > r {
                let along = dx * forward.0 + dy * forward.1;
                let across = dx * right.0 + dy * right.1;
                let off_axis = across.atan2(along).abs();
                if off_axis > half_fov + (r / dist).asin() {
                    continue;
                }
            }
            self.visible.push(i as u32);
        }

        let last_row = (height - 1) as i32;
        let cy_px = height as Real / 2.0;
        for u in 0..width {
            let x = self.xs[u];
            let h = (forward.0 + x * right.0, forward.1 + x * right.1);
            let a = h.0 * h.0 + h.1 * h.1;
            self.candidates.clear();
            for &i in &self.visible {
                let o = &obstacles[i as usize];
                let (cx, cy, r) = o.footprint();
                let (ox, oy) = (eye.x - cx, eye.y - cy);
                let b = h.0 * ox + h.1 * oy;
                let c = ox * ox + oy * oy - r * r;
                let disc = b * b - a * c;
                if disc < 0.0 {
                    continue;
                }
                let root = disc.sqrt();
                let t1 = (-b + root) / a;
                if t1 < 0.0 {
                    continue;
                }
                let t0 = ((-b - root) / a).max(0.0);
                if t0 >= max_range {
                    continue;
                }
                // Rows whose ray can be inside the obstacle's height band somewhere in [t0, t1].
                let (z_lo, z_hi) = o.z_range();
                let t1 = t1.min(max_range);
                let (first_row, last) = if t0 < 1e-3 {
                    (0, last_row)
                } else {
                    let y_hi = ((z_hi - eye.z) / t0).max((z_hi - eye.z) / t1);
                    let y_lo = ((z_lo - eye.z) / t0).min((z_lo - eye.z) / t1);
                    let first = (cy_px - y_hi * self.focal - 0.5).floor() as i32 - 1;
                    let last = (cy_px - y_lo * self.focal - 0.5).ceil() as i32 + 1;
                    (first.clamp(0, last_row + 1), last.clamp(-1, last_row))
                };
                if first_row > last {
                    continue;
                }
                self.candidates.push(Candidate { t_enter: t0, index: i, first_row: first_row as u16, last_row: last as u16 });
            }
            self.candidates.sort_unstable_by(|p, q| p.t_enter.total_cmp(&q.t_enter));

            for v in 0..height {
                let y = self.ys[v];
                let dir = Vec3::new(h.0, h.1, y);
                let mut best = if y < 0.0 { (eye.z / -y).min(max_range) } else { max_range };
                for cand in &self.candidates {
                    if cand.t_enter >= best {
                        break;
                    }
                    if (v as u16) < cand.first_row || (v as u16) > cand.last_row {
                        continue;
                    }
                    if let Some(t) = obstacles[cand.index as usize].ray_entry(eye, &dir, best) {
                        best = t;
                    }
                }
                out[v * width + u] = best;
            }
        }
    }

    /// Encodes metric depth as the observation's u8: 255 = nearest, 0 = at or beyond max range.
    pub fn encode(&self, depth_m: &[Real], out: &mut [u8]) {
        let max = self.config.max_range;
        for (o, &d) in out.iter_mut().zip(depth_m) {
            *o = if d >= max { 0 } else { ((1.0 - d / max) * 255.0).round().clamp(1.0, 255.0) as u8 };
        }
    }

    /// Metric depth a u8 pixel stands for; `None` for 0 (nothing within range).
    pub fn decode(&self, pixel: u8) -> Option<Real> {
        (pixel > 0).then(|| (1.0 - pixel as Real / 255.0) * self.config.max_range)
    }
}

#[cfg(test)]
mod tests {
    use approx::assert_relative_eq;

    use super::*;
    use crate::shapes::ObstacleSpec;

    fn wall(x: Real, thickness: Real) -> Obstacle {
        Obstacle::new(ObstacleSpec::Box { center: [x + thickness / 2.0, 0.0, 10.0], half_extents: [thickness / 2.0, 60.0, 10.0], yaw_deg: 0.0 }).unwrap()
    }

    /// A wall facing the camera at distance D reads D in every pixel (planar depth).
    #[test]
    fn wall_at_known_distance_matches_analytic_depth() {
        let mut cam = DepthCamera::new(CameraConfig::default());
        let eye = Vec3::new(0.0, 0.0, 5.0);
        let n = cam.config().width * cam.config().height;
        for d in [4.0, 8.0, 12.5, 17.0] {
            let mut depth = vec![0.0; n];
            cam.render(&[wall(d, 0.2)], &eye, 0.0, &mut depth);
            let mut encoded = vec![0u8; n];
            cam.encode(&depth, &mut encoded);
            for (v, row) in depth.chunks(cam.config().width).enumerate() {
                for (u, &m) in row.iter().enumerate() {
                    // Rows below the horizon see the ground first where it is nearer than the wall.
                    let ground = eye.z / -cam.ys[v];
                    let expected = if cam.ys[v] < 0.0 { d.min(ground) } else { d };
                    assert_relative_eq!(m, expected, max_relative = 1e-4);
                    if expected > 5.0 {
                        let decoded = cam.decode(encoded[v * cam.config().width + u]).unwrap();
                        assert!((decoded - expected).abs() / expected < 0.01, "u8 depth {decoded} vs {expected}");
                    }
                }
            }
        }
    }

    /// Turning the camera turns the image: a wall to the left (+y) fills the frame at yaw 90°.
    #[test]
    fn yaw_rotates_the_view() {
        let mut cam = DepthCamera::new(CameraConfig::default());
        let left_wall = Obstacle::new(ObstacleSpec::Box { center: [0.0, 6.1, 5.0], half_extents: [60.0, 0.1, 10.0], yaw_deg: 0.0 }).unwrap();
        let mut depth = vec![0.0; 8000];
        cam.render(std::slice::from_ref(&left_wall), &Vec3::new(0.0, 0.0, 5.0), std::f32::consts::FRAC_PI_2, &mut depth);
        assert_relative_eq!(depth[40 * 100 + 50], 6.0, max_relative = 1e-4);
        cam.render(std::slice::from_ref(&left_wall), &Vec3::new(0.0, 0.0, 5.0), -std::f32::consts::FRAC_PI_2, &mut depth);
        assert_eq!(depth[10 * 100 + 50], 20.0, "looking away sees sky");
    }

    /// The column-culled renderer gives the same image as testing every obstacle for every pixel.
    #[test]
    fn culling_changes_nothing() {
        let world = crate::world::World::generate(crate::world::WorldKind::World1, 3);
        let mut cam = DepthCamera::new(CameraConfig::default());
        for (i, yaw) in [0.0, 1.0, 2.5, -2.0].into_iter().enumerate() {
            let eye = Vec3::new(i as Real * 7.0 - 10.0, 3.0 - i as Real * 4.0, 2.0 + i as Real * 2.0);
            let mut fast = vec![0.0; 8000];
            cam.render(world.obstacles(), &eye, yaw, &mut fast);
            for v in 0..80 {
                for u in 0..100 {
                    let dir = cam.pixel_direction(yaw, u, v);
                    let mut best = if dir.z < 0.0 { (eye.z / -dir.z).min(20.0) } else { 20.0 };
                    for o in world.obstacles() {
                        if let Some(t) = o.ray_entry(&eye, &dir, best) {
                            best = t;
                        }
                    }
                    assert_eq!(fast[v * 100 + u], best, "pixel ({u}, {v}) at pose {i}");
                }
            }
        }
    }
}
