//! The machine's CPU time as Linux accounts it (`/proc/stat`'s aggregate line): what the
//! profiles and benchmarks set a run's own CPU time against, and the one reader of that line.
//!
//! On a shared cloud VM the **steal** column matters most: the time the hypervisor gave this
//! guest's cores to other guests while they wanted to run. It slows every figure of a run
//! without showing in any thread's CPU time, so two measurements compare fairly only where
//! their steal was alike ([`MachineTicks::steal_share`] over each).

/// The machine's CPU time since boot, summed over its cores, in USER_HZ ticks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MachineTicks {
    /// user + nice + system + irq + softirq (guest time is already inside user and nice).
    pub busy: u64,
    /// idle + iowait.
    pub idle: u64,
    /// Time the hypervisor ran something else while this guest's cores wanted to run.
    pub steal: u64,
}

impl MachineTicks {
    /// The totals now (`None` where `/proc/stat` is unreadable, e.g. not on Linux).
    pub fn now() -> Option<MachineTicks> {
        MachineTicks::parse(&std::fs::read_to_string("/proc/stat").ok()?)
    }

    /// The aggregate `cpu ` line of a `/proc/stat` text: user nice system idle iowait irq
    /// softirq steal (guest, guest_nice); kernels before 2.6.11 stop before steal, which then
    /// counts as 0. `None` without such a line or with a field that is not a number.
    pub fn parse(stat: &str) -> Option<MachineTicks> {
        let line = stat.lines().find(|l| l.starts_with("cpu "))?;
        let fields: Vec<u64> = line.split_whitespace().skip(1).map(|f| f.parse().ok()).collect::<Option<_>>()?;
        if fields.len() < 4 {
            return None;
        }
        let field = |i: usize| fields.get(i).copied().unwrap_or(0);
        Some(MachineTicks { busy: field(0) + field(1) + field(2) + field(5) + field(6), idle: field(3) + field(4), steal: field(7) })
    }

    /// All of the machine's time: busy, idle and stolen.
    pub fn total(&self) -> u64 {
        self.busy + self.idle + self.steal
    }

    /// The ticks from `earlier` to these (each column never below 0).
    pub fn since(&self, earlier: &MachineTicks) -> MachineTicks {
        MachineTicks {
            busy: self.busy.saturating_sub(earlier.busy),
            idle: self.idle.saturating_sub(earlier.idle),
            steal: self.steal.saturating_sub(earlier.steal),
        }
    }

    /// The hypervisor's share of the machine's time from `earlier` to these (`None` when no
    /// time passed between the readings).
    pub fn steal_share(&self, earlier: &MachineTicks) -> Option<f64> {
        let d = self.since(earlier);
        (d.total() > 0).then(|| d.steal as f64 / d.total() as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn totals_are_read_from_the_aggregate_line() {
        let stat = "cpu  100 5 20 700 10 1 2 30 4 0\ncpu0 50 2 10 350 5 0 1 15 2 0\nintr 1 2 3\n";
        assert_eq!(MachineTicks::parse(stat), Some(MachineTicks { busy: 128, idle: 710, steal: 30 }));
        // An old kernel without the steal column.
        assert_eq!(MachineTicks::parse("cpu  1 2 3 4\n"), Some(MachineTicks { busy: 6, idle: 4, steal: 0 }));
        assert_eq!(MachineTicks::parse("cpu0 1 2 3 4\n"), None, "a single core's line is not the machine's");
        assert_eq!(MachineTicks::parse("cpu  1 x 3 4\n"), None);
        assert_eq!(MachineTicks::parse("cpu  1 2\n"), None);
    }

    #[test]
    fn the_steal_share_is_of_all_the_time_between_two_readings() {
        let start = MachineTicks { busy: 1000, idle: 500, steal: 0 };
        let end = MachineTicks { busy: 1600, idle: 700, steal: 200 };
        assert_eq!(end.since(&start), MachineTicks { busy: 600, idle: 200, steal: 200 });
        assert_eq!(end.steal_share(&start), Some(0.2));
        assert_eq!(start.steal_share(&start), None, "no time passed");
    }

    #[test]
    fn this_machine_reports_its_time() {
        if !std::path::Path::new("/proc/stat").exists() {
            return;
        }
        let a = MachineTicks::now().expect("/proc/stat readable");
        assert!(a.total() > 0);
        let b = MachineTicks::now().unwrap();
        assert!(b.total() >= a.total(), "the totals only grow");
    }
}
