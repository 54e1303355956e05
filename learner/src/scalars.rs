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

/// The scalars, in CSV column order; TensorBoard tags are `train/<name>` (the `eval_` ones:
/// `eval/<name>` against env steps, see [`ScalarLog::log_evaluation`]).
pub const COLUMNS: [&str; 17] = [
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
    "eval_success_rate",
    "eval_crash_rate",
    "eval_timeout_rate",
    "eval_mean_reward",
];

/// The columns an evaluation row fills (besides `env_steps` and `policy_version`).
const EVAL_COLUMNS: [&str; 4] = ["eval_success_rate", "eval_crash_rate", "eval_timeout_rate", "eval_mean_reward"];

fn column(name: &str) -> usize {
    COLUMNS.iter().position(|c| *c == name).expect("a known column")
}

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
    /// In TensorBoard's proto a member of the `value` oneof: it must be on the wire even when
    /// 0 (a plain proto3 float 0.0 would be left out, and TensorBoard would drop the value).
    #[prost(float, optional, tag = "2")]
    simple_value: Option<f32>,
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

/// Writes scalars to `<dir>/events.out.tfevents.<time>.td3fd` and `<dir>/scalars.csv`, and the
/// evaluations' to `<dir>/eval/events.out.tfevents.<time>.td3fd` (TensorBoard run `eval`): their
/// step is env steps, not updates, and one event file must not mix step axes (TensorBoard drops
/// the events after a step that goes back).
#[derive(Debug)]
pub struct ScalarLog {
    events: BufWriter<File>,
    eval_events: BufWriter<File>,
    csv: BufWriter<File>,
    events_path: PathBuf,
}

fn event_file(dir: &Path) -> Result<(BufWriter<File>, PathBuf)> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = dir.join(format!("events.out.tfevents.{}.td3fd", now() as u64));
    let file = File::options().create(true).append(true).open(&path).with_context(|| format!("creating {}", path.display()))?;
    let mut events = BufWriter::new(file);
    record(&mut events, &Event { wall_time: now(), step: 0, file_version: Some("brain.Event:2".into()), summary: None })?;
    Ok((events, path))
}

fn record(out: &mut BufWriter<File>, event: &Event) -> Result<()> {
    let data = event.encode_to_vec();
    let len = (data.len() as u64).to_le_bytes();
    out.write_all(&len)?;
    out.write_all(&masked_crc(&len).to_le_bytes())?;
    out.write_all(&data)?;
    out.write_all(&masked_crc(&data).to_le_bytes())?;
    Ok(())
}

impl ScalarLog {
    /// Creates `dir` and a new event file in it; appends to `scalars.csv` (header when new), so a
    /// resumed run keeps one CSV. A CSV with other columns (written by an older version) is
    /// moved aside to `scalars.<unix time>.csv` rather than appended to.
    pub fn create(dir: &Path) -> Result<ScalarLog> {
        let (events, events_path) = event_file(dir)?;
        let (eval_events, _) = event_file(&dir.join("eval"))?;
        let csv_path = dir.join("scalars.csv");
        let header = format!("step,wall_time,phase,{}", COLUMNS.join(","));
        if let Ok(text) = std::fs::read_to_string(&csv_path)
            && text.lines().next().is_some_and(|first| first != header)
        {
            let aside = dir.join(format!("scalars.{}.csv", now() as u64));
            std::fs::rename(&csv_path, &aside).with_context(|| format!("moving {} aside", csv_path.display()))?;
        }
        let new_csv = !csv_path.exists() || std::fs::metadata(&csv_path).map(|m| m.len() == 0).unwrap_or(true);
        let csv = File::options().create(true).append(true).open(&csv_path).with_context(|| format!("opening {}", csv_path.display()))?;
        let mut log = ScalarLog { events, eval_events, csv: BufWriter::new(csv), events_path };
        if new_csv {
            writeln!(log.csv, "{header}")?;
        }
        log.flush()?;
        Ok(log)
    }

