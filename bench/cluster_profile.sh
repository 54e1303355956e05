#!/usr/bin/env bash
# Where the time of a running local cluster goes, and what a lever changes: starts
# `td3fd train --quick --profile` (any extra `td3fd train` flags, e.g. `--set threads=2`; the
# environment passes through, e.g. OMP_WAIT_POLICY=PASSIVE), waits for the reinforcement phase,
# measures updates/s and env steps/s over a window (and the hypervisor's steal meanwhile: compare
# two builds in windows with alike steal, interleaved), stops the run and prints the profile table
# (every thread of every process, and the learner's trainer thread by part).
# Usage: bench/cluster_profile.sh <label> [window seconds, 60] [td3fd train flags...]
# Needs `cargo build --release -p td3fd` (or TD3FD_BIN=<a td3fd binary>, e.g. an older build to
# compare with); run nothing else meanwhile (`ps` first).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
td3fd=${TD3FD_BIN:-$root/target/release/td3fd}
label=${1:?a label}; window=${2:-60}; shift 2 || shift $#
dir=$(mktemp -d)
"$td3fd" train --quick --run-dir "$dir/run" --set total_timesteps=10000000 --replay-port 50071 --learner-port 50072 --profile "$@" >"$dir/train.out" 2>"$dir/train.err" &
pid=$!
status() { "$td3fd" status --learner http://127.0.0.1:50072 --json 2>/dev/null || true; }
field() { python3 -c "import json,sys; print(json.load(sys.stdin)['$1'])" 2>/dev/null || true; }
# Each poll starts a td3fd process (about 0.3 CPU s: it loads libtorch), which the session's
# profile counts under "other processes"; every 3 s keeps that small (none during the window).
for _ in $(seq 200); do
  [ "$(status | field phase)" = reinforcement ] && break
  sleep 3
done
sleep 10
s0=$(status); t0=$(date +%s.%N); stat0=$(head -1 /proc/stat)
sleep "$window"
s1=$(status); t1=$(date +%s.%N); stat1=$(head -1 /proc/stat)
python3 - "$label" "$t0" "$t1" "$s0" "$s1" "$stat0" "$stat1" <<'PY'
import json, sys
label, t0, t1, a, b = sys.argv[1], float(sys.argv[2]), float(sys.argv[3]), json.loads(sys.argv[4]), json.loads(sys.argv[5])
dt = t1 - t0
# The hypervisor's share of the machine over the window (/proc/stat: user nice system idle
# iowait irq softirq steal): a build measured in a spell of steal is slower for it.
before, after = ([int(x) for x in line.split()[1:9]] for line in sys.argv[6:8])
ticks = sum(after) - sum(before)
steal = f", steal {100 * (after[7] - before[7]) / ticks:.0f} %" if ticks > 0 else ""
cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "unknown CPU")
print(f"machine: {cpu}, {__import__('os').cpu_count()} cores (figures differ between host CPU models: compare within one run)")
print(f"{label}: {(b['update_step'] - a['update_step']) / dt:.1f} updates/s, {(b['env_steps'] - a['env_steps']) / dt:.1f} env steps/s over {dt:.0f} s of reinforcement{steal}")
PY
kill -TERM $pid; wait $pid || true
sed -n '/CPU time of the cluster/,$p' "$dir/train.err" | grep -v "^td3fd: stopped"
rm -rf "$dir"
