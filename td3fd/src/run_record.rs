//! `run.json`: what a run directory records of each session that worked in it (the exact
//! command, the commit, the seed, the host, start, end and outcome) and the wall-clock of all.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use learner::config::TrainConfig;

/// What `run.json` in a run directory records: how the run was made and how long it took.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub(crate) struct RunRecord {
    /// The run's seed (also in `config.toml`).
    seed: u64,
    /// `td3fd`, `td3` or `bc`.
    algorithm: String,
    /// The training world.
    world: String,
    /// One entry per `td3fd train` on this directory (a resumed run has several).
    sessions: Vec<RunSession>,
    /// Wall-clock of the sessions together, seconds.
    wall_clock_s: f64,
    #[serde(skip)]
    path: PathBuf,
}

/// One `td3fd train` on a run directory.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct RunSession {
    /// The exact command line.
    command: Vec<String>,
    /// The commit the binary was built from (`git describe --always --dirty`).
    commit: String,
    /// Host name, logical cores, and CPU model and memory.
    host: String,
    cores: usize,
    #[serde(default)]
    machine: String,
    started_unix_s: f64,
    ended_unix_s: Option<f64>,
    /// `running`, `finished`, `stopped` (Ctrl-C / SIGTERM) or `failed`.
    outcome: String,
}

/// CPU model and memory of this machine, as Linux reports them.
fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| t.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split(':').nth(1)).map(|s| s.trim().to_string()))
        .unwrap_or_else(|| "unknown CPU".into());
    let memory = std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|t| t.lines().next().and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok()))
        .map_or(String::new(), |kb| format!(", {:.0} GiB", kb / 1024.0 / 1024.0));
    format!("{cpu}{memory}")
}

fn unix_now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

impl RunRecord {
    /// Reads `run.json` (a fresh record when there is none), adds this session, writes it.
    pub(crate) fn start(run_dir: &Path, config: &TrainConfig) -> Result<RunRecord> {
        let path = run_dir.join("run.json");
        let mut record = match std::fs::read(&path) {
            Ok(bytes) => {
                serde_json::from_slice::<RunRecord>(&bytes).with_context(|| format!("{} is not a run record (move it away to start afresh)", path.display()))?
            }
            Err(_) => RunRecord {
                seed: config.seed,
                algorithm: config.algorithm.name().into(),
                world: config.world.clone(),
                sessions: Vec::new(),
                wall_clock_s: 0.0,
                path: PathBuf::new(),
            },
        };
        record.path = path;
        // A session that never wrote its end was killed: it ran until its last write at most.
        for s in record.sessions.iter_mut().filter(|s| s.ended_unix_s.is_none()) {
            s.outcome = "killed".into();
        }
        record.sessions.push(RunSession {
            command: invocation(),
            commit: env!("TD3FD_COMMIT").into(),
            host: std::fs::read_to_string("/etc/hostname").map(|h| h.trim().to_string()).unwrap_or_default(),
            cores: std::thread::available_parallelism().map_or(1, usize::from),
            machine: machine(),
            started_unix_s: unix_now(),
            ended_unix_s: None,
            outcome: "running".into(),
        });
        record.seed = config.seed;
        record.write()?;
        Ok(record)
    }

    /// Marks this session ended with `outcome`.
    pub(crate) fn end(&mut self, outcome: &str) -> Result<()> {
        if let Some(s) = self.sessions.last_mut() {
            s.ended_unix_s = Some(unix_now());
            s.outcome = outcome.into();
        }
        self.wall_clock_s = self.sessions.iter().filter_map(|s| s.ended_unix_s.map(|e| e - s.started_unix_s)).sum();
        self.write()
    }

    fn write(&self) -> Result<()> {
        sim::files::write_atomic(&self.path, serde_json::to_string_pretty(self)?.as_bytes()).with_context(|| format!("writing {}", self.path.display()))?;
        Ok(())
    }
}

/// This invocation as run records keep it: the program as `td3fd` (not the path it was started
/// from, which names a directory of one machine), then its arguments.
pub(crate) fn invocation() -> Vec<String> {
    std::iter::once("td3fd".to_string()).chain(std::env::args().skip(1)).collect()
}
