//! A replay snapshot file's bytes, as the replay server reads one at start: anything but a
//! valid snapshot is refused with an error, never a panic (or an allocation the file's length
//! does not justify). Half the inputs are taken as they are (magic, version, length and CRC
//! checks); the other half as a snapshot's body, framed with a valid header and CRC-32 so that
//! the mutations reach the parser behind the checksum.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else { return };
    if mode & 1 == 0 {
        let _ = replay_server::snapshot::decode(rest, 4096, false);
        return;
    }
    let version = 1 + u32::from(mode >> 1) % replay_server::snapshot::VERSION;
    let mut file = b"TD3FDRPL".to_vec();
    file.extend_from_slice(&version.to_le_bytes());
    file.extend_from_slice(&(rest.len() as u64).to_le_bytes());
    file.extend_from_slice(rest);
    let crc = crc32fast::hash(&file);
    file.extend_from_slice(&crc.to_le_bytes());
    let _ = replay_server::snapshot::decode(&file, 4096, mode & 2 != 0);
});
