//! The write-ahead log that makes an acknowledgement durable (`--durability wal`, the default).
//!
//! A batch is acknowledged only once its record is in the log and the log is synced. One thread
//! owns the log file and commits in groups: it takes every record that arrived while the last
//! `fdatasync` ran, writes them with one `write`, syncs once, and only then hands each record on
//! (in log order) to be stored and acknowledged. Under load one sync covers many batches, so
//! throughput is bounded by the disk's bandwidth rather than its sync latency.
//!
//! Recovery is the latest snapshot plus every record after the log position the snapshot covers
//! ([`Recovered`]); a snapshot lets the segments it covers go ([`Wal::truncate_through`]).
//!
//! ```text
//! directory  := segment*              named <first LSN, 20 digits>.wal
//! segment    := record*
//! record     := length u32 · crc32 u32 (of lsn and body) · lsn u64 · body (length − 8 bytes)
//! body       := kind u8 · …     kind 1: a batch, format version 1 ([`encode_batch`])
//! ```
//!
//! The kind byte is the body's format version: a change to a batch's layout is a new kind,
//! which a build that does not know it refuses by number (with the kinds it reads) instead of
//! misreading it; older kinds stay readable.
//!
//! LSNs (log sequence numbers) start at 1 and increase by one per record, across segments. A
//! record cut by a crash can only be the last one of the last segment (it was never synced, so
//! never acknowledged): recovery detects it by its length or checksum, finds no intact record
//! after it, and cuts it off. Damage anywhere else — in an older segment, or in the last one with
//! any intact record after it — is corruption: an error that names the file, the offset and how
//! many records lie after it, unless the operator accepts the loss
//! ([`WalRecovery::Truncate`], which counts what it drops). The log is never misread.
//!
//! The body is opaque here; [`crate::replay`] encodes batches into it ([`encode_batch`]).

use std::fs::{File, OpenOptions};
use std::io::{BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use contracts::{DEPTH_FRAME_BYTES, STATE_DIM};
use tracing::{info, warn};

use crate::buffer::{FrameMaker, Stored, WriterKey};
use crate::snapshot::Reader;

/// Largest record body accepted when reading a log (a batch of 1024 transitions with two
/// incompressible frames each is ≈ 16.5 MB).
pub const MAX_RECORD_BYTES: usize = 32 << 20;
/// Most bytes one group commit writes before syncing (a group larger than this is split).
const MAX_GROUP_BYTES: usize = 64 << 20;
const RECORD_HEADER: usize = 4 + 4;
const SEGMENT_SUFFIX: &str = "wal";

/// Why the log could not be read or written.
#[derive(Debug, Clone, thiserror::Error)]
pub enum WalError {
    /// The file system refused.
    #[error("write-ahead log {path}: {message}")]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The cause.
        message: String,
    },
    /// A record is damaged where a crash cannot have left it.
    #[error("write-ahead log {path}: {message}")]
    Corrupt {
        /// The segment.
        path: PathBuf,
        /// What is wrong and where.
        message: String,
    },
}

fn io_error(path: &Path, e: &std::io::Error) -> WalError {
    WalError::Io { path: path.to_owned(), message: e.to_string() }
}

fn segment_path(dir: &Path, first_lsn: u64) -> PathBuf {
    dir.join(format!("{first_lsn:020}.{SEGMENT_SUFFIX}"))
}

/// The segments of `dir` by first LSN, oldest first.
fn segments(dir: &Path) -> Result<Vec<(u64, PathBuf)>, WalError> {
    let mut out = Vec::new();
    let entries = std::fs::read_dir(dir).map_err(|e| io_error(dir, &e))?;
    for entry in entries {
        let path = entry.map_err(|e| io_error(dir, &e))?.path();
        if path.extension().and_then(|e| e.to_str()) != Some(SEGMENT_SUFFIX) {
            continue;
        }
        let first = path.file_stem().and_then(|s| s.to_str()).and_then(|s| s.parse::<u64>().ok());
        match first {
            Some(first) if first > 0 => out.push((first, path)),
            _ => warn!(path = %path.display(), "not a log segment name; ignored"),
        }
    }
    out.sort();
    Ok(out)
}

fn sync_dir(dir: &Path) -> Result<(), WalError> {
    File::open(dir).and_then(|d| d.sync_all()).map_err(|e| io_error(dir, &e))
}

/// What recovery does with damage in the last segment that intact records follow (corruption,
/// not a torn tail).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::ValueEnum)]
pub enum WalRecovery {
    /// Refuse to start, naming the segment, the offset and the records after the damage.
    #[default]
    Refuse,
    /// Cut the segment at the damage and start, dropping the damaged record and every record
    /// after it (acknowledged data: the count is logged and in the metrics).
    Truncate,
}

/// What [`Wal::open`] found in the log.
#[derive(Debug, Default)]
pub struct Recovered {
    /// Records after the position the caller's snapshot covers, in LSN order: (LSN, body).
    pub records: Vec<(u64, Vec<u8>)>,
    /// Bytes cut from a torn tail (0 when the log ended cleanly).
    pub torn_bytes: u64,
    /// Records [`WalRecovery::Truncate`] dropped: the damaged one and the intact ones after it.
    pub dropped_records: u64,
    /// Acknowledged transitions in the intact records dropped (the damaged record's own cannot
    /// be counted: its count is part of what is damaged).
    pub dropped_transitions: u64,
    /// The LSN the next record gets.
    pub next_lsn: u64,
}

