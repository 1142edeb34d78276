#!/usr/bin/env bash
# The layering rules of ARCHITECTURE.md ("Layers"), checked on the resolved
# dependency graph (`cargo tree`, normal + build edges), so a transitive path
# counts too:
#   messages  visdyn-msgs        no DDS, no libtorch
#   bag fmt   visdyn-bags        the messages and mcap only: no DDS, no node logic, no libtorch
#   logic     visdyn_nodes lib   (default-features = false) no DDS, no libtorch
#   models    visdyn-models      libtorch, no DDS
#   ROS       visdyn-ros         DDS, no libtorch
#   trainer   visdyn-train       models + logic (+ learned) + bag format: no DDS
#   tools     visdyn_bag_tools   DDS + logic + bag format, no libtorch
#   view      visdyn_view        DDS + bag format + the Foxglove SDK, no libtorch, no node logic
#   nodes     visdyn_nodes bins  everything (learned + ros)
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."

dds=(ros2-client rustdds visdyn-ros)
torch=(tch torch-sys visdyn-models)

fail=0
deps_of() { # crate [cargo tree args...]
  local crate=$1; shift
  cargo tree --locked -e normal,build -p "$crate" "$@" --prefix none --format '{p}' | awk '{print $1}' | sort -u
}
forbid() { # label, dependency list (newline separated), forbidden...
  local label=$1 deps=$2; shift 2
  for bad in "$@"; do
    if grep -qx "$bad" <<<"$deps"; then
      echo "check-deps: $label depends on $bad (not allowed; see ARCHITECTURE.md, Layers)" >&2
      fail=1
    fi
  done
}

forbid visdyn-msgs "$(deps_of visdyn-msgs)" "${dds[@]}" "${torch[@]}" mcap visdyn_nodes
forbid visdyn-bags "$(deps_of visdyn-bags)" "${dds[@]}" "${torch[@]}" visdyn_nodes
forbid "visdyn_nodes (no default features)" "$(deps_of visdyn_nodes --no-default-features)" "${dds[@]}" "${torch[@]}"
forbid visdyn-models "$(deps_of visdyn-models)" "${dds[@]}" visdyn_nodes visdyn-bags
forbid visdyn-ros "$(deps_of visdyn-ros)" "${torch[@]}"
forbid visdyn-train "$(deps_of visdyn-train)" "${dds[@]}"
forbid visdyn_bag_tools "$(deps_of visdyn_bag_tools)" "${torch[@]}"
forbid visdyn_view "$(deps_of visdyn_view)" "${torch[@]}"

if [ "$fail" = 0 ]; then
  echo "check-deps: ok (messages and bag format without DDS or libtorch; trainer without DDS; libtorch only in models, trainer and the learned nodes)"
fi
exit "$fail"
