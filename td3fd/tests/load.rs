//! The CI-sized load run (`tests::load`): 12 writers over gRPC and 4 over iceoryx2, each with its
//! own connection or port and a policy stream from the learner, against one replay server with
//! the write-ahead log and one learner training from it, for 20 s: every acknowledged transition
//! is stored, none twice, none refused, every writer receives policies, and the processes' memory
//! stays within what their buffers hold. The figures are printed (not asserted: the machine is
//! shared); the 64 + 8 writer run is `cargo bench -p td3fd --bench load`.

use std::time::Duration;

use tests::load::{LoadReport, LoadSpec};

#[test]
fn sixteen_writers_and_a_learner_lose_nothing_double_nothing_and_stay_in_memory() {
    let dir = tempfile::tempdir().unwrap();
    let spec = LoadSpec { grpc_writers: 12, shm_writers: 4, duration: Duration::from_secs(20), batches_per_s: 2.0, buffer_size: 20_000, learner: true };
    let report = tests::load::run(env!("CARGO_BIN_EXE_td3fd").as_ref(), dir.path(), &spec);
    eprintln!("{}\n{}", LoadReport::MARKDOWN_HEADER, report.markdown_row("CI, 12 gRPC + 4 iceoryx2 + learner"));
    assert!(report.acked > 0 && report.sampled_batches > 0, "{report:?}");
    assert_eq!(report.stored, report.acked, "every acknowledged transition stored, nothing else: {report:?}");
    assert_eq!((report.duplicates, report.rejects), (0, 0), "{report:?}");
    assert!(report.policies_received.is_some_and(|(fewest, _)| fewest > 0), "every writer received the learner's policy: {report:?}");
    // The buffer holds at most 20 000 transitions of ≈ 8 KB (consecutive steps share a frame):
    // ≈ 160 MB, plus the process's own ≈ 100 MB and the log's buffers.
    assert!(report.rss_mib.1 < 600.0, "the server's memory grew past what its buffer holds: {report:?}");
}
