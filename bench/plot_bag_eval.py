"""Plots of a `bag_eval` run: dynamics error over time per row, and the
replayed vs recorded actions. Usage: python bench/plot_bag_eval.py <out_dir>
(reads <out_dir>/frames.csv, writes <out_dir>/dynamics_error.png and
<out_dir>/actions.png)."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def load(path: Path) -> dict[str, list[float]]:
    with path.open() as f:
        rows = list(csv.DictReader(f))
    cols: dict[str, list[float]] = {k: [] for k in rows[0]} if rows else {}
    for r in rows:
        for k, v in r.items():
            cols[k].append(float(v) if v != "" else float("nan"))
    return cols


def main(out: Path) -> None:
    cols = load(out / "frames.csv")
    if not cols:
        raise SystemExit(f"{out}/frames.csv has no frames")
    t0 = cols["stamp_nanos"][0]
    t = [(x - t0) * 1e-9 for x in cols["stamp_nanos"]]
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for k in cols:
        if k.endswith("_position_error_m"):
            ax.plot(t, cols[k], label=k.removesuffix("_position_error_m"))
    ax.set_xlabel("bag time (s)")
    ax.set_ylabel("relative position error (m)")
    ax.set_title("dynamics estimate vs recorded privileged truth")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "dynamics_error.png", dpi=100)
    fig, axes = plt.subplots(4, 1, figsize=(8, 7), sharex=True)
    for i, k in enumerate(["vx", "vy", "vz"]):
        axes[i].plot(t, cols[f"recorded_{k}_mps"], label="recorded")
        axes[i].plot(t, cols[f"replayed_{k}_mps"], "--", label="replayed")
        axes[i].set_ylabel(f"{k} (m/s)")
    axes[0].legend(fontsize=8)
    axes[3].plot(t, cols["action_l2_mps"], color="k")
    axes[3].set_ylabel("L2 (m/s)")
    axes[3].set_xlabel("bag time (s)")
    fig.suptitle("policy: replayed vs recorded velocity targets")
    fig.tight_layout()
    fig.savefig(out / "actions.png", dpi=100)
    print(f"wrote {out / 'dynamics_error.png'} and {out / 'actions.png'}")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "bag_eval_out"))
