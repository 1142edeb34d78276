"""The recorded bags in bags/ read with outside readers, independently of
our code: PyPI `rosbags` (rosbag2 Reader on the bag directory, AnyReader
with a typestore built from the bags' own ros2msg schema texts) and `mcap` +
`mcap-ros2-support`. Every message decodes, the two readers agree with each
other field for field, rosbags re-serializes each message to the stored
bytes, and the content is what the bridge publishes (64x64 rgb8 frames,
RESET events with the seeds, truth stamped like the frame after it)."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
BAGS = [ROOT / "bags" / "fake_seed3", ROOT / "bags" / "pybullet_seed3"]
SEP = "=" * 80


def typestore_from_schemas(schemas: dict[str, str]):
    """A rosbags typestore with every type of the given ros2msg schema texts."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.EMPTY)
    types = {}
    for name, text in schemas.items():
        parts = text.split(SEP + "\n")
        types.update(get_types_from_msg(parts[0], name))
        for part in parts[1:]:
            head, _, body = part.partition("\n")
            assert head.startswith("MSG: "), head
            types.update(get_types_from_msg(body, head.removeprefix("MSG: ").strip()))
    store.register(types)
    return store


def mcap_files(bag: Path) -> list[Path]:
    return sorted(bag.glob("*.mcap"))


def schemas_of(bag: Path) -> dict[str, str]:
    from mcap.reader import make_reader

    out = {}
    for f in mcap_files(bag):
        with f.open("rb") as fh:
            summary = make_reader(fh).get_summary()
            for s in summary.schemas.values():
                assert s.encoding == "ros2msg"
                out[s.name] = s.data.decode()
    return out


def plain(v):
    """A decoded message as plain Python (both readers' objects compare)."""
    import numpy as np

    if isinstance(v, np.ndarray):
        return v.tolist()
    if isinstance(v, (bytes, bytearray)):
        return list(v)
    if isinstance(v, (list, tuple)):
        return [plain(x) for x in v]
    if hasattr(v, "__slots__") or hasattr(v, "__dataclass_fields__"):
        names = getattr(v, "__dataclass_fields__", None) or v.__slots__
        # Constants (RESET=0 ...) are not fields on the wire.
        return {k: plain(getattr(v, k)) for k in names if not k.startswith("_") and not k.isupper()}
    return v


@pytest.mark.parametrize("bag", BAGS, ids=lambda p: p.name)
def test_rosbags_reads_the_metadata_and_every_message_with_our_schemas(bag):
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Reader

    with Reader(bag) as r:
        meta_count = r.message_count
        assert meta_count > 0
        topics = r.topics
        assert "/camera/image_raw" in topics and "/visdyn/projectiles" in topics
        qos = {c.topic: c.ext.offered_qos_profiles for c in r.connections}
        assert qos["/camera/image_raw"][0].reliability.name == "BEST_EFFORT"
        assert qos["/visdyn/episode"][0].depth == 100

    store = typestore_from_schemas(schemas_of(bag))
    n = 0
    frames, truth_stamps, resets = [], set(), []
    with AnyReader([bag], default_typestore=store) as reader:
        for conn, _t, raw in reader.messages():
            msg = store.deserialize_cdr(raw, conn.msgtype)
            ser = bytes(store.serialize_cdr(msg, conn.msgtype))
            # The stored bytes are the sender's (Cyclone pads the sample to a
            # multiple of 4 with zeros; rosbags does not pad).
            pad = bytes(raw)[len(ser) :]
            assert bytes(raw)[: len(ser)] == ser and pad == bytes(len(pad)) and len(pad) < 4, (
                conn.topic
            )
            n += 1
            if conn.topic == "/camera/image_raw":
                assert (msg.height, msg.width, msg.encoding) == (64, 64, "rgb8")
                assert len(msg.data) == 64 * 64 * 3
                frames.append((msg.header.stamp.sec, msg.header.stamp.nanosec))
                assert frames[-1] in truth_stamps, "truth of the frame came first"
            elif conn.topic == "/visdyn/projectiles":
                assert msg.max_projectiles == 3
                truth_stamps.add((msg.header.stamp.sec, msg.header.stamp.nanosec))
            elif conn.topic == "/visdyn/episode" and msg.event == 0:
                resets.append(int(msg.episode_seed))
    assert n == meta_count
    assert resets and resets[0] == 3
    assert len(frames) >= 60


@pytest.mark.parametrize("bag", BAGS, ids=lambda p: p.name)
def test_mcap_ros2_support_decodes_every_message_like_rosbags(bag):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    store = typestore_from_schemas(schemas_of(bag))
    with AnyReader([bag], default_typestore=store) as reader:
        expected = [
            (c.topic, plain(store.deserialize_cdr(raw, c.msgtype)))
            for c, _t, raw in reader.messages()
        ]
    got = []
    for f in mcap_files(bag):
        with f.open("rb") as fh:
            r = make_reader(fh, decoder_factories=[DecoderFactory()])
            assert r.get_header().profile == "ros2"
            for _schema, channel, _message, decoded in r.iter_decoded_messages(log_time_order=True):
                assert channel.message_encoding == "cdr"
                assert "offered_qos_profiles" in channel.metadata
                got.append((channel.topic, plain(decoded)))
    assert len(got) == len(expected)
    for (topic_a, a), (topic_b, b) in zip(got, expected, strict=True):
        assert topic_a == topic_b
        assert a == b, topic_a
