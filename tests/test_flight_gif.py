"""scripts/flight_gif.py on the committed bags: one GIF frame per shown camera
frame of the chosen episode, the onboard view beside the top-down plot."""

import sys

import pytest
from conftest import ROOT

sys.path.insert(0, str(ROOT / "scripts"))
import flight_gif  # noqa: E402


def test_a_bag_becomes_a_gif_of_its_episode(tmp_path):
    fl = flight_gif.read_flight(ROOT / "bags" / "fake_seed3", episode=1)
    assert len(fl.frames) == len(fl.frame_stamps) > 10
    assert fl.gates and fl.path
    assert any(w == "gate_passed" for _, w in fl.events)
    # the score shown at the end is the episode's own running totals
    last = fl.totals[-1]
    assert fl.score_at(last[0]) == (last[1], last[2])
    assert last[1] == sum(1 for _, w in fl.events if w == "gate_passed")
    out = tmp_path / "f.gif"
    assert flight_gif.main([str(ROOT / "bags" / "fake_seed3"), str(out), "--episode", "1"]) == 0
    import imageio.v2 as imageio

    frames = imageio.mimread(out)
    shown = (len(fl.frames) + 1) // 2  # every 2nd frame, then the end held (GIF merges repeats)
    assert shown < len(frames) <= shown + 8
    h, w = frames[0].shape[:2]
    assert (h, w) == (64 * 4, 2 * 64 * 4), "view and plot side by side"


def test_an_episode_the_bag_does_not_have_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="episode 7"):
        flight_gif.read_flight(ROOT / "bags" / "fake_seed3", episode=7)


def test_an_episode_that_ends_in_a_hit_counts_the_hit_once():
    # the HIT event, then DONE with outcome "hit" and the same totals
    fl = flight_gif.Flight(
        events=[(0, "reset"), (10, "gate_passed"), (20, "hit"), (20, "hit")],
        totals=[(0, 0, 0), (10, 1, 0), (20, 1, 1), (20, 1, 1)],
    )
    assert fl.score_at(5) == (0, 0)
    assert fl.score_at(15) == (1, 0)
    assert fl.score_at(25) == (1, 1)
