"""Where the dynamics module's gate estimate goes wrong: the decoded gate
position error of `train tracks` outputs, binned by distance to the gate, by
steps since the target gate changed, and by whether the gate is inside the
camera's field of view; with the per-axis bias and spread of the error and the
step-to-step jitter of the estimate against that of the truth.

    for s in $(seq 5000 5009); do
      train tracks --agent models/shipped/vision --seed $s --out runs/tracks/nominal-$s
    done
    python scripts/gate_error_profile.py runs/tracks/nominal-* [--out profile.md]

Positions are the heading-frame relative ones that `train tracks` decodes
with its linear probe (x ahead, y left, z up, metres); the probe's own error on
the true tokens is given beside the prediction's, so the probe's share of an
error stays visible. Needs only the standard library.
"""

from __future__ import annotations

import argparse
import csv
import math
import statistics
import sys
from pathlib import Path

# The camera: square image, 60 deg vertical fov (docs/sim.md), so 30 deg
# either side of the optical axis, which looks along the heading (x).
HALF_FOV_DEG = 30.0
SWITCH_JUMP_M = 1.0  # a jump of the true gate position this large is a new target


def load_gate_steps(folder: Path) -> list[dict]:
    """The gate slot's rows of one tracked episode, in step order."""
    path = folder / "tracks.csv"
    if not path.is_file():
        raise SystemExit(f"gate_error_profile: {path} does not exist (not a `train tracks` --out?)")
    rows = []
    with path.open(newline="") as f:
        for r in csv.DictReader(f):
            if r["kind"] != "gate" or r["true_present"] != "1":
                continue
            rows.append(
                {
                    "step": int(r["step"]),
                    "true": tuple(float(r[f"true_{a}"]) for a in "xyz"),
                    "probe": tuple(float(r[f"probe_{a}"]) for a in "xyz"),
                    "pred": tuple(float(r[f"pred_{a}"]) for a in "xyz"),
                }
            )
    rows.sort(key=lambda r: r["step"])
    since = 0
    for i, r in enumerate(rows):
        if i > 0 and math.dist(r["true"], rows[i - 1]["true"]) > SWITCH_JUMP_M:
            since = 0
        r["since_switch"] = since
        since += 1
    return rows


def in_view(p: tuple[float, float, float]) -> bool:
    x, y, z = p
    if x <= 0.0:
        return False
    bearing, elevation = math.degrees(math.atan2(y, x)), math.degrees(math.atan2(z, x))
    return max(abs(bearing), abs(elevation)) <= HALF_FOV_DEG


Row = tuple[str, int, float, float]  # where, steps, predicted error, probe error


def summary_row(name: str, sel: list[dict]) -> Row:
    return (
        name,
        len(sel),
        statistics.fmean(math.dist(s["pred"], s["true"]) for s in sel),
        statistics.fmean(math.dist(s["probe"], s["true"]) for s in sel),
    )


def binned(steps: list[dict], key, edges: list[float], label: str) -> list[Row]:
    out = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = [s for s in steps if lo <= key(s) < hi]
        name = f"{label} {lo:g}-{hi:g}" if math.isfinite(hi) else f"{label} >= {lo:g}"
        if sel:
            out.append(summary_row(name, sel))
    return out


def profile(folders: list[Path]) -> str:
    episodes = [load_gate_steps(f) for f in folders]
    steps = [s for e in episodes for s in e]
    if not steps:
        raise SystemExit("gate_error_profile: no gate rows in the given folders")
    lines = [
        f"Gate estimate of {len(episodes)} tracked episodes"
        f" ({len(steps)} steps with a target gate).",
        "",
        "| where | steps | predicted error, m | probe error, m |",
        "|---|---|---|---|",
    ]
    rows = binned(steps, lambda s: 0, [0, 1], "all")
    distance = [0, 1, 2, 3, 4, math.inf]
    rows += binned(steps, lambda s: math.dist(s["true"], (0, 0, 0)), distance, "distance, m")
    since = [0, 5, 15, 30, math.inf]
    rows += binned(steps, lambda s: s["since_switch"], since, "steps since the target changed")
    for name, sel in (
        ("gate in view", [s for s in steps if in_view(s["true"])]),
        ("gate out of view", [s for s in steps if not in_view(s["true"])]),
    ):
        if sel:
            rows.append(summary_row(name, sel))
    lines += [f"| {n} | {k} | {e:.2f} | {p:.2f} |" for n, k, e, p in rows]
    lines += [
        "",
        "| axis | bias (pred - true), m | error sd, m | step-to-step change, pred / true, m |",
        "|---|---|---|---|",
    ]
    for i, a in enumerate("xyz"):
        err = [s["pred"][i] - s["true"][i] for s in steps]
        dp, dt = [], []
        for e in episodes:
            for u, v in zip(e[:-1], e[1:], strict=True):
                if v["since_switch"] == 0:
                    continue
                dp.append(abs(v["pred"][i] - u["pred"][i]))
                dt.append(abs(v["true"][i] - u["true"][i]))
        jitter = f"{statistics.fmean(dp):.3f} / {statistics.fmean(dt):.3f}" if dp else "-"
        bias, sd = statistics.fmean(err), statistics.pstdev(err)
        lines.append(f"| {a} | {bias:+.2f} | {sd:.2f} | {jitter} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("folders", nargs="+", type=Path, help="`train tracks` --out folders")
    ap.add_argument("--out", type=Path, help="also write the tables here")
    a = ap.parse_args(argv)
    text = profile(a.folders)
    sys.stdout.write(text)
    if a.out:
        a.out.write_text(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
