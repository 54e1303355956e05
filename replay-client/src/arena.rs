//! Frame arenas: depth frames written once, by the actor, into shared memory that the replay
//! buffer keeps — the zero-copy half of the iceoryx2 intake.
//!
//! Each [`ShmWriter`](crate::shm::ShmWriter) owns one arena: a file in `/dev/shm` of fixed-size
//! frame slots. The actor writes a frame into a free slot ([`ClientArena::frame`]: render into
//! it, or copy into it), the batch sent over iceoryx2 names the slot instead of carrying 8 000
//! bytes, and the replay server maps the arena and stores the slot itself as the frame
//! (`replay_server::arena`). Nothing is copied on the server; a frame costs the actor one write.
//!
//! Who may reuse a slot: each slot has a hold word in the arena, `server generation << 32 |
//! count`, that the server raises for every stored frame on the slot and lowers when the frame
//! is evicted. The actor reuses a slot only when it holds no handle to it and the word says no
//! frame of the *current* server holds it (a count of 0, or a generation of a server that is
//! gone). So a slot is never written while the buffer holds it, and a server restart frees
//! every slot its predecessor held. An actor can only ever spoil its own frames: arenas are
//! per actor, and the server never writes a frame.
//!
//! A shrunk arena: [`ClientArena`] sizes its file once and never touches the length again, but
//! any process of the actor's user could truncate it while the server maps it, and reading a
//! mapped page past the end of a file raises `SIGBUS`. Every mapping is therefore registered
//! with a `SIGBUS` handler ([`fault`]) that, for a fault inside an arena, maps zero pages over
//! the rest of that mapping and marks the arena spoiled: the faulting read goes on and reads
//! zeros, the server drops the arena (its next lookup reopens it, and the reopen refuses
//! the shrunk file), and everyone else's frames are untouched. Faults outside arenas go to the
//! handler that was there before (Rust's stack-overflow handler, or the default: a core dump).
//! This costs nothing per frame, where copying every frame out of the arena on receive (the
//! other way to be safe) would cost a copy per frame and the zero-copy intake with it.
//!
//! ```text
//! arena := header (64 bytes: magic "TDFA" · version u32 (1) · slot_bytes u32 · slots u32 · 0…)
//!          · hold u64 × slots · (pad to 4 096) · frame u8[slot_bytes] × slots
//! ```
//!
//! The file is removed by its actor when the writer goes (the server's mapping outlives the name);
//! one left by an actor that was killed is removed by the next writer or server that looks
//! ([`remove_abandoned`]: a live writer holds a lock on its file).
//!
//! This is the workspace's one module that maps memory, so it allows `unsafe`; every block says
//! why it holds.
#![allow(unsafe_code)]

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use anyhow::{Context, Result};
use contracts::DEPTH_FRAME_BYTES;

/// Where arenas live: the same tmpfs iceoryx2 uses for its shared memory.
pub const ARENA_DIR: &str = "/dev/shm";
/// Every arena file's name starts with this.
pub const ARENA_PREFIX: &str = "td3fd-frames.";
/// Frame slots in one actor's arena (500 MiB of address space; tmpfs only backs the slots
/// that have been written). An actor whose frames fill them all sends further frames inline.
pub const ARENA_SLOTS: u32 = 1 << 16;
/// An arena file's first bytes.
pub const MAGIC: &[u8; 4] = b"TDFA";
/// The layout version in the header.
pub const VERSION: u32 = 1;
/// Bytes of the header (magic, version, slot size, slot count, zeros).
pub const HEADER_BYTES: usize = 64;

fn frames_offset(slots: usize) -> usize {
    (HEADER_BYTES + 8 * slots).div_ceil(4096) * 4096
}

/// The length of an arena file of `slots` slots: a file of any other length is not one.
pub fn file_len(slots: usize) -> usize {
    frames_offset(slots) + slots * DEPTH_FRAME_BYTES
}

/// A shared mapping of an arena file (either side), registered with the [`fault`] handler.
#[derive(Debug)]
pub struct Mapping {
    base: *mut u8,
    len: usize,
    slots: usize,
    guard: fault::Registration,
}

// SAFETY: the mapping is plain shared memory; frames are written only through a `FrameWriter`
// (one per slot, never while anyone reads it) and hold words only atomically.
unsafe impl Send for Mapping {}
// SAFETY: see above.
unsafe impl Sync for Mapping {}

