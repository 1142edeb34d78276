"""DDS helpers: domain ids, QoS, the loopback default, codegen errors."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

from visdyn_bridge import dds, topics

ROOT = Path(__file__).resolve().parents[2]


def test_an_unset_or_empty_domain_id_means_domain_zero():
    assert dds.parse_domain_id(None) == 0
    assert dds.parse_domain_id("  ") == 0
    assert dds.parse_domain_id("42") == 42


@pytest.mark.parametrize("bad", ["233", "-1", "abc", "1.5"])
def test_a_bad_domain_id_is_an_error_naming_the_value(bad):
    with pytest.raises(dds.DdsConfigError, match=bad):
        dds.parse_domain_id(bad)


def test_the_default_cyclone_config_keeps_dds_on_loopback(monkeypatch):
    monkeypatch.delenv("CYCLONEDDS_URI", raising=False)
    uri = dds.ensure_loopback_default()
    text = Path(uri.removeprefix("file://")).read_text()
    assert '<NetworkInterface name="lo"/>' in text
    assert "<AllowMulticast>false</AllowMulticast>" in text
    assert '<Peer address="127.0.0.1"/>' in text
    monkeypatch.setenv("CYCLONEDDS_URI", "file:///elsewhere.xml")
    assert dds.ensure_loopback_default() == "file:///elsewhere.xml"


def test_qos_profiles_follow_the_topic_table():
    from cyclonedds.core import Policy

    qos = dds.make_qos(topics.CAMERA_IMAGE.qos)
    assert qos[Policy.Reliability] == Policy.Reliability.BestEffort
    assert qos[Policy.History] == Policy.History.KeepLast(5)
    qos = dds.make_qos(topics.CMD_VEL.qos)
    assert isinstance(qos[Policy.Reliability], Policy.Reliability.Reliable)


def test_a_node_rejects_a_type_that_is_not_the_topics_type():
    from visdyn_bridge.msgs import geometry_msgs

    with dds.RosNode("type_check", domain_id=231) as node:
        with pytest.raises(TypeError, match="carries sensor_msgs/msg/Image"):
            node.create_writer(topics.CAMERA_IMAGE, cls=geometry_msgs.Twist)
        with pytest.raises(ValueError, match="absolute"):
            node.create_reader(topics.CMD_VEL, "cmd_vel")


def load_generator():
    spec = importlib.util.spec_from_file_location("gen_msgs", ROOT / "msgs/codegen/gen_msgs.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["gen_msgs"] = module  # dataclasses look their module up
    spec.loader.exec_module(module)
    return module


def test_the_generator_names_the_file_and_line_of_a_bad_msg(tmp_path, monkeypatch):
    gen = load_generator()
    monkeypatch.setattr(gen, "ROOT", tmp_path)
    bad = tmp_path / "Bad.msg"
    bad.write_text("float64 x\nfloat64 Bad-Name\n")
    with pytest.raises(gen.MsgError, match="Bad.msg:2.*snake_case"):
        gen.parse_msg("pkg", bad)
    bad.write_text("float64 x\nNoSuchType[3 y\n")
    with pytest.raises(gen.MsgError, match="Bad.msg:2.*cannot parse type"):
        gen.parse_msg("pkg", bad)


def test_a_bad_realtime_priority_is_refused_and_scheduling_stays_normal(monkeypatch, capsys):
    import os

    from visdyn_bridge import dds

    monkeypatch.delenv(dds.RT_PRIORITY_ENV, raising=False)
    assert dds.realtime_from_env() is None
    for bad in ("0", "150", "fast"):
        monkeypatch.setenv(dds.RT_PRIORITY_ENV, bad)
        assert dds.realtime_from_env() is None
        assert "expected 1..99" in capsys.readouterr().err
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
