//! A replay snapshot file's bytes, as the replay server reads one at start: anything but a
//! valid snapshot is refused with an error, never a panic (or an allocation the file's length
//! does not justify).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = replay_server::snapshot::decode(data, 4096, false);
});
