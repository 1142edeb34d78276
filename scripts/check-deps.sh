#!/usr/bin/env bash
# Dependency rules (ARCHITECTURE.md): libtorch (tch, torch-sys) only in model
# and training crates; the message crate has no DDS either. Checked on the
# resolved graph, so a transitive path counts too.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

fail=0
forbid() { # crate, forbidden dependency...
  local crate=$1; shift
  local deps
  deps=$(cargo tree --locked -e normal,build -p "$crate" --prefix none --format '{p}' | awk '{print $1}' | sort -u)
  for bad in "$@"; do
    if grep -qx "$bad" <<<"$deps"; then
      echo "check-deps: $crate depends on $bad (not allowed)" >&2
      cargo tree --locked -e normal,build -p "$crate" -i "$bad" >&2 || true
      fail=1
    fi
  done
}

forbid visdyn-msgs tch torch-sys ros2-client rustdds
forbid visdyn-ros tch torch-sys
# bag I/O builds without libtorch (visdyn_nodes without its `learned` feature)
forbid visdyn-bags tch torch-sys

[ "$fail" = 0 ] && echo "check-deps: ok (no libtorch outside model/training crates; no DDS in visdyn-msgs)"
exit "$fail"
