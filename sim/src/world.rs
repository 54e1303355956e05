//! Worlds: obstacles plus where goals lie. Generated from a seed, or loaded from a scene file.
//!
//! The first four built-in worlds follow the paper's evaluation environments; the other three
//! stand above the 15 m ceiling, so that climbing over everything solves none of them:
//!
//! | world | obstacles | goals |
//! |---|---|---|
//! | `world1` | boxes and cylinders of mixed heights, some low enough to fly over | circle, r = 40 m |
//! | `world2` | `world1` plus a tall building (taller than the 15 m ceiling) | circle, r = 40 m |
//! | `rocks` | irregular convex rocks | circle, r = 60 m |
//! | `neighborhood` | houses with roofs, trees, garden fences | 10 fixed goals |
//! | `forest` | a dense stand of tall trunks (18–30 m), some with low branches | circle, r = 40 m |
//! | `walls` | three rings of long, thin, tall walls (17–25 m) with gaps that do not line up | circle, r = 40 m |
//! | `poles` | thin masts (6–18 cm radius, a pixel or two of the depth image at 10 m), most above the ceiling | circle, r = 40 m |
//!
//! A world's layout is a function of its kind and a layout seed; the same kind makes as many
//! layouts as there are seeds, which is what training on a pool of layouts draws from.
//!
//! Every world keeps a clear disc around the take-off point. A scene file is the same data as
//! TOML or JSON (see [`SceneFile`]); `td3fd export-scene` writes one to start from.

use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::math::Real;
use crate::shapes::{Obstacle, ObstacleSpec};

/// No obstacle comes closer than this to the take-off point (horizontal), metres.
pub const CLEAR_RADIUS: Real = 6.0;

/// The built-in worlds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WorldKind {
    /// The training world.
    World1,
    /// World1 with a tall building that cannot be flown over.
    World2,
    /// Rock field, goals at 60 m.
    Rocks,
    /// Houses, trees and fences; 10 fixed goals.
    Neighborhood,
    /// Tall trunks, above the ceiling.
    Forest,
    /// Long tall walls with gaps.
    Walls,
    /// Thin masts, mostly above the ceiling.
    Poles,
}

impl WorldKind {
    /// Every built-in world: the paper's four, then the three that stand above the ceiling.
    pub const ALL: [WorldKind; 7] =
        [WorldKind::World1, WorldKind::World2, WorldKind::Rocks, WorldKind::Neighborhood, WorldKind::Forest, WorldKind::Walls, WorldKind::Poles];

    /// The paper's evaluation worlds, in its order.
    pub const PAPER: [WorldKind; 4] = [WorldKind::World1, WorldKind::World2, WorldKind::Rocks, WorldKind::Neighborhood];

    /// The name used on the command line and in files.
    pub fn name(self) -> &'static str {
        match self {
            WorldKind::World1 => "world1",
            WorldKind::World2 => "world2",
            WorldKind::Rocks => "rocks",
            WorldKind::Neighborhood => "neighborhood",
            WorldKind::Forest => "forest",
            WorldKind::Walls => "walls",
            WorldKind::Poles => "poles",
        }
    }

    /// Every name, comma-separated (for error messages and help).
    pub fn names() -> String {
        WorldKind::ALL.map(WorldKind::name).join(", ")
    }
}

impl std::str::FromStr for WorldKind {
    type Err = WorldError;

    fn from_str(s: &str) -> Result<Self, WorldError> {
        WorldKind::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| WorldError::Invalid(format!("unknown world {s:?} (expected one of {})", WorldKind::names())))
    }
}

/// Where episode goals are placed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum GoalSpec {
    /// On a circle around the take-off point at take-off altitude, at a random bearing.
    Circle {
        /// Circle radius, metres.
        radius: Real,
    },
    /// One of a fixed list of points, chosen at random.
    Fixed {
        /// Goal positions `[x, y, z]`, metres.
        points: Vec<[Real; 3]>,
    },
}

