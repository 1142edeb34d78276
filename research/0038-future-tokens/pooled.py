"""The pooled columns of research/0038: futures - control over both training
seeds, paired on the validation seeds, 95% percentile bootstrap resampling
the validation seeds (both seeds' pairs together).

    python research/0038-future-tokens/pooled.py   # reads runs/validation_p16
"""

import json
import random


def load(p):
    return {r["seed"]: r for r in map(json.loads, open(p))}


random.seed(0)
print("preset  gates diff [CI]   hit diff [CI]")
for c in ["nominal", "wind", "lighting", "scenery"]:
    pairs = []
    for s in ["", "_s2"]:
        f = load(f"runs/validation_p16/{c}/{c}-p16_futures{s}.jsonl")
        k = load(f"runs/validation_p16/{c}/{c}-p16_control{s}.jsonl")
        pairs.append([(f[x], k[x]) for x in sorted(set(f) & set(k))])
    seeds = list(range(len(pairs[0])))

    def stat(idx, pairs=pairs):
        g = h = gc = 0
        for pp in pairs:
            for i in idx:
                a, b = pp[i]
                g += a["gates_passed"] - b["gates_passed"]
                gc += a["gate_count"]
                h += (a["hits"] > 0) - (b["hits"] > 0)
        return g / gc * 100, h / (len(idx) * len(pairs)) * 100

    pt = stat(seeds)
    bs = [stat([random.choice(seeds) for _ in seeds]) for _ in range(2000)]
    gs = sorted(b[0] for b in bs)
    hs = sorted(b[1] for b in bs)
    gate = f"{pt[0]:+.1f} [{gs[50]:+.1f}, {gs[1949]:+.1f}]"
    hit = f"{pt[1]:+.1f} [{hs[50]:+.1f}, {hs[1949]:+.1f}]"
    print(f"{c:9s} {gate}   {hit}")
