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
//! time went (`trainer-time.json`: waiting for batches, updating, broadcasting, evaluating,
//! checkpointing) — see `learner::train::TrainerTime`. Beside them it reads the machine's own
//! totals (`/proc/stat`) at the start and after each round of samples, so the report also says
//! how much of the machine went elsewhere: to processes outside the cluster, to idleness, and to
//! the hypervisor (steal time: on a shared cloud VM, the cores' time other guests of the host took,
//! which slows every figure of a run without showing in any thread's CPU time). The report ends
//! at the last round of samples: what the processes do while they stop after it is left out of
//! every figure alike.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use service_runtime::machine::MachineTicks;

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
    /// The machine's totals when the profile started (absent where `/proc/stat` is unreadable).
    machine_at_start: Option<MachineTicks>,
    /// When the last round of samples ended ([`CpuProfile::mark`]), with the machine's totals
    /// then: the report's window ends there, so that the work of processes stopping after
    /// their last sample (a checkpoint, a snapshot) is in neither the cluster's CPU time nor
    /// the machine's nor the wall-clock, instead of showing as other processes.
    marked: Option<(Instant, Option<MachineTicks>)>,
}

impl CpuProfile {
    pub(crate) fn new() -> CpuProfile {
        CpuProfile { started: Instant::now(), ticks_per_second: USER_HZ, threads: BTreeMap::new(), machine_at_start: MachineTicks::now(), marked: None }
    }

    /// Ends a round of [`CpuProfile::sample`] calls (one per process): the report covers the
    /// session up to the last mark (up to the report itself if there is none).
    pub(crate) fn mark(&mut self) {
        self.marked = Some((Instant::now(), MachineTicks::now()));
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

    /// The summary from the profile's start to its last [`CpuProfile::mark`] on a machine with `cores`.
    pub(crate) fn report(&self, cores: usize) -> serde_json::Value {
        let (end, machine_at_end) = self.marked.unwrap_or_else(|| (Instant::now(), MachineTicks::now()));
        let wall = end.duration_since(self.started).as_secs_f64();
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
        let machine = self.machine_at_start.zip(machine_at_end).map(|(start, end)| self.machine_shares(start, end, total));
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
            "machine": machine,
        })
    }

    /// Where the whole machine's time went between two readings (`core_s`: seconds summed over
    /// its cores), as shares of it: other processes (the busy time beyond the cluster's
    /// `cluster_cpu_s`, its threads' CPU time), idle, and steal.
    fn machine_shares(&self, start: MachineTicks, end: MachineTicks, cluster_cpu_s: f64) -> serde_json::Value {
        let d = end.since(&start);
        let seconds = |ticks: u64| ticks as f64 / self.ticks_per_second;
        let (busy, idle, steal) = (seconds(d.busy), seconds(d.idle), seconds(d.steal));
        let all = busy + idle + steal;
        let share = |s: f64| if all > 0.0 { round(s / all) } else { 0.0 };
        serde_json::json!({
            "core_s": round(all),
            "steal": share(steal),
            "idle": share(idle),
            "other_processes": share((busy - cluster_cpu_s).max(0.0)),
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
    if let Some(m) = report["machine"].as_object() {
        out.push_str(&format!(
            "The rest of the machine meanwhile: {} idle, {} other processes, {} taken by the hypervisor (steal: other guests of a shared host; it slows every figure here)\n",
            pct(&m["idle"]),
            pct(&m["other_processes"]),
            pct(&m["steal"]),
        ));
    }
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

    #[test]
    fn the_machine_shares_split_its_time_into_cluster_other_idle_and_steal() {
        let p = CpuProfile::new();
        let start = MachineTicks { busy: 1000, idle: 500, steal: 0 };
        // 10 s of machine time: 6 s busy (4 s of them the cluster's), 2 s idle, 2 s stolen.
        let end = MachineTicks { busy: 1600, idle: 700, steal: 200 };
        let shares = p.machine_shares(start, end, 4.0);
        assert_eq!(shares["core_s"], 10.0);
        assert_eq!(shares["steal"], 0.2);
        assert_eq!(shares["idle"], 0.2);
        assert_eq!(shares["other_processes"], 0.2);
    }

    /// The report ends at the last mark: CPU time spent after it is in no figure (before, the
    /// machine's totals and the wall-clock ran on to the report and showed it as other processes).
    #[test]
    fn the_report_ends_at_the_last_mark() {
        let mut p = CpuProfile::new();
        p.sample("me", std::process::id());
        p.mark();
        let (marked_at, machine_at_mark) = p.marked.expect("marked");
        let spin = Instant::now();
        let mut x = 0u64;
        while spin.elapsed().as_millis() < 300 {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
        }
        std::hint::black_box(x);
        let report = p.report(2);
        let wall = report["wall_clock_s"].as_f64().unwrap();
        let window = marked_at.duration_since(p.started).as_secs_f64();
        assert!((wall - window).abs() < 1e-3, "the wall-clock stops at the mark: {wall} s, marked after {window} s");
        // The machine's shares are those of the readings at the start and at the mark.
        let expected = p.machine_at_start.zip(machine_at_mark).map(|(start, end)| p.machine_shares(start, end, report["cpu_s"].as_f64().unwrap()));
        assert_eq!(report["machine"], expected.unwrap_or(serde_json::Value::Null));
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
        if std::path::Path::new("/proc/stat").exists() {
            assert!(report["machine"]["core_s"].as_f64().unwrap() > 0.0, "{report}");
            assert!(table(&report, None).contains("taken by the hypervisor"));
        }
    }
}
