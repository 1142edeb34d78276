"""`make bench-anticipation` (issue 27): can the dynamics module say where each
projectile will be?

Runs `train anticipation` on an agent with a dynamics module (default: the
shipped vision-only agent): anticipation heads on its frozen decoder queries,
trained on flights it makes itself (seeds.toml `anticipation_train`), scored
on held-out flights per preset (seeds.toml `validation`). For the projectiles
inside the camera's view, per horizon, the median position error (m) of

* `module_error_m`: the heads' predictions;
* `extrapolation_error_m`: ballistic extrapolation from the module's own
  present estimate (the heads' present position and velocity);
* `truth_extrapolation_error_m`: the same from the true present state (the
  floor: only the drone's own acceleration is unknown to it);
* `hold_present_error_m`: the present estimate repeated (a stand-in that does
  not anticipate);

and for the image tokens of the frame k steps ahead (k = 8, 15, 30 at 30 Hz),
their MSE over the tokens' variance: `token_nmse_module` (the token
forecaster on the module's queries) and `token_nmse_copy` ("the next frame
looks like this one").

Writes results/anticipation/summary.json (the trainer's summary with the
load, the command and the commit) and results/anticipation/errors.png (error
against horizon per preset), and prints one JSON line.

Usage: python bench/bench_anticipation.py [--agent models/shipped/vision]
       [--train-episodes 40] [--eval-episodes 25] [--out results/anticipation]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def train_bin() -> Path:
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    return target / "release" / "train"


def plot(summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    presets = list(summary["module_error_m"])
    hz = summary["horizons_s"]
    fig, axes = plt.subplots(1, len(presets), figsize=(3.2 * len(presets), 3.0), sharey=True)
    axes = [axes] if len(presets) == 1 else list(axes)
    series = (
        ("module_error_m", "module (heads)", "C0"),
        ("extrapolation_error_m", "ballistic from its estimate", "C1"),
        ("truth_extrapolation_error_m", "ballistic from truth", "C2"),
        ("hold_present_error_m", "estimate held", "C7"),
    )
    for ax, preset in zip(axes, presets, strict=True):
        for key, label, color in series:
            ys = summary[key][preset]
            pts = [(h, y) for h, y in zip(hz, ys, strict=True) if y is not None]
            if pts:
                ax.plot(*zip(*pts, strict=True), "o-", color=color, label=label)
        ax.set_title(preset)
        ax.set_xlabel("horizon (s)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("median error, visible projectiles (m)")
    axes[-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--agent", default="models/shipped/vision")
    ap.add_argument("--variant", default="vision")
    ap.add_argument("--train-episodes", type=int, default=40)
    ap.add_argument("--eval-episodes", type=int, default=25)
    ap.add_argument("--conditions", default="nominal,wind,lighting,scenery")
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--out", default="results/anticipation")
    args = ap.parse_args()

    subprocess.run(
        ["cargo", "build", "--release", "--locked", "-q", "-p", "visdyn-train", "--bin", "train"],
        cwd=ROOT,
        check=True,
    )
    out = ROOT / args.out
    head_dir = out / "head"
    cmd = [
        str(train_bin()),
        "anticipation",
        "--agent",
        args.agent,
        "--variant",
        args.variant,
        "--train-episodes",
        str(args.train_episodes),
        "--eval-episodes",
        str(args.eval_episodes),
        "--conditions",
        args.conditions,
        "--epochs",
        str(args.epochs),
        "--out",
        str(head_dir),
    ]
    load0 = os.getloadavg()[0]
    t0 = time.monotonic()
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if res.returncode != 0:
        sys.stderr.write(res.stderr[-4000:])
        return res.returncode
    wall = time.monotonic() - t0
    summary = json.loads((head_dir / "summary.json").read_text())
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
    ).stdout.strip()
    summary["bench"] = {
        "command": " ".join(["train", *cmd[1:]]),
        "commit": commit,
        "wall_s": round(wall, 1),
        "load_1m": [round(load0, 2), round(os.getloadavg()[0], 2)],
        "cpus": os.cpu_count(),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    plot(summary, out / "errors.png")
    line = {
        k: summary[k]
        for k in (
            "horizons_s",
            "module_error_m",
            "extrapolation_error_m",
            "truth_extrapolation_error_m",
            "hold_present_error_m",
            "token_nmse_module",
            "token_nmse_copy",
        )
    }
    line["load_1m_start"], line["load_1m_end"] = summary["bench"]["load_1m"]
    print(json.dumps(line))
    return 0


if __name__ == "__main__":
    sys.exit(main())
