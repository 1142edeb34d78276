"""Learning curves of a training run: ``python train/plot_curves.py runs/NAME``
writes ``runs/NAME/curves.png`` from metrics.csv and eval.csv (``train plot``
runs this)."""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def read(path: Path) -> dict[str, list[float]]:
    cols: dict[str, list[float]] = {}
    if not path.exists():
        return cols
    with path.open() as f:
        for row in csv.DictReader(f):
            for k, v in row.items():
                cols.setdefault(k, []).append(float(v) if v not in ("", None) else float("nan"))
    return cols


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--out", type=Path, help="default: RUN/curves.png")
    args = ap.parse_args()
    m = read(args.run / "metrics.csv")
    e = read(args.run / "eval.csv")
    if not m:
        print(f"{args.run}/metrics.csv: no rows", file=sys.stderr)
        return 1
    step = m["global_step"]
    fig, ax = plt.subplots(2, 3, figsize=(13, 7))
    panels = [
        ("charts/episodic_return", "training episodic return"),
        ("charts/success_rate", "success rate"),
        ("losses/value_loss", "value loss"),
        ("losses/policy_loss", "policy loss"),
        ("losses/approx_kl", "approx KL"),
        ("losses/explained_variance", "explained variance"),
    ]
    for a, (key, title) in zip(ax.flat, panels, strict=True):
        a.plot(step, m[key], lw=0.8, label="train")
        a.set_title(title)
        a.set_xlabel("env steps")
        a.grid(alpha=0.3)
    if e:
        ax[0, 0].plot(e["global_step"], e["return_mean"], "o-", ms=3, label="eval (mean action)")
        ax[0, 1].plot(e["global_step"], e["success_rate"], "o-", ms=3, label="eval (mean action)")
        ax[0, 1].set_ylim(-0.05, 1.05)
    ax[0, 0].legend()
    ax[0, 1].legend()
    fig.suptitle(f"{args.run.name}")
    fig.tight_layout()
    out = args.out or args.run / "curves.png"
    fig.savefig(out, dpi=90)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