/// A world as a file: `name`, `goals`, and `[[obstacles]]`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SceneFile {
    /// Scene format version; this build reads 1.
    pub format_version: u32,
    /// Display name.
    pub name: String,
    /// Goal placement.
    pub goals: GoalSpec,
    /// Every obstacle, in the scene file's units (metres, radians).
    pub obstacles: Vec<ObstacleSpec>,
}

/// The scene format version this build writes and reads.
pub const SCENE_FORMAT_VERSION: u32 = 1;

/// Why a world could not be built or loaded.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// What went wrong.
        source: std::io::Error,
    },
    /// The file is not valid TOML/JSON for a scene.
    #[error("{path}: {message}")]
    Parse {
        /// The file.
        path: String,
        /// The parser's message (it names the line and the field).
        message: String,
    },
    /// The scene parsed but describes something impossible.
    #[error("{0}")]
    Invalid(String),
}

/// A world ready to simulate.
#[derive(Debug, Clone, PartialEq)]
pub struct World {
    name: String,
    goals: GoalSpec,
    obstacles: Vec<Obstacle>,
}

impl World {
    /// Builds a world from its parts, validating every obstacle and goal.
    pub fn from_scene(scene: SceneFile) -> Result<Self, WorldError> {
        if scene.format_version != SCENE_FORMAT_VERSION {
            return Err(WorldError::Invalid(format!("format_version {} is not supported (this build reads {SCENE_FORMAT_VERSION})", scene.format_version)));
        }
        match &scene.goals {
            GoalSpec::Circle { radius } if !(radius.is_finite() && *radius > 2.0) => {
                return Err(WorldError::Invalid(format!("goals.radius must be a finite number above 2 m, got {radius}")));
            }
            GoalSpec::Fixed { points } if points.is_empty() => {
                return Err(WorldError::Invalid("goals.points is empty".into()));
            }
            GoalSpec::Fixed { points } => {
                if let Some((i, p)) = points.iter().enumerate().find(|(_, p)| !p.iter().all(|x| x.is_finite()) || p[2] <= 0.5) {
                    return Err(WorldError::Invalid(format!("goals.points[{i}] = {p:?} must be finite and above the ground")));
                }
            }
            GoalSpec::Circle { .. } => {}
        }
        let obstacles = scene
            .obstacles
            .into_iter()
            .enumerate()
            .map(|(i, spec)| Obstacle::new(spec).map_err(|e| WorldError::Invalid(format!("obstacles[{i}]: {e}"))))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(World { name: scene.name, goals: scene.goals, obstacles })
    }

    /// The scene-file form of this world.
    pub fn to_scene(&self) -> SceneFile {
        SceneFile {
            format_version: SCENE_FORMAT_VERSION,
            name: self.name.clone(),
            goals: self.goals.clone(),
            obstacles: self.obstacles.iter().map(|o| o.spec().clone()).collect(),
        }
    }

