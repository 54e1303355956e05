//! Training scalars, written twice: TensorBoard event files and a CSV with the same numbers.
//!
//! The event file is TensorBoard's TFRecord format: each record is
//! `u64 length · u32 masked CRC-32C(length) · Event protobuf · u32 masked CRC-32C(event)`, the
//! first event carrying `file_version = "brain.Event:2"`, the rest one `Summary` of simple values
//! each. The two messages are declared here with prost (only the fields written).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};
use prost::Message;

/// The scalars, in CSV column order; TensorBoard tags are `train/<name>`.
pub const COLUMNS: [&str; 13] = [
    "critic_loss",
    "actor_loss",
    "bc_loss",
    "mean_q",
    "bc_lambda",
    "updates_per_second",
    "env_steps",
    "env_steps_per_second",
    "policy_version",
    "success_rate",
    "crash_rate",
    "timeout_rate",
    "mean_episode_reward",
];

/// One row: a value per [`COLUMNS`] entry, `None` where there is none (e.g. no episode yet).
pub type Row = [Option<f64>; COLUMNS.len()];

#[derive(Clone, PartialEq, prost::Message)]
struct Event {
    #[prost(double, tag = "1")]
    wall_time: f64,
    #[prost(int64, tag = "2")]
    step: i64,
    #[prost(string, optional, tag = "3")]
    file_version: Option<String>,
    #[prost(message, optional, tag = "5")]
    summary: Option<Summary>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct Summary {
    #[prost(message, repeated, tag = "1")]
    value: Vec<SummaryValue>,
}

#[derive(Clone, PartialEq, prost::Message)]
struct SummaryValue {
    #[prost(string, tag = "1")]
    tag: String,
    #[prost(float, tag = "2")]
    simple_value: f32,
}

/// CRC-32C (Castagnoli), bytewise with a table built at compile time.
fn crc32c(data: &[u8]) -> u32 {
    const TABLE: [u32; 256] = {
        let mut table = [0u32; 256];
        let mut i = 0;
        while i < 256 {
            let mut crc = i as u32;
            let mut k = 0;
            while k < 8 {
                crc = if crc & 1 != 0 { (crc >> 1) ^ 0x82F6_3B78 } else { crc >> 1 };
                k += 1;
            }
            table[i] = crc;
            i += 1;
        }
        table
    };
    !data.iter().fold(!0u32, |crc, &b| TABLE[((crc ^ u32::from(b)) & 0xFF) as usize] ^ (crc >> 8))
}

fn masked_crc(data: &[u8]) -> u32 {
    let crc = crc32c(data);
    (crc.rotate_right(15)).wrapping_add(0xA282_EAD8)
}

fn now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// Writes scalars to `<dir>/events.out.tfevents.<time>.td3fd` and `<dir>/scalars.csv`.
#[derive(Debug)]
pub struct ScalarLog {
    events: BufWriter<File>,
    csv: BufWriter<File>,
    events_path: PathBuf,
}

impl ScalarLog {
    /// Creates `dir` and a new event file in it; appends to `scalars.csv` (header when new), so a
    /// resumed run keeps one CSV.
    pub fn create(dir: &Path) -> Result<ScalarLog> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let events_path = dir.join(format!("events.out.tfevents.{}.td3fd", now() as u64));
        let events = File::options().create(true).append(true).open(&events_path).with_context(|| format!("creating {}", events_path.display()))?;
        let csv_path = dir.join("scalars.csv");
        let new_csv = !csv_path.exists() || std::fs::metadata(&csv_path).map(|m| m.len() == 0).unwrap_or(true);
        let csv = File::options().create(true).append(true).open(&csv_path).with_context(|| format!("opening {}", csv_path.display()))?;
        let mut log = ScalarLog { events: BufWriter::new(events), csv: BufWriter::new(csv), events_path };
        log.record(&Event { wall_time: now(), step: 0, file_version: Some("brain.Event:2".into()), summary: None })?;
        if new_csv {
            writeln!(log.csv, "step,wall_time,phase,{}", COLUMNS.join(","))?;
        }
        log.flush()?;
        Ok(log)
    }

    /// The event file being written.
    pub fn events_path(&self) -> &Path {
        &self.events_path
    }

    fn record(&mut self, event: &Event) -> Result<()> {
        let data = event.encode_to_vec();
        let len = (data.len() as u64).to_le_bytes();
        self.events.write_all(&len)?;
        self.events.write_all(&masked_crc(&len).to_le_bytes())?;
        self.events.write_all(&data)?;
        self.events.write_all(&masked_crc(&data).to_le_bytes())?;
        Ok(())
    }

    /// Logs one row at update `step` in `phase`, and flushes both files.
    pub fn log(&mut self, step: u64, phase: &str, row: &Row) -> Result<()> {
        let wall_time = now();
        let value = COLUMNS
            .iter()
            .zip(row)
            .filter_map(|(name, v)| v.map(|v| SummaryValue { tag: format!("train/{name}"), simple_value: v as f32 }))
            .collect();
        self.record(&Event { wall_time, step: step as i64, file_version: None, summary: Some(Summary { value }) })?;
        let cells: Vec<String> = row.iter().map(|v| v.map(|v| format!("{v}")).unwrap_or_default()).collect();
        writeln!(self.csv, "{step},{wall_time:.3},{phase},{}", cells.join(","))?;
        self.flush()
    }

    fn flush(&mut self) -> Result<()> {
        self.events.flush()?;
        self.csv.flush()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_known_values() {
        // RFC 3720 test vectors.
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
    }

    #[test]
    fn csv_has_a_header_once_and_a_row_per_log() {
        let dir = tempfile::tempdir().unwrap();
        let mut row: Row = [None; COLUMNS.len()];
        row[0] = Some(1.5);
        ScalarLog::create(dir.path()).unwrap().log(10, "imitation", &row).unwrap();
        ScalarLog::create(dir.path()).unwrap().log(20, "imitation", &row).unwrap();
        let csv = std::fs::read_to_string(dir.path().join("scalars.csv")).unwrap();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 3, "{csv}");
        assert!(lines[0].starts_with("step,wall_time,phase,critic_loss"));
        assert!(lines[2].starts_with("20,") && lines[2].contains(",imitation,1.5,"));
    }
}
