//! Where the CPU time of a local cluster goes: every thread of every process, from Linux's own
//! accounting.
//!
//! [`CpuProfile`] reads `/proc/<pid>/task/<tid>/stat` (user + system time) and `comm` (the thread's
//! name) of each process `td3fd train` runs, every few seconds and once more before each process
//! is stopped, and keeps the latest reading of every thread it saw (a thread or an actor that
//! exits keeps its last one; a restarted actor is a new process). [`CpuProfile::report`] sums
//! them per process and per thread name (`tokio-runtime-w` ×2, `trainer`, `evaluator`, …) and
//! sets them against the session's wall-clock × cores: `profile.json` in the run directory and,
//! with `td3fd train --profile`, a table on stderr. The learner adds where its trainer thread's
//! time went (`trainer-time.json`: waiting for batches, converting, updating, broadcasting,
//! checkpointing) — see `learner::train::TrainerTime`.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

/// The unit of `/proc/…/stat` times: Linux reports them in USER_HZ, 100 on every architecture's
/// user ABI (`getconf CLK_TCK`), whatever the kernel's own tick rate.
const USER_HZ: f64 = 100.0;

/// One thread's CPU time.
#[derive(Debug, Clone)]
struct ThreadTime {
    name: String,
    cpu_s: f64,
}

/// CPU seconds per thread of the processes sampled, and the wall-clock since the first sample.
#[derive(Debug)]
pub(crate) struct CpuProfile {
    started: Instant,
    ticks_per_second: f64,
    /// (process label, pid, tid) → latest reading.
    threads: BTreeMap<(String, u32, u32), ThreadTime>,
}

impl CpuProfile {
    pub(crate) fn new() -> CpuProfile {
        CpuProfile { started: Instant::now(), ticks_per_second: USER_HZ, threads: BTreeMap::new() }
    }

    /// Reads every thread of process `pid`, labelled `process` (a process gone is skipped).
    pub(crate) fn sample(&mut self, process: &str, pid: u32) {
        let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else { return };
        for task in tasks.flatten() {
            let Some(tid) = task.file_name().to_str().and_then(|t| t.parse::<u32>().ok()) else { continue };
            let dir = task.path();
            let (Ok(stat), Ok(comm)) = (std::fs::read_to_string(dir.join("stat")), std::fs::read_to_string(dir.join("comm"))) else { continue };
            if let Some(ticks) = cpu_ticks(&stat) {
                self.threads.insert((process.to_string(), pid, tid), ThreadTime { name: comm.trim().to_string(), cpu_s: ticks as f64 / self.ticks_per_second });
            }
        }
    }

    /// The summary since the first sample on a machine with `cores`.
    pub(crate) fn report(&self, cores: usize) -> serde_json::Value {
        let wall = self.started.elapsed().as_secs_f64();
        let capacity = wall * cores as f64;
        let share = |cpu: f64| if capacity > 0.0 { cpu / capacity } else { 0.0 };
        // Process label → (pids, CPU s, thread name → CPU s).
        let mut processes: BTreeMap<&str, (std::collections::BTreeSet<u32>, f64, BTreeMap<&str, f64>)> = BTreeMap::new();
        for ((process, pid, _), t) in &self.threads {
            let p = processes.entry(process).or_default();
            p.0.insert(*pid);
            p.1 += t.cpu_s;
            *p.2.entry(&t.name).or_default() += t.cpu_s;
        }
        let total: f64 = processes.values().map(|p| p.1).sum();
        let rows: Vec<serde_json::Value> = processes
            .iter()
            .map(|(name, (pids, cpu, threads))| {
                let mut threads: Vec<(&&str, &f64)> = threads.iter().collect();
                threads.sort_by(|a, b| b.1.total_cmp(a.1));
                serde_json::json!({
                    "process": name,
                    "processes": pids.len(),
                    "cpu_s": round(*cpu),
                    "share_of_machine": round(share(*cpu)),
                    "threads": threads.iter().map(|(n, c)| serde_json::json!({"name": n, "cpu_s": round(**c), "share_of_machine": round(share(**c))})).collect::<Vec<_>>(),
                })
            })
            .collect();
        serde_json::json!({
            "wall_clock_s": round(wall),
            "cores": cores,
            "cpu_s": round(total),
            "busy_cores": round(if wall > 0.0 { total / wall } else { 0.0 }),
            "utilisation": round(share(total)),
            "processes": rows,
        })
    }
}

