"""bench/observability.py's summary (issue 27, item 1): the look-back from an
impact counts the frames a module's history would hold, from the recorded
track, and the pixel counts are binned by distance."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import observability as obs  # noqa: E402

VARIANTS = [(64, 60.0), (128, 60.0)]


def episode(visible_steps, impact_step):
    """One projectile, in flight from step 0 to the impact, 0.1 m closer per
    step; visible (1 px at 64, 4 px at 128) on ``visible_steps``."""
    track = []
    for s in range(impact_step):
        d = 0.1 * (impact_step - s)
        on = s in visible_steps
        track.append((s, d, [1 if on else 0, 4 if on else 0]))
    return {"tracks": {7: track}, "hits": [{"projectile": 7, "impact_step": impact_step}]}


def test_the_window_before_impact_counts_the_visible_frames():
    # visible from 12 to 2 steps before an impact at step 40, a gap at step 30
    visible = set(range(28, 39)) - {30}
    s = obs.summarize([episode(visible, 40)], VARIANTS)["hits"]["64px_60deg"]
    assert s["hits"] == 1 and s["visible_before_impact_share"] == 1.0
    # the stretch 31..38 ends 2 steps (< 0.2 s) before the impact: 8 frames
    assert s["visible_until_impact_median_s"] == pytest.approx(8 / 30)
    w = s["velocity_observable_share"]
    # 0.25 s = 8 steps: the window ends at step 32 (29..32 for N=4: 29, 31, 32)
    assert w["lead_0.25s_history_4"] == 1.0
    assert w["lead_0.25s_history_2"] == 1.0  # 31, 32
    # 0.5 s = 15 steps: ends at step 25, before it was ever visible
    assert w["lead_0.5s_history_16"] == 0.0


def test_a_projectile_never_seen_counts_as_invisible_and_pixels_are_binned():
    eps = [episode(set(), 30), episode(set(range(0, 30)), 30)]
    out = obs.summarize(eps, VARIANTS)
    h = out["hits"]["128px_60deg"]
    assert h["hits"] == 2 and h["visible_before_impact_share"] == 0.5
    b = out["pixels_vs_distance"]["1-1.5"]
    assert b["samples"] == 10  # 5 distances x 2 episodes
    assert b["128px_60deg"]["visible_share"] == 0.5
    assert b["64px_60deg"]["median_px_when_visible"] == 1
    # both thrown 30 steps (1 s) before their impact
    assert out["hit_flight_time_median_s"] == pytest.approx(1.0)
    assert out["hits_in_flight_at_lead_share"] == {"lead_0.25s": 1.0, "lead_0.5s": 1.0}


def test_a_malformed_variant_is_refused():
    with pytest.raises(SystemExit, match="PIXELSxFOV"):
        obs.parse_variant("64-60")
    with pytest.raises(SystemExit, match="outside"):
        obs.parse_variant("4096x60")
