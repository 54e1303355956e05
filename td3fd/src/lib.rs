//! `td3fd`: the command line of the TD3fD cluster, as a library of commands (`main.rs` only
//! parses and dispatches).
//!
//! ```text
//! td3fd record-demos --world world1 --episodes 10 --out demos.safetensors
//! td3fd eval --world world2 --policy expert --episodes 50 --markdown eval.md --json eval.json --plot traj.png
//! td3fd eval --suite --weights runs/train/policy.safetensors --markdown suite.md   # held-out layouts
//! td3fd export-scene --world rocks --out rocks.toml --obj rocks.obj
//! td3fd export --weights runs/train/policy.safetensors --onnx policy.onnx   # for the drone (+ policy.json)
//! td3fd train --quick     # the local cluster: demonstrations, replay, learner, actors
//! td3fd status            # the learner's status (--json for scripts)
//! td3fd certs --out tls   # a local CA and one certificate per role for mTLS between the services
//! td3fd reproduce --seeds 3 --out results/   # the paper's experiments, resumable
//! td3fd replay-server | learner | actor   # one service (what `train` and the containers run)
//! ```

pub mod certs;
pub mod demos;
pub mod eval;
pub mod export;
mod final_eval;
mod plot;
mod profile;
pub mod reproduce;
mod run_record;
pub mod scene;
pub mod status;
mod suite;
mod supervisor;
pub mod train;

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use sim::{World, WorldKind};

/// Which world to fly in.
#[derive(Debug, Args)]
pub struct WorldArgs {
    /// Built-in world: world1, world2, rocks, neighborhood (the paper's), forest, walls or poles.
    #[arg(long, default_value = "world1", conflicts_with = "scene")]
    pub world: WorldKind,
    /// Seed the built-in world is generated from.
    #[arg(long, default_value_t = 0)]
    pub world_seed: u64,
    /// A scene file (TOML or JSON) instead of a built-in world.
    #[arg(long)]
    pub scene: Option<PathBuf>,
}

impl WorldArgs {
    /// The world these arguments name, generated or read from its scene file.
    pub fn load(&self) -> Result<World> {
        match &self.scene {
            Some(path) => Ok(World::load(path)?),
            None => Ok(World::generate(self.world, self.world_seed)),
        }
    }
}

/// Checks σ of the Gaussian noise `flag` puts on every action: a number in [0, 1] (actions lie in
/// [-1, 1], so a larger σ is mostly clipping).
pub(crate) fn check_action_noise(flag: &str, sigma: f64) -> anyhow::Result<()> {
    anyhow::ensure!(sigma.is_finite() && (0.0..=1.0).contains(&sigma), "{flag} must be a σ in [0, 1] (actions lie in [-1, 1]), got {sigma}");
    Ok(())
}

/// A progress bar over `len` episodes, labelled `what`.
pub(crate) fn progress(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template("{msg:>12} [{bar:30}] {pos}/{len} episodes, {elapsed} elapsed, eta {eta} {prefix}")
            .expect("valid template")
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

/// Writes `bytes` to `path`, making its parent folders.
pub(crate) fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// A flag that Ctrl-C or SIGTERM sets.
pub(crate) fn stop_on_signal() -> Result<Arc<AtomicBool>> {
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    let rt = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    std::thread::spawn(move || {
        rt.block_on(service_runtime::shutdown_signal());
        flag.store(true, Ordering::SeqCst);
    });
    Ok(stop)
}