    /// The event file being written.
    pub fn events_path(&self) -> &Path {
        &self.events_path
    }

    /// Logs one row at update `step` in `phase`, and flushes both files.
    pub fn log(&mut self, step: u64, phase: &str, row: &Row) -> Result<()> {
        let wall_time = now();
        let value =
            COLUMNS.iter().zip(row).filter_map(|(name, v)| v.map(|v| SummaryValue { tag: format!("train/{name}"), simple_value: Some(v as f32) })).collect();
        record(&mut self.events, &Event { wall_time, step: step as i64, file_version: None, summary: Some(Summary { value }) })?;
        let cells: Vec<String> = row.iter().map(|v| v.map(|v| format!("{v}")).unwrap_or_default()).collect();
        writeln!(self.csv, "{step},{wall_time:.3},{phase},{}", cells.join(","))?;
        self.flush()
    }

    /// Logs an evaluation during training: TensorBoard `eval/success_rate`, `eval/crash_rate`,
    /// `eval/timeout_rate`, `eval/mean_reward` at step = its env-step point (so curves of runs
    /// line up by experience, as in the paper's Fig. 3; in the `eval/` event file), and a CSV row with phase `evaluation`
    /// (step = update step; `env_steps` = the point).
    pub fn log_evaluation(&mut self, e: &crate::evaluation::Evaluation) -> Result<()> {
        let wall_time = now();
        let values = [e.success_rate, e.crash_rate, e.timeout_rate, e.mean_reward];
        let value = EVAL_COLUMNS
            .iter()
            .zip(values)
            .map(|(name, v)| SummaryValue { tag: format!("eval/{}", name.trim_start_matches("eval_")), simple_value: Some(v as f32) })
            .collect();
        record(&mut self.eval_events, &Event { wall_time, step: e.env_steps as i64, file_version: None, summary: Some(Summary { value }) })?;
        let mut row: Row = [None; COLUMNS.len()];
        row[column("env_steps")] = Some(e.env_steps as f64);
        for (name, v) in EVAL_COLUMNS.iter().zip(values) {
            row[column(name)] = Some(v);
        }
        let cells: Vec<String> = row.iter().map(|v| v.map(|v| format!("{v}")).unwrap_or_default()).collect();
        writeln!(self.csv, "{},{wall_time:.3},evaluation,{}", e.update_step, cells.join(","))?;
        self.flush()
    }

    fn flush(&mut self) -> Result<()> {
        self.events.flush()?;
        self.eval_events.flush()?;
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

    #[test]
    fn an_evaluation_row_names_its_env_step_point() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("scalars.csv"), "step,wall_time,phase,critic_loss\n1,2,imitation,3\n").unwrap();
        let e = crate::evaluation::Evaluation {
            env_steps: 2500,
            actual_env_steps: 2513,
            update_step: 7600,
            episodes: 20,
            success_rate: 0.85,
            crash_rate: 0.1,
            timeout_rate: 0.05,
            mean_reward: 31.5,
            policy: "policies/step-2500.safetensors".into(),
            best: true,
            wall_time: 0.0,
        };
        ScalarLog::create(dir.path()).unwrap().log_evaluation(&e).unwrap();
        let csv = std::fs::read_to_string(dir.path().join("scalars.csv")).unwrap();
        let lines: Vec<&str> = csv.lines().collect();
        assert_eq!(lines.len(), 2, "an older CSV is moved aside, not appended to: {csv}");
        let header: Vec<&str> = lines[0].split(',').collect();
        let row: Vec<&str> = lines[1].split(',').collect();
        let cell = |name: &str| row[header.iter().position(|h| *h == name).unwrap()];
        assert_eq!((row[0], row[2], cell("env_steps"), cell("eval_success_rate"), cell("eval_mean_reward")), ("7600", "evaluation", "2500", "0.85", "31.5"));
        assert_eq!(cell("critic_loss"), "");
        let aside = std::fs::read_dir(dir.path()).unwrap().filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().starts_with("scalars.1")).count();
        assert_eq!(aside, 1);
    }
}