/// Reads every record of `dir` after `covered_lsn`, cutting a torn tail off the last segment
/// (and, with [`WalRecovery::Truncate`], damage that intact records follow).
fn recover(dir: &Path, covered_lsn: u64, recovery: WalRecovery) -> Result<Recovered, WalError> {
    let segments = segments(dir)?;
    let mut recovered = Recovered { next_lsn: covered_lsn + 1, ..Default::default() };
    let mut expected: Option<u64> = None;
    let last = segments.len().saturating_sub(1);
    for (k, (first, path)) in segments.iter().enumerate() {
        if let Some(e) = expected
            && *first != e
        {
            return Err(WalError::Corrupt { path: path.clone(), message: format!("segment starts at LSN {first}, the one before ended at {}", e - 1) });
        }
        let file = File::open(path).map_err(|e| io_error(path, &e))?;
        let len = file.metadata().map_err(|e| io_error(path, &e))?.len();
        let mut reader = BufReader::with_capacity(1 << 20, file);
        let mut offset = 0u64;
        let mut lsn = *first;
        loop {
            match read_record(&mut reader, len - offset) {
                Ok(None) => break,
                Ok(Some((record_lsn, body, size))) => {
                    if record_lsn != lsn {
                        return Err(WalError::Corrupt {
                            path: path.clone(),
                            message: format!("record at offset {offset} has LSN {record_lsn}, expected {lsn}"),
                        });
                    }
                    if lsn > covered_lsn {
                        recovered.records.push((lsn, body));
                    }
                    offset += size;
                    lsn += 1;
                }
                Err(damage) if k == last => {
                    let rest = read_from(path, offset)?;
                    let after = intact_records_after(&rest, lsn);
                    if after.records == 0 {
                        // A record the crash cut: never synced, so never acknowledged.
                        warn!(path = %path.display(), offset, bytes = len - offset, %damage, "cutting the torn tail of the write-ahead log");
                    } else if recovery == WalRecovery::Refuse {
                        return Err(WalError::Corrupt {
                            path: path.clone(),
                            message: format!(
                                "record at offset {offset} (LSN {lsn}): {damage}, and {} intact records (LSN {}..={}, {} acknowledged transitions) follow it: \
                                 corruption, not a torn tail. Nothing was changed; `--wal-recovery truncate` starts by dropping the damaged record and \
                                 those after it",
                                after.records, after.first_lsn, after.last_lsn, after.transitions
                            ),
                        });
                    } else {
                        recovered.dropped_records = after.records + 1;
                        recovered.dropped_transitions = after.transitions;
                        warn!(
                            path = %path.display(), offset, lsn, %damage, dropped_records = recovered.dropped_records,
                            dropped_acked_transitions = after.transitions,
                            "--wal-recovery truncate: cutting damaged write-ahead log records and every record after them (acknowledged data lost)"
                        );
                    }
                    let f = OpenOptions::new().write(true).open(path).map_err(|e| io_error(path, &e))?;
                    f.set_len(offset).and_then(|()| f.sync_all()).map_err(|e| io_error(path, &e))?;
                    recovered.torn_bytes = len - offset;
                    break;
                }
                Err(damage) => {
                    return Err(WalError::Corrupt {
                        path: path.clone(),
                        message: format!("record at offset {offset}: {damage} (not the last segment, so not a torn tail)"),
                    });
                }
            }
        }
        expected = Some(lsn);
        recovered.next_lsn = recovered.next_lsn.max(lsn);
    }
    if let Some((first, path)) = segments.first()
        && *first > covered_lsn + 1
    {
        return Err(WalError::Corrupt {
            path: path.clone(),
            message: format!(
                "the log starts at LSN {first}, but the snapshot covers only up to {covered_lsn}: records {}..{first} are missing",
                covered_lsn + 1
            ),
        });
    }
    Ok(recovered)
}

/// The bytes of `path` from `offset` to its end.
fn read_from(path: &Path, offset: u64) -> Result<Vec<u8>, WalError> {
    use std::io::{Seek, SeekFrom};
    let mut file = File::open(path).map_err(|e| io_error(path, &e))?;
    let mut rest = Vec::new();
    file.seek(SeekFrom::Start(offset)).and_then(|_| file.read_to_end(&mut rest)).map_err(|e| io_error(path, &e))?;
    Ok(rest)
}

/// Intact records found after a damaged one.
#[derive(Debug, Default, PartialEq, Eq)]
struct IntactAfter {
    records: u64,
    first_lsn: u64,
    last_lsn: u64,
    /// Transitions the intact records hold (their batch headers' counts).
    transitions: u64,
}

/// The intact records in `rest` (the bytes from a damaged record of LSN `damaged_lsn` to the end
/// of its segment): every byte position after the damaged record's start is tried as a record
/// start whose LSN is above `damaged_lsn` and whose checksum holds; from the first one found, the
/// records that follow it in sequence are counted (and after further damage, the search goes on).
fn intact_records_after(rest: &[u8], damaged_lsn: u64) -> IntactAfter {
    let mut found = IntactAfter::default();
    let mut at = 1;
    let mut floor = damaged_lsn;
    while at + RECORD_HEADER + 8 <= rest.len() {
        match record_at(rest, at, floor) {
            Some((lsn, body, size)) => {
                if found.records == 0 {
                    found.first_lsn = lsn;
                }
                found.records += 1;
                found.last_lsn = lsn;
                found.transitions += batch_transitions(body).unwrap_or(0);
                floor = lsn;
                at += size;
            }
            None => at += 1,
        }
    }
    found
}

