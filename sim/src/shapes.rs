//! Obstacle shapes: what a scene file names, analytic ray casts for the depth camera, and the
//! matching parry3d shapes for collision.
//!
//! Every obstacle is convex. The camera uses closed-form ray intersections (slabs for boxes, a
//! quadratic plus caps for vertical cylinders, a quadratic for balls, plane clipping for convex
//! hulls): parry's generic GJK ray cast for cylinders is an order of magnitude slower.
//! Collisions use parry3d's exact shape casts, so the two paths are independent implementations
//! of the same geometry and a test checks that they agree.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use parry3d::shape::SharedShape;
use serde::{Deserialize, Serialize};

use crate::math::{Real, Vec3};

/// An obstacle as a scene file writes it (TOML or JSON, `type = "box" | "cylinder" | "ball" | "convex"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum ObstacleSpec {
    /// A box, rotated about the vertical axis by `yaw_deg`.
    Box {
        /// Centre, metres.
        center: [Real; 3],
        /// Half the size along each local axis, metres.
        half_extents: [Real; 3],
        /// Rotation about +z, degrees.
        #[serde(default)]
        yaw_deg: Real,
    },
    /// A vertical cylinder from `z_min` to `z_max`.
    Cylinder {
        /// Axis position (x, y), metres.
        center: [Real; 2],
        /// Radius, metres.
        radius: Real,
        /// Bottom, metres.
        z_min: Real,
        /// Top, metres.
        z_max: Real,
    },
    /// A sphere.
    Ball {
        /// Centre, metres.
        center: [Real; 3],
        /// Radius, metres.
        radius: Real,
    },
    /// The convex hull of a set of points (rocks, roofs).
    Convex {
        /// At least four points not in one plane, metres.
        points: Vec<[Real; 3]>,
    },
}

/// Why an obstacle cannot be built.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct ShapeError(pub String);

/// A half-space `normal · p <= offset` bounding a convex hull.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Plane {
    normal: Vec3,
    offset: Real,
}

/// The camera-side form of an obstacle, with everything a ray cast needs precomputed.
#[derive(Debug, Clone, PartialEq)]
enum Geometry {
    Box { center: Vec3, half: Vec3, cos: Real, sin: Real },
    Cylinder { cx: Real, cy: Real, radius: Real, z_min: Real, z_max: Real },
    Ball { center: Vec3, radius: Real },
    Convex { planes: Vec<Plane> },
}

/// A built obstacle: ray casts, bounds and a parry shape for collisions.
#[derive(Clone)]
pub struct Obstacle {
    spec: ObstacleSpec,
    geometry: Geometry,
    /// Horizontal bounding circle (centre x, centre y, radius): camera culling and broad phase.
    footprint: (Real, Real, Real),
    /// Vertical extent (bottom, top).
    z_range: (Real, Real),
    /// Collision shape and its pose.
    collider: (Isometry3<Real>, SharedShape),
    /// Vertices and triangles, for mesh export.
    mesh: Mesh,
}

impl std::fmt::Debug for Obstacle {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Obstacle").field("spec", &self.spec).finish()
    }
}

impl PartialEq for Obstacle {
    fn eq(&self, other: &Self) -> bool {
        self.spec == other.spec
    }
}

