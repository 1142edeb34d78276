"""visdyn_bringup: installs the launch files, parameters and the Foxglove layout (ament_python)."""

from glob import glob

from setuptools import setup

setup(
    name="visdyn_bringup",
    version="0.1.0",
    packages=[],
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/visdyn_bringup"]),
        ("share/visdyn_bringup", ["package.xml"]),
        ("share/visdyn_bringup/launch", glob("launch/*.launch.yaml")),
        ("share/visdyn_bringup/config", glob("config/*.yaml")),
        ("share/visdyn_bringup/foxglove", glob("foxglove/*.json")),
    ],
    license="Apache-2.0",
    description="Launch files of visdyn",
)
