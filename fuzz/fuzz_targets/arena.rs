//! An actor's frame arena file as the replay server maps it: any file must be refused with the
//! reason, or mapped with every slot readable and countable, never a read past its end. The
//! first byte picks the server generation and whether the file is sized as its header says
//! (so that the fuzzer reaches mappings); the rest is the file.
#![no_main]

use libfuzzer_sys::fuzz_target;
use replay_server::arena::ServerArena;

const NAME: &str = "td3fd-frames.fuzz.1.2";

fn dir() -> &'static std::path::Path {
    static DIR: std::sync::OnceLock<tempfile::TempDir> = std::sync::OnceLock::new();
    DIR.get_or_init(|| tempfile::tempdir_in("/dev/shm").or_else(|_| tempfile::tempdir()).unwrap()).path()
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, file)) = data.split_first() else { return };
    let path = dir().join(NAME);
    std::fs::write(&path, file).unwrap();
    if mode & 1 != 0 && file.len() >= 16 {
        let slots = u64::from(u32::from_le_bytes(file[12..16].try_into().unwrap()));
        if slots <= 64 {
            let len = (64 + 8 * slots).div_ceil(4096) * 4096 + slots * sim::DEPTH_FRAME_BYTES as u64;
            std::fs::OpenOptions::new().write(true).open(&path).unwrap().set_len(len).unwrap();
        }
    }
    if let Ok(arena) = ServerArena::open(dir(), NAME, 1 + u32::from(mode >> 1)) {
        for slot in 0..arena.slots() {
            arena.hold(slot);
            std::hint::black_box(arena.frame(slot).iter().map(|&b| u32::from(b)).sum::<u32>());
            arena.release(slot);
        }
    }
});
