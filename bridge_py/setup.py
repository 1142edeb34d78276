"""visdyn_bridge: the simulator bridge, its Cyclone DDS message types and
the launcher. Installable with pip, and an ament_python package for colcon
(`ros2 run visdyn_bridge bridge_node`). Exact versions of the whole
environment: python/requirements.lock at the repository root."""

from setuptools import find_packages, setup

setup(
    name="visdyn_bridge",
    version="0.1.0",
    description="visdyn's Python side: ROS 2 message types for Cyclone DDS, DDS helpers, "
    "the PyBullet simulator and its bridge node",
    license="Apache-2.0",
    python_requires="==3.11.*",
    packages=find_packages(include=["visdyn_bridge", "visdyn_bridge.*"]),
    package_data={"visdyn_bridge": ["data/*.xml"], "visdyn_bridge.sim": ["assets/*"]},
    install_requires=[
        "cyclonedds==11.0.1",
        "numpy==2.4.6",
        "pybullet==3.2.7",
        "gymnasium==1.4.0",
        "PyYAML==6.0.4",
    ],
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/visdyn_bridge"]),
        ("share/visdyn_bridge", ["package.xml"]),
    ],
    entry_points={
        "console_scripts": [
            "bridge_node = visdyn_bridge.bridge_node:main",
            "visdyn_launch = visdyn_bridge.launch:main",
            "wire_check = visdyn_bridge.wire_check:main",
            "teleop = visdyn_bridge.teleop:main",
        ]
    },
)
