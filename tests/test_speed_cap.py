"""The speed cap is set in one place, msgs/topics.toml [limits], and every
side takes it from there: the simulator's SimConfig default (the bridge's
clamp), the fake world, the teleop node, and (generated) visdyn_msgs::limits
for cmd_vel_node, the Rust expert and the trainer, which writes it into each
policy checkpoint (the Rust side: nodes/visdyn_nodes/tests/learned.rs)."""

import importlib.util
import sys
import tomllib
from pathlib import Path

import pytest
import yaml

from visdyn_bridge import fake_world, teleop, topics
from visdyn_bridge.sim import SimConfig

ROOT = Path(__file__).resolve().parents[1]
TOPICS_TOML = ROOT / "msgs" / "topics.toml"


def gen_msgs():
    spec = importlib.util.spec_from_file_location("gen_msgs", ROOT / "msgs/codegen/gen_msgs.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def test_every_side_takes_the_cap_from_the_one_table():
    cap = tomllib.loads(TOPICS_TOML.read_text())["limits"]["speed_cap_mps"]
    assert topics.SPEED_CAP_MPS == cap
    assert SimConfig().control.speed_cap_mps == cap
    assert fake_world.SPEED_CAP_MPS == cap
    assert teleop.DEFAULTS["max_speed_mps"] == cap
    rust = (ROOT / "msgs" / "src" / "generated.rs").read_text()
    assert f"pub const SPEED_CAP_MPS: f64 = {float(cap)!r};" in rust
    # cmd_vel_node's limits are left to their default, the generated constant
    params = yaml.safe_load(
        (ROOT / "ros_ws/src/visdyn_bringup/config/visdyn.params.yaml").read_text()
    )
    node = params["cmd_vel_node"]["ros__parameters"]
    assert "max_speed_mps" not in node and "max_vertical_speed_mps" not in node


def test_changing_the_table_changes_both_generated_sides(tmp_path, monkeypatch):
    gen = gen_msgs()
    changed = tmp_path / "topics.toml"
    text = TOPICS_TOML.read_text()
    assert "speed_cap_mps = 3.0" in text
    changed.write_text(text.replace("speed_cap_mps = 3.0", "speed_cap_mps = 2.5"))
    monkeypatch.setattr(gen, "TOPICS_FILE", changed)
    assert "pub const SPEED_CAP_MPS: f64 = 2.5;" in gen.generate_rust_limits(gen.load_limits())
    msgs = gen.load_messages()
    topic_list, qos = gen.load_topics(msgs)
    assert "\nSPEED_CAP_MPS = 2.5\n" in gen.generate_python_topics(topic_list, qos)


@pytest.mark.parametrize("bad", ["-1.0", "0.0", '"fast"', "true"])
def test_an_impossible_cap_is_refused_naming_it(tmp_path, monkeypatch, bad):
    gen = gen_msgs()
    changed = tmp_path / "topics.toml"
    changed.write_text(
        TOPICS_TOML.read_text().replace("speed_cap_mps = 3.0", f"speed_cap_mps = {bad}")
    )
    monkeypatch.setattr(gen, "TOPICS_FILE", changed)
    with pytest.raises(gen.MsgError, match=r"limits\.speed_cap_mps must be a positive number"):
        gen.load_limits()
