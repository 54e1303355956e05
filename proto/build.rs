//! Generates the td3fd.v1 types and services with a vendored protoc (no system protoc needed)
//! and writes the file descriptor set that gRPC reflection serves.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "proto/td3fd/v1/td3fd.proto";
    println!("cargo:rerun-if-changed={proto}");
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);

    let mut config = prost_build::Config::new();
    config.protoc_executable(protoc_bin_vendored::protoc_bin_path()?);
    // Depth frames decode as `Bytes` slices of the request buffer instead of fresh Vecs.
    config.bytes(["."]);

    tonic_prost_build::configure().file_descriptor_set_path(out_dir.join("td3fd_descriptor.bin")).compile_with_config(config, &[proto], &["proto"])?;
    Ok(())
}