    /// Loads a scene file; `.json` is JSON, anything else TOML.
    pub fn load(path: &Path) -> Result<Self, WorldError> {
        let shown = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| WorldError::Io { path: shown.clone(), source })?;
        let scene: SceneFile = if path.extension().is_some_and(|e| e == "json") {
            serde_json::from_str(&text).map_err(|e| WorldError::Parse { path: shown.clone(), message: e.to_string() })?
        } else {
            toml::from_str(&text).map_err(|e| WorldError::Parse { path: shown.clone(), message: e.to_string() })?
        };
        World::from_scene(scene).map_err(|e| match e {
            WorldError::Invalid(m) => WorldError::Invalid(format!("{shown}: {m}")),
            other => other,
        })
    }

    /// Writes the scene file; `.json` is JSON, anything else TOML.
    pub fn save(&self, path: &Path) -> Result<(), WorldError> {
        let shown = path.display().to_string();
        let scene = self.to_scene();
        let text = if path.extension().is_some_and(|e| e == "json") {
            serde_json::to_string_pretty(&scene).map_err(|e| WorldError::Parse { path: shown.clone(), message: e.to_string() })?
        } else {
            toml::to_string(&scene).map_err(|e| WorldError::Parse { path: shown.clone(), message: e.to_string() })?
        };
        std::fs::write(path, text).map_err(|source| WorldError::Io { path: shown, source })
    }

    /// The built-in world `kind`, generated deterministically from `seed`.
    pub fn generate(kind: WorldKind, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (kind as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15));
        let (goals, obstacles) = match kind {
            WorldKind::World1 => (GoalSpec::Circle { radius: 40.0 }, field_of_blocks(&mut rng)),
            WorldKind::World2 => {
                let mut obstacles = field_of_blocks(&mut rng);
                let building = tall_building(&mut rng);
                obstacles.retain(|o| !overlaps(o, &building, 1.5));
                obstacles.push(building);
                (GoalSpec::Circle { radius: 40.0 }, obstacles)
            }
            WorldKind::Rocks => (GoalSpec::Circle { radius: 60.0 }, rock_field(&mut rng)),
            WorldKind::Neighborhood => neighborhood(&mut rng),
            WorldKind::Forest => (GoalSpec::Circle { radius: 40.0 }, tall_forest(&mut rng)),
            WorldKind::Walls => (GoalSpec::Circle { radius: 40.0 }, walls_with_gaps(&mut rng)),
            WorldKind::Poles => (GoalSpec::Circle { radius: 40.0 }, thin_poles(&mut rng)),
        };
        let scene = SceneFile {
            format_version: SCENE_FORMAT_VERSION,
            name: kind.name().into(),
            goals,
            obstacles: obstacles.iter().map(|o| o.spec().clone()).collect(),
        };
        World::from_scene(scene).expect("generated worlds are valid")
    }

    /// Display name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Goal placement.
    pub fn goals(&self) -> &GoalSpec {
        &self.goals
    }

    /// Every obstacle with its collision shape, as the camera and the collision checks see them.
    pub fn obstacles(&self) -> &[Obstacle] {
        &self.obstacles
    }

    /// Writes the world as a Wavefront OBJ triangle mesh (obstacles and a ground square).
    pub fn write_obj(&self, out: &mut impl std::io::Write) -> std::io::Result<()> {
        writeln!(out, "# td3fd world {:?}: {} obstacles, z up, metres", self.name, self.obstacles.len())?;
        let extent = self.extent() + 10.0;
        writeln!(out, "o ground")?;
        for (x, y) in [(-extent, -extent), (extent, -extent), (extent, extent), (-extent, extent)] {
            writeln!(out, "v {x} {y} 0")?;
        }
        writeln!(out, "f 1 2 3\nf 1 3 4")?;
        let mut base = 5;
        for (i, o) in self.obstacles.iter().enumerate() {
            let (vertices, triangles) = o.mesh();
            writeln!(out, "o obstacle_{i}")?;
            for v in vertices {
                writeln!(out, "v {} {} {}", v.x, v.y, v.z)?;
            }
            for t in triangles {
                writeln!(out, "f {} {} {}", base + t[0], base + t[1], base + t[2])?;
            }
            base += vertices.len() as u32;
        }
        Ok(())
    }

    /// Horizontal radius that holds every goal and obstacle.
    pub fn extent(&self) -> Real {
        let goals = match &self.goals {
            GoalSpec::Circle { radius } => *radius,
            GoalSpec::Fixed { points } => points.iter().map(|p| p[0].hypot(p[1])).fold(0.0, Real::max),
        };
        self.obstacles
            .iter()
            .map(|o| {
                let (x, y, r) = o.footprint();
                x.hypot(y) + r
            })
            .fold(goals, Real::max)
    }
}

/// Horizontal distance from the vertical line through the take-off point (0 to 30 m up) to
/// `obstacle`: at least [`CLEAR_RADIUS`] for every obstacle of a built-in world.
pub fn take_off_clearance(obstacle: &Obstacle) -> Real {
    let mast = parry3d::shape::Segment::new(nalgebra::Point3::new(0.0, 0.0, 0.0), nalgebra::Point3::new(0.0, 0.0, 30.0));
    let (pose, shape) = obstacle.collider();
    parry3d::query::distance(&nalgebra::Isometry3::identity(), &mast, pose, shape.as_ref()).unwrap_or(0.0)
}