impl Obstacle {
    /// Builds an obstacle, checking that its dimensions make sense.
    pub fn new(spec: ObstacleSpec) -> Result<Self, ShapeError> {
        let finite = |v: &[Real]| v.iter().all(|x| x.is_finite());
        match &spec {
            ObstacleSpec::Box { center, half_extents, yaw_deg } => {
                if !finite(center) || !finite(half_extents) || !yaw_deg.is_finite() {
                    return Err(ShapeError("box: every number must be finite".into()));
                }
                if half_extents.iter().any(|h| *h <= 0.0) {
                    return Err(ShapeError(format!("box: half_extents must be positive, got {half_extents:?}")));
                }
                let c = Vec3::from(*center);
                let h = Vec3::from(*half_extents);
                let yaw = yaw_deg.to_radians();
                let (sin, cos) = yaw.sin_cos();
                let rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
                let pose = Isometry3::from_parts(Translation3::from(c), rotation);
                let corners: Vec<Point3<Real>> = (0..8)
                    .map(|i| {
                        let local = Vec3::new(if i & 1 == 0 { -h.x } else { h.x }, if i & 2 == 0 { -h.y } else { h.y }, if i & 4 == 0 { -h.z } else { h.z });
                        pose * Point3::from(local)
                    })
                    .collect();
                let radius = (h.x * h.x + h.y * h.y).sqrt();
                Ok(Obstacle {
                    geometry: Geometry::Box { center: c, half: h, cos, sin },
                    footprint: (c.x, c.y, radius),
                    z_range: (c.z - h.z, c.z + h.z),
                    collider: (pose, SharedShape::cuboid(h.x, h.y, h.z)),
                    mesh: hull_mesh(&corners)?,
                    spec,
                })
            }
            ObstacleSpec::Cylinder { center, radius, z_min, z_max } => {
                if !finite(center) || !radius.is_finite() || !z_min.is_finite() || !z_max.is_finite() {
                    return Err(ShapeError("cylinder: every number must be finite".into()));
                }
                if *radius <= 0.0 || z_max <= z_min {
                    return Err(ShapeError(format!("cylinder: needs radius > 0 and z_max > z_min, got radius {radius}, z {z_min}..{z_max}")));
                }
                let half_height = (z_max - z_min) / 2.0;
                // parry's cylinder stands on its local y axis: turn y onto z.
                let rotation = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f32::consts::FRAC_PI_2);
                let pose = Isometry3::from_parts(Translation3::new(center[0], center[1], z_min + half_height), rotation);
                let ring: Vec<Point3<Real>> = (0..24)
                    .flat_map(|i| {
                        let a = i as Real / 24.0 * std::f32::consts::TAU;
                        let (x, y) = (center[0] + radius * a.cos(), center[1] + radius * a.sin());
                        [Point3::new(x, y, *z_min), Point3::new(x, y, *z_max)]
                    })
                    .collect();
                Ok(Obstacle {
                    geometry: Geometry::Cylinder { cx: center[0], cy: center[1], radius: *radius, z_min: *z_min, z_max: *z_max },
                    footprint: (center[0], center[1], *radius),
                    z_range: (*z_min, *z_max),
                    collider: (pose, SharedShape::cylinder(half_height, *radius)),
                    mesh: hull_mesh(&ring)?,
                    spec,
                })
            }
            ObstacleSpec::Ball { center, radius } => {
                if !finite(center) || !radius.is_finite() || *radius <= 0.0 {
                    return Err(ShapeError(format!("ball: needs a finite centre and radius > 0, got radius {radius}")));
                }
                let c = Vec3::from(*center);
                let sphere: Vec<Point3<Real>> = (0..12)
                    .flat_map(|i| {
                        (0..7).map(move |j| {
                            let az = i as Real / 12.0 * std::f32::consts::TAU;
                            let el = (j as Real / 6.0 - 0.5) * std::f32::consts::PI;
                            Point3::from(c + Vec3::new(el.cos() * az.cos(), el.cos() * az.sin(), el.sin()) * *radius)
                        })
                    })
                    .collect();
                Ok(Obstacle {
                    geometry: Geometry::Ball { center: c, radius: *radius },
                    footprint: (c.x, c.y, *radius),
                    z_range: (c.z - radius, c.z + radius),
                    collider: (Isometry3::translation(c.x, c.y, c.z), SharedShape::ball(*radius)),
                    mesh: hull_mesh(&sphere)?,
                    spec,
                })
            }
            ObstacleSpec::Convex { points } => {
                if points.len() < 4 {
                    return Err(ShapeError(format!("convex: needs at least 4 points, got {}", points.len())));
                }
                if !points.iter().all(|p| finite(p)) {
                    return Err(ShapeError("convex: every coordinate must be finite".into()));
                }
                let pts: Vec<Point3<Real>> = points.iter().map(|p| Point3::from(*p)).collect();
                let (vertices, triangles) = hull_mesh(&pts)?;
                let planes = hull_planes(&vertices, &triangles);
                let shape = SharedShape::convex_hull(&pts).ok_or_else(|| ShapeError("convex: the points span no volume (all in one plane?)".into()))?;
                let (mut cx, mut cy) = (0.0, 0.0);
                for v in &vertices {
                    cx += v.x;
                    cy += v.y;
                }
                cx /= vertices.len() as Real;
                cy /= vertices.len() as Real;
                let radius = vertices.iter().map(|v| ((v.x - cx).powi(2) + (v.y - cy).powi(2)).sqrt()).fold(0.0, Real::max);
                let z_min = vertices.iter().map(|v| v.z).fold(Real::INFINITY, Real::min);
                let z_max = vertices.iter().map(|v| v.z).fold(Real::NEG_INFINITY, Real::max);
                Ok(Obstacle {
                    geometry: Geometry::Convex { planes },
                    footprint: (cx, cy, radius),
                    z_range: (z_min, z_max),
                    collider: (Isometry3::identity(), shape),
                    mesh: (vertices, triangles),
                    spec,
                })
            }
        }
    }

    /// The scene-file form this obstacle was built from.
    pub fn spec(&self) -> &ObstacleSpec {
        &self.spec
    }

    /// Horizontal bounding circle `(x, y, radius)`.
    pub fn footprint(&self) -> (Real, Real, Real) {
        self.footprint
    }

    /// Vertical extent `(bottom, top)`.
    pub fn z_range(&self) -> (Real, Real) {
        self.z_range
    }

    /// Pose and shape for parry3d queries.
    pub fn collider(&self) -> (&Isometry3<Real>, &SharedShape) {
        (&self.collider.0, &self.collider.1)
    }

    /// Exact distance from `point` to the obstacle's surface (0 inside).
    pub fn distance_to_point(&self, point: &Vec3) -> Real {
        self.collider.1.distance_to_point(&self.collider.0, &Point3::from(*point), true)
    }

    /// Triangle mesh (vertices, counter-clockwise triangles seen from outside).
    pub fn mesh(&self) -> (&[Point3<Real>], &[[u32; 3]]) {
        (&self.mesh.0, &self.mesh.1)
    }

    /// The smallest `t` in `[0, t_max)` at which `origin + t * dir` enters the obstacle, if any.
    /// `dir` need not be normalised: `t` is in units of `dir`. An origin inside gives `Some(0)`.
    #[inline]
    pub fn ray_entry(&self, origin: &Vec3, dir: &Vec3, t_max: Real) -> Option<Real> {
        let (t_in, t_out) = match &self.geometry {
            Geometry::Box { center, half, cos, sin } => {
                // Into the box frame: rotate by -yaw about z.
                let rel = origin - center;
                let o = Vec3::new(cos * rel.x + sin * rel.y, -sin * rel.x + cos * rel.y, rel.z);
                let d = Vec3::new(cos * dir.x + sin * dir.y, -sin * dir.x + cos * dir.y, dir.z);
                slab(&o, &d, half)?
            }
            Geometry::Cylinder { cx, cy, radius, z_min, z_max } => {
                let (ox, oy) = (origin.x - cx, origin.y - cy);
                let a = dir.x * dir.x + dir.y * dir.y;
                let (r0, r1) = if a <= Real::EPSILON {
                    if ox * ox + oy * oy > radius * radius {
                        return None;
                    }
                    (Real::NEG_INFINITY, Real::INFINITY)
                } else {
                    let b = ox * dir.x + oy * dir.y;
                    let c = ox * ox + oy * oy - radius * radius;
                    let disc = b * b - a * c;
                    if disc < 0.0 {
                        return None;
                    }
                    let s = disc.sqrt();
                    ((-b - s) / a, (-b + s) / a)
                };
                let (z0, z1) = interval_1d(origin.z, dir.z, *z_min, *z_max)?;
                (r0.max(z0), r1.min(z1))
            }
            Geometry::Ball { center, radius } => {
                let oc = origin - center;
                let a = dir.norm_squared();
                let b = oc.dot(dir);
                let c = oc.norm_squared() - radius * radius;
                let disc = b * b - a * c;
                if disc < 0.0 {
                    return None;
                }
                let s = disc.sqrt();
                ((-b - s) / a, (-b + s) / a)
            }
            Geometry::Convex { planes } => {
                let (mut t_in, mut t_out) = (Real::NEG_INFINITY, Real::INFINITY);
                for plane in planes {
                    let denom = plane.normal.dot(dir);
                    let dist = plane.offset - plane.normal.dot(origin);
                    if denom.abs() <= Real::EPSILON {
                        if dist < 0.0 {
                            return None;
                        }
                    } else {
                        let t = dist / denom;
                        if denom < 0.0 {
                            t_in = t_in.max(t);
                        } else {
                            t_out = t_out.min(t);
                        }
                        if t_in > t_out {
                            return None;
                        }
                    }
                }
                (t_in, t_out)
            }
        };
        if t_in > t_out || t_out < 0.0 {
            return None;
        }
        let t = t_in.max(0.0);
        (t < t_max).then_some(t)
    }
}