impl Mapping {
    /// Maps `len` bytes of `file`, an arena of `slots` slots whose length the caller checked
    /// ([`file_len`]); fails when the fault handler's table is full.
    pub fn map(file: &std::fs::File, len: usize, slots: usize) -> std::io::Result<Mapping> {
        use std::os::fd::AsRawFd;
        // SAFETY: a fresh shared mapping of `len` bytes of an open file; checked for failure.
        let base = unsafe { libc::mmap(std::ptr::null_mut(), len, libc::PROT_READ | libc::PROT_WRITE, libc::MAP_SHARED, file.as_raw_fd(), 0) };
        if base == libc::MAP_FAILED {
            return Err(std::io::Error::last_os_error());
        }
        match fault::register(base as usize, len) {
            Some(guard) => Ok(Mapping { base: base.cast(), len, slots, guard }),
            None => {
                // SAFETY: unmaps the mapping made above, which nothing refers to yet.
                unsafe { libc::munmap(base, len) };
                Err(std::io::Error::new(std::io::ErrorKind::OutOfMemory, format!("more than {} frame arenas mapped at once", fault::CAPACITY)))
            }
        }
    }

    /// Whether a read of this mapping faulted (its file shrank) and now reads zeros.
    pub fn spoiled(&self) -> bool {
        self.guard.spoiled()
    }

    /// Slots in the arena.
    pub fn slots(&self) -> usize {
        self.slots
    }

    /// The hold word of `slot` (see the module docs; [`hold_generation`], [`hold_count`]).
    ///
    /// # Panics
    /// If `slot` is not below [`slots`](Self::slots).
    pub fn hold(&self, slot: u32) -> &AtomicU64 {
        assert!((slot as usize) < self.slots, "slot {slot} of {}", self.slots);
        // SAFETY: in bounds (asserted), 8-aligned (page-aligned base, 64-byte header), and hold
        // words are only ever accessed atomically.
        unsafe { &*self.base.add(HEADER_BYTES + 8 * slot as usize).cast::<AtomicU64>() }
    }

    /// The frame in `slot`, to read. Callers hold the slot (see the module docs): nobody
    /// writes it while the returned slice lives.
    ///
    /// # Panics
    /// If `slot` is not below [`slots`](Self::slots).
    pub fn frame(&self, slot: u32) -> &[u8] {
        // SAFETY: `frame_ptr` is in bounds with DEPTH_FRAME_BYTES behind it; writers keep off a
        // held slot.
        unsafe { std::slice::from_raw_parts(self.frame_ptr(slot), DEPTH_FRAME_BYTES) }
    }

    fn frame_ptr(&self, slot: u32) -> *mut u8 {
        assert!((slot as usize) < self.slots, "slot {slot} of {}", self.slots);
        // SAFETY: in bounds of the mapping (asserted above; the file has `slots` frames).
        unsafe { self.base.add(frames_offset(self.slots) + slot as usize * DEPTH_FRAME_BYTES) }
    }
}

impl Drop for Mapping {
    fn drop(&mut self) {
        // Unregistered first: a fault in this range is no longer this mapping's once it goes.
        self.guard.release();
        // SAFETY: unmaps exactly what `map` mapped (zero pages the fault handler put over part
        // of it included); nothing refers to it any more (every user holds an `Arc` of its arena).
        unsafe { libc::munmap(self.base.cast(), self.len) };
    }
}

