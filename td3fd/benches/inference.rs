//! Batch-1 inference latency on one CPU thread, as an actor or a drone's companion computer acts:
//! the project's own (`policy::LoadedPolicy`, libtorch through tch) beside ONNX Runtime on the
//! same policy exported by `td3fd export`, in one run on one machine. Prints Markdown rows
//! (BENCHMARKS.md keeps the latest).
//!
//! ```text
//! cargo bench -p td3fd --bench inference                      # 5 000 calls per side and policy
//! INFERENCE_CALLS=1000 cargo bench -p td3fd --bench inference
//! ```

use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use policy::LoadedPolicy;
use sim::{Env, EnvConfig, Expert, Observation, Policy, World, WorldKind};
use tch::{Device, Tensor};

/// An actor and two mixed (IBRL) policies of `results/`.
const POLICIES: [(&str, &str); 3] = [
    ("actor (TD3fD, pool)", "results/raw/pool-demos500/runs/td3fd-seed0/policy.safetensors"),
    ("mixed: two actors, chosen by critic 1", "results/raw/pool-screen/demos500-ibrl-tdbc1-seed0/policy.safetensors"),
    ("mixed: two actors, chosen by min(critic 1, critic 2)", "results/raw/pool-screen/ibrl-clip-seed0/policy.safetensors"),
];

fn observations() -> Vec<Observation> {
    let mut env = Env::new(Arc::new(World::generate(WorldKind::Forest, 7)), EnvConfig::default());
    let mut expert = Expert::default();
    let mut out = Vec::new();
    let mut obs = env.reset(0);
    expert.reset(&env);
    while out.len() < 64 {
        out.push(obs.clone());
        let r = env.step(&expert.act(&env, &obs));
        obs = if r.terminated || r.truncated {
            let o = env.reset(out.len() as u64);
            expert.reset(&env);
            o
        } else {
            r.observation
        };
    }
    out
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn main() {
    let calls: usize = std::env::var("INFERENCE_CALLS").ok().and_then(|v| v.parse().ok()).unwrap_or(5000);
    tch::set_num_threads(1);
    let root = tests::repo_root();
    let tmp = tempfile::tempdir().unwrap();
    let observations = observations();
    let camera = sim::camera::DepthCamera::new(EnvConfig::default().camera);
    let depth: Vec<f32> = observations.iter().flat_map(|o| o.depth.iter().map(|&p| camera.decode(p).unwrap_or(f32::NAN))).collect();
    let state: Vec<f32> = observations.iter().flat_map(|o| o.state).collect();
    let n = observations.len() as i64;
    let inputs = tmp.path().join("observations.safetensors");
    let tensors =
        [("depth_m".to_string(), Tensor::from_slice(&depth).reshape([n, 1, 80, 100])), ("state".to_string(), Tensor::from_slice(&state).reshape([n, 6]))];
    std::fs::write(&inputs, policy::weights::to_safetensors(&tensors, None).unwrap()).unwrap();

    println!("| policy | ours (tch), median / p99 µs | ONNX Runtime, median / p99 µs | ours ÷ ONNX Runtime (median) |");
    println!("|---|---|---|---|");
    for (label, relative) in POLICIES {
        let weights = root.join(relative);
        let ours = LoadedPolicy::from_file(&weights, Device::Cpu).unwrap();
        for k in 0..200 {
            ours.act_batch(&[&observations[k % observations.len()]]);
        }
        let mut times: Vec<f64> = (0..calls)
            .map(|k| {
                let start = Instant::now();
                ours.act_batch(&[&observations[k % observations.len()]]).unwrap();
                start.elapsed().as_secs_f64() * 1e6
            })
            .collect();
        times.sort_by(f64::total_cmp);
        let (median, p99) = (percentile(&times, 0.5), percentile(&times, 0.99));

        let onnx = tmp.path().join("policy.onnx");
        policy_onnx::export_file(&weights, &onnx, policy_onnx::Flies::AsTrained).unwrap();
        let out = std::process::Command::new(tests::venv_python().unwrap())
            .arg(root.join("bench/onnx_latency.py"))
            .args([onnx.as_path(), inputs.as_path(), Path::new(&calls.to_string())])
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let (ort_median, ort_p99) = (v["median_us"].as_f64().unwrap(), v["p99_us"].as_f64().unwrap());
        println!("| {label} | {median:.0} / {p99:.0} | {ort_median:.0} / {ort_p99:.0} | {:.2}× |", median / ort_median);
    }
}
