"""colcon builds the project's ROS 2 packages here (PyPI's colcon-core,
colcon-ros and colcon-ros-cargo, with cargo-ament-build): the bridge
(ament_python), the Rust nodes (ament_cargo) and the bringup package
(ament_python); every executable runs from install/<pkg>/lib/<pkg>/, where
`ros2 run` looks, and the launch file is in install/<pkg>/share/<pkg>/launch/.

visdyn_msgs (ament_cmake + rosidl_generate_interfaces) needs a ROS 2 install
to build and is not part of this test."""

import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = [
    ROOT / "bridge_py",
    ROOT / "nodes" / "visdyn_nodes",
    ROOT / "nodes" / "visdyn_bag_tools",
    ROOT / "nodes" / "visdyn_view",
    ROOT / "ros_ws/src/visdyn_bringup",
]


@pytest.fixture(scope="module")
def install(tmp_path_factory):
    # A build base in the cache keeps the Rust release build incremental.
    cache = Path(os.environ.get("VISDYN_CACHE", Path.home() / ".cache" / "visdyn"))
    build_base = cache / "colcon-build"
    install_base = tmp_path_factory.mktemp("colcon") / "install"
    log = tmp_path_factory.mktemp("colcon-log")
    res = subprocess.run(
        [
            "colcon",
            "--log-base",
            str(log),
            "build",
            "--base-paths",
            *map(str, PACKAGES),
            "--build-base",
            str(build_base),
            "--install-base",
            str(install_base),
        ],
        capture_output=True,
        text=True,
        timeout=1500,
        cwd=tmp_path_factory.mktemp("ws"),
    )
    assert res.returncode == 0, (res.stdout + res.stderr)[-4000:]
    for name in (
        "visdyn_bridge", "visdyn_nodes", "visdyn_bag_tools", "visdyn_view", "visdyn_bringup"
    ):  # fmt: skip
        assert f"Finished <<< {name}" in res.stdout, res.stdout[-3000:]
    return install_base


@pytest.mark.parametrize(
    "pkg,exe",
    [
        ("visdyn_nodes", "cmd_vel_node"),
        ("visdyn_nodes", "policy_node"),
        ("visdyn_nodes", "dynamics_node"),
        ("visdyn_bag_tools", "recorder_node"),
        ("visdyn_bag_tools", "player_node"),
        ("visdyn_view", "view_node"),
    ],
)
def test_every_rust_node_runs_from_where_ros2_run_looks(install, pkg, exe):
    path = install / pkg / "lib" / pkg / exe
    assert path.is_file() and os.access(path, os.X_OK), path
    # It starts, parses its ROS args and refuses an unknown parameter by name.
    res = subprocess.run(
        [str(path), "--ros-args", "-p", "no_such_param:=1"],
        capture_output=True,
        text=True,
        timeout=30,
        env=dict(os.environ, ROS_DOMAIN_ID="230"),
    )
    assert res.returncode != 0 and "no_such_param" in res.stderr, res.stderr[-2000:]


def test_the_bridge_runs_from_where_ros2_run_looks(install):
    path = install / "visdyn_bridge" / "lib" / "visdyn_bridge" / "bridge_node"
    assert path.is_file() and os.access(path, os.X_OK), path
    site = next((install / "visdyn_bridge" / "lib").glob("python3.*/site-packages"))
    env = dict(os.environ, PYTHONPATH=str(site), ROS_DOMAIN_ID="230")
    res = subprocess.run(
        [str(path), "--ros-args", "-p", "no_such_param:=1"],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )
    assert res.returncode == 2 and "no_such_param" in res.stderr, res.stderr[-2000:]
    # The installed copy is importable on its own (package data included).
    assert (site / "visdyn_bridge" / "data" / "cyclonedds-loopback.xml").is_file()
    assert (site / "visdyn_bridge" / "sim" / "assets" / "cf2x.urdf").is_file()


def test_the_launch_file_and_params_are_installed_in_share(install):
    share = install / "visdyn_bringup" / "share" / "visdyn_bringup"
    assert (share / "launch" / "visdyn_sim.launch.yaml").is_file()
    assert (share / "config" / "visdyn.params.yaml").is_file()
    assert (share / "foxglove" / "visdyn.layout.json").is_file()
    for pkg in ("visdyn_bridge", "visdyn_nodes", "visdyn_bringup"):
        marker = install / pkg / "share" / "ament_index" / "resource_index" / "packages" / pkg
        assert marker.is_file(), marker