/// The `SIGBUS` guard of arena mappings (see the module docs): a fixed table of mapped ranges
/// that the handler searches without locks or allocation, so it is safe to run in a handler.
pub mod fault {
    use std::sync::OnceLock;
    use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};

    /// Arena mappings one process can hold at once (each holds a few words of this table; a
    /// server keeps an arena mapped while its buffer holds a frame of it).
    pub const CAPACITY: usize = 4096;
    /// `len` of an entry being filled in.
    const CLAIMED: usize = usize::MAX;

    struct Range {
        base: AtomicUsize,
        /// 0: free; [`CLAIMED`]: being filled in; otherwise the mapping's length.
        len: AtomicUsize,
        spoiled: AtomicBool,
    }

    static RANGES: [Range; CAPACITY] = [const { Range { base: AtomicUsize::new(0), len: AtomicUsize::new(0), spoiled: AtomicBool::new(false) } }; CAPACITY];
    static FAULTS: AtomicU64 = AtomicU64::new(0);
    static PAGE: AtomicUsize = AtomicUsize::new(4096);
    /// The `SIGBUS` action before ours, to hand faults outside arenas to.
    static PREVIOUS: OnceLock<libc::sigaction> = OnceLock::new();

    /// Faults in arena mappings this process has survived (each spoils one arena).
    pub fn faults() -> u64 {
        FAULTS.load(Ordering::Relaxed)
    }

    /// One mapped range in the table; [`release`](Self::release) it before unmapping.
    #[derive(Debug)]
    pub(super) struct Registration(usize);

    impl Registration {
        pub(super) fn spoiled(&self) -> bool {
            RANGES[self.0].spoiled.load(Ordering::Acquire)
        }

        pub(super) fn release(&self) {
            let r = &RANGES[self.0];
            r.len.store(CLAIMED, Ordering::Release);
            r.spoiled.store(false, Ordering::Relaxed);
            r.base.store(0, Ordering::Relaxed);
            r.len.store(0, Ordering::Release);
        }
    }

    /// Registers `len` mapped bytes at `base` (installing the handler on first use); None when
    /// the table is full.
    pub(super) fn register(base: usize, len: usize) -> Option<Registration> {
        install();
        let index = RANGES.iter().position(|r| r.len.compare_exchange(0, CLAIMED, Ordering::AcqRel, Ordering::Relaxed).is_ok())?;
        let r = &RANGES[index];
        r.spoiled.store(false, Ordering::Relaxed);
        r.base.store(base, Ordering::Relaxed);
        r.len.store(len, Ordering::Release);
        Some(Registration(index))
    }

    fn install() {
        PREVIOUS.get_or_init(|| {
            // SAFETY: sysconf has no preconditions.
            let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
            if page > 0 {
                PAGE.store(page as usize, Ordering::Relaxed);
            }
            // SAFETY: a zeroed sigaction is a valid value to fill in; `on_sigbus` has the
            // SA_SIGINFO signature; `previous` receives the action it replaces.
            unsafe {
                let mut action: libc::sigaction = std::mem::zeroed();
                action.sa_sigaction = on_sigbus as *const () as libc::sighandler_t;
                action.sa_flags = libc::SA_SIGINFO | libc::SA_ONSTACK;
                libc::sigemptyset(&mut action.sa_mask);
                let mut previous: libc::sigaction = std::mem::zeroed();
                if libc::sigaction(libc::SIGBUS, &action, &mut previous) != 0 {
                    previous.sa_sigaction = libc::SIG_DFL;
                }
                previous
            }
        });
    }

    /// The handler: a fault inside a registered arena gets zero pages from the faulting page to
    /// the end of that mapping (the file ends at or before that page, so nothing after it is
    /// backed either) and the faulting read is retried; any other `SIGBUS` goes to the previous
    /// action. Only atomics and `mmap`/`sigaction` system calls: async-signal-safe.
    extern "C" fn on_sigbus(signal: libc::c_int, info: *mut libc::siginfo_t, context: *mut libc::c_void) {
        // SAFETY: the kernel passes a valid siginfo to an SA_SIGINFO handler; si_addr is
        // meaningful for kernel-raised faults (si_code > 0), the only ones looked at.
        let addr = unsafe { if (*info).si_code > 0 { (*info).si_addr() as usize } else { 0 } };
        if addr != 0 {
            for r in &RANGES {
                let len = r.len.load(Ordering::Acquire);
                if len == 0 || len == CLAIMED {
                    continue;
                }
                let base = r.base.load(Ordering::Relaxed);
                if addr < base || addr >= base + len {
                    continue;
                }
                let page = addr & !(PAGE.load(Ordering::Relaxed) - 1);
                // SAFETY: replaces pages inside this process's own registered arena mapping
                // (still mapped: its owner unregisters before unmapping) with private zero pages.
                let zeros = unsafe {
                    libc::mmap(
                        page as *mut libc::c_void,
                        base + len - page,
                        libc::PROT_READ | libc::PROT_WRITE,
                        libc::MAP_FIXED | libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
                        -1,
                        0,
                    )
                };
                if zeros != libc::MAP_FAILED {
                    r.spoiled.store(true, Ordering::Release);
                    FAULTS.fetch_add(1, Ordering::Relaxed);
                    return;
                }
                break;
            }
        }
        match PREVIOUS.get() {
            Some(previous) if previous.sa_sigaction != libc::SIG_DFL && previous.sa_sigaction != libc::SIG_IGN => {
                // SAFETY: the previous action's handler, called as the kind it was installed as.
                unsafe {
                    if previous.sa_flags & libc::SA_SIGINFO != 0 {
                        let handler: extern "C" fn(libc::c_int, *mut libc::siginfo_t, *mut libc::c_void) = std::mem::transmute(previous.sa_sigaction);
                        handler(signal, info, context);
                    } else {
                        let handler: extern "C" fn(libc::c_int) = std::mem::transmute(previous.sa_sigaction);
                        handler(signal);
                    }
                }
            }
            _ => {
                // The default action: on return a fault repeats and ends the process as it
                // would have without this handler; a signal sent by a process is raised again
                // (delivered on return, once this handler's mask is lifted).
                // SAFETY: a zeroed sigaction with SIG_DFL is the default action; raise has no
                // preconditions.
                unsafe {
                    let mut default: libc::sigaction = std::mem::zeroed();
                    default.sa_sigaction = libc::SIG_DFL;
                    libc::sigaction(libc::SIGBUS, &default, std::ptr::null_mut());
                    if addr == 0 {
                        libc::raise(signal);
                    }
                }
            }
        }
    }
}