fn round(x: f64) -> f64 {
    (x * 1000.0).round() / 1000.0
}

/// utime + stime (fields 14 and 15) of a `/proc/…/stat` line; the command name (field 2) may
/// hold spaces and parentheses, so fields are counted after its last `)`.
fn cpu_ticks(stat: &str) -> Option<u64> {
    let rest = &stat[stat.rfind(')')? + 1..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    // `rest` starts at field 3 (state): utime is field 14, stime 15.
    Some(fields.get(11)?.parse::<u64>().ok()? + fields.get(12)?.parse::<u64>().ok()?)
}

/// The profile as a table: per process, its threads by name, and the learner's trainer thread
/// split by what it did (`trainer_time`, from `trainer-time.json`, when there is one).
pub(crate) fn table(report: &serde_json::Value, trainer_time: Option<&serde_json::Value>) -> String {
    let mut out = String::new();
    let pct = |v: &serde_json::Value| format!("{:.1} %", v.as_f64().unwrap_or(0.0) * 100.0);
    out.push_str(&format!(
        "CPU time of the cluster: {:.0} s over {:.0} s of wall-clock on {} cores = {:.2} cores busy on average ({} of the machine)\n",
        report["cpu_s"].as_f64().unwrap_or(0.0),
        report["wall_clock_s"].as_f64().unwrap_or(0.0),
        report["cores"],
        report["busy_cores"].as_f64().unwrap_or(0.0),
        pct(&report["utilisation"]),
    ));
    out.push_str("| process | thread | CPU s | share of the machine |\n|---|---|---|---|\n");
    for p in report["processes"].as_array().into_iter().flatten() {
        let label = match p["processes"].as_u64() {
            Some(n) if n > 1 => format!("{} ({n} processes)", p["process"].as_str().unwrap_or("")),
            _ => p["process"].as_str().unwrap_or("").to_string(),
        };
        out.push_str(&format!("| **{label}** | all | {:.1} | {} |\n", p["cpu_s"].as_f64().unwrap_or(0.0), pct(&p["share_of_machine"])));
        for t in p["threads"].as_array().into_iter().flatten().filter(|t| t["cpu_s"].as_f64().unwrap_or(0.0) >= 0.5) {
            out.push_str(&format!(
                "| | {} | {:.1} | {} |\n",
                t["name"].as_str().unwrap_or(""),
                t["cpu_s"].as_f64().unwrap_or(0.0),
                pct(&t["share_of_machine"])
            ));
        }
    }
    if let Some(t) = trainer_time.and_then(|t| t.as_object()) {
        let total: f64 = t.values().filter_map(serde_json::Value::as_f64).sum();
        out.push_str("\nThe learner's trainer thread (wall-clock):\n| part | s | share |\n|---|---|---|\n");
        for (part, s) in t {
            let s = s.as_f64().unwrap_or(0.0);
            out.push_str(&format!("| {part} | {s:.1} | {:.1} % |\n", if total > 0.0 { s / total * 100.0 } else { 0.0 }));
        }
    }
    out
}

/// Reads the learner's `trainer-time.json` from `run_dir`, if it wrote one.
pub(crate) fn trainer_time(run_dir: &Path) -> Option<serde_json::Value> {
    serde_json::from_slice(&std::fs::read(run_dir.join("trainer-time.json")).ok()?).ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_ticks_are_read_after_the_command_name_whatever_it_holds() {
        let stat = "4242 (tokio (x) w) S 1 4242 4242 0 -1 4194560 1234 0 0 0 150 25 0 0 20 0 3 0 100 0 0";
        assert_eq!(cpu_ticks(stat), Some(175));
        assert_eq!(cpu_ticks("garbage"), None);
    }

    /// This test process's own threads are found, with its CPU time.
    #[test]
    fn a_running_process_is_profiled_per_thread() {
        let mut p = CpuProfile::new();
        let spin = Instant::now();
        let mut x = 0u64;
        while spin.elapsed().as_millis() < 300 {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
        }
        std::hint::black_box(x);
        p.sample("me", std::process::id());
        let report = p.report(2);
        let me = &report["processes"][0];
        assert_eq!(me["process"], "me");
        assert!(me["cpu_s"].as_f64().unwrap() >= 0.1, "{report}");
        assert!(table(&report, None).contains("| **me** | all |"));
    }
}
