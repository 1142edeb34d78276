"""scripts/gate_error_profile.py on a synthetic `train tracks` output."""

import csv
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "scripts"))

from gate_error_profile import in_view, load_gate_steps, main, profile  # noqa: E402

HEADER = (
    "step,t_s,slot,kind,true_present,true_x,true_y,true_z,probe_x,probe_y,probe_z,"
    "pred_slot,pred_presence,pred_x,pred_y,pred_z"
).split(",")


def write_tracks(folder: Path, gate_rows) -> Path:
    folder.mkdir(parents=True)
    with (folder / "tracks.csv").open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(HEADER)
        for step, true, pred in gate_rows:
            w.writerow([step, step / 30, 3, "gate", 1, *true, *true, 3, 1, *pred])
            # a projectile row, which the profile ignores
            w.writerow([step, step / 30, 0, "projectile", 1, 9, 9, 9, 9, 9, 9, 0, 1, 0, 0, 0])
    return folder


def test_errors_are_binned_and_a_new_target_restarts_the_count(tmp_path):
    # gate 4 m ahead, closing 0.5 m a step, predicted 1 m short (a bias on x);
    # at step 4 the target becomes the next gate, 5 m ahead and 4 m to the left
    rows = [(k, (4.0 - 0.5 * k, 0.0, 0.0), (3.0 - 0.5 * k, 0.0, 0.0)) for k in range(4)]
    rows += [(4 + k, (5.0, 4.0, 0.0), (5.0, 4.0, 0.0)) for k in range(2)]
    ep = write_tracks(tmp_path / "ep", rows)
    steps = load_gate_steps(ep)
    assert [s["since_switch"] for s in steps] == [0, 1, 2, 3, 0, 1]
    assert in_view(steps[0]["true"]) and not in_view(steps[4]["true"])  # 38.7 deg to the side
    text = profile([ep])
    assert "| all 0-1 | 6 | 0.67 | 0.00 |" in text
    assert "| gate in view | 4 | 1.00 | 0.00 |" in text
    assert "| gate out of view | 2 | 0.00 | 0.00 |" in text
    assert "| x | -0.67 |" in text
    # the step-to-step change skips the switch: 0.5, 0.5, 0.5, then 0 (the
    # second gate holds still), the same on both sides
    assert "| x | -0.67 | 0.47 | 0.375 / 0.375 |" in text


def test_a_folder_without_tracks_is_a_clear_error(tmp_path):
    with pytest.raises(SystemExit, match="does not exist"):
        main([str(tmp_path)])