/// How many stored frames a hold word counts.
pub fn hold_count(word: u64) -> u32 {
    word as u32
}

/// Which server's holds a hold word counts (0: none yet).
pub fn hold_generation(word: u64) -> u32 {
    (word >> 32) as u32
}

// ---------------------------------------------------------------------------------------------
// Actor side
// ---------------------------------------------------------------------------------------------

/// One actor's arena: creates the file, hands out free slots, and knows which slots its handles
/// and the current server still hold.
#[derive(Debug)]
pub struct ClientArena {
    name: String,
    path: PathBuf,
    map: Mapping,
    slots: Mutex<SlotLists>,
    /// The open file, with a shared lock held for the writer's life: an arena nobody locks was
    /// left by a process that is gone ([`remove_abandoned`]).
    _owner_lock: std::fs::File,
}

#[derive(Debug, Default)]
struct SlotLists {
    /// Free slots, most recently freed last (reused first: their pages are backed and warm).
    free: Vec<u32>,
    /// Slots whose last handle went but that a server may still hold.
    parked: Vec<u32>,
    /// The generation of the server that answered last (0 before any answer).
    server_generation: u32,
    /// Collect `parked` when it grows to this: a quarter more than the last collection left,
    /// so each frame costs a few hold checks and the slots in use stay near what is held.
    collect_at: usize,
}

impl ClientArena {
    /// Creates the arena of actor `actor_id` in [`ARENA_DIR`], removing files left there by
    /// earlier processes of the same actor.
    pub fn create(actor_id: &str, slots: u32) -> Result<Arc<ClientArena>> {
        Self::create_in(Path::new(ARENA_DIR), actor_id, slots)
    }

