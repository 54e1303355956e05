//! The weight format: named tensors as safetensors bytes (f32, or i64 for counters), sorted by
//! name. Policy broadcasts and policy files hold an actor's variables under their
//! [`crate::networks`] names, with `format = "td3fd-policy/v1"` in the metadata
//! ([`policy_bytes`]); the learner's checkpoints use the same encoding for everything they keep.

use std::collections::HashMap;

use anyhow::{Result, bail};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use tch::{Device, Kind, Tensor, nn};

/// Serialises named tensors (f32 or i64) and `metadata` into safetensors bytes, sorted by name.
pub fn to_safetensors(tensors: &[(String, Tensor)], metadata: Option<HashMap<String, String>>) -> Result<Vec<u8>> {
    let mut sorted: Vec<&(String, Tensor)> = tensors.iter().collect();
    sorted.sort_by(|a, b| a.0.cmp(&b.0));
    let data = sorted
        .iter()
        .map(|(name, t)| {
            let t = t.to_device(Device::Cpu).contiguous();
            let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
            let (dtype, bytes) = match t.kind() {
                Kind::Int64 => (Dtype::I64, Vec::<i64>::try_from(t.flatten(0, -1))?.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>()),
                _ => (Dtype::F32, Vec::<f32>::try_from(t.to_kind(Kind::Float).flatten(0, -1))?.iter().flat_map(|v| v.to_le_bytes()).collect()),
            };
            Ok((name.as_str(), dtype, shape, bytes))
        })
        .collect::<Result<Vec<_>>>()?;
    let views = data
        .iter()
        .map(|(name, dtype, shape, bytes)| Ok((*name, TensorView::new(*dtype, shape.clone(), bytes)?)))
        .collect::<Result<Vec<_>, safetensors::SafeTensorError>>()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    safetensors::serialize(views, &metadata).map_err(|e| anyhow::anyhow!("{e:?}"))
}

/// The `format` metadata value of policy files, before the version number.
pub const POLICY_FORMAT: &str = "td3fd-policy/v";
/// The policy file layout this build writes and reads: the tensor names of [`crate::networks`],
/// an actor alone or a mixed policy (`imitation.actor.*`, `critic1.*`, optionally `critic2.*`).
pub const POLICY_FORMAT_VERSION: u32 = 1;

/// A policy's tensors as the bytes of a policy file or broadcast: [`to_safetensors`] with
/// `format = "td3fd-policy/v1"` in the metadata (one key: safetensors writes a metadata map in
/// its hash order, and the same weights must give the same bytes).
pub fn policy_bytes(tensors: &[(String, Tensor)]) -> Result<Vec<u8>> {
    let metadata = HashMap::from([("format".to_string(), format!("{POLICY_FORMAT}{POLICY_FORMAT_VERSION}"))]);
    to_safetensors(tensors, Some(metadata))
}

/// Checks a policy's `format` (safetensors metadata): another format, or a version this build
/// does not read, is refused naming what it found. Without it the bytes come from a build that
/// did not write it yet, whose layout is version 1.
pub fn check_policy_format(metadata: Option<&HashMap<String, String>>) -> Result<()> {
    let Some(format) = metadata.and_then(|m| m.get("format")) else { return Ok(()) };
    match format.strip_prefix(POLICY_FORMAT).map(str::parse::<u32>) {
        Some(Ok(POLICY_FORMAT_VERSION)) => Ok(()),
        Some(Ok(v)) => bail!("policy format version {v} is not one this build reads (it reads {POLICY_FORMAT_VERSION}): a newer td3fd wrote it"),
        _ => bail!("format {format:?} is not a td3fd policy ({POLICY_FORMAT}<version>)"),
    }
}

/// One tensor of a parsed safetensors file as a CPU tensor (f32 or i64).
pub fn tensor_from(st: &SafeTensors<'_>, name: &str) -> Result<Tensor> {
    let view = st.tensor(name).map_err(|_| anyhow::anyhow!("tensor {name} is missing"))?;
    let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
    let data = view.data();
    Ok(match view.dtype() {
        Dtype::F32 => Tensor::from_slice(&data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect::<Vec<f32>>()).reshape(&shape),
        Dtype::I64 => {
            Tensor::from_slice(&data.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes"))).collect::<Vec<i64>>()).reshape(&shape)
        }
        other => bail!("tensor {name} is {other:?}, expected F32 or I64"),
    })
}

/// Every variable of `vs` as f32 safetensors bytes, sorted by name.
pub fn export_safetensors(vs: &nn::VarStore) -> anyhow::Result<Vec<u8>> {
    let variables: Vec<(String, Tensor)> = vs.variables().into_iter().collect();
    to_safetensors(&variables, None)
}

/// Loads safetensors bytes into `vs`: every variable of `vs` must be present with its shape.
pub fn load_safetensors(vs: &nn::VarStore, bytes: &[u8]) -> anyhow::Result<()> {
    let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| anyhow::anyhow!("not a safetensors payload: {e:?}"))?;
    tch::no_grad(|| {
        for (name, mut var) in vs.variables() {
            let value = tensor_from(&st, &name)?;
            anyhow::ensure!(value.kind() == Kind::Float, "tensor {name} is {:?}, expected F32", value.kind());
            anyhow::ensure!(value.size() == var.size(), "tensor {name} has shape {:?}, expected {:?}", value.size(), var.size());
            var.copy_(&value.to_device(var.device()));
        }
        Ok(())
    })
}
