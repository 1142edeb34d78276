"""The message contract on the Python side: generated code is current, the
golden CDR files are what Cyclone DDS writes today, outside readers decode
them with our schema texts to the same values, and the raw-bytes fast path
writes the same bytes as Cyclone's generic one."""

import base64
import dataclasses
import json
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from cyclonedds.idl import IdlStruct, types

from visdyn_bridge import topics
from visdyn_bridge.msgs import ALL_TYPES, SCHEMAS, sensor_msgs, std_msgs, visdyn_msgs
from visdyn_bridge.msgs._convert import from_plain, to_plain

ROOT = Path(__file__).resolve().parents[2]
GOLDEN = ROOT / "msgs" / "tests" / "golden"
CASES = sorted(GOLDEN.glob("*.json"))


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=ROOT)


def test_generated_rust_and_python_match_the_msg_files():
    res = run("msgs/codegen/gen_msgs.py", "--check")
    assert res.returncode == 0, res.stderr


def test_golden_files_are_what_cyclone_dds_serializes_today():
    res = run("msgs/tests/golden/generate.py", "--verify")
    assert res.returncode == 0, res.stderr
    assert "verified" in res.stdout


def test_every_type_has_golden_cases():
    covered = {json.loads(p.read_text())["type"] for p in CASES}
    assert covered == set(ALL_TYPES)


def plain(value):
    """Outside readers' decoded objects as to_plain's JSON view."""
    if isinstance(value, np.ndarray):
        return (
            {"$base64": base64.b64encode(value.tobytes()).decode()}
            if value.dtype == np.uint8
            else [plain(v) for v in value.tolist()]
        )
    if isinstance(value, (bytes, bytearray)):
        return {"$base64": base64.b64encode(bytes(value)).decode()}
    if isinstance(value, (list, tuple)):
        return [plain(v) for v in value]
    if dataclasses.is_dataclass(value):  # rosbags
        return {
            f.name: plain(getattr(value, f.name))
            for f in dataclasses.fields(value)
            if not f.name.startswith("__") and not f.name.isupper()
        }  # not constants
    if hasattr(value, "__slots__") or hasattr(value, "__dict__"):  # mcap_ros2
        names = getattr(value, "__slots__", None) or [
            k for k in vars(value) if not k.startswith("_")
        ]
        return {n: plain(getattr(value, n)) for n in names}
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return value


def uint8_lists_as_bytes(expected, got):
    """mcap_ros2 gives uint8[N] as a list of ints where we write bytes."""
    if isinstance(expected, dict) and "$base64" in expected and isinstance(got, list):
        return {"$base64": base64.b64encode(bytes(got)).decode()}
    if isinstance(expected, dict) and isinstance(got, dict):
        return {k: uint8_lists_as_bytes(expected.get(k), v) for k, v in got.items()}
    if isinstance(expected, list) and isinstance(got, list):
        return [uint8_lists_as_bytes(e, g) for e, g in zip(expected, got, strict=False)]
    return got


@pytest.mark.parametrize("case", CASES, ids=lambda p: p.stem)
def test_mcap_ros2_decodes_golden_bytes_with_our_schema(case):
    from mcap_ros2._dynamic import generate_dynamic

    doc = json.loads(case.read_text())
    name = doc["type"]
    decoder = generate_dynamic(name, SCHEMAS[name])[name]
    got = plain(decoder(case.with_suffix(".cdr").read_bytes()))
    assert uint8_lists_as_bytes(doc["value"], got) == doc["value"]


@pytest.mark.parametrize("case", CASES, ids=lambda p: p.stem)
def test_rosbags_decodes_golden_bytes_with_our_schema(case):
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    doc = json.loads(case.read_text())
    name = doc["type"]
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(SCHEMAS[name], name))
    decoded = store.deserialize_cdr(case.with_suffix(".cdr").read_bytes(), name)
    assert plain(decoded) == doc["value"]
    for const in [n for n in dir(ALL_TYPES[name]) if n.isupper() and n != "ROS_TYPE_NAME"]:
        assert getattr(decoded, const) == getattr(ALL_TYPES[name], const)


