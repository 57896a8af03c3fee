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

echo "== the patient's package (.deb of the agent: files, control, desktop entry, udev rule)"
bash scripts/test-package-deb.sh --profile dev && echo "package: 1 passed, 0 failed"

echo "== firmware boards (Pico and Nano builds, Nano boot in simavr)"
bash firmware/boards/build.sh

echo "== web app (unit tests, headless Chromium against the real server)"
bash web/test.sh
