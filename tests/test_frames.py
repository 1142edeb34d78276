"""The encoder's frame datasets (visdyn_bridge.frames): what is recorded, from
which seeds, and that a recording reproduces exactly."""

import json

import numpy as np
import pytest
from safetensors.numpy import load_file

from visdyn_bridge import frames, seeds


def test_the_plans_take_their_seeds_from_their_blocks_and_pair_the_probe_presets():
    pre = frames.plan("encoder_pretrain", 10, probe=False, train_episodes=0)
    b = seeds.block("encoder_pretrain")
    assert [s for s, _ in pre] == list(range(b.first, b.first + 10))
    assert [c for _, c in pre[:5]] == list(frames.PRESETS)  # the presets cycle
    probe = frames.plan("encoder_probe", 3, probe=True, train_episodes=4)
    pb = seeds.block("encoder_probe")
    train = probe[:4]
    assert all(c == "nominal" for _, c in train)
    test = probe[4:]
    assert len(test) == 3 * len(frames.PRESETS)
    # paired: every preset flies the same test seeds, none of them a training seed
    by_preset = {p: [s for s, c in test if c == p] for p in frames.PRESETS}
    assert len({tuple(v) for v in by_preset.values()}) == 1
    assert not {s for s, _ in train} & {s for s, _ in test}
    assert all(pb.holds(s) for s, _ in probe)
    with pytest.raises(SystemExit, match="too few"):
        frames.plan("encoder_probe", 600, probe=True, train_episodes=4)


def test_a_recording_holds_what_its_json_says_and_reproduces_exactly(tmp_path):
    a = frames.record(tmp_path / "a", "encoder_pretrain", 2, every=5, workers=1)
    b = frames.record(tmp_path / "b", "encoder_pretrain", 2, every=5, workers=1)
    ta = load_file(str(tmp_path / "a" / "frames.safetensors"))
    tb = load_file(str(tmp_path / "b" / "frames.safetensors"))
    meta = json.loads((tmp_path / "a" / "frames.json").read_text())
    n = meta["count"]
    assert n == a["count"] == b["count"] > 0
    assert ta["images"].shape == (n, meta["height"], meta["width"], 3)
    assert ta["images"].dtype == np.uint8 and meta["encoding"] == "rgb8"
    assert ta["privileged"].shape == (n, (meta["p_max"] + 1) * 9)
    assert set(np.unique(ta["condition"])) <= {0, 1}  # nominal, wind: the first two presets
    assert (ta["step"] % 5 == 0).all()
    for k in ta:
        assert np.array_equal(ta[k], tb[k]), k
    # the target gate's row is the last one and always present
    assert (ta["privileged_mask"][:, -1] == 1).all()
    # frames of a flight differ (the camera moves)
    assert not np.array_equal(ta["images"][0], ta["images"][-1])
    with pytest.raises(SystemExit, match="exists"):
        frames.record(tmp_path / "a", "encoder_pretrain", 1, every=5, workers=1)
