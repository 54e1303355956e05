//! `td3fd train` and `td3fd reproduce` end to end with small budgets, as local processes on
//! 127.0.0.1:
//! - TD3 (no demonstrations), configured by the deployed cluster file (`deploy/td3fd.toml`, the
//!   one compose and Kubernetes use) with small budgets on top, explores at random for `learning_starts` env steps without the
//!   rate limiter holding its actors, then makes exactly one update per later env step,
//!   evaluates its noiseless policy at every point, and the run stops every process cleanly;
//! - `td3fd reproduce` (1 seed, tiny budgets) trains BC, TD3fD and TD3, evaluates every policy
//!   in every test world, writes the tables and figures, resumes without redoing finished work,
//!   and `--plots-only` rebuilds the figures from the raw data alone.

use std::path::Path;
use std::process::{Command, Output};

use learner::checkpoint::Checkpoint;
use tests::process::free_port;

const TD3FD: &str = env!("CARGO_BIN_EXE_td3fd");

fn run(args: &[&str], cwd: &Path) -> Output {
    let out = Command::new(TD3FD).args(args).current_dir(cwd).env("RUST_LOG", "info").output().unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "td3fd {} failed ({}):\n{text}", args.join(" "), out.status);
    out
}

fn text(out: &Output) -> String {
    format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr))
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

#[test]
fn td3_warms_up_then_trains_to_its_budget_and_stops_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    let run_dir = dir.path().join("run");
    let (replay_port, learner_port) = (free_port().to_string(), free_port().to_string());
    let settings = [
        "algorithm=td3",
        "learning_starts=200",
        "total_timesteps=600",
        "eval_interval=200",
        "eval_episodes=2",
        "policy_broadcast_interval=25",
        "log_interval=20",
        "checkpoint_interval=100",
        "seed=3",
    ];
    let cluster_file = tests::repo_root().join("deploy/td3fd.toml");
    let mut args = vec![
        "train",
        "--config",
        cluster_file.to_str().unwrap(),
        "--run-dir",
        run_dir.to_str().unwrap(),
        "--eval-episodes",
        "2",
        "--replay-port",
        &replay_port,
        "--learner-port",
        &learner_port,
        "--replay-metrics-port",
        "0",
        "--learner-metrics-port",
        "0",
    ];
    for s in &settings {
        args.extend(["--set", s]);
    }
    let out = run(&args, dir.path());
    let log = text(&out);
    assert!(!log.contains("did not stop within its grace period"), "every process stops by itself at the end:\n{log}");

    // One update per env step after the warm-up: 400 updates, the phase finished.
    let meta = Checkpoint::read(&run_dir.join("checkpoints/learner.safetensors")).unwrap().meta;
    assert_eq!((meta.phase.as_str(), meta.algorithm.as_str(), meta.update_step), ("finished", "td3", 400), "{meta:?}");
    assert!(meta.env_steps >= 600, "{meta:?}");
    let csv = std::fs::read_to_string(run_dir.join("tensorboard/scalars.csv")).unwrap();
    assert!(csv.lines().any(|l| l.split(',').nth(2) == Some("reinforcement")), "updates were logged:\n{csv}");

    // The noiseless policy at 0 and 600 env steps and at the points of 200 and 400 that were not
    // passed while an evaluation ran (the random warm-up runs far ahead of any evaluator), each
    // kept, the best too.
    let evaluations = learner::evaluation::read_log(&run_dir).unwrap();
    let points: Vec<u64> = evaluations.iter().map(|e| e.env_steps).collect();
    assert!(points.first() == Some(&0) && points.last() == Some(&600) && points.windows(2).all(|w| w[0] < w[1] && w[1] % 200 == 0), "{evaluations:?}");
    assert_eq!(evaluations[0].update_step, 0, "the point-0 policy is the untrained one");
    assert_eq!(evaluations.last().unwrap().update_step, 400, "the last point is the final policy");
    for e in &evaluations {
        assert!(run_dir.join(&e.policy).exists(), "{}", e.policy);
        assert_eq!(e.episodes, 2);
    }
    assert!(run_dir.join("policies/best.safetensors").exists());

    // What the run directory records, and the labelled final evaluation.
    let record = json(&run_dir.join("run.json"));
    assert_eq!((record["seed"].as_u64(), record["algorithm"].as_str()), (Some(3), Some("td3")));
    let session = &record["sessions"][0];
    assert_eq!(session["outcome"], "finished");
    assert!(session["command"].as_array().unwrap().iter().any(|a| a == "seed=3"), "{session}");
    assert!(!session["commit"].as_str().unwrap().is_empty());
    let config = std::fs::read_to_string(run_dir.join("config.toml")).unwrap();
    assert!(config.contains("seed = 3"), "{config}");
    // Every process read its section of one file: the deployed one with the run's settings, and
    // the rate limiter's keys following the learner's schedule.
    let cluster: toml::Table = std::fs::read_to_string(run_dir.join("td3fd.toml")).unwrap().parse().unwrap();
    let section = |name: &str| cluster[name].as_table().unwrap().clone();
    assert_eq!(section("learner")["algorithm"].as_str(), Some("td3"));
    let replay = section("replay");
    assert_eq!((replay["uncounted_inserts"].as_integer(), replay["sample_budget"].as_integer(), replay["seed"].as_integer()), (Some(200), Some(400), Some(3)));
    assert_eq!((replay["buffer_size"].as_integer(), section("actor")["envs"].as_integer()), (Some(50_000), Some(4)), "the deployed file's values");
    for process in ["replay-server", "learner", "actor-0"] {
        let log = std::fs::read_to_string(run_dir.join(format!("logs/{process}.log"))).unwrap();
        assert!(!log.contains("unknown key"), "{process}: {log}");
    }
    assert_eq!(json(&run_dir.join("eval.json"))["policy"], "td3 (final)");
    assert!(run_dir.join("trajectories.png").exists());
    let replay_log = std::fs::read_to_string(run_dir.join("logs/replay-server.log")).unwrap();
    assert!(!replay_log.contains("held the batch past its deadline"), "the warm-up was not throttled:\n{replay_log}");
}

