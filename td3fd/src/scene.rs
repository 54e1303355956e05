//! `td3fd export-scene`: a world as a scene file to start one's own from, and as a mesh.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;
use tracing::info;

use crate::WorldArgs;

/// `td3fd export-scene`.
#[derive(Debug, Args)]
pub struct ExportScene {
    #[command(flatten)]
    world: WorldArgs,
    /// Scene file to write (.toml or .json).
    #[arg(long)]
    out: PathBuf,
    /// Also write the obstacles and ground as a Wavefront OBJ mesh here.
    #[arg(long)]
    obj: Option<PathBuf>,
}

/// Writes the scene (and the mesh) `args` ask for.
pub fn export_scene(args: &ExportScene) -> Result<()> {
    let world = args.world.load()?;
    world.save(&args.out)?;
    info!(path = %args.out.display(), obstacles = world.obstacles().len(), "scene written");
    if let Some(path) = &args.obj {
        let mut out = std::io::BufWriter::new(std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?);
        world.write_obj(&mut out).with_context(|| format!("writing {}", path.display()))?;
        info!(path = %path.display(), "mesh written");
    }
    Ok(())
}
