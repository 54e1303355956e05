//! The replay server's side of the actors' frame arenas: maps the arena a batch names (after
//! checking its name and header), reads frames in place and counts the holds on their slots, and
//! keeps the open arenas by name for the intake thread. The layout, the actors' side and the
//! `SIGBUS` guard that every mapping is registered with are the shared part, in
//! [`replay_client::arena`]; the rules of who may reuse a slot are in its module docs.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::Ordering;

use contracts::{DEPTH_FRAME_BYTES, InvalidField};
use replay_client::arena::{ARENA_PREFIX, ARENA_SLOTS, HEADER_BYTES, MAGIC, Mapping, VERSION, file_len, hold_count, hold_generation};

/// Why the server cannot use an arena a batch names.
#[derive(Debug, Clone, PartialEq)]
pub enum ArenaError {
    /// The name or the file is not a usable arena: the batch is refused as malformed.
    Invalid(InvalidField),
    /// It cannot be mapped now (out of file descriptors, memory or [`replay_client::arena::fault::CAPACITY`]): the
    /// batch is not stored, and its writer resends it.
    Unavailable(String),
}

impl ArenaError {
    /// An I/O error while `doing` something with an arena: transient for a lack of descriptors
    /// or memory, otherwise (no such file, no permission, …) invalid.
    fn of_io(doing: &str, e: std::io::Error) -> ArenaError {
        let transient = matches!(e.raw_os_error(), Some(libc::EMFILE | libc::ENFILE | libc::ENOMEM | libc::EAGAIN | libc::EINTR | libc::ENOBUFS))
            || e.kind() == std::io::ErrorKind::OutOfMemory;
        if transient { ArenaError::Unavailable(format!("{doing}: {e}")) } else { ArenaError::Invalid(InvalidField::new("arena", format!("{doing}: {e}"))) }
    }
}

impl std::fmt::Display for ArenaError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ArenaError::Invalid(field) => field.fmt(f),
            ArenaError::Unavailable(why) => write!(f, "arena unavailable for now: {why}"),
        }
    }
}

impl std::error::Error for ArenaError {}

/// An actor's arena as the replay server maps it: frames are read in place, holds counted.
#[derive(Debug)]
pub struct ServerArena {
    map: Mapping,
    generation: u32,
}

impl ServerArena {
    /// Opens arena file `name` (as a batch names it) in `dir` for the server of `generation`.
    /// The error names what is wrong with the name or the file ([`ArenaError::Invalid`]), or
    /// says why it cannot be mapped now ([`ArenaError::Unavailable`]: out of descriptors,
    /// memory or table entries; the batch is worth resending).
    pub fn open(dir: &Path, name: &str, generation: u32) -> Result<Arc<ServerArena>, ArenaError> {
        let bad = |why: String| ArenaError::Invalid(InvalidField::new("arena", why));
        if !name.starts_with(ARENA_PREFIX) || name.len() > 255 || !name.bytes().all(|b| b.is_ascii_alphanumeric() || b"._:-".contains(&b)) {
            return Err(bad(format!("{name:?} is not a frame arena name ({ARENA_PREFIX}…, [A-Za-z0-9._:-])")));
        }
        let path = dir.join(name);
        let io = |doing: &str, e: std::io::Error| ArenaError::of_io(&format!("{doing} {}", path.display()), e);
        let file = std::fs::OpenOptions::new().read(true).write(true).open(&path).map_err(|e| io("opening", e))?;
        let meta = file.metadata().map_err(|e| io("reading the size of", e))?;
        if !meta.is_file() || meta.len() < HEADER_BYTES as u64 {
            return Err(bad(format!("{} is not a frame arena ({} bytes)", path.display(), meta.len())));
        }
        let mut header = [0u8; HEADER_BYTES];
        {
            use std::os::unix::fs::FileExt;
            file.read_exact_at(&mut header, 0).map_err(|e| io("reading", e))?;
        }
        let word = |at: usize| u32::from_le_bytes(header[at..at + 4].try_into().expect("4 bytes"));
        if &header[..4] != MAGIC || word(4) != VERSION {
            return Err(bad(format!("{} is not a version {VERSION} frame arena", path.display())));
        }
        if word(8) as usize != DEPTH_FRAME_BYTES {
            return Err(bad(format!("{} has {}-byte slots, frames are {DEPTH_FRAME_BYTES}", path.display(), word(8))));
        }
        let slots = word(12) as usize;
        if slots > ARENA_SLOTS as usize {
            return Err(bad(format!("{} declares {slots} slots, at most {ARENA_SLOTS}", path.display())));
        }
        let len = file_len(slots);
        if slots == 0 || meta.len() != len as u64 {
            return Err(bad(format!("{} is {} bytes, {slots} slots need {len}", path.display(), meta.len())));
        }
        let map = Mapping::map(&file, len, slots).map_err(|e| io("mapping", e))?;
        Ok(Arc::new(ServerArena { map, generation }))
    }