/// The record starting at `bytes[at]` if its length fits, its LSN is above `floor` (and no
/// further than one LSN per minimal record) and its checksum holds: (LSN, body, size).
fn record_at(bytes: &[u8], at: usize, floor: u64) -> Option<(u64, &[u8], usize)> {
    let header = bytes.get(at..at + RECORD_HEADER)?;
    let length = u32::from_le_bytes(header[..4].try_into().expect("4 bytes")) as usize;
    if !(8..=MAX_RECORD_BYTES + 8).contains(&length) {
        return None;
    }
    let data = bytes.get(at + RECORD_HEADER..at + RECORD_HEADER + length)?;
    let lsn = u64::from_le_bytes(data[..8].try_into().expect("8 bytes"));
    if lsn <= floor || lsn - floor > bytes.len() as u64 {
        return None;
    }
    (crc32fast::hash(data) == u32::from_le_bytes(header[4..].try_into().expect("4 bytes"))).then_some((lsn, &data[8..], RECORD_HEADER + length))
}

/// The transition count in a batch body's header ([`encode_batch`]), without decoding the rest.
fn batch_transitions(body: &[u8]) -> Option<u64> {
    if *body.first()? != KIND_BATCH {
        return None;
    }
    let id_len = u16::from_le_bytes(body.get(17..19)?.try_into().ok()?) as usize;
    let n = body.get(19 + id_len..23 + id_len)?;
    Some(u64::from(u32::from_le_bytes(n.try_into().ok()?)))
}

/// One record from `reader`, `remaining` bytes before the end of the file: `Ok(None)` at a clean
/// end, `Err` for a cut or damaged record.
fn read_record(reader: &mut impl Read, remaining: u64) -> Result<Option<(u64, Vec<u8>, u64)>, String> {
    if remaining == 0 {
        return Ok(None);
    }
    if remaining < RECORD_HEADER as u64 + 8 {
        return Err(format!("{remaining} bytes, less than a record header"));
    }
    let mut header = [0u8; RECORD_HEADER];
    reader.read_exact(&mut header).map_err(|e| e.to_string())?;
    let length = u32::from_le_bytes(header[..4].try_into().expect("4 bytes")) as usize;
    let crc = u32::from_le_bytes(header[4..].try_into().expect("4 bytes"));
    if !(8..=MAX_RECORD_BYTES + 8).contains(&length) {
        return Err(format!("record length {length} is out of bounds"));
    }
    if (length + RECORD_HEADER) as u64 > remaining {
        return Err(format!("record of {length} bytes, {} left in the file", remaining - RECORD_HEADER as u64));
    }
    let mut data = vec![0u8; length];
    reader.read_exact(&mut data).map_err(|e| e.to_string())?;
    if crc32fast::hash(&data) != crc {
        return Err("checksum mismatch".into());
    }
    let lsn = u64::from_le_bytes(data[..8].try_into().expect("8 bytes"));
    data.drain(..8);
    Ok(Some((lsn, data, (length + RECORD_HEADER) as u64)))
}

/// A record handed to the log: its body, and what to do with it once it is durable.
struct Append<T> {
    body: Vec<u8>,
    item: T,
}

enum Command<T> {
    Append(Append<T>),
    /// Start a new segment; answers the LSN it starts at.
    Rotate(tokio::sync::oneshot::Sender<Result<u64, WalError>>),
    /// Remove every segment whose records all lie at or below the LSN.
    Truncate(u64, tokio::sync::oneshot::Sender<Result<usize, WalError>>),
}

/// Called on the log thread for each record, in LSN order: `Ok(lsn)` once the record is synced,
/// `Err` when it could not be written (then nothing after it is written either).
pub type OnDurable<T> = Box<dyn FnMut(Result<u64, WalError>, T) + Send>;

/// Counters of the log, for stats and metrics.
#[derive(Debug, Default, Clone, Copy)]
pub struct WalStats {
    /// Records written.
    pub records: u64,
    /// Bytes written (headers included).
    pub bytes: u64,
    /// Syncs (group commits).
    pub syncs: u64,
    /// Seconds spent in sync calls.
    pub sync_seconds: f64,
    /// Group writes that failed and were cut back (their batches refused, not acknowledged).
    pub write_failures: u64,
}

/// The log: a writer thread with group commit.
pub struct Wal<T: Send + 'static> {
    dir: PathBuf,
    commands: mpsc::Sender<Command<T>>,
    thread: Option<std::thread::JoinHandle<()>>,
    stats: Arc<Mutex<WalStats>>,
    failed: Arc<Mutex<Option<WalError>>>,
}

impl<T: Send + 'static> std::fmt::Debug for Wal<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Wal").field("dir", &self.dir).finish_non_exhaustive()
    }
}

