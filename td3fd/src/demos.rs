//! `td3fd record-demos`: the expert's demonstrations, over one world or a pool of layouts.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result};
use clap::Args;
use sim::{Demonstrations, EnvConfig, Expert};
use tracing::info;

use crate::{WorldArgs, progress};

/// `td3fd record-demos`.
#[derive(Debug, Args)]
pub struct RecordDemos {
    #[command(flatten)]
    world: WorldArgs,
    /// Episodes to fly (the paper: 10).
    #[arg(long, default_value_t = 10)]
    episodes: u64,
    /// Record across a pool of layouts instead of one: each episode flies the layout its seed
    /// draws from these layout seeds ("1..1001", "3,5,8..12"; never a reserved evaluation seed).
    #[arg(long, conflicts_with = "scene")]
    world_seeds: Option<String>,
    /// With --world-seeds: the kinds of the pool, comma-separated (default: --world).
    #[arg(long, requires = "world_seeds")]
    world_kinds: Option<String>,
    /// Domain randomisation of the expert's episodes (the actors' flags of the same names).
    #[command(flatten)]
    randomisation: actor::cli::RandomisationArgs,
    /// σ of Gaussian noise on every action the expert flies, clipped to [-1, 1] (the actors'
    /// exploration noise; 0: none). The file holds the actions flown, so the demonstrations also
    /// visit the states a small error leads to and show the expert's way back (DART).
    #[arg(long, default_value_t = 0.0)]
    action_noise_sigma: f64,
    /// Seed of the first episode; episode k uses seed + k.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output file.
    #[arg(long, default_value = "demos.safetensors")]
    out: PathBuf,
    /// Keep an existing, readable output file instead of recording again (one-shot recorder
    /// containers rerun on every `docker compose up`).
    #[arg(long)]
    if_missing: bool,
}

/// Records the demonstrations `args` ask for (or keeps a readable file with `--if-missing`).
pub fn record_demos(args: &RecordDemos) -> Result<()> {
    if args.if_missing && args.out.exists() {
        let demos = Demonstrations::load(&args.out)
            .with_context(|| format!("{} exists but is not a demonstration file (delete it to record a new one)", args.out.display()))?;
        info!(path = %args.out.display(), transitions = demos.transitions.len(), "demonstrations already recorded");
        return Ok(());
    }
    let obstacles = args.randomisation.obstacles_for(args.world_seeds.is_some())?;
    let layouts = match &args.world_seeds {
        Some(seeds) => sim::suite::Layouts::pool(
            sim::suite::LayoutPool::from_lists(args.world_kinds.as_deref(), args.world.world, seeds).map_err(anyhow::Error::msg)?.with_variation(obstacles),
            0,
        ),
        None => sim::suite::Layouts::Fixed(Arc::new(args.world.load()?)),
    };
    record_demonstrations(layouts, args.randomisation.env_config()?, args.episodes, args.seed, args.action_noise_sigma, &args.out)
}

/// Flies the expert for `episodes` episodes (seeds `first_seed`, `first_seed + 1`, …) in
/// environments configured by `env`, with N(0, `action_noise_sigma`) on its actions when that is
/// above 0 (the noise seeded by `first_seed`), with a progress bar, and writes the
/// demonstrations to `path` (atomically, parent folders made).
pub(crate) fn record_demonstrations(
    mut layouts: sim::suite::Layouts,
    env: EnvConfig,
    episodes: u64,
    first_seed: u64,
    action_noise_sigma: f64,
    path: &Path,
) -> Result<()> {
    crate::check_action_noise("the expert's action noise", action_noise_sigma)?;
    let mut expert: Box<dyn sim::Policy> =
        if action_noise_sigma > 0.0 { Box::new(sim::NoisyPolicy::new(Expert::default(), action_noise_sigma, first_seed)) } else { Box::new(Expert::default()) };
    let seeds: Vec<u64> = (first_seed..first_seed + episodes).collect();
    let bar = progress(episodes, "recording");
    let mut successes = 0;
    let variation = match &layouts {
        sim::suite::Layouts::Pool { pool, .. } => *pool.variation(),
        sim::suite::Layouts::Fixed(_) => sim::ObstacleVariation::default(),
    };
    let mut demos = sim::demos::record_layouts(&mut layouts, env, expert.as_mut(), &seeds, |record| {
        successes += usize::from(record.outcome == sim::EpisodeOutcome::Success);
        bar.set_prefix(format!("({successes} successful)"));
        bar.inc(1);
    });
    bar.finish();
    if env.randomisation.is_active() {
        demos.metadata.insert("randomisation".into(), serde_json::to_string(&env.randomisation)?);
    }
    if variation.is_active() {
        demos.metadata.insert("obstacle_variation".into(), serde_json::to_string(&variation)?);
    }
    if action_noise_sigma > 0.0 {
        demos.metadata.insert("expert_action_noise_sigma".into(), action_noise_sigma.to_string());
    }
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    demos.save(path)?;
    info!(path = %path.display(), world = demos.metadata["world"], episodes, transitions = demos.transitions.len(), successes, "demonstrations written");
    Ok(())
}
