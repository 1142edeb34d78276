#!/usr/bin/env bash
# Idempotent set-up of everything the project needs, on a fresh machine or a
# ready one:
#   1. the project venv with the exact pins of python/requirements.lock,
#      built once per pin set in the cache ($VISDYN_CACHE, default
#      ~/.cache/visdyn) and linked as .venv;
#   2. nothing else to install for Rust: cargo fetches and builds the pinned
#      crates (Cargo.lock) into $CARGO_TARGET_DIR, which scripts/env.sh puts
#      in the cache too, so fresh clones reuse the heavy builds.
# A re-run on a ready machine takes well under a second.
set -euo pipefail

root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cache=${VISDYN_CACHE:-$HOME/.cache/visdyn}
python=${VISDYN_PYTHON:-python3}
lock="$root/python/requirements.lock"

if ! "$python" -c 'import sys; sys.exit(0 if sys.version_info[:2] == (3, 11) else 1)' 2>/dev/null; then
  echo "setup: need Python 3.11 as '$python' (set VISDYN_PYTHON); found: $("$python" --version 2>&1 || echo none)" >&2
  exit 1
fi
for tool in cargo rustfmt; do
  command -v "$tool" >/dev/null || { echo "setup: '$tool' not found: install the Rust toolchain (rustup)" >&2; exit 1; }
done

pyver=$("$python" -c 'import sys; print(sys.version.split()[0])')
key=$( (cat "$lock"; echo "$pyver") | sha256sum | cut -c1-16)
venv="$cache/venv-$key"

if [ ! -f "$venv/.visdyn-ready" ]; then
  mkdir -p "$cache"
  # One builder at a time per pin set (parallel clones, CI beside a session).
  exec 9>"$venv.lock"
  flock 9
  if [ ! -f "$venv/.visdyn-ready" ]; then
    echo "setup: building the Python venv $venv (once per pin set; torch makes it a few GB)"
    rm -rf "$venv"
    "$python" -m venv "$venv"
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check --no-deps -r "$lock"
    "$venv/bin/python" -m pip check >&2 || { echo "setup: the pinned set is inconsistent" >&2; exit 1; }
    touch "$venv/.visdyn-ready"
  fi
  exec 9>&-
fi
ln -sfn "$venv" "$root/.venv"
