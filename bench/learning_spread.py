#!/usr/bin/env python3
"""The spread of the final policy's noiseless success over many full-schedule runs, by group.

One training run gives one final policy, and one final policy one figure (`eval.json`: 50
noiseless episodes on fixed seeds, so the figure is a property of the policy, not of the
evaluation's luck). Runs of the same build and seed differ by the interleaving of actors and
learner, which no seed fixes, so "is the learning unchanged" is a question about two
distributions of run outcomes, not about two numbers. This prints, for each group of run
directories, every run's final success, their mean and range, and — for two groups — the
two-sided exact permutation test of the difference of their means (every way of splitting the
pooled runs into groups of those sizes; a p-value near 1 says the groups look alike, one below
0.05 that their means differ beyond what relabelling gives).

Usage: bench/learning_spread.py <label>=<run dir or glob>[,<more>...] <label>=...
  e.g. bench/learning_spread.py 'before=results/throughput/full-schedule/before-td3fd-seed*' \
           'after=results/throughput/full-schedule/after-td3fd-seed*'
A run directory counts if it holds `eval.json` (written when `td3fd train` finishes) and
`run.json` (its seed comes from there); name only runs of one schedule and algorithm. Stdlib
only.
"""

import glob
import itertools
import json
import math
import pathlib
import random
import signal
import statistics
import sys

# Beyond this many splits the test draws this many at random instead (seeded: the same answer
# each time), which estimates the same p-value.
EXACT_SPLITS = 2_000_000


def runs_of(patterns):
    """(path, seed, final success) of every finished run the patterns name."""
    found = []
    for pattern in patterns.split(","):
        for d in sorted(glob.glob(pattern)):
            d = pathlib.Path(d)
            try:
                final = json.loads((d / "eval.json").read_text())
                run = json.loads((d / "run.json").read_text())
            except (OSError, ValueError):
                continue
            found.append((d, run.get("seed"), final["success_rate"]))
    return found


def permutation_p(a, b):
    """Two-sided permutation test of mean(a) − mean(b): the share of the splits of the pooled
    values into groups of len(a) and len(b) whose difference is at least as large in magnitude
    (all splits, or EXACT_SPLITS random ones where there are more); and whether it was exact."""
    pooled = a + b
    total_sum = sum(pooled)

    def difference(group_sum):
        return abs(group_sum / len(a) - (total_sum - group_sum) / len(b))

    observed = difference(sum(a))
    exact = math.comb(len(pooled), len(a)) <= EXACT_SPLITS
    if exact:
        splits = itertools.combinations(range(len(pooled)), len(a))
    else:
        rng = random.Random(0)
        splits = (rng.sample(range(len(pooled)), len(a)) for _ in range(EXACT_SPLITS))
    total, extreme = 0, 0
    for chosen in splits:
        total += 1
        # A tolerance for float sums: ties with the observed split count as extreme.
        extreme += difference(sum(pooled[i] for i in chosen)) >= observed - 1e-12
    return extreme / total, exact


def main(argv):
    groups = []
    for arg in argv:
        label, sep, patterns = arg.partition("=")
        if not sep or not patterns:
            sys.exit(f"expected <label>=<run dirs>, got {arg!r}")
        runs = runs_of(patterns)
        if not runs:
            sys.exit(f"{label}: no finished run (eval.json + run.json) matches {patterns!r}")
        groups.append((label, runs))
    print("| group | runs | final success of each run (seed) | mean | range |")
    print("|---|---|---|---|---|")
    for label, runs in groups:
        values = [r[2] for r in runs]
        each = ", ".join(f"{100 * r[2]:.0f} % ({r[1]})" for r in runs)
        print(f"| {label} | {len(runs)} | {each} | {100 * statistics.mean(values):.1f} % | {100 * min(values):.0f}–{100 * max(values):.0f} % |")
    print()
    for label, runs in groups:
        print(f"{label}: " + "; ".join(str(r[0]) for r in runs))
    if len(groups) == 2:
        (la, ra), (lb, rb) = groups
        a, b = [r[2] for r in ra], [r[2] for r in rb]
        p, exact = permutation_p(a, b)
        splits = f"all {math.comb(len(a) + len(b), len(a))}" if exact else f"{EXACT_SPLITS} random"
        print()
        print(f"mean {la} − mean {lb}: {100 * (statistics.mean(a) - statistics.mean(b)):+.1f} points; "
              f"two-sided permutation test over {splits} splits of the {len(a) + len(b)} runs: p = {p:.2f}")


if __name__ == "__main__":
    # Piped into `head`: stop quietly, as other command-line tools do.
    signal.signal(signal.SIGPIPE, signal.SIG_DFL)
    main(sys.argv[1:])