    /// [`create`](Self::create) in `dir` (tests use a temporary directory).
    pub fn create_in(dir: &Path, actor_id: &str, slots: u32) -> Result<Arc<ClientArena>> {
        use std::os::unix::fs::OpenOptionsExt;
        proto::convert::validate_actor_id(actor_id)?;
        remove_abandoned(dir);
        let start = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_micros());
        let name = format!("{ARENA_PREFIX}{actor_id}.{}.{start}", std::process::id());
        let path = dir.join(&name);
        // Made under a name no cleaner looks at, locked, then renamed: a file with the arena
        // prefix always has its owner's lock while the owner lives.
        let partial = dir.join(format!(".partial-{name}"));
        let len = file_len(slots as usize);
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(&partial)
            .with_context(|| format!("creating frame arena {}", partial.display()))?;
        let made = (|| -> Result<Mapping> {
            lock(&file, libc::LOCK_SH).with_context(|| format!("locking frame arena {}", partial.display()))?;
            file.set_len(len as u64).with_context(|| format!("sizing frame arena {} to {len} bytes", partial.display()))?;
            let map = Mapping::map(&file, len, slots as usize).with_context(|| format!("mapping frame arena {}", partial.display()))?;
            // SAFETY: the header lies in the fresh mapping; nobody else has the file's name yet.
            unsafe {
                let h = std::slice::from_raw_parts_mut(map.base, HEADER_BYTES);
                h[..4].copy_from_slice(MAGIC);
                h[4..8].copy_from_slice(&VERSION.to_le_bytes());
                h[8..12].copy_from_slice(&(DEPTH_FRAME_BYTES as u32).to_le_bytes());
                h[12..16].copy_from_slice(&slots.to_le_bytes());
            }
            std::fs::rename(&partial, &path).with_context(|| format!("naming frame arena {}", path.display()))?;
            Ok(map)
        })();
        let map = made.inspect_err(|_| {
            let _ = std::fs::remove_file(&partial);
        })?;
        let lists = SlotLists { free: (0..slots).rev().collect(), server_generation: 0, collect_at: 64, parked: Vec::new() };
        Ok(Arc::new(ClientArena { name, path, map, slots: Mutex::new(lists), _owner_lock: file }))
    }

    /// The arena's file name (what batches carry; the server opens it in [`ARENA_DIR`]).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// Slots in the arena.
    pub fn slots(&self) -> u32 {
        self.map.slots as u32
    }

    /// Free slots now (after collecting what servers have let go).
    pub fn free_slots(&self) -> usize {
        let mut lists = self.lists();
        self.collect_parked(&mut lists);
        lists.free.len()
    }

    fn lists(&self) -> std::sync::MutexGuard<'_, SlotLists> {
        self.slots.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Records which server answers now (each ack carries its generation); slots held by an
    /// earlier one become free.
    pub fn set_server_generation(&self, generation: u32) {
        self.lists().server_generation = generation;
    }

    /// A frame to write, in a free slot of this arena, or None when every slot is held.
    pub fn frame(self: &Arc<Self>) -> Option<FrameWriter> {
        let mut lists = self.lists();
        if lists.parked.len() >= lists.collect_at || lists.free.is_empty() {
            self.collect_parked(&mut lists);
        }
        let slot = lists.free.pop()?;
        Some(FrameWriter(WriterData::Slot(Arc::new(SlotHandle { arena: self.clone(), slot }))))
    }

    fn collect_parked(&self, lists: &mut SlotLists) {
        let current = lists.server_generation;
        let SlotLists { free, parked, .. } = lists;
        parked.retain(|&slot| {
            let word = self.map.hold(slot).load(Ordering::Acquire);
            let held = hold_count(word) > 0 && (current == 0 || hold_generation(word) == current);
            if !held {
                free.push(slot);
            }
            held
        });
        lists.collect_at = lists.parked.len() + (lists.parked.len() / 4).max(64);
    }

    fn release(&self, slot: u32) {
        self.lists().parked.push(slot);
    }
}

impl Drop for ClientArena {
    fn drop(&mut self) {
        // The server keeps its mapping; only the name goes.
        let _ = std::fs::remove_file(&self.path);
    }
}

/// `flock(2)` on `file` (`LOCK_SH`, or `LOCK_EX | LOCK_NB`).
fn lock(file: &std::fs::File, how: libc::c_int) -> std::io::Result<()> {
    use std::os::fd::AsRawFd;
    // SAFETY: flock on an open descriptor; no memory is involved.
    match unsafe { libc::flock(file.as_raw_fd(), how) } {
        0 => Ok(()),
        _ => Err(std::io::Error::last_os_error()),
    }
}

/// Removes the arena files in `dir` whose writer is gone: a live writer holds a shared lock on
/// its file (across containers too: the lock is the kernel's, on the shared tmpfs), so a file
/// that can be locked exclusively has no owner. A server still holding frames there keeps its
/// mapping; only the name (and, once nothing maps it, the memory) goes. Returns how many went.
pub fn remove_abandoned(dir: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else { return 0 };
    let mut removed = 0;
    for entry in entries.flatten() {
        if !entry.file_name().to_str().is_some_and(|n| n.starts_with(ARENA_PREFIX)) {
            continue;
        }
        let Ok(file) = std::fs::File::open(entry.path()) else { continue };
        if lock(&file, libc::LOCK_EX | libc::LOCK_NB).is_ok() && std::fs::remove_file(entry.path()).is_ok() {
            tracing::info!(file = %entry.path().display(), "removed a frame arena whose writer is gone");
            removed += 1;
        }
    }
    removed
}

