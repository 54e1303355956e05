//! `td3fd export`: a trained policy in the format a drone runs (ONNX, with its card).

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;
use tracing::info;

/// `td3fd export`.
#[derive(Debug, Args)]
pub struct Export {
    /// Policy file to export (a run's `policy.safetensors`, or one of its `policies/`).
    #[arg(long)]
    weights: PathBuf,
    /// ONNX model to write; its card (inputs, outputs, units) goes beside it as `.json`.
    #[arg(long)]
    onnx: PathBuf,
    /// Of a mixed (IBRL) policy, export the RL actor alone.
    #[arg(long)]
    rl_actor_only: bool,
}

/// Writes the model and the card `args` ask for.
pub fn export(args: &Export) -> Result<()> {
    let flies = if args.rl_actor_only { policy_onnx::Flies::RlActorOnly } else { policy_onnx::Flies::AsTrained };
    let card = policy_onnx::export_file(&args.weights, &args.onnx, flies)?;
    info!(model = %args.onnx.display(), card = %card.display(), opset = policy_onnx::OPSET, "ONNX model written");
    Ok(())
}
