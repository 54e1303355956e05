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

/// Where [`write_atomic`] stages `path` before the rename (`<path>.tmp`).
pub fn staging_path(path: &Path) -> PathBuf {
    let mut name = path.file_name().map(|n| n.to_os_string()).unwrap_or_default();
    name.push(".tmp");
    path.with_file_name(name)
}
