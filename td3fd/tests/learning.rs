//! The loop learns, not only moves bytes: a short imitation phase alone (replay server preloaded
//! with 30 expert episodes, 1 500 learner updates, no actor) gives a policy whose success rate in
//! world1 — 20 fixed evaluation seeds, no noise — is far above a random policy's on the same
//! seeds.
//!
//! Stability: every source of randomness is seeded (demonstration seeds 0–29, the learner's
//! networks and target noise, the replay server's sampler, the evaluation seeds), so on one
//! machine the run repeats bit for bit (`td3fd learner --set seed=0` twice: the same
//! `policy.safetensors`); another CPU's float kernels give another run. The spread over the
//! learner's seed stands in for that: seeds 0–7 on the 2-core machine gave 60, 90, 70, 60, 60,
//! 60, 40 and 55 % (random: 0 %). With 10 episodes instead of 30 they gave 20–60 % and a CI
//! run 15 %, too close to the thresholds: ≥ 25 % and ≥ 20 points above random.

use std::process::{Command, Stdio};
use std::time::Duration;

use tests::process::{Process, free_port, wait_for_learner};

const TD3FD: &str = env!("CARGO_BIN_EXE_td3fd");

fn success_rate(json: &std::path::Path) -> f64 {
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(json).unwrap()).unwrap();
    v["success_rate"].as_f64().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn imitation_alone_beats_a_random_policy_by_far() {
    let dir = tempfile::tempdir().unwrap();
    let d = |name: &str| dir.path().join(name).display().to_string();
    assert!(Command::new(TD3FD).args(["record-demos", "--episodes", "30", "--out", &d("demos.safetensors")]).status().unwrap().success());

    let (replay_port, learner_port) = (free_port(), free_port());
    let spawn = |args: &[&str], log: &str| {
        let mut command = Command::new(TD3FD);
        command.args(args);
        Process::spawn(args[0], command, &dir.path().join(log))
    };
    let (replay_addr, learner_addr) = (format!("127.0.0.1:{replay_port}"), format!("127.0.0.1:{learner_port}"));
    let (replay_url, demos, run_dir) = (format!("http://{replay_addr}"), d("demos.safetensors"), d("run"));
    let mut replay = spawn(&["replay-server", "--addr", &replay_addr, "--metrics-addr", "", "--demos", &demos, "--snapshot-interval-s", "0"], "replay.log");
    let mut learner = spawn(
        &[
            "learner",
            "--addr",
            &learner_addr,
            "--metrics-addr",
            "",
            "--replay",
            &replay_url,
            "--run-dir",
            &run_dir,
            "--set",
            "imitation_updates=1500",
            "--set",
            "total_timesteps=0",
            "--set",
            "threads=2",
            "--set",
            "eval_interval=0",
        ],
        "learner.log",
    );
    wait_for_learner(&format!("http://{learner_addr}"), &proto::security::Credentials::none(), "imitation to finish", Duration::from_secs(600), |s| {
        s.phase == "finished"
    })
    .await;
    learner.sigterm();
    replay.sigterm();

    let eval = |extra: &[&str], out: &str| {
        let status =
            Command::new(TD3FD).args(["eval", "--world", "world1", "--episodes", "20", "--json", &d(out)]).args(extra).stdout(Stdio::null()).status().unwrap();
        assert!(status.success());
        success_rate(&dir.path().join(out))
    };
    let learned = eval(&["--weights", &d("run/policy.safetensors")], "learned.json");
    let random = eval(&["--policy", "random"], "random.json");
    eprintln!("success in world1 over 20 seeds: learned {:.0} %, random {:.0} %", 100.0 * learned, 100.0 * random);
    assert!(learned >= 0.25 && learned >= random + 0.20, "learned {learned}, random {random}");
}