/// Ray–slab intersection in the box's frame; `None` when the ray misses.
#[inline]
fn slab(o: &Vec3, d: &Vec3, half: &Vec3) -> Option<(Real, Real)> {
    let (mut t0, mut t1) = (Real::NEG_INFINITY, Real::INFINITY);
    for i in 0..3 {
        let (a, b) = interval_1d(o[i], d[i], -half[i], half[i])?;
        t0 = t0.max(a);
        t1 = t1.min(b);
    }
    Some((t0, t1))
}

/// Where `o + t d` lies in `[lo, hi]` along one axis.
#[inline]
fn interval_1d(o: Real, d: Real, lo: Real, hi: Real) -> Option<(Real, Real)> {
    if d.abs() <= Real::EPSILON {
        return (lo..=hi).contains(&o).then_some((Real::NEG_INFINITY, Real::INFINITY));
    }
    let inv = 1.0 / d;
    let (a, b) = ((lo - o) * inv, (hi - o) * inv);
    Some(if a <= b { (a, b) } else { (b, a) })
}

/// Vertices and outward-facing triangles.
type Mesh = (Vec<Point3<Real>>, Vec<[u32; 3]>);

/// Convex hull of `points` as a triangle mesh.
fn hull_mesh(points: &[Point3<Real>]) -> Result<Mesh, ShapeError> {
    let (vertices, triangles) = parry3d::transformation::convex_hull(points);
    // Volume by the divergence theorem: six times the sum of signed tetrahedra from the origin.
    let volume: Real = triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| vertices[i as usize].coords);
            a.dot(&b.cross(&c)) / 6.0
        })
        .sum();
    if triangles.len() < 4 || volume.abs() < 1e-6 {
        return Err(ShapeError("the points span no volume (all in one plane?)".into()));
    }
    Ok((vertices, triangles))
}