    /// Whether reading the arena faulted since it was mapped (its file shrank): its frames now
    /// read as zeros, and it is not used for new batches.
    pub fn spoiled(&self) -> bool {
        self.map.spoiled()
    }

    /// Slots in the arena.
    pub fn slots(&self) -> u32 {
        self.map.slots() as u32
    }

    /// Counts one more stored frame on `slot` (a hold of an earlier server is replaced).
    pub fn hold(&self, slot: u32) {
        let word = self.map.hold(slot);
        let mut current = word.load(Ordering::Acquire);
        loop {
            let next = if hold_generation(current) == self.generation { current + 1 } else { u64::from(self.generation) << 32 | 1 };
            match word.compare_exchange_weak(current, next, Ordering::AcqRel, Ordering::Acquire) {
                Ok(_) => return,
                Err(seen) => current = seen,
            }
        }
    }

    /// Counts one stored frame on `slot` gone (left alone if a later server took the slot over).
    pub fn release(&self, slot: u32) {
        let word = self.map.hold(slot);
        let mut current = word.load(Ordering::Acquire);
        while hold_generation(current) == self.generation && hold_count(current) > 0 {
            match word.compare_exchange_weak(current, current - 1, Ordering::AcqRel, Ordering::Acquire) {
                Ok(_) => return,
                Err(seen) => current = seen,
            }
        }
    }

    /// The frame in `slot`.
    pub fn frame(&self, slot: u32) -> &[u8] {
        self.map.frame(slot)
    }
}

/// The server's open arenas by name, for the intake thread; arenas unused for a while are let go
/// (frames still stored keep their mapping).
#[derive(Debug)]
pub struct ServerArenas {
    dir: PathBuf,
    generation: u32,
    open: std::collections::HashMap<String, (Arc<ServerArena>, std::time::Instant)>,
}

impl ServerArenas {
    /// Arenas in `dir` for the server of `generation` (non-zero).
    pub fn new(dir: &Path, generation: u32) -> Self {
        assert_ne!(generation, 0, "generation 0 means no server");
        ServerArenas { dir: dir.to_owned(), generation, open: Default::default() }
    }

    /// The arena called `name`, opened on first use. One whose file shrank under its mapping
    /// ([`ServerArena::spoiled`]) is opened afresh, which refuses the shrunk file.
    pub fn get(&mut self, name: &str) -> Result<Arc<ServerArena>, ArenaError> {
        let now = std::time::Instant::now();
        if let Some((arena, used)) = self.open.get_mut(name) {
            if !arena.spoiled() {
                *used = now;
                return Ok(arena.clone());
            }
            tracing::warn!(arena = name, "an actor's frame arena shrank while mapped; its frames read as zeros and it is let go");
            self.open.remove(name);
        }
        let arena = ServerArena::open(&self.dir, name, self.generation)?;
        tracing::info!(arena = name, slots = arena.slots(), "mapped an actor's frame arena");
        self.open.insert(name.to_owned(), (arena.clone(), now));
        if self.open.len().is_multiple_of(64) {
            self.forget_idle(std::time::Duration::from_secs(60));
        }
        Ok(arena)
    }

    /// Lets go of arenas no batch named within `idle`.
    pub fn forget_idle(&mut self, idle: std::time::Duration) {
        self.open.retain(|_, (_, used)| used.elapsed() < idle);
    }
}

