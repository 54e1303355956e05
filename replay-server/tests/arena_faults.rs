//! The frame arenas' fault guard, process-wide: a full mapping table is a transient refusal, and
//! a `SIGBUS` outside every arena still ends the process as it would without the guard. In a
//! test binary of their own, since both touch state every arena of the process shares. The
//! child maps and reads a truncated file by hand, so this file allows `unsafe`.
#![allow(unsafe_code)]

use replay_client::arena::{ClientArena, fault};
use replay_server::arena::{ArenaError, ServerArena};

/// Once the table of mapped arenas is full, opening one more is `Unavailable` (the batch is
/// resent later), not a refusal of the batch; freeing one makes room.
#[test]
fn a_full_mapping_table_is_unavailable_for_now_not_malformed() {
    let dir = tempfile::tempdir().unwrap();
    let client = ClientArena::create_in(dir.path(), "many", 1).unwrap();
    let mut held = Vec::new();
    let why = loop {
        match ServerArena::open(dir.path(), client.name(), 3) {
            Ok(arena) => held.push(arena),
            Err(ArenaError::Unavailable(why)) => break why,
            Err(other) => panic!("{other}"),
        }
        assert!(held.len() <= fault::CAPACITY, "the table holds at most {} mappings", fault::CAPACITY);
    };
    assert!(why.contains(&format!("more than {} frame arenas", fault::CAPACITY)), "{why}");
    assert_eq!(held.len(), fault::CAPACITY - 1, "every entry but the client's own");
    held.pop();
    ServerArena::open(dir.path(), client.name(), 3).expect("room again once one is unmapped");
}

/// A `SIGBUS` from a mapping that is not an arena is not swallowed: the child below maps a
/// plain file, truncates it and reads it, and must die of the signal.
#[test]
fn a_fault_outside_every_arena_still_ends_the_process() {
    use std::os::unix::process::ExitStatusExt;
    if std::env::var_os("ARENA_FAULTS_CHILD").is_some() {
        return;
    }
    let status = std::process::Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "fatal_fault_in_a_plain_mapping", "--nocapture", "--test-threads", "1"])
        .env("ARENA_FAULTS_CHILD", "1")
        .stderr(std::process::Stdio::null())
        .status()
        .unwrap();
    assert_eq!(status.signal(), Some(libc::SIGBUS), "the child ends by SIGBUS: {status:?}");
}

/// Run only as the child of the test above (does nothing otherwise).
#[test]
fn fatal_fault_in_a_plain_mapping() {
    if std::env::var_os("ARENA_FAULTS_CHILD").is_none() {
        return;
    }
    use std::os::fd::AsRawFd;
    let dir = tempfile::tempdir().unwrap();
    // The guard is installed, and an arena registered, before the foreign fault.
    let _arena = ClientArena::create_in(dir.path(), "installed", 1).unwrap();
    let file = tempfile::tempfile_in(dir.path()).unwrap();
    file.set_len(8192).unwrap();
    // SAFETY: a fresh shared read mapping of an open 8 KiB file; read below after the file is
    // cut short, which is the point (the process must die of it).
    let base = unsafe { libc::mmap(std::ptr::null_mut(), 8192, libc::PROT_READ, libc::MAP_SHARED, file.as_raw_fd(), 0) };
    assert_ne!(base, libc::MAP_FAILED);
    file.set_len(0).unwrap();
    // SAFETY: see above: the read faults.
    let byte = unsafe { std::ptr::read_volatile(base.cast::<u8>().add(4096)) };
    panic!("read {byte} from a truncated mapping without a fault");
}
