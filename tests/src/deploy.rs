//! What the tests of the deployed cluster (compose, swarm) share: the images built from this
//! build's binaries, the deployed cluster file with a test's small budgets on top, and a bounded
//! poll of a status that may not answer yet.

use std::future::Future;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use crate::process::run_bounded;

/// `deploy/` of the checkout.
pub fn deploy_dir() -> PathBuf {
    crate::repo_root().join("deploy")
}

/// Builds the images from the binaries next to `td3fd_binary` under `tag` (`deploy/build.sh`);
/// its log, or a panic with it.
pub fn build_images(td3fd_binary: &str, tag: &str) -> String {
    let binaries = Path::new(td3fd_binary).parent().expect("the binary's directory");
    let mut build = Command::new(deploy_dir().join("build.sh"));
    build.args(["--binaries", &binaries.display().to_string(), "--tag", tag]);
    let out = run_bounded(build, Duration::from_secs(900), "deploy/build.sh");
    let log = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "deploy/build.sh failed:\n{log}");
    log
}

/// Writes `deploy/td3fd.toml` with a test's small budgets on top to `dir/td3fd.toml` (what
/// `TD3FD_CONFIG_FILE` names) and returns its path: the rate limiter off (on CPU the learner
/// sets the pace, so more actors insert more), `actor_envs` environments per actor, a short
/// imitation phase of small batches, an endless schedule without evaluations, and the learner
/// `overrides` after those.
pub fn small_budget_config(dir: &Path, actor_envs: i64, overrides: &[(&str, i64)]) -> PathBuf {
    let path = dir.join("td3fd.toml");
    let mut file: toml::Table = std::fs::read_to_string(deploy_dir().join("td3fd.toml")).unwrap().parse().unwrap();
    let mut set = |section: &str, key: &str, value: toml::Value| {
        file.get_mut(section).and_then(toml::Value::as_table_mut).expect("deploy/td3fd.toml has the section").insert(key.into(), value);
    };
    set("replay", "samples_per_insert", toml::Value::Float(0.0));
    set("actor", "envs", toml::Value::Integer(actor_envs));
    let learner = [
        ("imitation_updates", 60),
        ("batch_size", 64),
        ("total_timesteps", 10_000_000),
        ("policy_broadcast_interval", 10),
        ("threads", 1),
        ("log_interval", 20),
        ("eval_interval", 0),
    ];
    for (key, value) in learner.iter().chain(overrides) {
        set("learner", key, toml::Value::Integer(*value));
    }
    std::fs::write(&path, toml::to_string(&file).unwrap()).unwrap();
    path
}

/// Polls `poll` until it answers with a value that satisfies `done` (at most `limit`); a status
/// that does not answer yet (`None`) is polled again.
pub async fn poll_until<T: std::fmt::Debug, F: Future<Output = Option<T>>>(
    limit: Duration,
    what: &str,
    mut poll: impl FnMut() -> F,
    done: impl Fn(&T) -> bool,
) -> T {
    let done = &done;
    crate::process::wait_for(what, limit, || {
        let value = poll();
        async move {
            match value.await {
                Some(v) if done(&v) => Ok(v),
                last => Err(format!("{last:?}")),
            }
        }
    })
    .await
}