/// No training pool may hold a layout kept for evaluation: the commands that draw layouts
/// refuse such a pool at start-up and name the seed.
#[test]
fn a_pool_with_a_held_out_layout_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demos.safetensors");
    for args in [
        vec!["record-demos", "--world-seeds", "999998..1000002", "--episodes", "1", "--out", out.to_str().unwrap()],
        vec!["actor", "--world-seeds", "5,1000010", "--max-env-steps", "1"],
    ] {
        let o = Command::new(TD3FD).args(&args).current_dir(dir.path()).output().unwrap();
        assert!(!o.status.success(), "td3fd {} must fail", args.join(" "));
        assert!(text(&o).contains("reserved for evaluation"), "{}", text(&o));
    }
    assert!(!out.exists(), "nothing recorded");
}

/// Domain randomisation is one set of flags for the expert, the actors and `eval`: an
/// out-of-range value is refused and named, obstacle variation needs a pool, and the expert's
/// episodes under randomisation are recorded (and differ from the plain ones).
#[test]
fn randomisation_flags_are_checked_and_randomise_the_expert() {
    let dir = tempfile::tempdir().unwrap();
    let plain = dir.path().join("plain.safetensors");
    let noisy = dir.path().join("noisy.safetensors");
    let p = plain.to_str().unwrap();
    for (args, named) in [
        (vec!["record-demos", "--episodes", "1", "--depth-noise", "0.9", "--out", p], "--depth-noise must be within"),
        (vec!["record-demos", "--episodes", "1", "--takeoff-offset", "5", "--out", p], "--takeoff-offset must be within"),
        (vec!["record-demos", "--episodes", "1", "--obstacle-thinning", "0.2", "--out", p], "give --world-seeds"),
        (vec!["eval", "--episodes", "1", "--obstacle-size-spread", "0.2"], "give --world-seeds"),
        (vec!["eval", "--suite", "--depth-dropout", "0.1"], "without domain randomisation"),
        (vec!["actor", "--obstacle-size-spread", "0.2", "--max-env-steps", "1"], "give --world-seeds"),
    ] {
        let o = Command::new(TD3FD).args(&args).current_dir(dir.path()).output().unwrap();
        assert!(!o.status.success(), "td3fd {} must fail", args.join(" "));
        assert!(text(&o).contains(named), "td3fd {}: {}", args.join(" "), text(&o));
    }
    assert!(!plain.exists(), "nothing recorded");
    let pool = ["--world-seeds", "1..5", "--world-kinds", "forest,walls", "--episodes", "2"];
    run(&[&["record-demos"][..], &pool, &["--out", p]].concat(), dir.path());
    let randomised =
        ["--depth-noise", "0.03", "--depth-dropout", "0.05", "--takeoff-offset", "2", "--goal-distance-spread", "0.2", "--obstacle-size-spread", "0.2"];
    run(&[&["record-demos"][..], &pool, &randomised, &["--out", noisy.to_str().unwrap()]].concat(), dir.path());
    let (a, b) = (sim::Demonstrations::load(&plain).unwrap(), sim::Demonstrations::load(&noisy).unwrap());
    assert_ne!(a.transitions[0].observation, b.transitions[0].observation, "the first frame shows the randomisation");
    // The same flags record the same file.
    let again = dir.path().join("again.safetensors");
    run(&[&["record-demos"][..], &pool, &randomised, &["--out", again.to_str().unwrap()]].concat(), dir.path());
    let again = sim::Demonstrations::load(&again).unwrap();
    assert_eq!(b.transitions, again.transitions);
    assert!(b.metadata["randomisation"].contains("\"depth_noise\":0.03"), "{:?}", b.metadata);
    assert!(!a.metadata.contains_key("randomisation"));
}

