//! The load run (`tests::load`): 64 writers over gRPC and 8 over iceoryx2 (each on its
//! own connection or port and with a policy stream from the learner, as actor processes), against
//! one replay server with the write-ahead log and one learner training from it, for 5 minutes.
//! Prints one Markdown row (RELIABILITY.md keeps the latest) and fails if anything acknowledged
//! is missing or doubled.
//!
//! ```text
//! cargo bench -p td3fd --bench load                     # 64 + 8 writers and the learner, 300 s
//! LOAD_GRPC=16 LOAD_SHM=0 LOAD_SECONDS=60 LOAD_LEARNER=0 cargo bench -p td3fd --bench load
//! ```

use std::time::Duration;

use tests::load::{LoadReport, LoadSpec};

fn env<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn main() {
    let spec = LoadSpec {
        grpc_writers: env("LOAD_GRPC", 64),
        shm_writers: env("LOAD_SHM", 8),
        duration: Duration::from_secs(env("LOAD_SECONDS", 300)),
        batches_per_s: env("LOAD_BATCHES_PER_S", 2.0),
        buffer_size: env("LOAD_BUFFER_SIZE", 50_000),
        learner: env("LOAD_LEARNER", 1) != 0,
    };
    eprintln!("load: {spec:?}");
    let dir = tempfile::tempdir().unwrap();
    let report = tests::load::run(env!("CARGO_BIN_EXE_td3fd").as_ref(), dir.path(), &spec);
    println!("{}\n{}", LoadReport::MARKDOWN_HEADER, report.markdown_row(&format!("{} gRPC + {} iceoryx2", spec.grpc_writers, spec.shm_writers)));
    println!(
        "learner updates (or sampled batches): {}, policies received per writer: {:?}, rejects: {}",
        report.sampled_batches, report.policies_received, report.rejects
    );
    assert_eq!(report.stored, report.acked, "acknowledged transitions missing or extra: {report:?}");
    assert_eq!(report.duplicates, 0, "{report:?}");
}