/// True when two obstacles' footprints come within `margin` of each other.
fn overlaps(a: &Obstacle, b: &Obstacle, margin: Real) -> bool {
    let (ax, ay, ar) = a.footprint();
    let (bx, by, br) = b.footprint();
    (ax - bx).hypot(ay - by) < ar + br + margin
}

/// A uniformly random point in the annulus `[r_min, r_max]` around the take-off point.
fn point_in_annulus(rng: &mut ChaCha8Rng, r_min: Real, r_max: Real) -> (Real, Real) {
    let r = (rng.gen_range(r_min * r_min..r_max * r_max)).sqrt();
    let a = rng.gen_range(0.0..std::f32::consts::TAU);
    (r * a.cos(), r * a.sin())
}

/// Places obstacles made by `make` until `count` fit without overlapping (or attempts run out).
fn scatter(rng: &mut ChaCha8Rng, count: usize, gap: Real, mut make: impl FnMut(&mut ChaCha8Rng) -> Obstacle) -> Vec<Obstacle> {
    let mut placed: Vec<Obstacle> = Vec::with_capacity(count);
    let mut attempts = 0;
    while placed.len() < count && attempts < count * 50 {
        attempts += 1;
        let o = make(rng);
        let (x, y, r) = o.footprint();
        if x.hypot(y) - r < CLEAR_RADIUS || placed.iter().any(|p| overlaps(p, &o, gap)) {
            continue;
        }
        placed.push(o);
    }
    placed
}

/// world1: boxes and cylinders; about a third low (≤ 3.5 m, flown over at the 5 m take-off
/// altitude), the rest 7–12 m (below the 15 m ceiling, so a climb clears everything).
fn field_of_blocks(rng: &mut ChaCha8Rng) -> Vec<Obstacle> {
    scatter(rng, 170, 2.5, |rng| {
        let (x, y) = point_in_annulus(rng, CLEAR_RADIUS, 52.0);
        let height = if rng.gen_bool(0.3) { rng.gen_range(1.5..3.5) } else { rng.gen_range(7.0..12.0) };
        let spec = if rng.gen_bool(0.5) {
            ObstacleSpec::Box {
                center: [x, y, height / 2.0],
                half_extents: [rng.gen_range(0.5..2.2), rng.gen_range(0.5..2.2), height / 2.0],
                yaw_deg: rng.gen_range(0.0..180.0),
            }
        } else {
            ObstacleSpec::Cylinder { center: [x, y], radius: rng.gen_range(0.4..1.6), z_min: 0.0, z_max: height }
        };
        Obstacle::new(spec).expect("generated dimensions are valid")
    })
}

/// world2's building: 50 m × 10 m × 22 m, its long side facing the take-off point at 15 m.
fn tall_building(rng: &mut ChaCha8Rng) -> Obstacle {
    let bearing: Real = rng.gen_range(0.0..360.0);
    let (s, c) = bearing.to_radians().sin_cos();
    Obstacle::new(ObstacleSpec::Box { center: [20.0 * c, 20.0 * s, 11.0], half_extents: [5.0, 25.0, 11.0], yaw_deg: bearing })
        .expect("building dimensions are valid")
}

