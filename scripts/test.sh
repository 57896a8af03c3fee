#!/usr/bin/env bash
# The whole telearm test suite, with the set-up it needs on a fresh clone.
# Usage: bash scripts/test.sh
set -euo pipefail
cd "$(dirname "$0")/.."

bash scripts/setup.sh

echo "== cargo fmt --check"
cargo fmt --all -- --check

echo "== cargo clippy (all targets, warnings are errors)"
cargo clippy --workspace --all-targets -- -D warnings

echo "== cargo test (workspace)"
cargo test --workspace

if [ -x firmware/boards/build.sh ]; then
  echo "== firmware boards"
  bash firmware/boards/build.sh
fi
