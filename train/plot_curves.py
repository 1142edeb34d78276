"""Learning curves of a training run: ``python train/plot_curves.py runs/NAME``
writes ``runs/NAME/curves.png`` from metrics.csv and eval.csv (``train plot``
runs this); for an encoder run (``train encoder``: a metrics.csv with
``dino_loss``), the losses, the teacher's entropy and feature spread, the
schedules and the gate probe of probe.csv."""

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
                try:
                    x = float(v) if v not in ("", None) else float("nan")
                except ValueError:  # a text column (condition, outcome)
                    x = float("nan")
                cols.setdefault(k, []).append(x)
    return cols


def encoder_curves(run: Path, m: dict[str, list[float]], out: Path) -> None:
    """The curves of a self-supervised encoder run (train/src/pretrain.rs)."""
    step = m["step"]
    kl = [d - h for d, h in zip(m["dino_loss"], m["teacher_entropy"], strict=True)]
    p = read(run / "probe.csv")
    fig, ax = plt.subplots(2, 3, figsize=(13, 7))
    ax[0, 0].plot(step, m["loss"], lw=0.6, label="total")
    ax[0, 0].plot(step, m["dino_loss"], lw=0.6, label="DINO (CLS)")
    ax[0, 0].plot(step, m["ibot_loss"], lw=0.6, label="iBOT (masked patches)")
    ax[0, 0].set_title("losses (cross-entropy)", fontsize=10)
    ax[0, 0].legend(fontsize=7)
    ax[0, 1].plot(step, kl, lw=0.6)
    ax[0, 1].set_title("DINO loss - teacher entropy (the distillation KL)", fontsize=10)
    ax[0, 2].plot(step, m["teacher_entropy"], lw=0.6)
    ax[0, 2].set_title("teacher entropy (nats; collapse: 0 or ln out_dim)", fontsize=10)
    ax[1, 0].plot(step, m["feature_std"], lw=0.6)
    ax[1, 0].set_title("spread of the L2-normed teacher CLS features", fontsize=10)
    ax[1, 1].plot(step, m["lr"], lw=0.8, label="learning rate")
    ax[1, 1].set_title("learning rate", fontsize=10)
    if p:
        ax[1, 2].plot(p["step"], p["gate_bearing_err_deg"], "o-", ms=3)
    ax[1, 2].set_title("gate probe (nominal test frames): bearing error, deg", fontsize=10)
    for a in ax.flat:
        a.set_xlabel("steps")
        a.grid(alpha=0.3)
    fig.suptitle(f"{run.name}")
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    print(f"wrote {out}")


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
    if "dino_loss" in m:
        encoder_curves(args.run, m, args.out or args.run / "curves.png")
        return 0
    step = m["global_step"]
    nan = [float("nan")] * len(step)
    fig, ax = plt.subplots(2, 3, figsize=(13, 7))
    # a fine-tune (no imitation iterations, a KL to its start): that KL where
    # the imitation loss would be
    im_loss = m.get("losses/imitation_loss", nan)
    kl = m.get("losses/kl_ref", nan)
    finetune = all(x != x for x in im_loss) and any(x == x for x in kl)
    panels = [
        ("charts/episodic_return", "episodic return"),
        ("charts/success_rate", "success rate (eval: also hit and crash rates)"),
        (None, "projectile hits per episode"),
        ("losses/kl_ref", "KL(pi || start policy)")
        if finetune
        else ("losses/imitation_loss", "imitation: squared error to the expert (m/s)^2"),
        ("losses/value_loss", "value loss"),
        ("losses/entropy", "policy entropy"),
    ]
    for a, (key, title) in zip(ax.flat, panels, strict=True):
        if key is not None:
            a.plot(step, m.get(key, nan), lw=0.8, label="train")
        a.set_title(title, fontsize=10)
        a.set_xlabel("env steps")
        a.grid(alpha=0.3)
    # training episodes' hits, averaged per iteration's worth of episodes
    eps = read(args.run / "episodes.csv")
    if eps and eps.get("hits"):
        k = 20
        xs, ys = eps["global_step"], eps["hits"]
        sm = [
            sum(ys[max(0, i - k + 1) : i + 1]) / len(ys[max(0, i - k + 1) : i + 1])
            for i in range(len(ys))
        ]
        ax[0, 2].plot(xs, sm, lw=0.8, label=f"train (last {k} episodes)")
    if e:
        ax[0, 0].plot(e["global_step"], e["return_mean"], "o-", ms=3, label="eval (mean action)")
        ax[0, 1].plot(e["global_step"], e["success_rate"], "o-", ms=3, label="eval (mean action)")
        ax[0, 1].set_ylim(-0.05, 1.05)
        for key, style in (("hit_rate", "s--"), ("crash_rate", "x:")):
            if key in e:
                ax[0, 1].plot(e["global_step"], e[key], style, ms=3, label=f"eval {key}")
        if "hits_mean" in e:
            ax[0, 2].plot(e["global_step"], e["hits_mean"], "o-", ms=3, label="eval (mean action)")
    # the imitation (DAgger) -> PPO switch
    beta = m.get("charts/expert_beta", [])
    im = [s for s, b in zip(step, m.get("losses/imitation_loss", nan), strict=False) if b == b]
    if im and beta:
        for a in ax.flat:
            a.axvline(max(im), color="grey", ls="--", lw=0.8)
        ax[0, 1].text(max(im), 0.02, " PPO from here", fontsize=7, color="grey")
    # the fine-tune's value warm-up: the actor joins where its lr first rises
    frac = m.get("charts/actor_lr_frac", [])
    joined = [x for x, f in zip(step, frac, strict=False) if f == f and f > 0]
    if finetune and joined:
        for a in ax.flat:
            a.axvline(min(joined), color="grey", ls=":", lw=0.8)
        ax[0, 1].text(min(joined), 0.02, " actor trains", fontsize=7, color="grey")
    for a in (ax[0, 0], ax[0, 1], ax[0, 2]):
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7)
    fig.suptitle(f"{args.run.name}")
    fig.tight_layout()
    out = args.out or args.run / "curves.png"
    fig.savefig(out, dpi=90)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
