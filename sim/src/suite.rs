//! Layout seeds, training pools and the held-out evaluation suite.
//!
//! A built-in world is a kind and a layout seed ([`World::generate`]). Training may draw its
//! layouts from a pool of seeds ([`LayoutPool`]); evaluation flies layouts no training run can
//! draw: every seed in [`RESERVED_LAYOUT_SEEDS`] is refused by [`LayoutPool::new`].
//!
//! The suite ([`SuiteSpec::held_out`]) flies every kind of [`SUITE_KINDS`] on
//! [`SUITE_LAYOUTS`] reserved layouts × [`SUITE_EPISODES_PER_LAYOUT`] episodes, noiseless, from
//! fixed episode seeds ([`SuiteSpec::episode_seed`]), on as many threads as asked, and reports
//! success, crash and timeout per kind and overall with 95 % Wilson intervals ([`SuiteReport`]).

use std::ops::Range;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};

use serde::{Deserialize, Serialize};

use crate::env::{Env, EnvConfig};
use crate::episode::{EpisodeRecord, Policy, run_episode};
use crate::randomise::ObstacleVariation;
use crate::transition::EpisodeOutcome;
use crate::world::{World, WorldKind};

/// Layout seeds kept for evaluation: no training pool may hold one.
pub const RESERVED_LAYOUT_SEEDS: Range<u64> = 1_000_000..2_000_000;

/// The kinds of the held-out suite: the paper's world with a building above the ceiling and the
/// three kinds that stand above it, where climbing over everything does not reach the goal.
pub const SUITE_KINDS: [WorldKind; 4] = [WorldKind::World2, WorldKind::Forest, WorldKind::Walls, WorldKind::Poles];

/// Held-out layouts per kind in the suite (the first ones of [`RESERVED_LAYOUT_SEEDS`]).
pub const SUITE_LAYOUTS: u64 = 20;

/// Episodes per layout in the suite.
pub const SUITE_EPISODES_PER_LAYOUT: u64 = 5;

/// The first episode seed of the suite (apart from the demonstrations' 0…, training's
/// evaluations 20 000… and `td3fd eval`'s 10 000…).
pub const SUITE_FIRST_EPISODE_SEED: u64 = 30_000;

/// The pool `td3fd train --pool` trains on: layout seeds 1 to 1 000 of every kind (seed 0 stays
/// the paper's single layout, reserved seeds stay out).
pub const DEFAULT_POOL_SEEDS: Range<u64> = 1..1001;

/// Why a pool of layout seeds was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PoolError {
    /// No seed or no kind.
    #[error("a layout pool needs at least one kind and one seed")]
    Empty,
    /// A seed is kept for evaluation.
    #[error("layout seed {0} is reserved for evaluation ({start}..{end} may not be trained on)", start = RESERVED_LAYOUT_SEEDS.start, end = RESERVED_LAYOUT_SEEDS.end)]
    Reserved(u64),
    /// The text does not name seeds.
    #[error("{0:?} is not a layout seed list (expected e.g. \"1..1001\", \"0\" or \"3,5,8..12\")")]
    Syntax(String),
}

/// Parses a seed list: comma-separated seeds and half-open ranges `a..b` (`a..=b` inclusive).
pub fn parse_seeds(text: &str) -> Result<Vec<u64>, PoolError> {
    let bad = || PoolError::Syntax(text.to_string());
    let mut seeds = Vec::new();
    for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        if let Some((a, b)) = part.split_once("..") {
            let (b, inclusive) = b.strip_prefix('=').map_or((b, false), |b| (b, true));
            let (a, b): (u64, u64) = (a.trim().parse().map_err(|_| bad())?, b.trim().parse().map_err(|_| bad())?);
            let end = if inclusive { b.checked_add(1).ok_or_else(bad)? } else { b };
            if end <= a || end - a > 10_000_000 {
                return Err(bad());
            }
            seeds.extend(a..end);
        } else {
            seeds.push(part.parse().map_err(|_| bad())?);
        }
    }
    if seeds.is_empty() {
        return Err(PoolError::Empty);
    }
    Ok(seeds)
}