@pytest.mark.parametrize("name", sorted(ALL_TYPES))
def test_plain_views_round_trip(name):
    cls = ALL_TYPES[name]
    case = GOLDEN / f"{name.replace('/msg/', '__')}__typical.json"
    value = json.loads(case.read_text())["value"]
    msg = from_plain(cls, value)
    assert to_plain(msg) == value
    assert cls.deserialize(msg.serialize()) == msg


def test_from_plain_names_unknown_and_missing_fields():
    with pytest.raises(KeyError, match="unknown fields \\['speed'\\].*missing \\['frame_id'\\]"):
        from_plain(std_msgs.Header, {"stamp": {"sec": 0, "nanosec": 0}, "speed": 1})


@dataclass
class GenericImage(IdlStruct, typename="visdyn_test::msg::dds_::GenericImage_"):
    """sensor_msgs/Image with Cyclone's generic uint8 sequence serializer."""

    header: std_msgs.Header = field(default_factory=std_msgs.Header)
    height: types.uint32 = 0
    width: types.uint32 = 0
    encoding: str = ""
    is_bigendian: types.uint8 = 0
    step: types.uint32 = 0
    data: types.sequence[types.uint8] = field(default_factory=list)


def test_raw_bytes_images_serialize_exactly_like_the_generic_path():
    rng = np.random.default_rng(0)
    for h, w in [(0, 0), (1, 1), (64, 64), (224, 224)]:
        data = rng.integers(0, 256, h * w * 3, dtype=np.uint8).tobytes()
        header = std_msgs.Header(frame_id="camera_link")
        fast = sensor_msgs.Image(
            header=header, height=h, width=w, encoding="rgb8", step=w * 3, data=data
        )
        slow = GenericImage(
            header=header, height=h, width=w, encoding="rgb8", step=w * 3, data=list(data)
        )
        wire = fast.serialize()
        assert wire == slow.serialize()
        back = sensor_msgs.Image.deserialize(wire)
        assert isinstance(back.data, bytes) and back.data == data


def test_constants_and_type_names_come_from_the_msg_files():
    assert visdyn_msgs.EpisodeEvent.GATE_PASSED == 1
    assert visdyn_msgs.EpisodeEvent.DONE == 4
    assert sensor_msgs.Image.ROS_TYPE_NAME == "sensor_msgs/msg/Image"
    assert sensor_msgs.Image.__idl_typename__ == "sensor_msgs::msg::dds_::Image_"


def test_schemas_start_with_the_type_and_list_each_dependency_once():
    s = SCHEMAS["visdyn_msgs/msg/ProjectileArray"]
    deps = [line[5:] for line in s.splitlines() if line.startswith("MSG: ")]
    assert deps == [
        "std_msgs/msg/Header",
        "builtin_interfaces/msg/Time",
        "visdyn_msgs/msg/Projectile",
        "geometry_msgs/msg/Point",
        "geometry_msgs/msg/Vector3",
    ]
    assert s.count("=" * 80 + "\n") == len(deps)


def test_topic_table_matches_the_architecture_contract():
    names = {t.name: t.type_name for t in topics.ALL}
    assert names == {
        "/camera/image_raw": "sensor_msgs/msg/Image",
        "/camera/camera_info": "sensor_msgs/msg/CameraInfo",
        "/visdyn/projectiles": "visdyn_msgs/msg/ProjectileArray",
        "/visdyn/target_gate": "visdyn_msgs/msg/Gate",
        "/odom": "nav_msgs/msg/Odometry",
        "/visdyn/episode": "visdyn_msgs/msg/EpisodeEvent",
        "/visdyn/dynamics": "visdyn_msgs/msg/DynamicsEstimate",
        "/visdyn/velocity_target": "geometry_msgs/msg/TwistStamped",
        "/cmd_vel": "geometry_msgs/msg/Twist",
        "/clock": "rosgraph_msgs/msg/Clock",
    }
    assert topics.CAMERA_IMAGE.dds_name == "rt/camera/image_raw"
    assert not topics.CAMERA_IMAGE.qos.reliable and topics.CMD_VEL.qos.reliable