/// Outward half-spaces of a convex hull's faces, coplanar triangles merged.
fn hull_planes(vertices: &[Point3<Real>], triangles: &[[u32; 3]]) -> Vec<Plane> {
    let mut planes: Vec<Plane> = Vec::new();
    for t in triangles {
        let [a, b, c] = t.map(|i| vertices[i as usize]);
        let n = (b - a).cross(&(c - a));
        let len = n.norm();
        if len <= 1e-9 {
            continue;
        }
        let normal = n / len;
        let offset = normal.dot(&a.coords);
        if !planes.iter().any(|p| p.normal.dot(&normal) > 0.9999 && (p.offset - offset).abs() < 1e-4) {
            planes.push(Plane { normal, offset });
        }
    }
    planes
}

#[cfg(test)]
mod tests {
    use approx::assert_relative_eq;
    use parry3d::query::Ray;

    use super::*;

    fn shapes() -> Vec<Obstacle> {
        [
            ObstacleSpec::Box { center: [5.0, 1.0, 2.0], half_extents: [1.0, 2.0, 2.0], yaw_deg: 30.0 },
            ObstacleSpec::Cylinder { center: [6.0, -2.0], radius: 0.8, z_min: 0.0, z_max: 4.0 },
            ObstacleSpec::Ball { center: [7.0, 0.0, 3.0], radius: 1.5 },
            ObstacleSpec::Convex { points: vec![[6.0, 0.0, 0.0], [8.0, 0.0, 0.0], [7.0, 2.0, 0.0], [7.0, 0.7, 3.0], [6.5, 0.5, 1.5]] },
        ]
        .into_iter()
        .map(|s| Obstacle::new(s).unwrap())
        .collect()
    }