/// An evaluation report names its command as `td3fd …`, not by the path the binary was started
/// from (a directory of one machine), as run records do.
#[test]
fn an_evaluation_report_names_its_command_without_the_binarys_path() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("eval.json");
    run(&["eval", "--episodes", "1", "--json", out.to_str().unwrap()], dir.path());
    let command = json(&out)["command"].as_str().unwrap().to_string();
    assert!(command.starts_with("td3fd eval --episodes 1 --json "), "{command}");
}

/// `--action-noise-sigma` records the expert through its noisy twin: the file holds the actions
/// flown (not the plain expert's), says the σ in its metadata, and the same flags record the
/// same file; a σ outside [0, 1] is refused before anything is flown.
#[test]
fn the_expert_records_with_action_noise_when_asked() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let (plain, noisy, again) = (path("plain.safetensors"), path("noisy.safetensors"), path("again.safetensors"));
    let o = Command::new(TD3FD).args(["record-demos", "--episodes", "1", "--action-noise-sigma=-0.1", "--out", &noisy]).output().unwrap();
    assert!(!o.status.success() && text(&o).contains("action noise must be a σ in [0, 1]"), "{}", text(&o));
    run(&["record-demos", "--episodes", "1", "--out", &plain], dir.path());
    run(&["record-demos", "--episodes", "1", "--action-noise-sigma", "0.2", "--out", &noisy], dir.path());
    run(&["record-demos", "--episodes", "1", "--action-noise-sigma", "0.2", "--out", &again], dir.path());
    let [a, b, c] = [&plain, &noisy, &again].map(|p| sim::Demonstrations::load(std::path::Path::new(p)).unwrap());
    assert_eq!(a.transitions[0].observation, b.transitions[0].observation, "one take-off");
    assert_ne!(a.transitions[0].action, b.transitions[0].action, "the noisy file holds the action flown");
    assert_eq!(b.transitions, c.transitions, "the noise is seeded");
    assert_eq!(b.metadata["expert_action_noise_sigma"], "0.2");
    assert!(!a.metadata.contains_key("expert_action_noise_sigma"));
}