/// A generation for a server starting now: non-zero, and different from the last server's.
pub fn new_generation() -> u32 {
    let t = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(1, |d| d.as_nanos() as u64);
    let g = (t ^ (t >> 32) ^ u64::from(std::process::id()) << 16) as u32;
    g.max(1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use replay_client::arena::{ClientArena, fault};

    fn dir() -> tempfile::TempDir {
        tempfile::tempdir().unwrap()
    }

    #[test]
    fn a_slot_held_by_the_server_is_not_reused_until_released() {
        let d = dir();
        let client = ClientArena::create_in(d.path(), "arena-actor", 2).unwrap();
        let server = ServerArena::open(d.path(), client.name(), 7).unwrap();
        client.set_server_generation(7);
        let mut a = client.frame().unwrap();
        a.fill(3);
        let a = a.freeze();
        let (_, slot) = a.slot().unwrap();
        server.hold(slot);
        assert_eq!(server.frame(slot), &[3u8; DEPTH_FRAME_BYTES][..], "the server reads the actor's bytes in place");
        drop(a);
        let b = client.frame().unwrap().freeze();
        assert_ne!(b.slot().unwrap().1, slot, "held by the server: not handed out again");
        assert!(client.frame().is_none(), "two slots, both taken");
        server.release(slot);
        let c = client.frame().expect("released by the server: free again").freeze();
        assert_eq!(c.slot().unwrap().1, slot);
    }

    #[test]
    fn a_new_server_frees_what_the_old_one_held() {
        let d = dir();
        let client = ClientArena::create_in(d.path(), "arena-actor", 1).unwrap();
        let old = ServerArena::open(d.path(), client.name(), 1).unwrap();
        client.set_server_generation(1);
        let f = client.frame().unwrap().freeze();
        old.hold(f.slot().unwrap().1);
        drop(f);
        assert!(client.frame().is_none());
        client.set_server_generation(2);
        assert!(client.frame().is_some(), "the old server is gone; its hold does not count");
    }

    /// The refusal of an arena that is not usable.
    fn refused(opened: Result<Arc<ServerArena>, ArenaError>) -> InvalidField {
        match opened.unwrap_err() {
            ArenaError::Invalid(field) => field,
            other => panic!("not a refusal: {other}"),
        }
    }

    #[test]
    fn bad_names_and_files_are_refused_with_the_reason() {
        let d = dir();
        assert!(refused(ServerArena::open(d.path(), "../etc/passwd", 1)).reason.contains("not a frame arena name"));
        assert!(refused(ServerArena::open(d.path(), "td3fd-frames.missing", 1)).reason.contains("opening"));
        std::fs::write(d.path().join("td3fd-frames.junk"), vec![0u8; 4096]).unwrap();
        let e = refused(ServerArena::open(d.path(), "td3fd-frames.junk", 1));
        assert_eq!(e.field, "arena");
        assert!(e.reason.contains("not a version 1 frame arena"), "{e}");
    }

    #[test]
    fn a_header_declaring_more_slots_than_an_arena_has_is_refused_before_mapping() {
        let d = dir();
        let slots = ARENA_SLOTS + 1;
        let mut header = vec![0u8; HEADER_BYTES];
        header[..4].copy_from_slice(MAGIC);
        header[4..8].copy_from_slice(&VERSION.to_le_bytes());
        header[8..12].copy_from_slice(&(DEPTH_FRAME_BYTES as u32).to_le_bytes());
        header[12..16].copy_from_slice(&slots.to_le_bytes());
        let path = d.path().join("td3fd-frames.huge.1.2");
        std::fs::write(&path, &header).unwrap();
        // A sparse file of exactly the declared size: only the bound stops it.
        std::fs::OpenOptions::new().write(true).open(&path).unwrap().set_len(file_len(slots as usize) as u64).unwrap();
        let e = refused(ServerArena::open(d.path(), "td3fd-frames.huge.1.2", 1));
        assert!(e.reason.contains(&format!("at most {ARENA_SLOTS}")), "{e}");
    }

    /// The SIGBUS attack: the actor's file is cut short while the server maps it and holds a
    /// frame in it. Without the guard, the reads below end the test process.
    #[test]
    fn an_arena_shrunk_under_its_mapping_reads_zeros_and_is_let_go() {
        let d = dir();
        let client = ClientArena::create_in(d.path(), "shrinking", 4).unwrap();
        let mut arenas = ServerArenas::new(d.path(), 9);
        let server = arenas.get(client.name()).unwrap();
        let mut f = client.frame().unwrap();
        f.fill(7);
        let f = f.freeze();
        let (_, slot) = f.slot().unwrap();
        server.hold(slot);
        assert_eq!(server.frame(slot)[0], 7);
        assert!(!server.spoiled());
        let faults = fault::faults();

        std::fs::OpenOptions::new().write(true).open(d.path().join(client.name())).unwrap().set_len(0).unwrap();
        assert!(server.frame(slot).iter().all(|&b| b == 0), "the shrunk arena's frame reads as zeros");
        assert!(server.spoiled(), "and the arena is marked");
        server.release(slot);
        server.hold(slot);
        assert!(f.bytes().iter().all(|&b| b == 0), "the actor's own mapping survives too");
        assert!(fault::faults() >= faults + 2, "both faults counted");

        let e = match arenas.get(client.name()) {
            Err(ArenaError::Invalid(field)) => field,
            other => panic!("a spoiled arena is reopened, and the shrunk file refused: {other:?}"),
        };
        assert!(e.reason.contains("0 bytes"), "{e}");
    }

    #[test]
    fn io_errors_that_pass_are_unavailable_the_rest_invalid() {
        let of = |code| ArenaError::of_io("opening x", std::io::Error::from_raw_os_error(code));
        assert!(matches!(of(libc::EMFILE), ArenaError::Unavailable(_)));
        assert!(matches!(of(libc::ENOMEM), ArenaError::Unavailable(_)));
        assert!(matches!(of(libc::ENOENT), ArenaError::Invalid(_)));
        assert!(matches!(of(libc::EACCES), ArenaError::Invalid(_)));
    }
}
