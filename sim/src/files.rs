//! Crash-safe file writes, used for every file a td3fd process must never leave half-written
//! (replay snapshots, learner checkpoints, policy weights, demonstrations).

use std::io::Write;
use std::path::{Path, PathBuf};

/// Writes `bytes` to `path` atomically: staged at [`staging_path`], synced, renamed over `path`,
/// then the directory is synced. A crash (or `kill -9`) at any point leaves the previous file
/// whole. Creates missing parent directories. Returns the bytes written.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<u64> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let tmp = staging_path(path);
    {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)?;
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(bytes.len() as u64)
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

    #[test]
    fn writers_of_one_file_side_by_side_each_leave_it_whole() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("shared.bin");
        // This process writes 1s while a second one (this test binary again) writes 2s.
        let mut child = std::process::Command::new(std::env::current_exe().unwrap())
            .args(["--exact", "files::tests::helper_writes_the_shared_file", "--ignored", "--nocapture"])
            .env("TD3FD_SHARED_FILE", &path)
            .spawn()
            .unwrap();
        for _ in 0..50 {
            write_atomic(&path, &[1u8; 1 << 16]).unwrap();
        }
        assert!(child.wait().unwrap().success());
        let back = std::fs::read(&path).unwrap();
        assert!(back == [1u8; 1 << 16] || back == [2u8; 1 << 16], "a torn file");
        assert!(!staging_path(&path).exists());
    }

    /// Run by the test above as a second process.
    #[test]
    #[ignore = "a helper process of writers_of_one_file_side_by_side_each_leave_it_whole"]
    fn helper_writes_the_shared_file() {
        if let Some(path) = std::env::var_os("TD3FD_SHARED_FILE") {
            for _ in 0..50 {
                write_atomic(Path::new(&path), &[2u8; 1 << 16]).unwrap();
            }
        }
    }
}
