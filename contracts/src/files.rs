//! Crash-safe file writes, used for every file a td3fd process must never leave half-written
//! (replay snapshots, learner checkpoints, policy weights, demonstrations).

use std::io::Write;
use std::path::{Path, PathBuf};

/// Writes `bytes` to `path` atomically: staged at [`staging_path`], synced, renamed over `path`,
/// then the directory is synced. A crash (or `kill -9`) at any point leaves the previous file
/// whole; a failed write (a full disk) removes the staged copy. Creates missing parent
/// directories. Returns the bytes written.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<u64> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let tmp = staging_path(path);
    let staged = std::fs::File::create(&tmp).and_then(|mut f| f.write_all(bytes).and_then(|()| f.sync_all()));
    if let Err(e) = staged.and_then(|()| std::fs::rename(&tmp, path)) {
        // A full disk must not stay full with a half-written copy: the old file is intact.
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    remove_orphaned_staging_files(path);
    Ok(bytes.len() as u64)
}

/// The staging files of `path` in its directory, any writer's ([`staging_path`]'s form).
pub fn staging_files(path: &Path) -> Vec<PathBuf> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let Some(name) = path.file_name().and_then(|n| n.to_str()) else { return Vec::new() };
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    entries.filter_map(Result::ok).map(|e| e.path()).filter(|p| staging_pid(name, p).is_some()).collect()
}

/// The writer's pid of `candidate`, when it is a staging file of the file `name`.
fn staging_pid(name: &str, candidate: &Path) -> Option<u32> {
    let file = candidate.file_name()?.to_str()?;
    file.strip_prefix(name)?.strip_prefix('.')?.strip_suffix(".tmp")?.parse().ok()
}

/// Removes the staging files of `path` that a writer killed mid-way left behind: those whose
/// process is gone (a snapshot's can be hundreds of MB; nothing ever reads them).
fn remove_orphaned_staging_files(path: &Path) {
    let Some(name) = path.file_name().and_then(|n| n.to_str()) else { return };
    for stale in staging_files(path) {
        if let Some(pid) = staging_pid(name, &stale)
            && pid != std::process::id()
            && !Path::new(&format!("/proc/{pid}")).exists()
        {
            let _ = std::fs::remove_file(stale);
        }
    }
}

/// Where [`write_atomic`] stages `path` before the rename: `<path>.<pid>.tmp`, so that two
/// processes writing the same file (two runs recording the same cached demonstrations) each
/// rename their own staging file and the last whole file wins. A writer killed mid-way leaves
/// its staging file behind; its next run (same pid or not) never reads it.
pub fn staging_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(format!(".{}.tmp", std::process::id()));
    path.with_file_name(name)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two processes write one file at once: this test, and this test binary again (started with
    /// `TD3FD_SHARED_FILE`, it writes 2s and exits), while this one writes 1s.
    #[test]
    fn writers_of_one_file_side_by_side_each_leave_it_whole() {
        const TEST: &str = "files::tests::writers_of_one_file_side_by_side_each_leave_it_whole";
        if let Some(path) = std::env::var_os("TD3FD_SHARED_FILE") {
            for _ in 0..50 {
                write_atomic(Path::new(&path), &[2u8; 1 << 16]).unwrap();
            }
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("shared.bin");
        let mut child = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["--exact", TEST, "--test-threads", "1"])
            .env("TD3FD_SHARED_FILE", &path)
            .stdout(std::process::Stdio::null())
            .spawn()
            .unwrap();
        for _ in 0..50 {
            write_atomic(&path, &[1u8; 1 << 16]).unwrap();
        }
        assert!(child.wait().unwrap().success());
        let back = std::fs::read(&path).unwrap();
        assert!(back == [1u8; 1 << 16] || back == [2u8; 1 << 16], "a torn file");
        assert!(staging_files(&path).is_empty(), "{:?}", staging_files(&path));
    }

    #[test]
    fn a_dead_writers_staging_file_goes_with_the_next_write_and_a_live_ones_stays() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("replay.snap");
        // No process has pid 0x7fff_fff0 (above Linux's pid_max); pid 1 is always alive.
        let dead = dir.path().join(format!("replay.snap.{}.tmp", 0x7fff_fff0u32));
        let live = dir.path().join("replay.snap.1.tmp");
        let other = dir.path().join("replay.snapshot.5.tmp");
        for f in [&dead, &live, &other] {
            std::fs::write(f, b"partial").unwrap();
        }
        assert_eq!(staging_files(&path).len(), 2, "{:?}", staging_files(&path));
        write_atomic(&path, b"whole").unwrap();
        assert!(!dead.exists(), "a killed writer's staging file is removed");
        assert!(live.exists() && other.exists(), "a live writer's, and another file's, stay");
        assert_eq!(std::fs::read(&path).unwrap(), b"whole");
    }
}
