//! Rate limiting with Reverb's `SampleToInsertRatio` semantics, in the units TD3fD needs.
//!
//! - **Units**: one *insert* is one transition from an actor (an environment step); one *sample*
//!   is one mini-batch (one learner update). `samples_per_insert = 1` is the paper's "one update
//!   per environment step". The demonstration preload and imitation-phase batches (Algorithm 1
//!   samples N_imitation batches before any interaction) are not counted.
//! - **Minimum size**: no batch until the buffer holds `min_size_to_sample` transitions.
//! - **Ratio with an error buffer**: `diff = samples_per_insert · inserts − samples` must stay in
//!   `[-error_buffer, +error_buffer]`: a batch may be drawn while `diff − 1 ≥ −error_buffer`
//!   (the learner may run at most `error_buffer` updates ahead of the actors), and an insert is
//!   admitted while `diff ≤ error_buffer` (actors may run at most that far ahead of the learner).
//!   An insert batch is admitted whole once the condition holds, so large batches never deadlock.
//! - `samples_per_insert = 0` turns the ratio off (minimum size still applies).
//! - **Only what the learner can consume is counted** (Reverb offsets its ratio by
//!   `min_size_to_sample` for the same reason): the first `uncounted_inserts` actor inserts (TD3's
//!   random warm-up, `learning_starts`: the learner draws no batch until then) are admitted at
//!   once and not counted; and once the learner has drawn its `sample_budget` of rate-limited
//!   batches (its schedule is done) no insert is held any more. Neither a warm-up nor the
//!   actors' last flush after the final update waits for a sample that will not come, while
//!   every batch of the budget still sees at most `error_buffer` transitions beyond its ratio.
//!
//! - **After a crash** the inserts since the last snapshot come back from the write-ahead log,
//!   but the batches the learner drew meanwhile do not (sampling is not logged): the restored
//!   diff would be far above the error buffer, and no actor could insert until the learner had
//!   drawn again every batch it drew since the snapshot. [`RateLimiter::resume_after_log`]
//!   instead credits the learner with what the ratio says it must have drawn: while the server
//!   ran, every insert was admitted at `diff ≤ error_buffer`, so the learner had drawn at least
//!   `samples_per_insert · inserts − error_buffer` batches (less at most the last insert
//!   batch). The limiter resumes there: actors insert at once, and the ratio holds from then on
//!   within the same error buffer.
//!
//! Callers wait on [`tokio::sync::Notify`] with a deadline; nobody spins.

/// Limiter parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateLimiterConfig {
    /// Transitions the buffer must hold before any batch is sampled.
    pub min_size_to_sample: usize,
    /// Batches per inserted transition; 0 = no ratio limit.
    pub samples_per_insert: f64,
    /// How far (in batches) sampling and inserting may drift apart.
    pub error_buffer: f64,
    /// Actor inserts at the start that the ratio neither holds nor counts.
    pub uncounted_inserts: u64,
    /// Rate-limited batches the learner draws in all (`None`: no end); once they are drawn,
    /// inserts are admitted at once.
    pub sample_budget: Option<u64>,
}

impl Default for RateLimiterConfig {
    fn default() -> Self {
        RateLimiterConfig { min_size_to_sample: 128, samples_per_insert: 1.0, error_buffer: 256.0, uncounted_inserts: 0, sample_budget: None }
    }
}

/// Counts and decisions; the service keeps one behind its lock.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RateLimiter {
    config: RateLimiterConfig,
    inserts: u64,
    samples: u64,
}

impl RateLimiter {
    /// A limiter with no history.
    pub fn new(config: RateLimiterConfig) -> Self {
        RateLimiter { config, inserts: 0, samples: 0 }
    }

    /// A limiter resumed with counted history (from a snapshot).
    pub fn with_counts(config: RateLimiterConfig, inserts: u64, samples: u64) -> Self {
        RateLimiter { config, inserts, samples }
    }

    /// The parameters.
    pub fn config(&self) -> &RateLimiterConfig {
        &self.config
    }