/// One slot held by the actor: the slot stays out of the free list while any handle lives.
#[derive(Debug)]
pub(crate) struct SlotHandle {
    arena: Arc<ClientArena>,
    slot: u32,
}

impl Drop for SlotHandle {
    fn drop(&mut self) {
        self.arena.release(self.slot);
    }
}

/// A frame being written: 8 000 bytes to render or copy into, in a slot of the actor's arena
/// (or on the heap when none was free); [`freeze`](Self::freeze) it to use it in transitions.
#[derive(Debug)]
pub struct FrameWriter(WriterData);

#[derive(Debug)]
enum WriterData {
    Slot(Arc<SlotHandle>),
    Heap(Box<[u8]>),
}

impl FrameWriter {
    /// A frame on the heap (sent inline).
    pub fn heap() -> FrameWriter {
        FrameWriter(WriterData::Heap(vec![0u8; DEPTH_FRAME_BYTES].into()))
    }

    /// Whether the frame is in shared memory (sent by reference).
    pub fn in_shared_memory(&self) -> bool {
        matches!(self.0, WriterData::Slot(_))
    }

    /// Copies `bytes` (one frame) in. Into a slot it streams past the cache: the actor does not
    /// read the frame again, the server reads it much later, and a cold slot costs no read.
    ///
    /// # Panics
    /// If `bytes` is not one frame long.
    pub fn copy_from(&mut self, bytes: &[u8]) {
        assert_eq!(bytes.len(), DEPTH_FRAME_BYTES, "a depth frame is {DEPTH_FRAME_BYTES} bytes");
        match &mut self.0 {
            WriterData::Slot(s) => stream_copy(s.arena.map.frame_ptr(s.slot), bytes),
            WriterData::Heap(b) => b.copy_from_slice(bytes),
        }
    }

    /// The written frame, ready to be s and s' of transitions.
    pub fn freeze(self) -> ShmFrame {
        match self.0 {
            WriterData::Slot(s) => ShmFrame(FrameData::Slot(s)),
            WriterData::Heap(b) => ShmFrame(FrameData::Heap(b.into())),
        }
    }
}

impl std::ops::Deref for FrameWriter {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match &self.0 {
            WriterData::Slot(s) => s.arena.map.frame(s.slot),
            WriterData::Heap(b) => b,
        }
    }
}

impl std::ops::DerefMut for FrameWriter {
    fn deref_mut(&mut self) -> &mut [u8] {
        match &mut self.0 {
            // SAFETY: as above; the writer is the slot's only handle (it is not Clone), and the
            // slot was free: neither a server nor another handle holds it.
            WriterData::Slot(s) => unsafe { std::slice::from_raw_parts_mut(s.arena.map.frame_ptr(s.slot), DEPTH_FRAME_BYTES) },
            WriterData::Heap(b) => b,
        }
    }
}

/// Copies one frame to `dst` (a slot: 64-byte aligned, see [`frames_offset`]) with
/// non-temporal stores.
fn stream_copy(dst: *mut u8, src: &[u8]) {
    debug_assert_eq!(dst as usize % 64, 0, "slots are 64-byte aligned");
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{__m128i, _mm_loadu_si128, _mm_sfence, _mm_stream_si128};
        const _: () = assert!(DEPTH_FRAME_BYTES.is_multiple_of(16));
        for i in (0..DEPTH_FRAME_BYTES).step_by(16) {
            // SAFETY: SSE2 is part of x86_64; `src` has DEPTH_FRAME_BYTES bytes (asserted by the
            // caller), the slot at `dst` as many, 16-byte aligned; unaligned loads are allowed.
            unsafe { _mm_stream_si128(dst.add(i).cast::<__m128i>(), _mm_loadu_si128(src.as_ptr().add(i).cast::<__m128i>())) };
        }
        // SAFETY: a store fence; orders the streamed stores before the batch that names the slot.
        unsafe { _mm_sfence() };
    }
    #[cfg(not(target_arch = "x86_64"))]
    // SAFETY: both ranges are DEPTH_FRAME_BYTES long and do not overlap (a slot is not the heap).
    unsafe {
        std::ptr::copy_nonoverlapping(src.as_ptr(), dst, DEPTH_FRAME_BYTES)
    };
}

