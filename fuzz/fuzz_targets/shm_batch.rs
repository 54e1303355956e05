//! A batch from shared memory, as the replay server's iceoryx2 intake reads it: any bytes must
//! be refused with an error naming a field, never a panic. Arenas are looked up in a folder
//! with none, so every slot reference is refused too.
#![no_main]

use libfuzzer_sys::fuzz_target;
use replay_server::arena::ServerArenas;
use replay_server::shm_batch::{FrameSource, decode};

fuzz_target!(|data: &[u8]| {
    let mut arenas = ServerArenas::new(std::path::Path::new("/nonexistent/td3fd-fuzz"), 1);
    let _ = decode(data, &mut arenas, |source| match source {
        FrameSource::Inline(bytes) => bytes.len(),
        FrameSource::Slot(arena, slot) => arena.frame(slot).len(),
    });
});
