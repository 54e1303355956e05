//! Depth frames per second, ours against Embree (PyPI `embreex`), side by side in one run.
//!
//! `cargo bench -p sim --bench depth` (after `scripts/setup.sh`, which installs embreex).
//!
//! 1. Flies the expert in world1 and keeps every camera pose it visits.
//! 2. Writes the world as an OBJ mesh and the poses as JSON under `target/bench/depth/`.
//! 3. Renders every pose with `sim::camera` on one core, then runs `bench/peers/embree_depth.py`
//!    on the same mesh and poses, also on one core.
//! 4. Checks that both saw the same scene (pixels that agree within 2 %) and prints both rates
//!    and their ratio as one JSON line.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::Arc;
use std::time::Instant;

use sim::camera::DepthCamera;
use sim::{Env, EnvConfig, Expert, Policy, World, WorldKind};

fn main() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let out = root.join("target/bench/depth");
    std::fs::create_dir_all(&out).expect("create target/bench/depth");
    let world = Arc::new(World::generate(WorldKind::World1, 0));
    let config = EnvConfig::default();

    let mut env = Env::new(world.clone(), config);
    let mut expert = Expert::default();
    let mut poses = Vec::new();
    for seed in 0..5 {
        let mut observation = env.reset(seed);
        expert.reset(&env);
        loop {
            let v = env.vehicle();
            poses.push((v.position, v.yaw));
            let action = expert.act(&env, &observation);
            let result = env.step(&action);
            if result.terminated || result.truncated {
                break;
            }
            observation = result.observation;
        }
    }

    let obj = out.join("world1.obj");
    let mut file = std::io::BufWriter::new(std::fs::File::create(&obj).expect("create obj"));
    world.write_obj(&mut file).expect("write obj");
    drop(file);
    let cam_config = config.camera;
    let poses_json = serde_json::json!({
        "width": cam_config.width, "height": cam_config.height,
        "hfov_deg": cam_config.hfov_deg, "max_range": cam_config.max_range,
        "poses": poses.iter().map(|(p, yaw)| serde_json::json!({"eye": [p.x, p.y, p.z], "yaw": yaw})).collect::<Vec<_>>(),
    });
    let poses_path = out.join("poses.json");
    std::fs::write(&poses_path, poses_json.to_string()).expect("write poses");

    // Ours, one core.
    let mut camera = DepthCamera::new(cam_config);
    let pixels = cam_config.width * cam_config.height;
    let mut ours = vec![0.0f32; pixels * poses.len()];
    camera.render(world.obstacles(), &poses[0].0, poses[0].1, &mut ours[..pixels]);
    let rounds = 5;
    let start = Instant::now();
    for _ in 0..rounds {
        for (k, (p, yaw)) in poses.iter().enumerate() {
            camera.render(world.obstacles(), p, *yaw, &mut ours[k * pixels..(k + 1) * pixels]);
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    let our_fps = (rounds * poses.len()) as f64 / seconds;

    // Embree, same mesh, same poses, one core.
    let python = root.join(".venv/bin/python");
    let embree_depth = out.join("embree_depth.npy");
    let peer = Command::new(&python)
        .arg(root.join("bench/peers/embree_depth.py"))
        .args([&obj, &poses_path, &embree_depth])
        .output()
        .unwrap_or_else(|e| panic!("running {} (run scripts/setup.sh first): {e}", python.display()));
    assert!(peer.status.success(), "embree peer failed:\n{}", String::from_utf8_lossy(&peer.stderr));
    let peer_json: serde_json::Value = serde_json::from_slice(peer.stdout.trim_ascii()).expect("peer prints one JSON line");
    let embree_fps = peer_json["frames_per_second"].as_f64().expect("frames_per_second");

    let theirs = read_npy_f32(&embree_depth);
    assert_eq!(theirs.len(), ours.len(), "both rendered every pose");
    let agree = ours.iter().zip(&theirs).filter(|(a, b)| (*a - *b).abs() <= 0.02 * a.max(**b).max(0.5)).count();
    let agreement = agree as f64 / ours.len() as f64;

    println!(
        "{}",
        serde_json::json!({
            "bench": "depth",
            "world": "world1",
            "obstacles": world.obstacles().len(),
            "triangles": peer_json["triangles"],
            "poses": poses.len(),
            "ours_frames_per_second": our_fps.round(),
            "ours_rays_per_second": (our_fps * pixels as f64).round(),
            "embree_frames_per_second": embree_fps.round(),
            "ratio": (our_fps / embree_fps * 100.0).round() / 100.0,
            "pixels_agreeing_within_2pct": (agreement * 10000.0).round() / 10000.0,
        })
    );
}

/// Reads a little-endian float32 `.npy` file (any shape) written by numpy.
fn read_npy_f32(path: &Path) -> Vec<f32> {
    let bytes = std::fs::read(path).expect("read npy");
    assert_eq!(&bytes[..6], b"\x93NUMPY", "not an npy file");
    let (header_len, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        _ => (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12),
    };
    let header = std::str::from_utf8(&bytes[start..start + header_len]).expect("ascii header");
    assert!(header.contains("'<f4'") && header.contains("'fortran_order': False"), "unexpected npy header {header}");
    bytes[start + header_len..].chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}
