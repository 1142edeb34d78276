#!/usr/bin/env bash
# The whole test suite (README's `make test`; .ci/run calls exactly that).
# Sets everything up first (scripts/setup.sh), then: generated code and
# golden files current, the README's results block current, formatting,
# lints, dependency rules, Rust tests, Python tests (unit,
# cross-implementation, live DDS on loopback).
set -euo pipefail
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$root"

t0=$(date +%s)
step() { printf '\n==> %s (t+%ss)\n' "$1" "$(( $(date +%s) - t0 ))"; }

step "setup"
scripts/setup.sh
# shellcheck source=scripts/env.sh
source scripts/env.sh

step "generated code matches the .msg files"
python msgs/codegen/gen_msgs.py --check
python train/codegen/gen_shm_layout.py --check

step "the README's results block matches results/eval*"
python scripts/readme_results.py --check

step "formatting and lints"
cargo fmt --all --check
ruff check .
ruff format --check .
cargo clippy --workspace --all-targets --locked -- -D warnings

step "dependency rules"
scripts/check-deps.sh

step "rust tests"
cargo build --workspace --bins --locked
cargo test --workspace --locked

step "python tests"
# the trainer binary the Python tests fly with: this checkout's, just built
# (the target folder is shared; a release binary there may be another tree's)
export VISDYN_TRAIN_BIN="$CARGO_TARGET_DIR/debug/train"
scripts/isolated.sh python -m pytest -q

step "done in $(( $(date +%s) - t0 ))s"