impl<T: Send + 'static> Wal<T> {
    /// Opens (creating) the log in `dir`: returns the records after `covered_lsn` (what the
    /// caller's snapshot does not hold) and a log that appends from the next LSN on, in a new
    /// segment. `on_durable` runs on the log thread for every appended record, in order.
    /// Damage in the last segment that intact records follow is refused unless `recovery` is
    /// [`WalRecovery::Truncate`].
    pub fn open(dir: &Path, covered_lsn: u64, recovery: WalRecovery, on_durable: OnDurable<T>) -> Result<(Wal<T>, Recovered), WalError> {
        std::fs::create_dir_all(dir).map_err(|e| io_error(dir, &e))?;
        let recovered = recover(dir, covered_lsn, recovery)?;
        let next_lsn = recovered.next_lsn;
        let path = segment_path(dir, next_lsn);
        let file = OpenOptions::new().create(true).append(true).open(&path).map_err(|e| io_error(&path, &e))?;
        let segment_len = file.metadata().map_err(|e| io_error(&path, &e))?.len();
        sync_dir(dir)?;
        let (commands, rx) = mpsc::channel();
        let stats = Arc::new(Mutex::new(WalStats::default()));
        let failed = Arc::new(Mutex::new(None));
        let mut writer = LogWriter {
            dir: dir.to_owned(),
            file,
            path,
            segment_len,
            refusing: None,
            next_lsn,
            segment_first: next_lsn,
            on_durable,
            stats: stats.clone(),
            failed: failed.clone(),
        };
        let thread = std::thread::Builder::new().name("replay-wal".into()).spawn(move || writer.run(&rx)).map_err(|e| io_error(dir, &e))?;
        info!(dir = %dir.display(), replayed = recovered.records.len(), next_lsn, "write-ahead log open");
        Ok((Wal { dir: dir.to_owned(), commands, thread: Some(thread), stats, failed }, recovered))
    }

    /// The log directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Queues a record; `on_durable` gets `item` once it is synced. Never blocks.
    pub fn append(&self, body: Vec<u8>, item: T) -> Result<(), WalError> {
        if let Some(e) = self.failure() {
            return Err(e);
        }
        self.commands
            .send(Command::Append(Append { body, item }))
            .map_err(|_| WalError::Io { path: self.dir.clone(), message: "the log thread has stopped".into() })
    }

    /// The error that stopped the log, if one did (every append fails after it).
    pub fn failure(&self) -> Option<WalError> {
        self.failed.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clone()
    }

    /// Starts a new segment once everything queued before is durable and handed on; returns its
    /// first LSN (every record below it has gone through `on_durable`).
    pub async fn rotate(&self) -> Result<u64, WalError> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        self.commands.send(Command::Rotate(tx)).map_err(|_| self.stopped())?;
        rx.await.map_err(|_| self.stopped())?
    }

    /// Removes the segments a snapshot covering LSNs up to `lsn` makes unnecessary; returns how
    /// many went.
    pub async fn truncate_through(&self, lsn: u64) -> Result<usize, WalError> {
        let (tx, rx) = tokio::sync::oneshot::channel();
        self.commands.send(Command::Truncate(lsn, tx)).map_err(|_| self.stopped())?;
        rx.await.map_err(|_| self.stopped())?
    }

    fn stopped(&self) -> WalError {
        WalError::Io { path: self.dir.clone(), message: "the log thread has stopped".into() }
    }

    /// Counters so far.
    pub fn stats(&self) -> WalStats {
        *self.stats.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }
}

