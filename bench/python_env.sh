#!/usr/bin/env bash
# Environment steps/s from Python (td3fd's Gymnasium env, one and vectorised) beside pybullet's
# depth rendering at 100 x 80 in the same scene, and the Rust figure, in one run:
#   bench/python_env.sh [seconds per measurement, default 20]
# Builds the release wheel of python/ and installs it (and pybullet, if missing) into .venv.
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
seconds=${1:-20}
venv="$root/.venv"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
"$venv/bin/python" -c 'import pybullet' 2>/dev/null || "$venv/bin/pip" install --quiet --disable-pip-version-check "pybullet==3.2.7"
(cd "$root/python" && "$venv/bin/maturin" build --release --quiet --out "$work/wheels")
"$venv/bin/pip" install --quiet --disable-pip-version-check --force-reinstall --no-deps "$work"/wheels/td3fd-*.whl
cargo build --release --quiet -p td3fd
"$root/target/release/td3fd" export-scene --world world1 --out "$work/world1.toml" --obj "$work/world1.obj" >/dev/null
echo "[python_env] Rust (cargo bench -p sim --bench env_step):"
cargo bench --quiet -p sim --bench env_step 2>/dev/null | grep steps_per_second
echo "[python_env] Python and pybullet, one pinned core each, ${seconds} s per measurement:"
"$venv/bin/python" "$root/bench/peers/python_env.py" "$work/world1.obj" --seconds "$seconds"