/// Parses a comma-separated list of world kinds (`world1,forest`).
pub fn parse_kinds(text: &str) -> Result<Vec<WorldKind>, crate::world::WorldError> {
    text.split(',').map(str::trim).filter(|k| !k.is_empty()).map(str::parse).collect()
}

/// The layouts a training run draws from: kinds × seeds, none of them reserved.
#[derive(Debug, Clone, PartialEq)]
pub struct LayoutPool {
    kinds: Vec<WorldKind>,
    seeds: Vec<u64>,
    variation: ObstacleVariation,
}

impl LayoutPool {
    /// A pool of `kinds` × `seeds`; refuses an empty pool and any reserved seed.
    pub fn new(kinds: Vec<WorldKind>, seeds: Vec<u64>) -> Result<Self, PoolError> {
        if kinds.is_empty() || seeds.is_empty() {
            return Err(PoolError::Empty);
        }
        if let Some(&seed) = seeds.iter().find(|s| RESERVED_LAYOUT_SEEDS.contains(s)) {
            return Err(PoolError::Reserved(seed));
        }
        Ok(LayoutPool { kinds, seeds, variation: ObstacleVariation::default() })
    }

    /// The pool with each layout's obstacles varied by `variation` (drawn from the layout's seed).
    pub fn with_variation(mut self, variation: ObstacleVariation) -> Self {
        self.variation = variation;
        self
    }

    /// How each layout's obstacles are varied.
    pub fn variation(&self) -> &ObstacleVariation {
        &self.variation
    }

    /// The world of `layout` (`kind`, `seed`), varied as the pool says.
    pub fn world(&self, (kind, seed): (WorldKind, u64)) -> World {
        self.variation.apply(World::generate(kind, seed), seed)
    }

    /// The pool that a command line or a cluster file names: `seeds` a seed list
    /// ([`parse_seeds`]), `kinds` a kind list ([`parse_kinds`], default `[default_kind]`); the
    /// error names the flag or key at fault (`--world-seeds`, `--world-kinds`).
    pub fn from_lists(kinds: Option<&str>, default_kind: WorldKind, seeds: &str) -> Result<Self, String> {
        let seeds = parse_seeds(seeds).map_err(|e| format!("--world-seeds: {e}"))?;
        let kinds = match kinds {
            Some(list) => parse_kinds(list).map_err(|e| format!("--world-kinds: {e}"))?,
            None => vec![default_kind],
        };
        LayoutPool::new(kinds, seeds).map_err(|e| format!("--world-seeds: {e}"))
    }

    /// Layouts in the pool.
    pub fn len(&self) -> usize {
        self.kinds.len() * self.seeds.len()
    }

    /// Whether the pool holds no layout (never: [`LayoutPool::new`] refuses that).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The world kinds the pool draws from, in the order indices cycle through them.
    pub fn kinds(&self) -> &[WorldKind] {
        &self.kinds
    }

    /// The layout seeds of every kind, none of them reserved for evaluation.
    pub fn seeds(&self) -> &[u64] {
        &self.seeds
    }

    /// Layout `index` (modulo the pool's size): kinds vary fastest, so consecutive indices
    /// cycle through the kinds.
    pub fn layout(&self, index: u64) -> (WorldKind, u64) {
        let index = index % self.len() as u64;
        let kinds = self.kinds.len() as u64;
        (self.kinds[(index % kinds) as usize], self.seeds[(index / kinds) as usize])
    }

    /// The layout of `episode` for a run seeded `run_seed`: a pseudo-random function of both
    /// (SplitMix64), so that a resumed run draws the layouts the uninterrupted run would have.
    pub fn layout_for_episode(&self, run_seed: u64, episode: u64) -> (WorldKind, u64) {
        self.layout(splitmix64(run_seed ^ splitmix64(episode)))
    }
}