    /// The analytic camera casts agree with parry3d's on every shape, over a fan of rays.
    #[test]
    fn analytic_ray_casts_match_parry() {
        let origin = Vec3::new(0.0, 0.3, 1.7);
        for shape in shapes() {
            let (pose, collider) = shape.collider();
            let mut hits = 0;
            for i in 0..60 {
                for j in 0..30 {
                    let az = (i as Real / 59.0 - 0.5) * 1.6;
                    let el = (j as Real / 29.0 - 0.5) * 1.2;
                    let dir = Vec3::new(az.cos(), az.sin(), el.tan());
                    let ours = shape.ray_entry(&origin, &dir, 100.0);
                    let theirs = collider.cast_ray(pose, &Ray::new(Point3::from(origin), dir), 100.0, true);
                    match (ours, theirs) {
                        (Some(a), Some(b)) => {
                            hits += 1;
                            assert_relative_eq!(a, b, epsilon = 2e-3, max_relative = 2e-3);
                        }
                        (None, None) => {}
                        // Grazing rays may differ by an epsilon: accept only when parry's hit is tangent.
                        (a, b) => panic!("{:?}: ray {i},{j} ours {a:?} parry {b:?}", shape.spec()),
                    }
                }
            }
            assert!(hits > 20, "{:?} was hit by only {hits} rays", shape.spec());
        }
    }

    #[test]
    fn origin_inside_gives_zero() {
        let ball = Obstacle::new(ObstacleSpec::Ball { center: [0.0, 0.0, 0.0], radius: 1.0 }).unwrap();
        assert_eq!(ball.ray_entry(&Vec3::zeros(), &Vec3::x(), 10.0), Some(0.0));
        assert_eq!(ball.ray_entry(&Vec3::new(5.0, 0.0, 0.0), &Vec3::x(), 10.0), None, "behind the ray");
    }

    #[test]
    fn bad_dimensions_are_named() {
        let err = Obstacle::new(ObstacleSpec::Cylinder { center: [0.0, 0.0], radius: -1.0, z_min: 0.0, z_max: 1.0 }).unwrap_err();
        assert!(err.0.contains("radius"), "{err}");
        let flat = ObstacleSpec::Convex { points: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]] };
        assert!(Obstacle::new(flat).unwrap_err().0.contains("volume"));
        let nan = ObstacleSpec::Box { center: [0.0, Real::NAN, 0.0], half_extents: [1.0; 3], yaw_deg: 0.0 };
        assert!(Obstacle::new(nan).unwrap_err().0.contains("finite"));
    }
}
