# Sourced by the Makefile (and by people: `source scripts/env.sh`): the
# environment every project command runs in. Needs scripts/setup.sh first.
visdyn_root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
visdyn_cache=${VISDYN_CACHE:-$HOME/.cache/visdyn}

export VIRTUAL_ENV="$visdyn_root/.venv"
export PATH="$VIRTUAL_ENV/bin:$PATH"
# The bridge package straight from the checkout (no per-clone install step).
export PYTHONPATH="$visdyn_root/bridge_py${PYTHONPATH:+:$PYTHONPATH}"

# Rust: builds go to a target dir in the cache, shared by clones of the
# project, so the heavy crates (ros2-client, later tch) build once.
export CARGO_TARGET_DIR=${CARGO_TARGET_DIR:-$visdyn_cache/target}
# tch takes libtorch from the venv's torch==2.13.0; the project, not the
# user, sets the runtime library path.
export LIBTORCH_USE_PYTORCH=1
visdyn_torch_lib="$VIRTUAL_ENV/lib/python3.11/site-packages/torch/lib"
export LD_LIBRARY_PATH="$visdyn_torch_lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"

# DDS stays on loopback (see ../shared/design/ros2-wire.md): Cyclone by this
# config, RustDDS by visdyn_ros (VISDYN_DDS_NETWORK, default loopback).
export CYCLONEDDS_URI=${CYCLONEDDS_URI:-file://$visdyn_root/bridge_py/visdyn_bridge/data/cyclonedds-loopback.xml}
export ROS_DISTRO=${ROS_DISTRO:-jazzy}
export RUST_LOG=${RUST_LOG:-warn,rustdds::rtps::writer=error,rustdds::network=error}
unset visdyn_torch_lib