/// Where a training environment's episodes fly: one world, or for each episode the pool's
/// layout for that episode's seed ([`LayoutPool::layout_for_episode`]), generated on first use
/// and kept while it is among the last few used.
#[derive(Debug, Clone)]
pub enum Layouts {
    /// Every episode in this world.
    Fixed(Arc<World>),
    /// A layout per episode.
    Pool {
        /// The kinds and layout seeds an episode draws from.
        pool: LayoutPool,
        /// Mixed into the draw (the run's seed).
        run_seed: u64,
        /// Recently used layouts, most recent last.
        recent: Vec<((WorldKind, u64), Arc<World>)>,
    },
}

/// Layouts a [`Layouts::Pool`] keeps generated.
const RECENT_LAYOUTS: usize = 8;

impl Layouts {
    /// Layouts drawn from `pool` for a run seeded `run_seed`.
    pub fn pool(pool: LayoutPool, run_seed: u64) -> Self {
        Layouts::Pool { pool, run_seed, recent: Vec::new() }
    }

    /// The world of the episode seeded `episode_seed`.
    pub fn world_for(&mut self, episode_seed: u64) -> Arc<World> {
        match self {
            Layouts::Fixed(world) => world.clone(),
            Layouts::Pool { pool, run_seed, recent } => {
                let layout = pool.layout_for_episode(*run_seed, episode_seed);
                if let Some(at) = recent.iter().position(|(key, _)| *key == layout) {
                    let entry = recent.remove(at);
                    recent.push(entry);
                } else {
                    if recent.len() == RECENT_LAYOUTS {
                        recent.remove(0);
                    }
                    recent.push((layout, Arc::new(pool.world(layout))));
                }
                recent.last().expect("just pushed").1.clone()
            }
        }
    }
}

/// SplitMix64's output function: a well-mixed 64-bit hash of `x`.
pub fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// What the suite flies: kinds × layouts × episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SuiteSpec {
    /// The world kinds flown, each on every layout seed.
    pub kinds: Vec<WorldKind>,
    /// The layout seeds of every kind (the held-out suite: reserved ones only).
    pub layout_seeds: Vec<u64>,
    /// Episodes flown on each layout, from consecutive episode seeds.
    pub episodes_per_layout: u64,
    /// The episode seed of a kind's first layout's first episode; every kind flies the same
    /// episode seeds ([`SuiteSpec::episode_seed`]).
    pub first_episode_seed: u64,
}

impl SuiteSpec {
    /// The held-out suite: [`SUITE_KINDS`] × the first [`SUITE_LAYOUTS`] reserved seeds ×
    /// [`SUITE_EPISODES_PER_LAYOUT`] episodes.
    pub fn held_out() -> Self {
        SuiteSpec {
            kinds: SUITE_KINDS.to_vec(),
            layout_seeds: (RESERVED_LAYOUT_SEEDS.start..RESERVED_LAYOUT_SEEDS.start + SUITE_LAYOUTS).collect(),
            episodes_per_layout: SUITE_EPISODES_PER_LAYOUT,
            first_episode_seed: SUITE_FIRST_EPISODE_SEED,
        }
    }

    /// A smaller suite for quick checks: the first `layouts` layouts of each kind, `episodes`
    /// episodes on each (at most the full suite's; the layouts are the same, the episode seeds
    /// follow [`SuiteSpec::episode_seed`]).
    pub fn with_size(mut self, layouts: u64, episodes: u64) -> Self {
        self.layout_seeds.truncate(layouts.max(1) as usize);
        self.episodes_per_layout = episodes.clamp(1, self.episodes_per_layout);
        self
    }

    /// The seed of episode `k` on the `layout`-th layout of a kind: the same numbers for every
    /// kind and every policy, so that policies fly the same episodes.
    pub fn episode_seed(&self, layout: usize, k: u64) -> u64 {
        self.first_episode_seed + layout as u64 * self.episodes_per_layout + k
    }

    /// Episodes flown in each kind: layouts × episodes per layout.
    pub fn episodes_per_kind(&self) -> u64 {
        self.layout_seeds.len() as u64 * self.episodes_per_layout
    }
}

/// One episode of the suite.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SuiteEpisode {
    /// The kind and layout seed the episode flew in.
    pub kind: WorldKind,
    /// With `kind`, the layout ([`World::generate`]).
    pub layout_seed: u64,
    /// How it went (outcome, steps, reward, path), flattened into the episode's JSON object.
    #[serde(flatten)]
    pub record: EpisodeRecord,
}