/// A depth frame of a transition sent over iceoryx2: a slot of the actor's arena (sent by
/// reference), or heap bytes when the arena had no free slot (sent inline). Clones share it.
#[derive(Debug, Clone)]
pub struct ShmFrame(pub(crate) FrameData);

#[derive(Debug, Clone)]
pub(crate) enum FrameData {
    Slot(Arc<SlotHandle>),
    Heap(Arc<[u8]>),
}

impl ShmFrame {
    /// A frame holding `bytes` on the heap (sent inline).
    pub fn heap(bytes: &[u8]) -> ShmFrame {
        ShmFrame(FrameData::Heap(bytes.into()))
    }

    /// The frame's bytes.
    pub fn bytes(&self) -> &[u8] {
        match &self.0 {
            FrameData::Slot(s) => s.arena.map.frame(s.slot),
            FrameData::Heap(b) => b,
        }
    }

    /// The arena slot this frame is in, if any.
    pub fn slot(&self) -> Option<(&Arc<ClientArena>, u32)> {
        match &self.0 {
            FrameData::Slot(s) => Some((&s.arena, s.slot)),
            FrameData::Heap(_) => None,
        }
    }

    /// Whether two frames are the same frame (not merely the same bytes).
    pub fn same(&self, other: &ShmFrame) -> bool {
        match (&self.0, &other.0) {
            (FrameData::Slot(a), FrameData::Slot(b)) => Arc::ptr_eq(a, b),
            (FrameData::Heap(a), FrameData::Heap(b)) => Arc::ptr_eq(a, b),
            _ => false,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Names and the arena directory, both sides
// ---------------------------------------------------------------------------------------------

/// Whether `name` is the name [`ClientArena::create`] gives an arena of `actor_id`:
/// `td3fd-frames.<actor_id>.<pid>.<start>`, the last two all digits (so that an actor whose id
/// is another's followed by `.…` cannot claim the other's arenas).
pub fn is_arena_of(name: &str, actor_id: &str) -> bool {
    let Some(rest) = name.strip_prefix(ARENA_PREFIX).and_then(|r| r.strip_prefix(actor_id)).and_then(|r| r.strip_prefix('.')) else { return false };
    let mut parts = rest.split('.');
    let digits = |p: Option<&str>| p.is_some_and(|p| !p.is_empty() && p.bytes().all(|b| b.is_ascii_digit()));
    digits(parts.next()) && digits(parts.next()) && parts.next().is_none()
}

/// `/dev/shm` as a [`Path`], for callers that take a directory.
pub fn arena_dir() -> &'static Path {
    Path::new(ARENA_DIR)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir() -> tempfile::TempDir {
        tempfile::tempdir().unwrap()
    }

    #[test]
    fn arena_names_belong_to_one_writer() {
        assert!(is_arena_of("td3fd-frames.a.12.34", "a"));
        assert!(!is_arena_of("td3fd-frames.a.12.34", "b"));
        assert!(!is_arena_of("td3fd-frames.a.b.12.34", "a"), "the arena of writer a.b");
        assert!(!is_arena_of("td3fd-frames.a.12", "a"));
        assert!(!is_arena_of("td3fd-frames.a.12.x4", "a"));
        assert!(!is_arena_of("td3fd-frames.ab.12.34", "a"));
    }

    #[test]
    fn arenas_of_writers_that_are_gone_are_removed_and_live_ones_kept() {
        let d = dir();
        std::fs::write(d.path().join("td3fd-frames.dead.12.34"), b"x").unwrap();
        std::fs::write(d.path().join("unrelated"), b"x").unwrap();
        let live = ClientArena::create_in(d.path(), "live", 1).unwrap();
        assert!(!d.path().join("td3fd-frames.dead.12.34").exists(), "nobody held its lock: removed");
        let other = ClientArena::create_in(d.path(), "other", 1).unwrap();
        assert!(d.path().join(live.name()).exists(), "a live writer's arena stays");
        assert!(d.path().join("unrelated").exists());
        assert_eq!(remove_abandoned(d.path()), 0);
        let path = d.path().join(other.name());
        drop(other);
        assert!(!path.exists(), "the writer removes its arena's name when it goes");
        assert!(d.path().join(live.name()).exists());
    }
}
