//! Faults a test causes on purpose, on resources it owns: a small filesystem that it fills to the
//! last byte and frees again ([`SmallDisk`]), and a TCP proxy between clients and a server that
//! it can partition ([`FaultProxy`]). Nothing here touches an address or a disk the test did not
//! make.

use std::io::Write;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use tokio::io::AsyncWriteExt;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::watch;

/// Whether `TD3FD_SKIP_ROOT_TESTS=1` leaves out the tests that need root (to mount a
/// [`SmallDisk`]).
pub fn root_tests_skipped() -> bool {
    std::env::var("TD3FD_SKIP_ROOT_TESTS").is_ok_and(|v| v == "1")
}

/// A tmpfs of a few MiB mounted at a directory of the test's own, unmounted when dropped: a disk
/// that [`fill`](Self::fill) makes full (every write fails with `ENOSPC`) and
/// [`free`](Self::free) gives back. Mounting needs root (CI runs as root); without it the
/// constructor panics saying so.
#[derive(Debug)]
pub struct SmallDisk {
    dir: PathBuf,
}

impl SmallDisk {
    /// Mounts a tmpfs of `bytes` at `dir` (created).
    pub fn mount(dir: &Path, bytes: u64) -> SmallDisk {
        std::fs::create_dir_all(dir).expect("the mount point");
        let out =
            Command::new("mount").args(["-t", "tmpfs", "-o", &format!("size={bytes},mode=0700"), "td3fd-test-disk"]).arg(dir).output().expect("running mount");
        assert!(
            out.status.success(),
            "mounting a {bytes}-byte tmpfs at {} failed ({}): {}; this test needs root (TD3FD_SKIP_ROOT_TESTS=1 leaves it out)",
            dir.display(),
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        );
        SmallDisk { dir: dir.to_owned() }
    }

    /// The mounted directory.
    pub fn path(&self) -> &Path {
        &self.dir
    }

    fn ballast(&self) -> PathBuf {
        self.dir.join("ballast")
    }

    /// Writes a ballast file until the filesystem refuses the next byte; returns its size.
    pub fn fill(&self) -> u64 {
        let mut file = std::fs::OpenOptions::new().create(true).append(true).open(self.ballast()).expect("the ballast file");
        let chunk = vec![0xA5u8; 64 << 10];
        let mut written = 0u64;
        for size in [64 << 10, 4 << 10, 512, 1] {
            loop {
                match file.write(&chunk[..size]) {
                    Ok(0) | Err(_) => break,
                    Ok(n) => written += n as u64,
                }
            }
        }
        written
    }

    /// Removes the ballast: the space is back.
    pub fn free(&self) {
        let _ = std::fs::remove_file(self.ballast());
    }
}

impl Drop for SmallDisk {
    fn drop(&mut self) {
        // Lazy: a process the test left behind may still hold a file open there.
        let _ = Command::new("umount").arg("-l").arg(&self.dir).status();
    }
}

/// A TCP proxy on a free loopback port that forwards each connection to `upstream` until
/// [`partition`](Self::partition): then no byte crosses in either direction (connections open
/// at the time hang, as over a cut network, and new ones are accepted but never answered) until
/// [`heal`](Self::heal), when those connections are closed and new ones go through again.
/// Stops when dropped.
#[derive(Debug)]
pub struct FaultProxy {
    addr: SocketAddr,
    partitioned: watch::Sender<bool>,
    task: tokio::task::JoinHandle<()>,
}

impl FaultProxy {
    /// Starts a proxy to `upstream`.
    pub async fn start(upstream: SocketAddr) -> FaultProxy {
        let listener = TcpListener::bind("127.0.0.1:0").await.expect("a loopback port for the proxy");
        let addr = listener.local_addr().expect("the proxy's address");
        let (partitioned, watching) = watch::channel(false);
        let task = tokio::spawn(async move {
            while let Ok((client, _)) = listener.accept().await {
                tokio::spawn(forward(client, upstream, watching.clone()));
            }
        });
        FaultProxy { addr, partitioned, task }
    }

    /// Where clients connect.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Cuts the network between clients and the upstream.
    pub fn partition(&self) {
        self.partitioned.send_replace(true);
    }

    /// Ends the partition.
    pub fn heal(&self) {
        self.partitioned.send_replace(false);
    }
}

impl Drop for FaultProxy {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// One proxied connection: bytes both ways while the network is whole; held silent through a
/// partition, then closed.
async fn forward(mut client: TcpStream, upstream: SocketAddr, mut partitioned: watch::Receiver<bool>) {
    if *partitioned.borrow() {
        let _ = partitioned.wait_for(|p| !*p).await;
        return; // dropped: the client sees its connection closed and reconnects
    }
    let Ok(Ok(mut server)) = tokio::time::timeout(Duration::from_secs(5), TcpStream::connect(upstream)).await else {
        let _ = client.shutdown().await;
        return;
    };
    let cut = tokio::select! {
        _ = tokio::io::copy_bidirectional(&mut client, &mut server) => false,
        _ = partitioned.wait_for(|p| *p) => true,
    };
    if cut {
        let _ = partitioned.wait_for(|p| !*p).await;
    }
}