/// A share of episodes with its 95 % Wilson score interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rate {
    /// Episodes with the outcome.
    pub count: u64,
    /// Episodes.
    pub of: u64,
    /// count / of.
    pub rate: f64,
    /// Lower end of the 95 % Wilson interval.
    pub low: f64,
    /// Upper end.
    pub high: f64,
}

impl Rate {
    /// `count` of `of` with its Wilson interval (z = 1.96).
    pub fn new(count: u64, of: u64) -> Self {
        let (low, high) = wilson_interval(count, of, 1.96);
        Rate { count, of, rate: if of == 0 { 0.0 } else { count as f64 / of as f64 }, low, high }
    }

    /// `"87 % (80–92)"`.
    pub fn shown(&self) -> String {
        format!("{:.0} % ({:.0}–{:.0})", 100.0 * self.rate, 100.0 * self.low, 100.0 * self.high)
    }
}

/// The Wilson score interval of `count` successes in `n` trials at `z` standard deviations;
/// (0, 1) for no trials.
pub fn wilson_interval(count: u64, n: u64, z: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (n, p) = (n as f64, count as f64 / n as f64);
    let z2 = z * z;
    let centre = (p + z2 / (2.0 * n)) / (1.0 + z2 / n);
    let half = z / (1.0 + z2 / n) * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    ((centre - half).max(0.0), (centre + half).min(1.0))
}

/// Outcomes of a set of episodes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Outcomes {
    /// Reached the goal.
    pub success: Rate,
    /// Hit something or left the workspace.
    pub crash: Rate,
    /// Cut by the step limit.
    pub timeout: Rate,
}

impl Outcomes {
    fn of<'a>(episodes: impl Iterator<Item = &'a SuiteEpisode> + Clone) -> Self {
        let n = episodes.clone().count() as u64;
        let count = |o| episodes.clone().filter(|e| e.record.outcome == o).count() as u64;
        Outcomes {
            success: Rate::new(count(EpisodeOutcome::Success), n),
            crash: Rate::new(count(EpisodeOutcome::Crash), n),
            timeout: Rate::new(count(EpisodeOutcome::Timeout), n),
        }
    }
}

/// One policy on the suite.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SuiteReport {
    /// Policy name.
    pub policy: String,
    /// What was flown.
    pub spec: SuiteSpec,
    /// Per kind, in the spec's order.
    pub kinds: Vec<(WorldKind, Outcomes)>,
    /// Over every episode.
    pub overall: Outcomes,
    /// Every episode, by kind, layout and seed.
    pub episodes: Vec<SuiteEpisode>,
}

impl SuiteReport {
    /// Summarises `episodes`.
    pub fn new(policy: &str, spec: SuiteSpec, mut episodes: Vec<SuiteEpisode>) -> Self {
        let order = |k: WorldKind| spec.kinds.iter().position(|&x| x == k).unwrap_or(usize::MAX);
        episodes.sort_by_key(|e| (order(e.kind), e.layout_seed, e.record.seed));
        let kinds = spec.kinds.iter().map(|&k| (k, Outcomes::of(episodes.iter().filter(move |e| e.kind == k)))).collect();
        let overall = Outcomes::of(episodes.iter());
        SuiteReport { policy: policy.into(), spec, kinds, overall, episodes }
    }

    /// The header of [`SuiteReport::markdown_rows`]' table: success per kind and overall.
    pub fn markdown_header(kinds: &[WorldKind]) -> String {
        let names: Vec<&str> = kinds.iter().map(|k| k.name()).collect();
        format!("| policy | {} | overall | crash | timeout |\n|---|{}---|---|---|", names.join(" | "), "---|".repeat(kinds.len()))
    }

    /// One row: success (95 % interval) per kind, overall, and the overall crash and timeout shares.
    pub fn markdown_row(&self) -> String {
        let cells: Vec<String> = self.kinds.iter().map(|(_, o)| o.success.shown()).collect();
        format!(
            "| {} | {} | **{}** | {:.0} % | {:.0} % |",
            self.policy,
            cells.join(" | "),
            self.overall.success.shown(),
            100.0 * self.overall.crash.rate,
            100.0 * self.overall.timeout.rate
        )
    }
}