#[test]
fn reproduce_trains_evaluates_reports_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("results");
    let work = dir.path().join("work");
    let (replay_port, learner_port) = (free_port().to_string(), free_port().to_string());
    let args = [
        "reproduce",
        "--seeds",
        "1",
        "--imitation-updates",
        "60",
        "--total-timesteps",
        "300",
        "--learning-starts",
        "100",
        "--bc-decay-steps",
        "150",
        "--eval-interval",
        "150",
        "--eval-episodes-during-training",
        "2",
        "--eval-episodes",
        "2",
        "--demo-episodes",
        "2",
        "--worlds",
        "world1,world2",
        "--suite-layouts",
        "1",
        "--suite-episodes",
        "1",
        "--out",
        out.to_str().unwrap(),
        "--work",
        work.to_str().unwrap(),
        "--replay-port",
        &replay_port,
        "--learner-port",
        &learner_port,
    ];
    run(&args, dir.path());

    let raw = out.join("raw");
    for name in ["bc-seed0", "td3fd-seed0", "td3-seed0"] {
        let kept = raw.join("paper/runs").join(name);
        for file in ["run.json", "config.toml", "policy.safetensors", "evaluations.jsonl", "scalars.csv", "eval.json"] {
            assert!(kept.join(file).exists(), "{name}/{file}");
        }
        for world in ["world1", "world2"] {
            let e = json(&raw.join("paper/eval").join(name).join(format!("final-{world}.json")));
            assert_eq!((e["world"].as_str(), e["episodes"].as_u64()), (Some(world), Some(2)));
        }
    }
    assert!(!raw.join("paper/eval/bc-seed0/best-world1.json").exists(), "bc's best is its final policy");
    assert!(raw.join("paper/eval/td3-seed0/best-world1.json").exists());
    for baseline in ["expert", "straight-line", "climb-then-straight"] {
        assert!(raw.join(format!("baselines/{baseline}-world2.json")).exists(), "{baseline}");
        let suite = json(&raw.join(format!("suite/baselines/{baseline}.json")));
        assert_eq!(suite["episodes"].as_array().unwrap().len(), 4, "{baseline}: one episode on one layout of each suite kind");
    }
    for name in ["bc-seed0", "td3fd-seed0", "td3-seed0"] {
        let suite = json(&raw.join(format!("paper/suite/{name}.json")));
        assert!(suite["episodes"].as_array().unwrap().iter().all(|e| e["layout_seed"].as_u64() == Some(1_000_000)), "{name}: held-out layouts only");
    }
    let readme = std::fs::read_to_string(out.join("README.md")).unwrap();
    for row in ["| world1 | expert |", "| world1 | bc (final) | 1 | 10.08 | 22 % |", "| world2 | td3fd (final) | 1 | 28.98 | 72 % |", "| world1 | td3 (best) |"]
    {
        assert!(readme.contains(row), "{row} missing from\n{readme}");
    }
    assert!(readme.contains("## Targets") && readme.contains("fig3.png"), "{readme}");
    assert!(readme.contains("## Held-out suite") && readme.contains("| td3fd | world1 layout 0 | 1 |"), "{readme}");
    for figure in ["fig3.png", "trajectories-paper-td3fd-seed0-world1.png", "trajectories-paper-td3fd-seed0-world2.png"] {
        assert!(std::fs::metadata(out.join(figure)).is_ok_and(|m| m.len() > 1000), "{figure}");
    }

    // Rerun: nothing is trained or flown again.
    let before = std::fs::read(raw.join("paper/eval/td3fd-seed0/final-world1.json")).unwrap();
    run(&args, dir.path());
    assert_eq!(json(&work.join("paper/td3fd-seed0/run.json"))["sessions"].as_array().unwrap().len(), 1, "a finished run is not redone");
    assert_eq!(std::fs::read(raw.join("paper/eval/td3fd-seed0/final-world1.json")).unwrap(), before);

    // Figures and tables come back from the raw data alone.
    std::fs::remove_dir_all(&work).unwrap();
    for generated in ["README.md", "fig3.png", "trajectories-paper-td3fd-seed0-world2.png"] {
        std::fs::remove_file(out.join(generated)).unwrap();
    }
    run(&["reproduce", "--plots-only", "--out", out.to_str().unwrap()], dir.path());
    assert_eq!(std::fs::read_to_string(out.join("README.md")).unwrap(), readme);
    for figure in ["fig3.png", "trajectories-paper-td3fd-seed0-world2.png"] {
        assert!(out.join(figure).exists(), "{figure}");
    }
}