    /// Counted inserts (actor transitions).
    pub fn inserts(&self) -> u64 {
        self.inserts
    }

    /// Counted samples (rate-limited batches).
    pub fn samples(&self) -> u64 {
        self.samples
    }

    fn ratio_on(&self) -> bool {
        self.config.samples_per_insert > 0.0
    }

    /// Inserts the ratio counts.
    fn counted_inserts(&self) -> u64 {
        self.inserts.saturating_sub(self.config.uncounted_inserts)
    }

    /// Whether inserts are admitted without the ratio: during the uncounted start, or once the
    /// learner has drawn its whole budget.
    fn unlimited_now(&self) -> bool {
        self.inserts < self.config.uncounted_inserts || self.config.sample_budget.is_some_and(|b| self.samples >= b)
    }

    /// `samples_per_insert · counted inserts − samples`.
    pub fn diff(&self) -> f64 {
        self.config.samples_per_insert * self.counted_inserts() as f64 - self.samples as f64
    }

    /// Whether a batch may be drawn from a buffer of `size` transitions now.
    pub fn can_sample(&self, size: usize, imitation: bool) -> bool {
        size > 0 && size >= self.config.min_size_to_sample && (imitation || !self.ratio_on() || self.diff() - 1.0 >= -self.config.error_buffer)
    }

    /// Whether an insert is admitted now.
    pub fn can_insert(&self) -> bool {
        !self.ratio_on() || self.unlimited_now() || self.diff() <= self.config.error_buffer
    }

    /// After the inserts since the last snapshot were replayed from the log: raises the sample
    /// count to the least the learner must have drawn for those inserts to have been admitted
    /// (`samples_per_insert · counted inserts − error_buffer`; module docs), so that the diff
    /// is back within the error buffer. Returns how many batches were credited (0 when the diff
    /// already was, or the ratio is off).
    pub fn resume_after_log(&mut self) -> u64 {
        if !self.ratio_on() || self.diff() <= self.config.error_buffer {
            return 0;
        }
        let least_drawn = (self.config.samples_per_insert * self.counted_inserts() as f64 - self.config.error_buffer).ceil() as u64;
        let credited = least_drawn.saturating_sub(self.samples);
        self.samples += credited;
        credited
    }

    /// Records `n` inserted transitions.
    pub fn record_inserts(&mut self, n: u64) {
        self.inserts += n;
    }

    /// Takes back `n` inserts recorded for a batch that was then refused (its log write failed).
    pub fn withdraw_inserts(&mut self, n: u64) {
        self.inserts = self.inserts.saturating_sub(n);
    }

