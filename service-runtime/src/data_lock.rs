//! One process per data directory: an exclusive advisory lock (`flock`) on a lock file, held for
//! the process's life and released by the kernel when it exits or is killed, so a `kill -9`
//! frees it for the next process at once. The file holds the holder's PID, for the error a
//! second process gets.

use std::fs::{File, OpenOptions, TryLockError};
use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

/// An exclusive lock on a lock file, held until dropped or the process ends.
#[derive(Debug)]
pub struct DataLock {
    _file: File,
    path: PathBuf,
}

impl DataLock {
    /// Takes the lock at `path` (created, with its folder, if missing) for `what` (e.g. "the
    /// replay snapshot runs/replay.snap"), or fails naming what is locked, the lock file and the
    /// holder's PID.
    pub fn acquire(path: &Path, what: &str) -> Result<DataLock> {
        if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).with_context(|| format!("creating {}", parent.display()))?;
        }
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(path)
            .with_context(|| format!("opening the lock file {}", path.display()))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(TryLockError::WouldBlock) => {
                let holder = std::fs::read_to_string(path).unwrap_or_default();
                let holder = match holder.trim() {
                    "" => "unknown".to_string(),
                    pid => pid.to_string(),
                };
                bail!(
                    "{what} is in use by another process (PID {holder}, which holds {}): one process per data directory; stop that one or give this one other paths",
                    path.display()
                );
            }
            Err(TryLockError::Error(e)) => return Err(e).with_context(|| format!("locking {}", path.display())),
        }
        file.set_len(0)
            .and_then(|()| writeln!(file, "{}", std::process::id()))
            .and_then(|()| file.sync_all())
            .with_context(|| format!("writing {}", path.display()))?;
        Ok(DataLock { _file: file, path: path.to_owned() })
    }

    /// The lock file.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_holder_is_refused_with_the_first_ones_pid_until_it_lets_go() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("data/replay.snap.lock");
        let first = DataLock::acquire(&path, "the replay snapshot data/replay.snap").unwrap();
        assert_eq!(std::fs::read_to_string(first.path()).unwrap().trim(), std::process::id().to_string());
        let refused = DataLock::acquire(&path, "the replay snapshot data/replay.snap").unwrap_err().to_string();
        assert!(refused.contains("the replay snapshot data/replay.snap is in use"), "{refused}");
        assert!(refused.contains(&format!("PID {}", std::process::id())), "{refused}");
        drop(first);
        DataLock::acquire(&path, "the replay snapshot data/replay.snap").expect("free once dropped");
    }
}
