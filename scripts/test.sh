#!/usr/bin/env bash
# The test suite, as the README runs it (after scripts/setup.sh): the formatting and lint gates,
# then every test of the workspace. Prints cargo's per-binary "test result:" lines and one total
# line, and exits non-zero on any failure (a file rustfmt would change, a clippy warning on any
# target, a failed test). Extra arguments go to `cargo test` (e.g. `-p learner`).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
started=$(date +%s)

# One formatting (rustfmt.toml).
if cargo fmt --version >/dev/null 2>&1; then
  cargo fmt --all -- --check || { echo "[test] error: formatting differs from rustfmt.toml; run \`cargo fmt --all\`" >&2; exit 1; }
else
  echo "[test] warning: rustfmt is not installed; formatting not checked" >&2
fi
# One lint gate: every target (benches and tests build too), warnings are errors.
if cargo clippy --version >/dev/null 2>&1; then
  cargo clippy --workspace --all-targets -- -D warnings || { echo "[test] error: clippy found problems" >&2; exit 1; }
else
  echo "[test] warning: clippy is not installed; lints not checked" >&2
fi

log=$(mktemp)
trap 'rm -f "$log"' EXIT
set +e
# --no-fail-fast: every test binary runs, so one failure does not hide the others.
cargo test --workspace --no-fail-fast "$@" 2>&1 | tee "$log"
status=${PIPESTATUS[0]}
set -e
totals=$(awk '/^test result:/ { for (i = 1; i <= NF; i++) { if ($(i+1) ~ /^passed/) p += $i; if ($(i+1) ~ /^failed/) f += $i } }
             END { printf "%d passed, %d failed", p, f }' "$log")
echo "[test] $totals in $(( $(date +%s) - started )) s"
exit "$status"
