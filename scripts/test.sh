#!/usr/bin/env bash
# The whole telearm test suite, with the set-up it needs on a fresh clone.
# Usage: bash scripts/test.sh
set -euo pipefail
cd "$(dirname "$0")/.."

bash scripts/setup.sh

# A one-shot full run gains nothing from incremental caches (they were a third of the target
# directory); say how much disk there is, since a full build needs several GB.
export CARGO_INCREMENTAL="${CARGO_INCREMENTAL:-0}"
echo "== disk: $(df -h --output=avail . | tail -1 | tr -d ' ') free where the build goes"

echo "== cargo fmt --check"
cargo fmt --all -- --check

echo "== cargo clippy (all targets, warnings are errors)"
cargo clippy --workspace --all-targets -- -D warnings

echo "== cargo doc (API docs of every crate, warnings are errors: broken links fail)"
RUSTDOCFLAGS="-D warnings" cargo doc -q --workspace --no-deps

echo "== cargo test (workspace: unit, property, pseudo-terminal and end-to-end tests; every failing binary reported)"
cargo test --workspace --no-fail-fast

echo "== the server's suites again on PostgreSQL (a throwaway cluster: scripts/pg-cluster.sh)"
pg_dir="$(mktemp -d /tmp/telearm-pg.XXXXXX)"
trap 'bash scripts/pg-cluster.sh stop "$pg_dir"; rm -rf "$pg_dir"' EXIT
pg_url="$(bash scripts/pg-cluster.sh start "$pg_dir")"
TELEARM_TEST_POSTGRES="$pg_url" TELEARM_TEST_PG_DIR="$pg_dir" cargo test -p telearm-server --no-fail-fast 2>&1 \
  | tee "$pg_dir/cargo-test.log" | grep -E "^test result|FAILED|panicked" || true
pg_counts="$(grep -E "^test result" "$pg_dir/cargo-test.log" | sed -E 's/.* ([0-9]+) passed; ([0-9]+) failed.*/\1 \2/' | awk '{p+=$1; f+=$2} END {print p+0, f+0}')"
read -r pg_passed pg_failed <<<"$pg_counts"
echo "postgres: ${pg_passed} passed, ${pg_failed} failed"
if [ "$pg_failed" != 0 ] || [ "$pg_passed" = 0 ]; then
  tail -100 "$pg_dir/cargo-test.log"
  exit 1
fi

echo "== the patient's package (.deb of the agent: files, control, desktop entry, udev rule)"
bash scripts/test-package-deb.sh --profile dev && echo "package: 1 passed, 0 failed"

echo "== firmware boards (Pico and Nano builds, Nano boot in simavr)"
bash firmware/boards/build.sh

echo "== web app (unit tests, headless Chromium against the real server)"
bash web/test.sh
