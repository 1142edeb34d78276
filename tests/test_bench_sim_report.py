"""bench/bench_sim.py's peer comparison: the gym-pybullet-drones figure is not
measured by the benchmark, so it is reported apart, labelled, with its source
and date (issue 21), never as a measured ratio."""

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_bench_sim():
    spec = importlib.util.spec_from_file_location("bench_sim", ROOT / "bench" / "bench_sim.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_peer_figure_is_labelled_as_not_measured_with_its_source_and_date():
    bench = load_bench_sim()
    line, entry = bench.peer_reference(655.0)
    assert entry["measured_in_this_run"] is False
    assert entry["frames_per_s"] == 131.0 and entry["frames_per_s_range"] == [117.0, 157.0]
    assert "issue 21" in entry["source"] and entry["date"].startswith("2026-12")
    assert entry["this_run_frames_per_s_over_it"] == 5.0
    assert line.startswith("reference, NOT measured in this run: gym-pybullet-drones")
    assert "131 (117-157; issue 21" in line and "5.0x that figure" in line
    json.dumps(entry)  # goes into the result JSON as is


def test_the_old_unmeasured_ratio_key_is_gone_from_the_report():
    text = (ROOT / "bench" / "bench_sim.py").read_text()
    assert "vs_gpd_camera_fps_ratio_min" not in text and "GPD_CAMERA_FPS" not in text
    assert '"reference_not_measured": ref_entry' in text
