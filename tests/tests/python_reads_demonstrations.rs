//! The demonstration file is readable from Python with the two lines docs/simulator.md shows.

use std::sync::Arc;

use sim::{Env, EnvConfig, Expert, World, WorldKind};

#[test]
fn python_reads_a_recorded_demonstration_file() {
    let world = Arc::new(World::generate(WorldKind::World1, 0));
    let mut env = Env::new(world, EnvConfig::default());
    let demos = sim::demos::record(&mut env, &mut Expert::default(), &[0, 1], |_| {});
    let dir = std::env::temp_dir().join(format!("td3fd-py-demos-{}", std::process::id()));
    let path = dir.join("demos.safetensors");
    demos.save(&path).unwrap();

    // The lines of docs/simulator.md, then a summary for the Rust side to compare.
    let code = r#"
import json, sys
from safetensors.numpy import load_file
demos = load_file(sys.argv[1])
from safetensors import safe_open
with safe_open(sys.argv[1], framework="numpy") as f:
    meta = f.metadata()
print(json.dumps({
    "shapes": {k: list(v.shape) for k, v in demos.items()},
    "dtypes": {k: str(v.dtype) for k, v in demos.items()},
    "reward_sum": float(demos["reward"].sum()),
    "first_action": demos["action"][0].tolist(),
    "depth_checksum": int(demos["depth"].astype("int64").sum()),
    "terminated": int(demos["terminated"].sum()),
    "episodes": sorted(set(demos["episode"].tolist())),
    "meta": meta,
}))
"#;
    let out = tests::run_python(code, &[path.to_str().unwrap()]).unwrap();
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let n = demos.transitions.len();
    assert_eq!(v["shapes"]["depth"], serde_json::json!([n, 80, 100]));
    assert_eq!(v["shapes"]["next_state"], serde_json::json!([n, 6]));
    assert_eq!(v["shapes"]["action"], serde_json::json!([n, 3]));
    assert_eq!(v["dtypes"]["depth"], "uint8");
    assert_eq!(v["dtypes"]["state"], "float32");
    assert_eq!(v["dtypes"]["terminated"], "uint8");
    let reward_sum: f64 = demos.transitions.iter().map(|t| f64::from(t.reward)).sum();
    assert!((v["reward_sum"].as_f64().unwrap() - reward_sum).abs() < 1e-3);
    let py_first: Vec<f64> = serde_json::from_value(v["first_action"].clone()).unwrap();
    let py_first: Vec<f32> = py_first.into_iter().map(|a| a as f32).collect();
    assert_eq!(py_first, demos.transitions[0].action.to_vec(), "float32 values survive exactly");
    let checksum: i64 = demos.transitions.iter().flat_map(|t| t.observation.depth.iter()).map(|&b| i64::from(b)).sum();
    assert_eq!(v["depth_checksum"].as_i64().unwrap(), checksum);
    assert_eq!(v["terminated"].as_u64().unwrap() as usize, demos.transitions.iter().filter(|t| t.terminated).count());
    assert_eq!(v["episodes"], serde_json::json!([0, 1]));
    assert_eq!(v["meta"]["format"], "td3fd-demonstrations");
    assert_eq!(v["meta"]["format_version"], "1");
    assert_eq!(v["meta"]["world"], "world1");
    std::fs::remove_dir_all(dir).ok();
}
