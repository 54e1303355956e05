#!/usr/bin/env bash
# A thread-placement lever measured in one running cluster, A and B in alternate segments, so
# that the host's drift (2× within an hour on the development VM, BENCHMARKS.md) falls on both
# alike: starts `td3fd train --quick`, waits for the
# reinforcement phase, then for each segment applies the lever (odd segments) or undoes it
# (even ones), waits 2 s and measures updates/s, steal and idle over the segment.
#   pin:  the learner's `trainer` thread bound to CPU 0 and `update-1` to CPU 1 / both free
#   nice: every other thread of every td3fd process at niceness 10 / back at 0 (undoing it
#         needs root or CAP_SYS_NICE)
# Usage: bench/probes/thread_ab.sh <pin|nice> [segments, 16] [seconds, 15]   (TD3FD_BIN= a build)
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
bin=${TD3FD_BIN:-$root/target/release/td3fd}
lever=${1:?pin or nice}; segments=${2:-16}; seconds=${3:-15}
dir=$(mktemp -d)
"$bin" train --quick --run-dir "$dir/run" --set total_timesteps=10000000 --replay-port 50071 --learner-port 50072 >"$dir/out" 2>"$dir/err" &
pid=$!
trap 'kill -TERM $pid 2>/dev/null; wait $pid 2>/dev/null; rm -rf "$dir"' EXIT
field() { "$bin" status --learner http://127.0.0.1:50072 --json 2>/dev/null | python3 -c "import json,sys; print(json.load(sys.stdin)['$1'])" 2>/dev/null || true; }
for _ in $(seq 200); do [ "$(field phase)" = reinforcement ] && break; sleep 3; done
sleep 5
# The cluster's threads: td3fd processes are the children of $pid (and $pid itself).
threads() { for p in $pid $(pgrep -P $pid); do ls /proc/$p/task 2>/dev/null || true; done; }
named() {  # the first thread called $1 (a thread's children inherit its name)
  for p in $pid $(pgrep -P $pid); do
    for t in $(ls /proc/$p/task | sort -n); do
      if [ "$(cat /proc/$p/task/$t/comm 2>/dev/null)" = "$1" ]; then echo $t; return; fi
    done
  done
}
trainer=$(named trainer); helper=$(named update-1)
apply() {
  case $lever in
    pin) if [ "$1" = on ]; then taskset -p 1 $trainer; taskset -p 2 $helper; else taskset -p 3 $trainer; taskset -p 3 $helper; fi ;;
    nice) for t in $(threads); do [ "$t" = "$trainer" ] || [ "$t" = "$helper" ] || renice -n $([ "$1" = on ] && echo 10 || echo 0) -p $t; done ;;
  esac >/dev/null 2>&1 || true
}
echo "lever $lever: trainer thread $trainer, update-1 $helper; $segments segments of $seconds s"
for k in $(seq "$segments"); do
  mode=$([ $((k % 2)) = 1 ] && echo on || echo off)
  apply $mode; sleep 2
  a=$(field update_step); t0=$(date +%s.%N); c0=$(head -1 /proc/stat)
  sleep "$seconds"
  b=$(field update_step); t1=$(date +%s.%N); c1=$(head -1 /proc/stat)
  python3 -c "
a=[int(x) for x in '$c0'.split()[1:9]]; b=[int(x) for x in '$c1'.split()[1:9]]; t=sum(b)-sum(a)
print('$lever $mode: %.1f updates/s, steal %.0f %%, idle %.0f %%' % (($b-$a)/($t1-$t0), 100*(b[7]-a[7])/t, 100*(b[3]-a[3])/t))"
done
