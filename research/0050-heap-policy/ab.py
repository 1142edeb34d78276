"""research/0050: release builds of the trainer against each other, interleaved
in one run (the order rotates each repetition): bench-ppo's two trainer sides
(from scratch on train/configs/bench_ppo.toml, then the fine-tune on
bench/ppo_finetune.toml from its last checkpoint), env steps/s of the training
loop and update seconds per iteration; medians, and each build's ratio to the
first one named.

  python research/0050-heap-policy/ab.py REPS OUT.json NAME=BINARY NAME=BINARY ...
"""

import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
import bench_ppo  # noqa: E402


def arm(exe: Path, runs: Path, name: str, rep: int) -> dict:
    d = runs / f"{name}{rep}"
    d.mkdir()
    (scratch, _, s_upd), (ft, _, f_upd) = bench_ppo.trainer_sides(exe, d, rep)
    return {"scratch": scratch, "scratch_update_s": s_upd, "ours": ft, "ours_update_s": f_upd}


def main(argv: list[str]) -> None:
    if len(argv) < 4 or any("=" not in a for a in argv[2:]):
        raise SystemExit(__doc__)
    reps, out = int(argv[0]), Path(argv[1])
    exes = dict(a.split("=", 1) for a in argv[2:])
    for name, exe in exes.items():
        if not os.access(exe, os.X_OK):
            raise SystemExit(f"{name}: {exe} is not an executable")
    names = list(exes)
    res = {n: [] for n in names}
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory() as runs:
        for r in range(reps):
            for name in names[r % len(names) :] + names[: r % len(names)]:
                res[name].append(arm(Path(exes[name]), Path(runs), name, r))
                print(r, name, res[name][-1], f"load {os.getloadavg()[0]:.2f}", flush=True)
    med = {n: {k: statistics.median(x[k] for x in v) for k in v[0]} for n, v in res.items()}
    base = med[names[0]]
    summary = {
        "ratio_vs_" + names[0]: {
            n: {k: round(med[n][k] / base[k], 3) for k in ("scratch", "ours")} for n in names[1:]
        },
        "medians": med,
        "runs": res,
        "binaries": exes,
        "reps": reps,
        "load_start": [round(x, 2) for x in load0],
        "load_end": [round(x, 2) for x in os.getloadavg()],
        "date": time.strftime("%Y-%m-%d %H:%M"),
    }
    out.write_text(json.dumps(summary, indent=1))
    print(json.dumps({k: v for k, v in summary.items() if k != "runs"}))


if __name__ == "__main__":
    main(sys.argv[1:])
