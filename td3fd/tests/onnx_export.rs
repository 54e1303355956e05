//! `td3fd export --onnx` against ONNX Runtime (PyPI's `onnxruntime`, a runtime written
//! elsewhere): trained policies of `results/` — one actor, and mixed (IBRL) ones — exported,
//! run on 256 recorded observations (actions within 1e-5 of the project's own inference, the
//! `command` output the action in physical units), and flown for 20 episodes in world1 through
//! ONNX Runtime with the success the project's own evaluation gives the same policy.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use learner::NetworkPolicy;
use policy::LoadedPolicy;
use sim::{Action, Env, EnvConfig, Expert, Observation, Policy, World, WorldKind};
use tch::{Device, Tensor};
use tests::process::run_bounded;

/// Trained policies shipped in `results/`: an actor, a mixed policy chosen by critic 1, one
/// chosen by min(critic 1, critic 2), and one whose critics have LayerNorms.
const POLICIES: [&str; 4] = [
    "results/raw/pool-demos500/runs/td3fd-seed0/policy.safetensors",
    "results/raw/pool-screen/demos500-ibrl-tdbc1-seed0/policy.safetensors",
    "results/raw/pool-screen/ibrl-clip-seed0/policy.safetensors",
    "results/raw/pool-screen/ibrl-clip-ln-seed0/policy.safetensors",
];
const FLIGHT_EPISODES: usize = 20;
const FIRST_EPISODE_SEED: u64 = 10_000;

