#!/usr/bin/env bash
# Runs a command in a network namespace of its own that has only `lo`, so
# nothing it does can reach another machine (tests, demos). Where that is not
# possible (not root, no unshare), runs it as is: DDS is still restricted to
# loopback by configuration (scripts/env.sh, visdyn_ros::NetworkScope).
set -euo pipefail
if [ "${VISDYN_NO_NETNS:-0}" != 1 ] && command -v unshare >/dev/null && command -v ip >/dev/null \
   && unshare -n true 2>/dev/null; then
  exec unshare -n bash -c 'ip link set lo up && exec "$@"' isolated "$@"
fi
echo "isolated: no private network namespace here; relying on loopback-only DDS configuration" >&2
exec "$@"