impl<T: Send + 'static> Drop for Wal<T> {
    fn drop(&mut self) {
        // Closing the channel ends the thread after it has committed what was queued.
        let (tx, _) = mpsc::channel();
        drop(std::mem::replace(&mut self.commands, tx));
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

struct LogWriter<T> {
    dir: PathBuf,
    file: File,
    path: PathBuf,
    /// Bytes of synced records in `file`: where a failed write is cut back to.
    segment_len: u64,
    /// After a failed write: its error, which every record already queued behind the refused
    /// group gets too (until the queue is empty), so that no writer's later batch is logged
    /// after its refused one and its sequence never has a gap.
    refusing: Option<WalError>,
    next_lsn: u64,
    segment_first: u64,
    on_durable: OnDurable<T>,
    stats: Arc<Mutex<WalStats>>,
    failed: Arc<Mutex<Option<WalError>>>,
}

impl<T> LogWriter<T> {
    fn run(&mut self, rx: &mpsc::Receiver<Command<T>>) {
        let mut group: Vec<Append<T>> = Vec::new();
        let mut bytes = Vec::with_capacity(1 << 20);
        while let Ok(first) = rx.recv() {
            let mut next = Some(first);
            // Everything that arrived while the last sync ran joins this group; the group is
            // written once the queue is empty. After a failed write, what queued meanwhile is
            // refused (`refusing`) until the queue is empty again.
            loop {
                let command = match next.take().map_or_else(|| rx.try_recv(), Ok) {
                    Ok(c) => c,
                    Err(_) if group.is_empty() => {
                        self.refusing = None;
                        break;
                    }
                    Err(_) => {
                        self.commit(&mut group, &mut bytes);
                        continue;
                    }
                };
                match command {
                    Command::Append(a) if self.refusing.is_some() => {
                        let e = self.refusing.clone().expect("checked");
                        (self.on_durable)(Err(e), a.item);
                    }
                    Command::Append(a) => {
                        group.push(a);
                        if group.iter().map(|a| a.body.len()).sum::<usize>() >= MAX_GROUP_BYTES {
                            self.commit(&mut group, &mut bytes);
                        }
                    }
                    Command::Rotate(answer) => {
                        self.commit(&mut group, &mut bytes);
                        let _ = answer.send(self.rotate());
                    }
                    Command::Truncate(lsn, answer) => {
                        self.commit(&mut group, &mut bytes);
                        let _ = answer.send(self.truncate(lsn));
                    }
                }
            }
        }
    }

    fn failure(&self) -> Option<WalError> {
        self.failed.lock().unwrap_or_else(std::sync::PoisonError::into_inner).clone()
    }

    /// Writes and syncs `group`, then hands each record on in order.
    fn commit(&mut self, group: &mut Vec<Append<T>>, bytes: &mut Vec<u8>) {
        if group.is_empty() {
            return;
        }
        let first_lsn = self.next_lsn;
        let result = match self.failure() {
            Some(e) => Err(e),
            None => {
                bytes.clear();
                for (k, a) in group.iter().enumerate() {
                    let lsn = first_lsn + k as u64;
                    let length = (a.body.len() + 8) as u32;
                    let mut hasher = crc32fast::Hasher::new();
                    hasher.update(&lsn.to_le_bytes());
                    hasher.update(&a.body);
                    bytes.extend_from_slice(&length.to_le_bytes());
                    bytes.extend_from_slice(&hasher.finalize().to_le_bytes());
                    bytes.extend_from_slice(&lsn.to_le_bytes());
                    bytes.extend_from_slice(&a.body);
                }
                let started = Instant::now();
                let written = self.file.write_all(bytes);
                let synced = if written.is_ok() { self.file.sync_data() } else { Ok(()) };
                let mut stats = self.stats.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                stats.sync_seconds += started.elapsed().as_secs_f64();
                match (written, synced) {
                    (Ok(()), Ok(())) => {
                        stats.records += group.len() as u64;
                        stats.bytes += bytes.len() as u64;
                        stats.syncs += 1;
                        self.next_lsn += group.len() as u64;
                        self.segment_len += bytes.len() as u64;
                        Ok(())
                    }
                    (Err(e), _) => {
                        // A write that failed (a full disk, most often) may have left part of the
                        // group: cut the segment back to its synced records, refuse this group
                        // and let the next one try again.
                        stats.write_failures += 1;
                        drop(stats);
                        let e = io_error(&self.path, &e);
                        match self.file.set_len(self.segment_len).and_then(|()| self.file.sync_data()) {
                            Ok(()) => {
                                warn!(error = %e, refused = group.len(), "write-ahead log write failed; these batches and those queued behind them are refused (not acknowledged); later ones are tried again");
                                self.refusing = Some(e.clone());
                                Err(e)
                            }
                            Err(cut) => {
                                self.stop(WalError::Io { path: self.path.clone(), message: format!("{e}; cutting the partial write off failed too: {cut}") })
                            }
                        }
                    }
                    (Ok(()), Err(e)) => {
                        // After a failed fsync the kernel may have dropped the dirty pages and
                        // forgotten the error: nothing written since can be trusted to be on disk.
                        drop(stats);
                        self.stop(WalError::Io { path: self.path.clone(), message: format!("fsync failed ({e}); restart the server to recover from the log") })
                    }
                }
            }
        };
        for (k, a) in group.drain(..).enumerate() {
            (self.on_durable)(result.clone().map(|()| first_lsn + k as u64), a.item);
        }
    }

    /// Stops the log for good: every later append fails with `e`.
    fn stop(&self, e: WalError) -> Result<(), WalError> {
        tracing::error!(error = %e, "write-ahead log stopped; no further batch is acknowledged");
        *self.failed.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = Some(e.clone());
        Err(e)
    }

    fn rotate(&mut self) -> Result<u64, WalError> {
        if let Some(e) = self.failure() {
            return Err(e);
        }
        if self.next_lsn == self.segment_first {
            return Ok(self.next_lsn); // the current segment is empty: it is the new one
        }
        let path = segment_path(&self.dir, self.next_lsn);
        let file = OpenOptions::new().create(true).append(true).open(&path).map_err(|e| io_error(&path, &e))?;
        sync_dir(&self.dir)?;
        self.file = file;
        self.path = path;
        self.segment_len = 0;
        self.segment_first = self.next_lsn;
        Ok(self.next_lsn)
    }

    fn truncate(&mut self, lsn: u64) -> Result<usize, WalError> {
        let segments = segments(&self.dir)?;
        let mut removed = 0;
        for pair in segments.windows(2) {
            let ((_, path), (next_first, _)) = (&pair[0], &pair[1]);
            // This segment ends at next_first − 1.
            if *next_first <= lsn + 1 {
                std::fs::remove_file(path).map_err(|e| io_error(path, &e))?;
                removed += 1;
            }
        }
        if removed > 0 {
            sync_dir(&self.dir)?;
        }
        Ok(removed)
    }
}

// ---------------------------------------------------------------------------------------------
// Batch records
// ---------------------------------------------------------------------------------------------

/// The body kind (and format version) of a batch record.
pub const KIND_BATCH: u8 = 1;
const F_TERMINATED: u8 = 1;
const F_TRUNCATED: u8 = 2;
const F_DEMO: u8 = 4;
/// s is the previous record's s' (the frame is not repeated).
const F_CHAINED: u8 = 8;

/// A batch as the log holds it: the writer, its sequence and the records.
#[derive(Debug)]
pub(crate) struct LoggedBatch {
    /// Who sent it.
    pub writer: WriterKey,
    /// Its sequence within the writer's incarnation.
    pub sequence: u64,
    /// The transitions, frames shared as they were when logged.
    pub records: Vec<Stored>,
}

/// The log body of a batch. Frames are LZ4-compressed (depth images compress several-fold) and a
/// frame shared by consecutive records is written once.
pub(crate) fn encode_batch(writer: &WriterKey, sequence: u64, records: &[Stored]) -> Vec<u8> {
    let id = writer.actor_id.as_bytes();
    let mut out = Vec::with_capacity(64 + records.len() * (DEPTH_FRAME_BYTES / 2));
    out.push(KIND_BATCH);
    out.extend_from_slice(&writer.incarnation.to_le_bytes());
    out.extend_from_slice(&sequence.to_le_bytes());
    out.extend_from_slice(&(id.len() as u16).to_le_bytes());
    out.extend_from_slice(id);
    out.extend_from_slice(&(records.len() as u32).to_le_bytes());
    let mut previous: Option<&Stored> = None;
    for s in records {
        let chained = previous.is_some_and(|p| Arc::ptr_eq(&p.next_depth, &s.depth));
        let flags =
            (u8::from(s.terminated) * F_TERMINATED) | (u8::from(s.truncated) * F_TRUNCATED) | (u8::from(s.is_demo) * F_DEMO) | (u8::from(chained) * F_CHAINED);
        out.push(flags);
        for x in s.state.iter().chain(&s.action).chain(std::iter::once(&s.reward)).chain(&s.next_state) {
            out.extend_from_slice(&x.to_le_bytes());
        }
        if !chained {
            put_frame(&mut out, s.depth.bytes());
        }
        put_frame(&mut out, s.next_depth.bytes());
        previous = Some(s);
    }
    out
}

fn put_frame(out: &mut Vec<u8>, frame: &[u8]) {
    let compressed = lz4_flex::block::compress(frame);
    out.extend_from_slice(&(compressed.len() as u32).to_le_bytes());
    out.extend_from_slice(&compressed);
}

/// Parses a record body as recovery does and drops it: what a damaged log can make of the parser
/// (the `wal` fuzz target reads log files through [`Wal::open`] and their bodies through this).
pub fn check_record_body(body: &[u8], frames: &FrameMaker) -> Result<(), String> {
    decode_batch(body, frames).map(drop)
}

/// Parses a batch body written by [`encode_batch`]; frames are made with `frames`. Every field is
/// checked: a body that does not parse whole is an error, never a partial batch.
pub(crate) fn decode_batch(body: &[u8], frames: &FrameMaker) -> Result<LoggedBatch, String> {
    let mut r = Reader { bytes: body, at: 0 };
    match r.u8()? {
        KIND_BATCH => {}
        kind => {
            return Err(format!("record kind {kind} is not one this build reads (it reads {KIND_BATCH}, a batch of format version 1): a newer td3fd wrote it"));
        }
    }
    let incarnation = r.u64()?;
    let sequence = r.u64()?;
    let id_len = u16::from_le_bytes(r.take(2)?.try_into().expect("2 bytes")) as usize;
    let actor_id = std::str::from_utf8(r.take(id_len)?).map_err(|_| "actor id is not UTF-8".to_string())?.to_owned();
    proto::convert::validate_actor_id(&actor_id).map_err(|e| e.to_string())?;
    let n = r.u32()? as usize;
    if n > proto::domain::MAX_TRANSITIONS_PER_INSERT.max(1 << 16) {
        return Err(format!("{n} transitions in one record"));
    }
    let mut records: Vec<Stored> = Vec::with_capacity(n);
    let mut scratch = vec![0u8; DEPTH_FRAME_BYTES];
    for k in 0..n {
        let flags = r.u8()?;
        if flags & !(F_TERMINATED | F_TRUNCATED | F_DEMO | F_CHAINED) != 0 {
            return Err(format!("transition {k}: unknown flags {flags:#x}"));
        }
        let mut floats = [0f32; 2 * STATE_DIM + contracts::ACTION_DIM + 1];
        for f in &mut floats {
            *f = r.f32()?;
        }
        if !floats.iter().all(|f| f.is_finite()) {
            return Err(format!("transition {k}: a value is not finite"));
        }
        let depth = if flags & F_CHAINED != 0 {
            records.last().ok_or_else(|| format!("transition {k}: chained to no previous transition"))?.next_depth.clone()
        } else {
            frames.frame(read_frame(&mut r, &mut scratch)?)
        };
        let next_depth = frames.frame(read_frame(&mut r, &mut scratch)?);
        records.push(Stored {
            depth,
            state: floats[..STATE_DIM].try_into().expect("sized"),
            action: floats[STATE_DIM..STATE_DIM + contracts::ACTION_DIM].try_into().expect("sized"),
            reward: floats[STATE_DIM + contracts::ACTION_DIM],
            next_depth,
            next_state: floats[STATE_DIM + contracts::ACTION_DIM + 1..].try_into().expect("sized"),
            terminated: flags & F_TERMINATED != 0,
            truncated: flags & F_TRUNCATED != 0,
            is_demo: flags & F_DEMO != 0,
        });
    }
    if r.at != body.len() {
        return Err(format!("{} bytes after the last transition", body.len() - r.at));
    }
    Ok(LoggedBatch { writer: WriterKey { actor_id, incarnation }, sequence, records })
}

/// One compressed frame from `r`, decompressed into `scratch`.
fn read_frame<'s>(r: &mut Reader<'_>, scratch: &'s mut [u8]) -> Result<&'s [u8], String> {
    let len = r.u32()? as usize;
    let compressed = r.take(len)?;
    let n = lz4_flex::block::decompress_into(compressed, scratch).map_err(|e| format!("depth frame does not decompress: {e}"))?;
    if n != DEPTH_FRAME_BYTES {
        return Err(format!("depth frame of {n} bytes, expected {DEPTH_FRAME_BYTES}"));
    }
    Ok(&scratch[..n])
}

#[cfg(test)]
mod tests {
    use std::sync::mpsc::{Receiver, channel};

    use super::*;

    fn open(dir: &Path, covered: u64) -> (Wal<u32>, Recovered, Receiver<(Result<u64, WalError>, u32)>) {
        let (tx, rx) = channel();
        let (wal, recovered) = Wal::open(dir, covered, WalRecovery::Refuse, Box::new(move |r, item| tx.send((r, item)).unwrap())).unwrap();
        (wal, recovered, rx)
    }

    fn body(k: u32) -> Vec<u8> {
        format!("record {k} ").repeat(k as usize + 1).into_bytes()
    }

    #[test]
    fn records_come_back_in_order_after_a_reopen() {
        let dir = tempfile::tempdir().unwrap();
        let (wal, recovered, rx) = open(dir.path(), 0);
        assert!(recovered.records.is_empty());
        for k in 0..50 {
            wal.append(body(k), k).unwrap();
        }
        let lsns: Vec<(u64, u32)> = (0..50).map(|_| rx.recv().unwrap()).map(|(r, k)| (r.unwrap(), k)).collect();
        assert_eq!(lsns, (0..50).map(|k| (u64::from(k) + 1, k)).collect::<Vec<_>>(), "handed on in order, LSNs from 1");
        assert!(wal.stats().syncs <= 50);
        drop(wal);
        let (_wal, recovered, _) = open(dir.path(), 20);
        assert_eq!(recovered.records.len(), 30, "only what the snapshot (LSN 20) does not cover");
        assert_eq!(recovered.records[0], (21, body(20)));
        assert_eq!(recovered.next_lsn, 51);
    }

    #[tokio::test]
    async fn a_torn_tail_is_cut_and_everything_before_it_kept() {
        let dir = tempfile::tempdir().unwrap();
        let (wal, _, rx) = open(dir.path(), 0);
        for k in 0..5 {
            wal.append(body(k), k).unwrap();
            rx.recv().unwrap().0.unwrap();
        }
        drop(wal);
        let (_, path) = segments(dir.path()).unwrap().pop().unwrap();
        let full = std::fs::read(&path).unwrap();
        // Every cut point inside the last record, and a flipped byte in it.
        let last_start = full.len() - (RECORD_HEADER + 8 + body(4).len());
        for cut in [last_start + 1, last_start + 7, last_start + 12, full.len() - 1] {
            std::fs::write(&path, &full[..cut]).unwrap();
            let (wal, recovered, _) = open(dir.path(), 0);
            assert_eq!(recovered.records.iter().map(|r| r.0).collect::<Vec<_>>(), vec![1, 2, 3, 4], "cut at {cut}");
            assert_eq!(recovered.torn_bytes, (cut - last_start) as u64);
            drop(wal);
            for (_, p) in segments(dir.path()).unwrap().into_iter().skip(1) {
                std::fs::remove_file(p).unwrap();
            }
        }
        let mut flipped = full.clone();
        flipped[last_start + RECORD_HEADER + 10] ^= 1;
        std::fs::write(&path, &flipped).unwrap();
        let (_, recovered, _) = open(dir.path(), 0);
        assert_eq!(recovered.records.len(), 4, "a damaged last record is cut, not misread");
    }

    /// A batch body of `len` transitions, as the replay server logs one.
    fn batch_body(sequence: u64, len: usize) -> Vec<u8> {
        let buffer = crate::buffer::ReplayBuffer::new(100, false);
        let transitions = crate::buffer::tests::episode(sequence as u8, len, false);
        let views: Vec<_> = transitions.iter().map(contracts::TransitionView::of).collect();
        encode_batch(&WriterKey { actor_id: "actor-1".into(), incarnation: 7 }, sequence, &buffer.frame_maker().records(&views))
    }

    /// A flipped byte in a middle record of the newest segment, intact records after it: not a
    /// torn tail. Refused by default, naming the file, the offset and what follows, and nothing
    /// changed; `Truncate` starts, cuts there and counts the acknowledged transitions dropped.
    #[tokio::test]
    async fn damage_that_intact_records_follow_is_corruption_not_a_torn_tail() {
        let dir = tempfile::tempdir().unwrap();
        let (wal, _, rx) = open(dir.path(), 0);
        for k in 0..6 {
            wal.append(batch_body(k, 2 + k as usize), k as u32).unwrap();
            rx.recv().unwrap().0.unwrap();
        }
        drop(wal);
        let (_, path) = segments(dir.path()).unwrap().pop().unwrap();
        let mut bytes = std::fs::read(&path).unwrap();
        // Records are laid end to end: find the start of the third (LSN 3).
        let mut at = 0;
        for _ in 0..2 {
            at += RECORD_HEADER + u32::from_le_bytes(bytes[at..at + 4].try_into().unwrap()) as usize;
        }
        bytes[at + RECORD_HEADER + 20] ^= 0x40;
        std::fs::write(&path, &bytes).unwrap();

        let (tx, _rx) = channel::<(Result<u64, WalError>, u32)>();
        let refused = Wal::open(dir.path(), 0, WalRecovery::Refuse, Box::new(move |r, item| tx.send((r, item)).unwrap())).unwrap_err().to_string();
        assert!(refused.contains(&path.display().to_string()), "names the segment: {refused}");
        assert!(refused.contains(&format!("offset {at}")), "names the offset: {refused}");
        // LSNs 4, 5 and 6 hold 5 + 6 + 7 transitions.
        assert!(refused.contains("3 intact records (LSN 4..=6, 18 acknowledged transitions)"), "{refused}");
        assert!(refused.contains("--wal-recovery truncate"), "{refused}");
        assert_eq!(std::fs::read(&path).unwrap(), bytes, "a refused log is left as it was");

        let (tx, _rx) = channel::<(Result<u64, WalError>, u32)>();
        let (_wal, recovered) = Wal::open(dir.path(), 0, WalRecovery::Truncate, Box::new(move |r, item| tx.send((r, item)).unwrap())).unwrap();
        assert_eq!(recovered.records.iter().map(|r| r.0).collect::<Vec<_>>(), vec![1, 2]);
        assert_eq!((recovered.dropped_records, recovered.dropped_transitions), (4, 18));
        assert_eq!(recovered.next_lsn, 3);
    }

    #[tokio::test]
    async fn damage_before_the_tail_is_an_error_naming_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let (wal, _, rx) = open(dir.path(), 0);
        wal.append(body(1), 1).unwrap();
        rx.recv().unwrap().0.unwrap();
        let second = wal.rotate().await.unwrap();
        assert_eq!(second, 2);
        wal.append(body(2), 2).unwrap();
        rx.recv().unwrap().0.unwrap();
        drop(wal);
        let first = segment_path(dir.path(), 1);
        let mut bytes = std::fs::read(&first).unwrap();
        bytes[RECORD_HEADER + 9] ^= 0x80;
        std::fs::write(&first, &bytes).unwrap();
        let (tx, _rx) = channel();
        let e = Wal::<u32>::open(dir.path(), 0, WalRecovery::Refuse, Box::new(move |r, i| tx.send((r, i)).unwrap())).unwrap_err();
        assert!(e.to_string().contains("00000000000000000001.wal") && e.to_string().contains("checksum"), "{e}");
    }

    #[tokio::test]
    async fn truncation_removes_only_covered_segments() {
        let dir = tempfile::tempdir().unwrap();
        let (wal, _, rx) = open(dir.path(), 0);
        for k in 0..3 {
            wal.append(body(k), k).unwrap();
        }
        for _ in 0..3 {
            rx.recv().unwrap().0.unwrap();
        }
        assert_eq!(wal.rotate().await.unwrap(), 4);
        wal.append(body(3), 3).unwrap();
        rx.recv().unwrap().0.unwrap();
        assert_eq!(wal.truncate_through(2).await.unwrap(), 0, "LSN 3 is not covered yet");
        assert_eq!(wal.truncate_through(3).await.unwrap(), 1);
        drop(wal);
        let (_, recovered, _) = open(dir.path(), 3);
        assert_eq!(recovered.records.iter().map(|r| r.0).collect::<Vec<_>>(), vec![4]);
        let (_, path) = segments(dir.path()).unwrap().remove(0);
        std::fs::remove_file(path).unwrap();
        let (tx, _rx) = channel();
        let e = Wal::<u32>::open(dir.path(), 0, WalRecovery::Refuse, Box::new(move |r, i| tx.send((r, i)).unwrap())).unwrap_err();
        assert!(e.to_string().contains("missing"), "a snapshot older than the log is refused: {e}");
    }

    #[test]
    fn batches_round_trip_with_frames_shared() {
        let mut buffer = crate::buffer::ReplayBuffer::new(100, false);
        let maker = buffer.frame_maker();
        let transitions = crate::buffer::tests::episode(7, 6, false);
        let views: Vec<_> = transitions.iter().map(contracts::TransitionView::of).collect();
        let records = maker.records(&views);
        let key = WriterKey { actor_id: "actor-1".into(), incarnation: 0xfeed };
        let body = encode_batch(&key, 9, &records);
        assert!(body.len() < 6 * DEPTH_FRAME_BYTES, "frames are compressed and shared frames written once ({} bytes)", body.len());
        let back = decode_batch(&body, &maker).unwrap();
        assert_eq!((&back.writer, back.sequence), (&key, 9));
        assert!(back.records.windows(2).all(|w| Arc::ptr_eq(&w[0].next_depth, &w[1].depth)));
        buffer.insert_prepared(&back.writer, back.sequence, back.records);
        let stored: Vec<_> = buffer.export().1.iter().map(|(_, _, s)| s.to_transition()).collect();
        assert_eq!(stored, transitions);
        for cut in [0, 1, 10, body.len() / 2, body.len() - 1] {
            assert!(decode_batch(&body[..cut], &maker).is_err(), "a cut body ({cut} bytes) is refused");
        }
    }
}
