#!/usr/bin/env bash
# The nemesis run's long form: `td3fd/tests/nemesis.rs` (a training cluster of 8 actors, a
# replay server on a small disk of its own, a learner; seeded faults: kill -9 and SIGSTOP of each
# process, network partitions, the disk full) for an hour and at least 500 faults, in release.
# The figures (faults by kind, acknowledged transitions, lost, duplicated, throughput with and
# without faults) go to the JSON report named by the second argument, and are printed.
# Usage: bench/nemesis.sh [seconds] [report.json] [seed]. Needs root (the small disk is a tmpfs).
# NEMESIS_ENV_STEPS sizes the learner's schedule (its total_timesteps): it must outlast the fault
# window, since recovery after the last fault is checked too: faults stop at 80 % of it if the
# window has not ended by then (and the test fails if that leaves too few faults). The default,
# 80 env steps per window second, lets the window end first below 64 env steps/s: the learner
# sets the pace (one batch per transition), and a 2-core machine gave 59/s under faults in
# release, so there the last 20 % of the schedule (about 15 minutes) runs fault-free. The
# replay server's disk is sized for every transition of the schedule (about 8.4 KB each, twice:
# the snapshot is rewritten beside the old one), so an hour needs about 8 GB of RAM for the tmpfs;
# NEMESIS_SNAPSHOT_INTERVAL_S (default 30 here, 5 in the short form) keeps multi-GB snapshots
# from taking a core.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
seconds=${1:-3600}
report=$(realpath -m "${2:-nemesis-report.json}")
export NEMESIS_SECONDS=$seconds NEMESIS_FAULTS=${NEMESIS_FAULTS:-500} NEMESIS_SEED=${3:-1} NEMESIS_REPORT=$report
export NEMESIS_ENV_STEPS=${NEMESIS_ENV_STEPS:-$((seconds * 80 + 5000))}
export NEMESIS_SNAPSHOT_INTERVAL_S=${NEMESIS_SNAPSHOT_INTERVAL_S:-30}
cd "$root"
cargo test --release -p td3fd --test nemesis -- --nocapture
echo "report: $report"