/// rocks: convex hulls of jittered points on an ellipsoid, half of them taller than flight altitude.
fn rock_field(rng: &mut ChaCha8Rng) -> Vec<Obstacle> {
    scatter(rng, 210, 3.0, |rng| {
        let (x, y) = point_in_annulus(rng, CLEAR_RADIUS + 1.0, 72.0);
        let rx = rng.gen_range(1.0..3.5);
        let ry = rng.gen_range(1.0..3.5);
        let height = if rng.gen_bool(0.35) { rng.gen_range(1.0..3.5) } else { rng.gen_range(6.0..12.0) };
        let mut points: Vec<[Real; 3]> = (0..14)
            .map(|i| {
                let a = i as Real / 14.0 * std::f32::consts::TAU + rng.gen_range(-0.2..0.2);
                let lift = if i % 2 == 0 { 0.0 } else { rng.gen_range(0.3..1.0) * height };
                let shrink = 1.0 - 0.6 * lift / height;
                let jitter = rng.gen_range(0.75..1.0);
                [x + rx * shrink * jitter * a.cos(), y + ry * shrink * jitter * a.sin(), lift]
            })
            .collect();
        points.push([x + rng.gen_range(-0.3..0.3) * rx, y + rng.gen_range(-0.3..0.3) * ry, height]);
        Obstacle::new(ObstacleSpec::Convex { points }).expect("rock hull spans a volume")
    })
}

/// forest: trunks of 0.25–0.7 m radius, 18–30 m tall (above the 15 m ceiling); a quarter carry
/// a crown at 7–12 m whose branches reach 1.5–3 m out, so that the way between trunks also
/// changes with altitude.
fn tall_forest(rng: &mut ChaCha8Rng) -> Vec<Obstacle> {
    let trunks = scatter(rng, 320, 2.2, |rng| {
        let (x, y) = point_in_annulus(rng, CLEAR_RADIUS + 1.0, 52.0);
        let spec = ObstacleSpec::Cylinder { center: [x, y], radius: rng.gen_range(0.25..0.7), z_min: 0.0, z_max: rng.gen_range(18.0..30.0) };
        Obstacle::new(spec).expect("generated dimensions are valid")
    });
    let mut obstacles = Vec::with_capacity(trunks.len() * 5 / 4);
    for trunk in trunks {
        let (x, y, _) = trunk.footprint();
        if rng.gen_bool(0.25) {
            let (z, reach) = (rng.gen_range(7.0..12.0), rng.gen_range(1.5..3.0));
            // A crown must not reach into the take-off disc.
            if x.hypot(y) - reach >= CLEAR_RADIUS {
                obstacles.push(Obstacle::new(ObstacleSpec::Ball { center: [x, y, z], radius: reach }).expect("crown is valid"));
            }
        }
        obstacles.push(trunk);
    }
    obstacles
}

/// walls: three rings of long, thin, tall walls (17–25 m, above the ceiling) at about 14, 24
/// and 34 m from take-off, each ring straight segments 9–20 m long with 4–7 m gaps between
/// them at random places, so that the way out runs through gaps that do not line up.
fn walls_with_gaps(rng: &mut ChaCha8Rng) -> Vec<Obstacle> {
    let mut obstacles = Vec::new();
    for ring in [14.0, 24.0, 34.0] {
        let radius: Real = ring + rng.gen_range(-1.5..1.5);
        let mut angle: Real = rng.gen_range(0.0..std::f32::consts::TAU);
        let end = angle + std::f32::consts::TAU;
        loop {
            let (wall, gap) = (rng.gen_range(9.0..20.0) / radius, rng.gen_range(4.0..7.0) / radius);
            // The last wall stops a gap short of the first.
            let wall = wall.min(end - angle - gap);
            if wall < 3.0 / radius {
                break;
            }
            let middle = angle + wall / 2.0;
            let (s, c) = middle.sin_cos();
            let (length, height) = (2.0 * radius * (wall / 2.0).sin(), rng.gen_range(17.0..25.0));
            let spec = ObstacleSpec::Box {
                center: [radius * c, radius * s, height / 2.0],
                half_extents: [rng.gen_range(0.15..0.4), length / 2.0, height / 2.0],
                yaw_deg: middle.to_degrees(),
            };
            obstacles.push(Obstacle::new(spec).expect("generated dimensions are valid"));
            angle += wall + gap;
        }
    }
    obstacles
}