    /// Records one drawn batch (imitation batches are not counted).
    pub fn record_sample(&mut self, imitation: bool) {
        if !imitation {
            self.samples += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limiter(min: usize, spi: f64, err: f64) -> RateLimiter {
        RateLimiter::new(RateLimiterConfig { min_size_to_sample: min, samples_per_insert: spi, error_buffer: err, uncounted_inserts: 0, sample_budget: None })
    }

    #[test]
    fn minimum_size_gates_every_sample() {
        let l = limiter(100, 0.0, 0.0);
        assert!(!l.can_sample(99, false));
        assert!(!l.can_sample(99, true), "imitation batches also need the minimum size");
        assert!(l.can_sample(100, false));
        assert!(!limiter(0, 0.0, 0.0).can_sample(0, true), "never from an empty buffer");
    }

    #[test]
    fn ratio_with_error_buffer() {
        let mut l = limiter(1, 1.0, 2.0);
        // No inserts yet: diff 0, the learner may run 2 batches ahead.
        assert!(l.can_sample(10, false));
        l.record_sample(false);
        assert!(l.can_sample(10, false));
        l.record_sample(false);
        assert!(!l.can_sample(10, false), "diff -2 is the floor");
        assert!(l.can_sample(10, true), "imitation batches are not limited");
        l.record_sample(true);
        assert_eq!(l.samples(), 2);
        // Actors may run 2 ahead of the learner.
        l.record_inserts(4);
        assert_eq!(l.diff(), 2.0);
        assert!(l.can_insert());
        l.record_inserts(1);
        assert!(!l.can_insert(), "diff 3 exceeds the buffer");
        l.record_sample(false);
        assert!(l.can_insert());
    }

    #[test]
    fn a_warm_up_and_the_end_of_the_budget_hold_no_insert() {
        // TD3: 1 000 warm-up steps the learner takes no batch for, then 1 000 batches.
        let config =
            RateLimiterConfig { min_size_to_sample: 1, samples_per_insert: 1.0, error_buffer: 2.0, uncounted_inserts: 1000, sample_budget: Some(1000) };
        let mut l = RateLimiter::new(config);
        for _ in 0..1000 {
            assert!(l.can_insert(), "the warm-up is never held (inserts {})", l.inserts());
            l.record_inserts(1);
        }
        assert_eq!(l.diff(), 0.0, "warm-up inserts are not counted");
        assert!(l.can_sample(5000, false), "the learner starts with the usual slack");
        l.record_inserts(2);
        assert!(l.can_insert());
        l.record_inserts(1);
        assert!(!l.can_insert(), "after the warm-up the ratio holds: diff {}", l.diff());
        for _ in 0..3 {
            l.record_sample(false);
        }
        // The learner keeps pace to the last batch of its budget: the ratio holds throughout.
        while l.samples() < 1000 {
            assert!(l.diff() <= 2.0);
            if l.can_insert() {
                l.record_inserts(1);
            }
            assert!(l.can_sample(5000, false));
            l.record_sample(false);
        }
        // It draws no more: the actors' last flushes are admitted.
        for _ in 0..10 {
            assert!(l.can_insert(), "after the budget nothing is held (inserts {})", l.inserts());
            l.record_inserts(64);
        }
    }

    /// A crash 10 000 batches after the last snapshot: the snapshot says 5 000 inserts and as
    /// many samples, the log brings back the 10 000 inserts since; without the credit the
    /// learner would have to draw 10 000 batches before the next insert.
    #[test]
    fn a_limiter_resumed_after_the_log_admits_inserts_at_once_and_keeps_the_ratio() {
        let config = RateLimiterConfig { min_size_to_sample: 1, samples_per_insert: 1.0, error_buffer: 256.0, uncounted_inserts: 100, sample_budget: None };
        let mut l = RateLimiter::with_counts(config, 5_100, 5_000);
        l.record_inserts(10_000);
        assert!(!l.can_insert(), "the diff restored as it was: {}", l.diff());
        assert_eq!(l.resume_after_log(), 10_000 - 256);
        assert_eq!(l.diff(), 256.0);
        assert!(l.can_insert(), "actors insert at once");
        assert!(l.can_sample(1_000_000, false));
        l.record_inserts(64);
        assert!(!l.can_insert(), "and the ratio holds again within its error buffer: diff {}", l.diff());
        for _ in 0..64 {
            l.record_sample(false);
        }
        assert!(l.can_insert());
        assert_eq!(l.resume_after_log(), 0, "nothing to credit when the diff is within the buffer");
        let mut off = RateLimiter::with_counts(RateLimiterConfig { samples_per_insert: 0.0, ..config }, 50_000, 0);
        assert_eq!(off.resume_after_log(), 0, "no ratio, nothing to credit");
        // A fractional ratio: two actor steps per update.
        let mut half = RateLimiter::with_counts(RateLimiterConfig { samples_per_insert: 0.5, error_buffer: 10.0, uncounted_inserts: 0, ..config }, 1_001, 0);
        half.resume_after_log();
        assert!(half.diff() <= 10.0 && half.diff() > 9.0, "diff {}", half.diff());
    }

    #[test]
    fn zero_ratio_turns_the_ratio_off() {
        let mut l = limiter(1, 0.0, 0.0);
        for _ in 0..1000 {
            assert!(l.can_sample(5, false));
            l.record_sample(false);
        }
        l.record_inserts(1_000_000);
        assert!(l.can_insert());
    }
}