/// Flies `spec` with policies made by `make_policy` (one per thread) on `threads` threads, each
/// taking the next (kind, layout) in turn; `on_layout` is called after each layout (progress).
/// The report is the same whatever the thread count: every episode is a function of its kind,
/// layout seed and episode seed alone.
pub fn run_suite(
    spec: &SuiteSpec,
    config: EnvConfig,
    threads: usize,
    make_policy: &(dyn Fn() -> Box<dyn Policy> + Sync),
    on_layout: &(dyn Fn() + Sync),
) -> SuiteReport {
    let jobs: Vec<(WorldKind, usize, u64)> = spec.kinds.iter().flat_map(|&k| spec.layout_seeds.iter().enumerate().map(move |(i, &s)| (k, i, s))).collect();
    let next = AtomicUsize::new(0);
    let mut name = String::new();
    let mut episodes = Vec::with_capacity(jobs.len() * spec.episodes_per_layout as usize);
    std::thread::scope(|scope| {
        let workers: Vec<_> = (0..threads.max(1))
            .map(|_| {
                scope.spawn(|| {
                    let mut policy = make_policy();
                    let mut flown = Vec::new();
                    while let Some(&(kind, layout, seed)) = jobs.get(next.fetch_add(1, Ordering::Relaxed)) {
                        let mut env = Env::new(Arc::new(World::generate(kind, seed)), config);
                        for k in 0..spec.episodes_per_layout {
                            let record = run_episode(&mut env, policy.as_mut(), spec.episode_seed(layout, k), |_, _, _| {});
                            flown.push(SuiteEpisode { kind, layout_seed: seed, record });
                        }
                        on_layout();
                    }
                    (policy.name().to_string(), flown)
                })
            })
            .collect();
        for worker in workers {
            let (policy, flown) = worker.join().expect("a suite worker panicked");
            name = policy;
            episodes.extend(flown);
        }
    });
    SuiteReport::new(&name, spec.clone(), episodes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::episode::StraightLine;

    #[test]
    fn seed_lists_parse_and_name_what_is_wrong() {
        assert_eq!(parse_seeds("3,5,8..11").unwrap(), [3, 5, 8, 9, 10]);
        assert_eq!(parse_seeds("1..=3").unwrap(), [1, 2, 3]);
        assert_eq!(parse_seeds(" 7 ").unwrap(), [7]);
        for bad in ["x", "5..3", "1..", "..4", "1-4"] {
            assert_eq!(parse_seeds(bad), Err(PoolError::Syntax(bad.into())), "{bad}");
        }
        assert_eq!(parse_seeds(""), Err(PoolError::Empty));
    }

    /// Training and evaluation never share a layout: a pool that holds a suite seed (or any
    /// reserved seed) is refused, and the default pool holds none.
    #[test]
    fn training_pools_never_hold_an_evaluation_layout() {
        let suite = SuiteSpec::held_out();
        for &seed in &suite.layout_seeds {
            assert!(RESERVED_LAYOUT_SEEDS.contains(&seed));
            assert_eq!(LayoutPool::new(vec![WorldKind::World1], vec![1, seed]), Err(PoolError::Reserved(seed)));
        }
        assert_eq!(LayoutPool::new(vec![WorldKind::Forest], parse_seeds("999990..1000001").unwrap()), Err(PoolError::Reserved(1_000_000)));
        let pool = LayoutPool::new(WorldKind::ALL.to_vec(), DEFAULT_POOL_SEEDS.collect()).unwrap();
        assert!(pool.seeds().len() >= 1000);
        assert!(pool.seeds().iter().all(|s| !suite.layout_seeds.contains(s) && *s != 0));
        // Every layout the pool can draw is in it.
        for episode in 0..2000 {
            let (kind, seed) = pool.layout_for_episode(7, episode);
            assert!(pool.kinds().contains(&kind) && pool.seeds().contains(&seed) && !RESERVED_LAYOUT_SEEDS.contains(&seed));
        }
        assert_eq!(LayoutPool::new(vec![], vec![1]), Err(PoolError::Empty));
    }

    /// The draw is a function of the run seed and the episode: the same twice, another for
    /// another run seed, and it covers the pool.
    #[test]
    fn the_layout_of_an_episode_is_fixed_by_run_seed_and_episode() {
        let pool = LayoutPool::new(vec![WorldKind::World1, WorldKind::Forest], (1..51).collect()).unwrap();
        let draws = |run| (0..400).map(|e| pool.layout_for_episode(run, e)).collect::<Vec<_>>();
        assert_eq!(draws(3), draws(3));
        assert_ne!(draws(3), draws(4));
        let distinct: std::collections::HashSet<_> = draws(3).into_iter().collect();
        assert!(distinct.len() > 90, "{} of 100 layouts drawn in 400 episodes", distinct.len());
    }

    /// A varied pool gives each layout its own variant, the same every time it is drawn.
    #[test]
    fn a_varied_pool_varies_each_layout_by_its_seed() {
        let variation = ObstacleVariation { size_spread: 0.2, thinning: 0.3 };
        let plain = LayoutPool::new(vec![WorldKind::Forest], vec![4, 5]).unwrap();
        let varied = plain.clone().with_variation(variation);
        let layout = (WorldKind::Forest, 4);
        assert_eq!(varied.world(layout), varied.world(layout));
        assert_eq!(varied.world(layout), variation.apply(plain.world(layout), 4));
        assert_ne!(varied.world(layout), plain.world(layout));
        let mut layouts = Layouts::pool(varied.clone(), 1);
        for episode in 0..20 {
            let world = layouts.world_for(episode);
            assert_eq!(*world, varied.world(varied.layout_for_episode(1, episode)));
        }
    }

    /// The suite's episode seeds are fixed numbers: the same spec twice gives the same seeds, and
    /// they are what they were when the suite was defined.
    #[test]
    fn the_suite_flies_fixed_episode_seeds() {
        let (a, b) = (SuiteSpec::held_out(), SuiteSpec::held_out());
        assert_eq!(a, b);
        assert_eq!(a.layout_seeds.first(), Some(&1_000_000));
        assert_eq!(a.layout_seeds.len(), 20);
        assert_eq!((a.episode_seed(0, 0), a.episode_seed(0, 4), a.episode_seed(1, 0), a.episode_seed(19, 4)), (30_000, 30_004, 30_005, 30_099));
        assert!(a.episodes_per_kind() >= 100);
    }

    #[test]
    fn wilson_intervals_match_known_values() {
        // 81 of 100 (a textbook example): 0.7222 … 0.8749.
        let (lo, hi) = wilson_interval(81, 100, 1.96);
        assert!((lo - 0.7222).abs() < 5e-4 && (hi - 0.8749).abs() < 5e-4, "{lo} {hi}");
        let (lo, hi) = wilson_interval(100, 100, 1.96);
        assert!(lo > 0.96 && hi > 0.9999, "{lo} {hi}");
        assert_eq!(wilson_interval(0, 0, 1.96), (0.0, 1.0));
    }

    /// The suite's report is the same on one thread and on three, and counts every episode.
    #[test]
    fn the_suite_report_does_not_depend_on_threads() {
        let spec = SuiteSpec {
            kinds: vec![WorldKind::Walls, WorldKind::Poles],
            layout_seeds: vec![1_000_000, 1_000_001],
            episodes_per_layout: 2,
            first_episode_seed: 30_000,
        };
        let make = || -> Box<dyn Policy> { Box::new(StraightLine) };
        let one = run_suite(&spec, EnvConfig::default(), 1, &make, &|| {});
        let three = run_suite(&spec, EnvConfig::default(), 3, &make, &|| {});
        assert_eq!(one, three);
        assert_eq!(one.episodes.len(), 8);
        assert_eq!(one.kinds.len(), 2);
        let o = one.overall;
        assert_eq!(o.success.count + o.crash.count + o.timeout.count, 8);
        assert!(one.markdown_row().starts_with("| straight-line |"), "{}", one.markdown_row());
    }
}