/// poles: masts of 6–18 cm radius (at 10 m a pole spans one or two of the camera's 0.9°
/// columns), 85 % of them 16–25 m tall (above the ceiling), the rest 6–12 m.
fn thin_poles(rng: &mut ChaCha8Rng) -> Vec<Obstacle> {
    scatter(rng, 480, 1.6, |rng| {
        let (x, y) = point_in_annulus(rng, CLEAR_RADIUS, 50.0);
        let height = if rng.gen_bool(0.85) { rng.gen_range(16.0..25.0) } else { rng.gen_range(6.0..12.0) };
        let spec = ObstacleSpec::Cylinder { center: [x, y], radius: rng.gen_range(0.06..0.18), z_min: 0.0, z_max: height };
        Obstacle::new(spec).expect("generated dimensions are valid")
    })
}

/// neighborhood: a grid of blocks with houses (box + gabled roof), trees (trunk + crown) and low
/// garden fences, streets along the grid lines, and 10 goals on the streets 30–45 m out.
fn neighborhood(rng: &mut ChaCha8Rng) -> (GoalSpec, Vec<Obstacle>) {
    const BLOCK: Real = 24.0;
    let mut obstacles: Vec<Obstacle> = Vec::new();
    // Adds the obstacle unless it crowds the take-off point or another obstacle; says whether it did.
    let push = |obstacles: &mut Vec<Obstacle>, spec: ObstacleSpec| -> bool {
        let o = Obstacle::new(spec).expect("generated dimensions are valid");
        let (x, y, r) = o.footprint();
        let fits = x.hypot(y) - r >= CLEAR_RADIUS && !obstacles.iter().any(|p| overlaps(p, &o, 0.8));
        if fits {
            obstacles.push(o);
        }
        fits
    };
    for bx in -3..=3 {
        for by in -3..=3 {
            // Lots are the squares between streets centred on multiples of BLOCK.
            let (lx, ly) = ((bx as Real + 0.5) * BLOCK, (by as Real + 0.5) * BLOCK);
            if lx.hypot(ly) > 70.0 {
                continue;
            }
            for (qx, qy) in [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)] {
                let (hx, hy) = (lx + qx * BLOCK, ly + qy * BLOCK);
                match rng.gen_range(0..10) {
                    0..=6 => {
                        let (w, d) = (rng.gen_range(3.0..4.5), rng.gen_range(3.0..4.5));
                        let wall = rng.gen_range(5.5..7.5);
                        let ridge = wall + rng.gen_range(2.0..3.5);
                        let body = ObstacleSpec::Box { center: [hx, hy, wall / 2.0], half_extents: [w, d, wall / 2.0], yaw_deg: 0.0 };
                        if !push(&mut obstacles, body) {
                            continue;
                        }
                        let roof = vec![
                            [hx - w, hy - d, wall],
                            [hx + w, hy - d, wall],
                            [hx - w, hy + d, wall],
                            [hx + w, hy + d, wall],
                            [hx - w, hy, ridge],
                            [hx + w, hy, ridge],
                        ];
                        // The roof sits on its house: add it without the overlap check.
                        obstacles.push(Obstacle::new(ObstacleSpec::Convex { points: roof }).expect("roof spans a volume"));
                    }
                    7..=8 => {
                        let trunk = rng.gen_range(2.5..4.0);
                        let crown = rng.gen_range(1.6..2.6);
                        let (tx, ty) = (hx + rng.gen_range(-2.0..2.0), hy + rng.gen_range(-2.0..2.0));
                        let trunk_spec = ObstacleSpec::Cylinder { center: [tx, ty], radius: 0.3, z_min: 0.0, z_max: trunk + crown };
                        if !push(&mut obstacles, trunk_spec) {
                            continue;
                        }
                        obstacles.push(Obstacle::new(ObstacleSpec::Ball { center: [tx, ty, trunk + crown * 0.8], radius: crown }).expect("crown is valid"));
                    }
                    _ => {}
                }
            }
            // A low fence along one side of the lot.
            if rng.gen_bool(0.6) {
                let along_x = rng.gen_bool(0.5);
                let offset = if rng.gen_bool(0.5) { 0.45 } else { -0.45 } * BLOCK;
                let (cx, cy, hx, hy) = if along_x { (lx, ly + offset, BLOCK * 0.4, 0.08) } else { (lx + offset, ly, 0.08, BLOCK * 0.4) };
                push(&mut obstacles, ObstacleSpec::Box { center: [cx, cy, 0.75], half_extents: [hx, hy, 0.75], yaw_deg: 0.0 });
            }
        }
    }
    // Goals on street crossings and mid-street points, 30–45 m out, spread over bearings.
    let mut candidates: Vec<[Real; 3]> = Vec::new();
    for i in -3..=3 {
        for j in -6..=6 {
            let (x, y) = (i as Real * BLOCK, j as Real * BLOCK / 2.0);
            for (gx, gy) in [(x, y), (y, x)] {
                let r = gx.hypot(gy);
                if (30.0..=45.0).contains(&r) && !candidates.iter().any(|c| c[0] == gx && c[1] == gy) {
                    candidates.push([gx, gy, 5.0]);
                }
            }
        }
    }
    // One goal per 36° sector, preferring goals that a straight flight at 5 m cannot reach
    // (a house or tree on the line), as the paper's goals lie behind houses.
    let origin = crate::math::Vec3::new(0.0, 0.0, 5.0);
    let blocked = |g: &[Real; 3]| {
        let dir = crate::math::Vec3::from(*g) - origin;
        obstacles.iter().any(|o| o.ray_entry(&origin, &dir, 1.0).is_some())
    };
    let sector = |g: &[Real; 3]| (((g[1].atan2(g[0]) + std::f32::consts::PI) / (std::f32::consts::TAU / 10.0)) as usize).min(9);
    let points: Vec<[Real; 3]> = (0..10)
        .filter_map(|k| {
            let in_sector: Vec<&[Real; 3]> = candidates.iter().filter(|g| sector(g) == k).collect();
            in_sector.iter().find(|g| blocked(g)).or(in_sector.first()).map(|g| **g)
        })
        .collect();
    (GoalSpec::Fixed { points }, obstacles)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generation_is_deterministic() {
        for kind in WorldKind::ALL {
            assert_eq!(World::generate(kind, 7), World::generate(kind, 7));
            assert_ne!(World::generate(kind, 7), World::generate(kind, 8));
        }
    }

    #[test]
    fn worlds_keep_take_off_clear_and_have_obstacles() {
        for kind in WorldKind::ALL {
            let w = World::generate(kind, 1);
            // Walls are few and long; everything else is a field of many obstacles.
            let least = if kind == WorldKind::Walls { 12 } else { 60 };
            assert!(w.obstacles().len() > least, "{} has {} obstacles", kind.name(), w.obstacles().len());
            // The vertical line through take-off keeps CLEAR_RADIUS from every obstacle.
            for o in w.obstacles() {
                let d = take_off_clearance(o);
                assert!(d >= CLEAR_RADIUS - 1e-3, "{kind:?}: {:?} is {d} m from take-off", o.spec());
            }
        }
    }

    #[test]
    fn world2_has_a_building_above_the_ceiling() {
        let w = World::generate(WorldKind::World2, 1);
        assert!(w.obstacles().iter().any(|o| o.z_range().1 > 15.0));
        assert!(World::generate(WorldKind::World1, 1).obstacles().iter().all(|o| o.z_range().1 < 13.0));
    }

    /// The kinds above the ceiling: climbing does not clear them (most obstacles, and all
    /// walls, stand above 15 m), the walls are long and the poles thin; in every layout.
    #[test]
    fn the_tall_kinds_stand_above_the_ceiling() {
        for seed in [0, 1, 1_000_000] {
            let share_above = |kind| {
                let w = World::generate(kind, seed);
                w.obstacles().iter().filter(|o| o.z_range().1 > 15.0).count() as f64 / w.obstacles().len() as f64
            };
            assert!(share_above(WorldKind::Forest) > 0.75, "forest {seed}: {}", share_above(WorldKind::Forest));
            assert_eq!(share_above(WorldKind::Walls), 1.0, "walls {seed}");
            assert!(share_above(WorldKind::Poles) > 0.6, "poles {seed}: {}", share_above(WorldKind::Poles));
            for o in World::generate(WorldKind::Walls, seed).obstacles() {
                let ObstacleSpec::Box { half_extents, .. } = o.spec() else { panic!("walls are boxes: {:?}", o.spec()) };
                assert!(half_extents[1] >= 1.5 && half_extents[0] <= 0.4, "{half_extents:?}");
            }
            for o in World::generate(WorldKind::Poles, seed).obstacles() {
                let ObstacleSpec::Cylinder { radius, .. } = o.spec() else { panic!("poles are cylinders: {:?}", o.spec()) };
                assert!(*radius <= 0.18, "{radius}");
            }
        }
    }

    #[test]
    fn scene_file_round_trip_toml_and_json() {
        let dir = std::env::temp_dir().join(format!("td3fd-scene-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for kind in WorldKind::ALL {
            let w = World::generate(kind, 5);
            for ext in ["toml", "json"] {
                let path = dir.join(format!("{}.{ext}", kind.name()));
                w.save(&path).unwrap();
                assert_eq!(World::load(&path).unwrap(), w, "{kind:?} via {ext}");
            }
        }
        std::fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn malformed_scene_files_name_the_problem() {
        let dir = std::env::temp_dir().join(format!("td3fd-bad-scene-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let cases = [
            ("unknown.toml", "format_version = 1\nname = \"x\"\ncolour = 3\ngoals = { type = \"circle\", radius = 40.0 }\nobstacles = []\n", "colour"),
            (
                "typo.toml",
                "format_version = 1\nname = \"x\"\ngoals = { type = \"circle\", radius = 40.0 }\n[[obstacles]]\ntype = \"cylinder\"\ncenter = [1.0, 2.0]\nradius = 1.0\nz_min = 0.0\n",
                "z_max",
            ),
            ("shape.toml", "format_version = 1\nname = \"x\"\ngoals = { type = \"circle\", radius = 40.0 }\n[[obstacles]]\ntype = \"pyramid\"\n", "pyramid"),
            (
                "negative.json",
                r#"{"format_version":1,"name":"x","goals":{"type":"circle","radius":40.0},"obstacles":[{"type":"ball","center":[0,0,0],"radius":1.0},{"type":"cylinder","center":[9,0],"radius":-2.0,"z_min":0,"z_max":3}]}"#,
                "obstacles[1]: cylinder: needs radius > 0",
            ),
            ("version.json", r#"{"format_version":7,"name":"x","goals":{"type":"circle","radius":40.0},"obstacles":[]}"#, "format_version 7"),
            ("goals.json", r#"{"format_version":1,"name":"x","goals":{"type":"fixed","points":[]},"obstacles":[]}"#, "goals.points is empty"),
            ("syntax.json", r#"{"format_version":1,"name":"x""#, "line 1"),
        ];
        for (file, text, needle) in cases {
            let path = dir.join(file);
            std::fs::write(&path, text).unwrap();
            let message = World::load(&path).unwrap_err().to_string();
            assert!(message.contains(needle), "{file}: {message:?} should mention {needle:?}");
            assert!(message.contains(file), "{file}: {message:?} should name the file");
        }
        let missing = World::load(&dir.join("nope.toml")).unwrap_err().to_string();
        assert!(missing.contains("nope.toml"), "{missing}");
        std::fs::remove_dir_all(dir).ok();
    }

    #[test]
    fn obj_export_lists_every_obstacle() {
        let w = World::generate(WorldKind::Neighborhood, 2);
        let mut obj = Vec::new();
        w.write_obj(&mut obj).unwrap();
        let text = String::from_utf8(obj).unwrap();
        assert_eq!(text.lines().filter(|l| l.starts_with("o obstacle_")).count(), w.obstacles().len());
        let vertices = text.lines().filter(|l| l.starts_with("v ")).count();
        for f in text.lines().filter(|l| l.starts_with("f ")) {
            for idx in f[2..].split(' ') {
                let i: usize = idx.parse().unwrap();
                assert!((1..=vertices).contains(&i));
            }
        }
    }
}
