#!/usr/bin/env bash
# What every busy thread on the machine did over a window, from the scheduler's own accounting
# (/proc/<pid>/task/<tid>/schedstat): time on a core, time runnable but waiting for a core (the
# run queue: another thread had it), and time slices; the rest of the window it was blocked
# (waiting for a batch, a lock, the other update thread). Run it beside a cluster
# (`td3fd train`, or `bench/cluster_profile.sh` in another shell) to see whether the update
# threads wait on each other (blocked) or on the other processes (run queue).
# Usage: bench/thread_sched.sh [window seconds, 20] [min CPU ms to list a thread, 50]
set -euo pipefail
exec python3 - "${1:-20}" "${2:-50}" <<'PY'
import os, sys, time

window, least = float(sys.argv[1]), float(sys.argv[2])
ROLES = ("replay-server", "learner", "actor", "train")


def role(pid):
    try:
        args = open(f"/proc/{pid}/cmdline", "rb").read().split(b"\0")
    except OSError:
        return "?"
    name = os.path.basename(args[0].decode(errors="replace")) if args and args[0] else "?"
    # td3fd runs its roles as `td3fd <role> …`: name the role, else the program.
    if len(args) > 1 and args[1].decode(errors="replace") in ROLES:
        return f"{name} {args[1].decode()}"
    return name


def snapshot():
    threads = {}
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            tids = os.listdir(f"/proc/{pid}/task")
        except OSError:
            continue
        for tid in tids:
            try:
                run, wait, slices = map(int, open(f"/proc/{pid}/task/{tid}/schedstat").read().split())
                comm = open(f"/proc/{pid}/task/{tid}/comm").read().strip()
            except (OSError, ValueError):
                continue
            threads[(pid, tid)] = (comm, run, wait, slices)
    return threads


roles, start = {}, snapshot()
t0 = time.monotonic()
time.sleep(window)
end, dt = snapshot(), time.monotonic() - t0
rows = []
for key, (comm, run, wait, slices) in end.items():
    if key not in start:
        continue
    _, run0, wait0, slices0 = start[key]
    on_cpu, queued = (run - run0) / 1e6, (wait - wait0) / 1e6
    if on_cpu >= least:
        pid = key[0]
        roles.setdefault(pid, role(pid))
        rows.append((on_cpu, queued, slices - slices0, roles[pid], comm))
rows.sort(reverse=True)
print(f"{dt:.1f} s window, {os.cpu_count()} cores; ms of it per thread")
print("| process | thread | on a core | waiting for a core | blocked | time slices |")
print("|---|---|---|---|---|---|")
for on_cpu, queued, slices, proc_, comm in rows:
    blocked = max(0.0, dt * 1e3 - on_cpu - queued)
    print(f"| {proc_} | {comm} | {on_cpu:.0f} | {queued:.0f} | {blocked:.0f} | {slices} |")
PY
