//! The Python package (`python/`): built into a wheel with
//! maturin, installed with pip into a clean virtual environment (offline, from the wheelhouse
//! `scripts/setup.sh` downloads), where `python/tests/check_package.py` runs Gymnasium's
//! `env_checker.check_env` on every environment, the expert, domain randomisation, the native vector environment,
//! reads a demonstration file this side recorded (its figures are compared with Rust's), and
//! exports it as a Minari dataset that Minari loads and shows and that holds it exactly; and
//! exports a trained policy as ONNX from Python.

use std::process::Command;
use std::sync::Arc;
use std::time::Duration;

use sim::{Env, EnvConfig, Expert, World, WorldKind};
use tests::process::run_bounded;

fn ok(output: std::process::Output, what: &str) -> String {
    let stdout = String::from_utf8_lossy(&output.stdout).into_owned();
    assert!(output.status.success(), "{what} failed ({}):\n{stdout}\n{}", output.status, String::from_utf8_lossy(&output.stderr));
    stdout
}

#[test]
fn the_wheel_installs_into_a_clean_venv_and_every_environment_passes_check_env() {
    let root = tests::repo_root();
    let python = tests::venv_python().expect("scripts/setup.sh has made .venv");
    let tmp = tempfile::tempdir().unwrap();
    let wheels = tmp.path().join("wheels");

    let mut build = Command::new(root.join(".venv/bin/maturin"));
    build.args(["build", "--quiet", "--out"]).arg(&wheels).current_dir(root.join("python"));
    ok(run_bounded(build, Duration::from_secs(1200), "maturin build"), "maturin build");

    let venv = tmp.path().join("venv");
    let mut make = Command::new(&python);
    make.args(["-m", "venv"]).arg(&venv);
    ok(run_bounded(make, Duration::from_secs(120), "python -m venv"), "python -m venv");
    let mut install = Command::new(venv.join("bin/pip"));
    install.args(["install", "--quiet", "--no-index", "--find-links"]).arg(root.join(".venv/wheelhouse")).arg("--find-links").arg(&wheels).arg("td3fd[minari]");
    ok(run_bounded(install, Duration::from_secs(300), "pip install td3fd"), "pip install of the wheel into a clean venv");

    let scene = tmp.path().join("rocks.toml");
    World::generate(WorldKind::Rocks, 3).save(&scene).unwrap();
    let mut env = Env::new(Arc::new(World::generate(WorldKind::World1, 0)), EnvConfig::default());
    let demos = sim::demos::record(&mut env, &mut Expert::default(), &[0, 1], |_| {});
    let demos_path = tmp.path().join("demos.safetensors");
    demos.save(&demos_path).unwrap();

    let mut check = Command::new(venv.join("bin/python"));
    let policy = root.join("results/raw/pool-demos500/runs/td3fd-seed0/policy.safetensors");
    check
        .arg(root.join("python/tests/check_package.py"))
        .arg(&scene)
        .arg(&demos_path)
        .arg(&policy)
        .arg(tmp.path())
        .env("MINARI_DATASETS_PATH", tmp.path().join("minari"));
    let out = ok(run_bounded(check, Duration::from_secs(600), "check_package.py"), "check_package.py");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("{e}: {out}"));
    for id in [
        "td3fd/World1-v0",
        "td3fd/World2-v0",
        "td3fd/Rocks-v0",
        "td3fd/Neighborhood-v0",
        "td3fd/Forest-v0",
        "td3fd/Walls-v0",
        "td3fd/Poles-v0",
        "td3fd/Scene-v0",
    ] {
        assert_eq!(v["check_env"][id], "passed", "{id}: {v}");
    }
    assert_eq!(v["vector"], "passed");
    assert_eq!(v["randomisation"], "passed");
    assert!(v["expert"]["outcome"].is_string(), "the expert's episode ended: {v}");

    // The demonstrations, as NumPy arrays, are the transitions recorded here.
    let d = &v["demos"];
    let n = demos.transitions.len();
    assert_eq!(d["n"], n);
    assert_eq!(d["shapes"]["depth"], serde_json::json!([n, 80, 100]));
    assert_eq!(d["shapes"]["action"], serde_json::json!([n, 3]));
    assert_eq!(
        (d["dtypes"]["depth"].as_str(), d["dtypes"]["state"].as_str(), d["dtypes"]["terminated"].as_str()),
        (Some("uint8"), Some("float32"), Some("bool"))
    );
    let reward_sum: f64 = demos.transitions.iter().map(|t| f64::from(t.reward)).sum();
    assert!((d["reward_sum"].as_f64().unwrap() - reward_sum).abs() < 1e-6 * reward_sum.abs().max(1.0));
    let first: Vec<f32> = serde_json::from_value::<Vec<f64>>(d["first_action"].clone()).unwrap().into_iter().map(|a| a as f32).collect();
    assert_eq!(first, demos.transitions[0].action.to_vec(), "float32 values survive exactly");
    let checksum = |f: &dyn Fn(&sim::Transition) -> &[u8]| -> i64 { demos.transitions.iter().flat_map(|t| f(t).iter()).map(|&b| i64::from(b)).sum() };
    assert_eq!(d["depth_checksum"].as_i64(), Some(checksum(&|t| &t.observation.depth)));
    assert_eq!(d["next_depth_checksum"].as_i64(), Some(checksum(&|t| &t.next_observation.depth)));
    assert_eq!(d["terminated"].as_u64(), Some(demos.transitions.iter().filter(|t| t.terminated).count() as u64));
    assert_eq!(d["episodes"], serde_json::json!([0, 1]));
    // And as a Minari dataset, exactly (the script compares every array).
    assert_eq!(v["minari"]["episodes"], 2);
    assert_eq!(v["minari"]["steps"], n);
    assert_eq!(v["minari"]["exact"], true);
    // A trained policy exported as ONNX from Python (onnx_export.rs runs such models).
    assert!(v["onnx"]["bytes"].as_u64().unwrap() > 50_000, "{v}");
    assert_eq!((v["onnx"]["inputs"].clone(), v["onnx"]["opset"].clone()), (serde_json::json!(["batch", 1, 80, 100]), serde_json::json!(17)));
    assert!(v["onnx"]["refused"].as_str().unwrap().contains("no actor"), "a demonstration file is not a policy: {v}");
}
