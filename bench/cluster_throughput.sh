#!/usr/bin/env bash
# End-to-end throughput of the local cluster (`td3fd train`) with 1, 2 and 4 gRPC actors of 4
# environments each: env steps/s and learner updates/s over a 30 s window of the reinforcement
# phase, read from `td3fd status --json`. Usage: bench/cluster_throughput.sh [seconds] [extra
# `td3fd train` flags]. Needs `cargo build --release -p td3fd`.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
td3fd="$root/target/release/td3fd"
window=${1:-30}
shift || true
field() { python3 -c "import json,sys; print(json.load(sys.stdin)['$1'])"; }
# The learner's status as JSON, retried while the learner is busy starting.
status() {
  for _ in $(seq 20); do
    if out=$("$td3fd" status --learner "$1" --json 2>/dev/null); then echo "$out"; return 0; fi
    sleep 0.5
  done
  return 1
}
echo "| actors | env steps/s | updates/s |"
echo "|---|---|---|"
for n in 1 2 4; do
  dir=$(mktemp -d)
  "$td3fd" train --quick --run-dir "$dir" --actors "$n" --set total_timesteps=10000000 --replay-port 50061 --learner-port 50062 "$@" >"$dir/train.out" 2>"$dir/train.err" &
  pid=$!
  url=http://127.0.0.1:50062
  for _ in $(seq 600); do
    phase=$(status $url | field phase || true)
    [ "$phase" = reinforcement ] && break
    sleep 1
  done
  sleep 5
  s0=$(status $url); t0=$(date +%s.%N)
  sleep "$window"
  s1=$(status $url); t1=$(date +%s.%N)
  python3 - "$n" "$t0" "$t1" <<PY
import json, sys
a, b = json.loads('''$s0'''), json.loads('''$s1''')
n, t0, t1 = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
dt = t1 - t0
print(f"| {n} | {(b['env_steps'] - a['env_steps']) / dt:.1f} | {(b['update_step'] - a['update_step']) / dt:.1f} |")
PY
  kill -TERM $pid; wait $pid || true
  rm -rf "$dir"
done
