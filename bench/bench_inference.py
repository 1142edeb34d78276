"""bench-inference: Rust (tch) vs PyTorch eager on the same models, weights and inputs.

Batch 1, CPU, 2 threads on both sides. Measures

* one control step of the default stack: patch encoder on the new 64x64 frame,
  dynamics module over the last N = 4 frames' tokens and actions, policy (``full``) on
  the current image tokens + the predicted tokens + the previous action;
* the same step on the frozen ViT pretrained here (``vit_*``: models/shipped/encoder's
  architecture, 96 wide, 4 layers, patch 8 at 64 px, random weights; the module and
  the policy take 96-wide tokens);
* DINOv2 ViT-S/14 at 224 px (random weights of the real architecture, HF layout).

Both sides load the same checkpoints (written here by models/parity/gen_parity.py's
reference modules) and the same inputs; Rust writes its outputs and the max |diff|
against PyTorch is reported. Repetitions alternate Rust and PyTorch (order flipped
each time); each figure is the median over repetitions of that repetition's p50 / p99.
ratio = Rust time / PyTorch time (< 1: Rust is faster).

Prints human-readable lines, then ONE JSON line, also written to
bench/results/inference.json. Run: ``make bench-inference`` or, in
``source scripts/env.sh``, ``python bench/bench_inference.py [--reps 5]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "models" / "parity"))
import gen_parity as ref  # noqa: E402

RESULTS = ROOT / "bench" / "results" / "inference.json"
THREADS = 2


def percentile(samples: list[float], q: float) -> float:
    s = sorted(samples)
    k = (len(s) - 1) * q
    lo, hi = int(k), min(int(k) + 1, len(s) - 1)
    return s[lo] + (s[hi] - s[lo]) * (k - lo)


def time_ms(fn, warmup: int, iters: int) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) * 1e3)
    return out


def write_models(d: Path, with_dinov2: bool):
    """Default-config models with seeded random weights, and the inputs."""
    torch.manual_seed(0)
    models = {}
    for name, kind, config in (
        ("patch_encoder", "patch_encoder", ref.patch_encoder_config()),
        ("dynamics", "dynamics", ref.dynamics_config()),
        ("policy_full", "policy", ref.policy_config()),
    ):
        m = ref.build(kind, config)
        ref.save_checkpoint(d, name, kind, config, m)
        models[name] = m
    vit = ref.vit_dino_config()
    for name, kind, config in (
        ("vit_encoder", "dinov2", vit),
        ("vit_dynamics", "dynamics", ref.dynamics_config(image_dim=vit["hidden_size"])),
        ("vit_policy_full", "policy", ref.policy_config(image_dim=vit["hidden_size"])),
    ):
        m = ref.hf_dinov2(config) if kind == "dinov2" else ref.build(kind, config)
        ref.save_checkpoint(d, name, kind, config, m)
        models[name] = (config, m) if kind == "dinov2" else m
    if with_dinov2:
        torch.manual_seed(1)
        c = ref.dinov2_config()
        m = ref.hf_dinov2(c)
        ref.save_checkpoint(d, "dinov2_vits14", "dinov2", c, m)
        models["dinov2"] = (c, m)
    g = torch.Generator().manual_seed(2)
    n = ref.dynamics_config()["history_frames"]
    inputs = {
        "image": torch.rand(1, 3, 64, 64, generator=g),
        # the previous N-1 frames' tokens (kept by the node between steps)
        "history": torch.randn(1, n - 1, 64, 64, generator=g),
        "actions": torch.randn(1, n, 3, generator=g),
        "image224": torch.rand(1, 3, 224, 224, generator=g),
        "vit_history": torch.randn(1, n - 1, 64, vit["hidden_size"], generator=g),
    }
    save_file(inputs, str(d / "inputs.safetensors"))
    return models, inputs


def pytorch_side(models, inputs, iters: int, dinov2_iters: int, warmup: int):
    enc, dyn, pol = models["patch_encoder"], models["dynamics"], models["policy_full"]
    image, history, actions = inputs["image"], inputs["history"], inputs["actions"]

    def step():
        prev_action = actions[:, -1]
        tokens = enc(image)  # (1, tokens, dim)
        current = tokens[:, None]
        pred, _, mask = dyn(torch.cat([history, current], 1), actions)
        return pol(prev_action, current, pred, mask), pred

    (vc, venc), vdyn, vpol = (
        models["vit_encoder"],
        models["vit_dynamics"],
        models["vit_policy_full"],
    )
    vhist = inputs["vit_history"]

    def vit_step():
        prev_action = actions[:, -1]
        current = ref.dinov2_patch_tokens(vc, venc, image)[:, None]
        pred, _, mask = vdyn(torch.cat([vhist, current], 1), actions)
        return vpol(prev_action, current, pred, mask), pred

    with torch.no_grad():
        res = {"default_step_ms": time_ms(step, warmup, iters)}
        res["vit_step_ms"] = time_ms(vit_step, warmup, iters)
        (mean, _, value), pred = step()
        outs = {"mean": mean, "value": value, "predicted_tokens": pred}
        (vmean, _, vvalue), vpred = vit_step()
        outs.update({"vit_mean": vmean, "vit_value": vvalue, "vit_predicted_tokens": vpred})
        if dinov2_iters:
            c, m = models["dinov2"]
            img = inputs["image224"]
            res["dinov2_224_ms"] = time_ms(
                lambda: ref.dinov2_patch_tokens(c, m, img), 2, dinov2_iters
            )
            outs["dinov2_patch_tokens"] = ref.dinov2_patch_tokens(c, m, img)
    return res, outs


def rust_side(binary: Path, d: Path, iters: int, dinov2_iters: int, warmup: int, outputs: Path):
    cmd = [str(binary), "--dir", str(d), "--iters", str(iters), "--warmup", str(warmup)]
    cmd += ["--dinov2-iters", str(dinov2_iters), "--threads", str(THREADS)]
    cmd += ["--outputs", str(outputs)]
    # no LD_LIBRARY_PATH needed: the binary carries an rpath to the venv's torch/lib
    env = {k: v for k, v in os.environ.items() if k != "LD_LIBRARY_PATH"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"bench_inference (Rust) failed:\n{proc.stdout}\n{proc.stderr}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def build_rust() -> Path:
    cmd = ["cargo", "build", "--release", "--locked", "-p", "visdyn-models"]
    cmd += ["--bin", "bench_inference", "--message-format=json"]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise SystemExit(f"cargo build failed:\n{proc.stderr[-4000:]}")
    for line in proc.stdout.splitlines():
        msg = json.loads(line)
        if msg.get("reason") == "compiler-artifact" and msg.get("executable"):
            if msg["target"]["name"] == "bench_inference":
                return Path(msg["executable"])
    raise SystemExit("cargo did not report the bench_inference executable")


def summary(per_rep: list[list[float]]) -> dict:
    return {
        "p50_ms": statistics.median(percentile(s, 0.5) for s in per_rep),
        "p99_ms": statistics.median(percentile(s, 0.99) for s in per_rep),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=5, help="alternating repetitions")
    ap.add_argument("--iters", type=int, default=300, help="timed control steps per rep")
    ap.add_argument("--dinov2-iters", type=int, default=10, help="timed DINOv2 runs per rep")
    ap.add_argument("--warmup", type=int, default=20)
    args = ap.parse_args(argv)
    t_start = time.time()
    load_start = os.getloadavg()
    torch.set_num_threads(THREADS)
    print("building the Rust side (cargo build --release) ...", flush=True)
    binary = build_rust()
    samples = {"rust": {}, "pytorch": {}}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        models, inputs = write_models(d, with_dinov2=args.dinov2_iters > 0)
        rust_out = d / "rust_outputs.safetensors"
        py_outs = None
        for rep in range(args.reps):
            order = ("rust", "pytorch") if rep % 2 == 0 else ("pytorch", "rust")
            for side in order:
                if side == "rust":
                    res = rust_side(binary, d, args.iters, args.dinov2_iters, args.warmup, rust_out)
                else:
                    res, py_outs = pytorch_side(
                        models, inputs, args.iters, args.dinov2_iters, args.warmup
                    )
                for k, v in res.items():
                    samples[side].setdefault(k, []).append(v)
            r = percentile(samples["rust"]["default_step_ms"][-1], 0.5)
            p = percentile(samples["pytorch"]["default_step_ms"][-1], 0.5)
            print(
                f"rep {rep + 1}/{args.reps}: default step p50 rust {r:.3f} ms, pytorch {p:.3f} ms"
            )
        rust_outs = load_file(str(rust_out))
    diffs = {k: ref.max_diff(rust_outs[k], v) for k, v in py_outs.items()}

    rs, ps = samples["rust"], samples["pytorch"]
    r_def, p_def = summary(rs["default_step_ms"]), summary(ps["default_step_ms"])
    r_unc = summary(rs["default_step_unchecked_ms"])
    ratios = [
        percentile(a, 0.5) / percentile(b, 0.5)
        for a, b in zip(rs["default_step_ms"], ps["default_step_ms"], strict=True)
    ]
    result = {
        "default_p50_ms": round(r_def["p50_ms"], 4),
        "default_p99_ms": round(r_def["p99_ms"], 4),
        "ratio_vs_pytorch": round(statistics.median(ratios), 4),
        "pytorch_default_p50_ms": round(p_def["p50_ms"], 4),
        "pytorch_default_p99_ms": round(p_def["p99_ms"], 4),
        "default_unchecked_p50_ms": round(r_unc["p50_ms"], 4),
    }
    r_vit, p_vit = summary(rs["vit_step_ms"]), summary(ps["vit_step_ms"])
    v_ratios = [
        percentile(a, 0.5) / percentile(b, 0.5)
        for a, b in zip(rs["vit_step_ms"], ps["vit_step_ms"], strict=True)
    ]
    result.update(
        {
            "vit_p50_ms": round(r_vit["p50_ms"], 4),
            "vit_p99_ms": round(r_vit["p99_ms"], 4),
            "pytorch_vit_p50_ms": round(p_vit["p50_ms"], 4),
            "vit_ratio_vs_pytorch": round(statistics.median(v_ratios), 4),
        }
    )
    if args.dinov2_iters:
        r_dino, p_dino = summary(rs["dinov2_224_ms"]), summary(ps["dinov2_224_ms"])
        d_ratios = [
            percentile(a, 0.5) / percentile(b, 0.5)
            for a, b in zip(rs["dinov2_224_ms"], ps["dinov2_224_ms"], strict=True)
        ]
        result.update(
            {
                "dinov2_224_p50_ms": round(r_dino["p50_ms"], 3),
                "dinov2_224_p99_ms": round(r_dino["p99_ms"], 3),
                "pytorch_dinov2_224_p50_ms": round(p_dino["p50_ms"], 3),
                "dinov2_ratio_vs_pytorch": round(statistics.median(d_ratios), 4),
            }
        )
    result.update(
        {
            "max_abs_diff_vs_pytorch": max(diffs.values()),
            "control_period_ms": round(1000 / 30, 3),
            "reps": args.reps,
            "iters_per_rep": args.iters,
            "dinov2_iters_per_rep": args.dinov2_iters,
            "threads": THREADS,
            "batch": 1,
            "device": "cpu",
            "cpu_count": os.cpu_count(),
            "load_avg_1m_start": round(load_start[0], 2),
            "load_avg_1m_end": round(os.getloadavg()[0], 2),
            "torch": torch.__version__,
            "machine": platform.machine(),
            "config": {
                "patch_encoder": ref.patch_encoder_config(),
                "dynamics": ref.dynamics_config(),
                "policy": ref.policy_config(),
                "dinov2": ref.dinov2_config(),
                "vit": ref.vit_dino_config(),
            },
            "wall_s": round(time.time() - t_start, 1),
        }
    )
    print()
    print(
        f"default step (encoder + dynamics + policy), batch 1, {THREADS} threads:\n"
        f"  rust    p50 {result['default_p50_ms']:.3f} ms  p99 {result['default_p99_ms']:.3f} ms"
        f"  (unchecked inputs: p50 {result['default_unchecked_p50_ms']:.3f} ms)\n"
        f"  pytorch p50 {result['pytorch_default_p50_ms']:.3f} ms"
        f"  p99 {result['pytorch_default_p99_ms']:.3f} ms\n"
        f"  ratio rust/pytorch {result['ratio_vs_pytorch']:.3f}"
        f" (control period {result['control_period_ms']} ms)"
    )
    print(
        f"the same step on the pretrained ViT (96 x 4, patch 8):\n"
        f"  rust    p50 {result['vit_p50_ms']:.3f} ms  p99 {result['vit_p99_ms']:.3f} ms\n"
        f"  pytorch p50 {result['pytorch_vit_p50_ms']:.3f} ms\n"
        f"  ratio rust/pytorch {result['vit_ratio_vs_pytorch']:.3f}"
    )
    if args.dinov2_iters:
        print(
            f"DINOv2 ViT-S/14 at 224 px: rust p50 {result['dinov2_224_p50_ms']:.1f} ms,"
            f" pytorch p50 {result['pytorch_dinov2_224_p50_ms']:.1f} ms,"
            f" ratio {result['dinov2_ratio_vs_pytorch']:.3f}"
        )
    print(f"outputs: max |rust - pytorch| = {result['max_abs_diff_vs_pytorch']:.2e}")
    print(
        f"load average {result['load_avg_1m_start']} -> {result['load_avg_1m_end']}"
        f" on {result['cpu_count']} cores; {result['wall_s']} s"
    )
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    line = json.dumps(result, sort_keys=True)
    RESULTS.write_text(line + "\n")
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
