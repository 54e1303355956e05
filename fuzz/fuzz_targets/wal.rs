//! A write-ahead log as the replay server reads one at start (`Wal::open` → recovery, then each
//! record's body decoded as a batch, LZ4 frames included): a damaged log is cut (a torn tail) or
//! refused naming file and offset, never misread, never a panic. Inputs whose first byte is odd
//! are a record body alone (reaching the batch decoder without a valid record frame around it);
//! the others are a segment file's bytes.
#![no_main]

use std::sync::OnceLock;

use libfuzzer_sys::fuzz_target;
use replay_server::{Replay, ReplayConfig};

fn replay() -> &'static Replay {
    static REPLAY: OnceLock<Replay> = OnceLock::new();
    REPLAY.get_or_init(|| Replay::open(ReplayConfig::default()).expect("an in-memory replay"))
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else { return };
    let frames = replay().frame_maker();
    if mode & 1 == 1 {
        let _ = replay_server::wal::check_record_body(rest, &frames);
        return;
    }
    let dir = tempfile::tempdir().expect("a temporary directory");
    std::fs::write(dir.path().join(format!("{:020}.wal", 1 + u64::from(mode >> 1))), rest).expect("writing the segment");
    if let Ok((_wal, recovered)) = replay_server::wal::Wal::<()>::open(dir.path(), 0, replay_server::wal::WalRecovery::Truncate, Box::new(|_, ()| {})) {
        for (_, body) in &recovered.records {
            let _ = replay_server::wal::check_record_body(body, &frames);
        }
    }
});