fn export(weights: &Path, onnx: &Path) -> serde_json::Value {
    let mut command = Command::new(env!("CARGO_BIN_EXE_td3fd"));
    command.args(["export", "--weights"]).arg(weights).arg("--onnx").arg(onnx).env("RUST_LOG", "warn");
    let out = run_bounded(command, Duration::from_secs(60), "td3fd export");
    assert!(out.status.success(), "td3fd export: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_str(&std::fs::read_to_string(onnx.with_extension("json")).unwrap()).unwrap()
}

/// Metric depth of a u8 frame, as the drone's camera gives it (no return: NaN or the range).
fn metres(frame: &[u8], no_return: f32) -> Vec<f32> {
    let camera = sim::camera::DepthCamera::new(EnvConfig::default().camera);
    frame.iter().map(|&p| camera.decode(p).unwrap_or(no_return)).collect()
}

/// 256 observations the expert met in world1, forest, poles and walls (64 of each, every
/// 3rd step of its episodes).
fn recorded_observations() -> Vec<Observation> {
    let mut out = Vec::new();
    for (kind, seed) in [(WorldKind::World1, 0), (WorldKind::Forest, 7), (WorldKind::Poles, 3), (WorldKind::Walls, 5)] {
        let mut env = Env::new(Arc::new(World::generate(kind, seed)), EnvConfig::default());
        let mut expert = Expert::default();
        let mut taken = Vec::new();
        for episode in 0.. {
            let mut obs = env.reset(episode);
            expert.reset(&env);
            for step in 0.. {
                if step % 3 == 0 && taken.len() < 64 {
                    taken.push(obs.clone());
                }
                let result = env.step(&expert.act(&env, &obs));
                if result.terminated || result.truncated {
                    break;
                }
                obs = result.observation;
            }
            if taken.len() == 64 {
                break;
            }
        }
        out.extend(taken);
    }
    out
}

/// A policy that asks an ONNX Runtime process for every action.
struct OnnxRuntime {
    child: std::process::Child,
}

impl OnnxRuntime {
    fn start(model: &Path) -> OnnxRuntime {
        let script = tests::repo_root().join("python/tests/onnx_runtime.py");
        let child = Command::new(tests::venv_python().unwrap())
            .arg(script)
            .arg("serve")
            .arg(model)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .spawn()
            .expect("python with onnxruntime (scripts/setup.sh)");
        OnnxRuntime { child }
    }
}

impl Drop for OnnxRuntime {
    fn drop(&mut self) {
        drop(self.child.stdin.take());
        let _ = self.child.wait();
    }
}

impl Policy for OnnxRuntime {
    fn name(&self) -> &str {
        "onnxruntime"
    }

    fn act(&mut self, _env: &Env, observation: &Observation) -> Action {
        let mut request: Vec<u8> = metres(&observation.depth, f32::NAN).iter().flat_map(|v| v.to_le_bytes()).collect();
        request.extend(observation.state.iter().flat_map(|v| v.to_le_bytes()));
        self.child.stdin.as_mut().unwrap().write_all(&request).unwrap();
        let mut reply = [0u8; 12];
        self.child.stdout.as_mut().unwrap().read_exact(&mut reply).expect("an action from onnxruntime");
        std::array::from_fn(|i| f32::from_le_bytes(reply[4 * i..4 * i + 4].try_into().unwrap()))
    }
}

#[test]
fn exported_policies_match_our_inference_in_onnx_runtime_and_fly_the_same() {
    let root = tests::repo_root();
    let tmp = tempfile::tempdir().unwrap();
    let observations = recorded_observations();
    let refs: Vec<&Observation> = observations.iter().collect();
    let config = EnvConfig::default();
    for (k, relative) in POLICIES.iter().enumerate() {
        let weights: PathBuf = root.join(relative);
        let onnx = tmp.path().join(format!("policy-{k}.onnx"));
        let card = export(&weights, &onnx);
        let ours = LoadedPolicy::from_file(&weights, Device::Cpu).unwrap();
        assert_eq!(card["policy"].as_str().unwrap().starts_with("mixed"), ours.is_mixed(), "{relative}: {card}");
        assert_eq!(card["opset"], 17);

        // 256 observations, half with no-return pixels as NaN and half as the range itself.
        let actions = ours.act_batch(&refs).unwrap();
        let depth: Vec<f32> = observations.iter().enumerate().flat_map(|(i, o)| metres(&o.depth, if i % 2 == 0 { f32::NAN } else { 20.0 })).collect();
        let state: Vec<f32> = observations.iter().flat_map(|o| o.state).collect();
        let flat: Vec<f32> = actions.iter().flatten().copied().collect();
        let command: Vec<f32> = actions
            .iter()
            .flat_map(|a| [(a[0] + 1.0) / 2.0 * config.max_forward_speed, a[1] * config.max_climb_rate, a[2] * config.max_yaw_rate_deg.to_radians()])
            .collect();
        let n = observations.len() as i64;
        let cases = tmp.path().join(format!("cases-{k}.safetensors"));
        let tensors = [
            ("depth_m".to_string(), Tensor::from_slice(&depth).reshape([n, 1, 80, 100])),
            ("state".to_string(), Tensor::from_slice(&state).reshape([n, 6])),
            ("action".to_string(), Tensor::from_slice(&flat).reshape([n, 3])),
            ("command".to_string(), Tensor::from_slice(&command).reshape([n, 3])),
        ];
        std::fs::write(&cases, policy::weights::to_safetensors(&tensors, None).unwrap()).unwrap();
        let mut parity = Command::new(tests::venv_python().unwrap());
        parity.arg(root.join("python/tests/onnx_runtime.py")).arg("parity").arg(&onnx).arg(&cases);
        let out = run_bounded(parity, Duration::from_secs(120), "onnx_runtime.py parity");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        assert_eq!(v["rows"], 256);
        assert!(v["max_abs_action"].as_f64().unwrap() <= 1e-5, "{relative}: ONNX Runtime vs our inference: {v}");
        assert!(v["max_abs_command"].as_f64().unwrap() <= 1e-4, "{relative}: command = action in m/s, m/s, rad/s: {v}");
        assert_eq!(v["inputs"]["depth"], serde_json::json!(["batch", 1, 80, 100]), "{v}");
        assert_eq!(v["outputs"]["action"], serde_json::json!(["batch", 3]), "{v}");

        // The same 20 episodes of world1, flown by our evaluation and through ONNX Runtime.
        let world = Arc::new(World::generate(WorldKind::World1, 0));
        let mut env = Env::new(world.clone(), config);
        let mut network = NetworkPolicy::new(LoadedPolicy::from_file(&weights, Device::Cpu).unwrap(), "ours");
        let own = sim::evaluate(&mut env, &mut network, FIRST_EPISODE_SEED, FLIGHT_EPISODES);
        let mut runtime = OnnxRuntime::start(&onnx);
        let mut env = Env::new(world, config);
        let flown = sim::evaluate(&mut env, &mut runtime, FIRST_EPISODE_SEED, FLIGHT_EPISODES);
        let outcomes = |r: &sim::EvalReport| r.records.iter().map(|e| format!("{:?}", e.outcome)).collect::<Vec<_>>();
        assert_eq!(flown.success_rate, own.success_rate, "{relative}: {:?} vs ours {:?}", outcomes(&flown), outcomes(&own));
        assert!(own.success_rate >= 0.5, "{relative} is a trained policy: {}", own.success_rate);
        eprintln!("{relative}: {:.0} % in world1 both ways; max |Δaction| {}", 100.0 * own.success_rate, v["max_abs_action"]);
    }
}
