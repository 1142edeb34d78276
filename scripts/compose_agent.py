"""A vision-only agent folder from a phase-1 policy and another agent's phase-2
module, for a policy whose token space is the module's (phase 1 with
``model.freeze = ["encoder", "privileged"]`` and ``init_from`` the module's
policy: docs/training.md, "Checking a policy against a module").

    python scripts/compose_agent.py POLICY_CHECKPOINT MODULE_AGENT OUT
    python scripts/compose_agent.py \\
        runs/phase1_privileged_tolerant1c/checkpoints/imitation-final \\
        models/shipped/rma runs/agents/tolerant1c_rma_module

Copies ``policy.*`` and ``encoder.*`` from POLICY_CHECKPOINT and
``dynamics.*`` / ``dynamics_encoder.*`` (and the module's anticipation heads
``anticipation.*``, when it has them: they read its decoder) from
MODULE_AGENT into OUT, after
checking that the module predicts this policy's tokens: the privileged MLP
(``privileged.*`` of policy.safetensors) is bit-identical in both, else it
is refused, naming the tensors that differ. (The module reads images through
its own ``dynamics_encoder.*``, a copy of its policy's encoder when it used
that one; the policy's image tokens come from its own ``encoder.*``.)
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from safetensors.numpy import load_file


def _differs(a: Path, b: Path, prefix: str = "") -> list[str]:
    ta, tb = load_file(str(a)), load_file(str(b))
    names = sorted(k for k in set(ta) | set(tb) if k.startswith(prefix))
    return [
        k
        for k in names
        if k not in ta
        or k not in tb
        or ta[k].shape != tb[k].shape
        or ta[k].dtype != tb[k].dtype
        or ta[k].tobytes() != tb[k].tobytes()
    ]


def compose(policy: Path, module: Path, out: Path) -> None:
    for f in (policy / "policy.safetensors", module / "dynamics.safetensors"):
        if not f.is_file():
            raise SystemExit(f"compose_agent: no {f}")
    bad = _differs(policy / "policy.safetensors", module / "policy.safetensors", "privileged.")
    if bad:
        raise SystemExit(
            f"compose_agent: the privileged MLP differs ({', '.join(bad)}): "
            f"{module}'s module predicts another token space than {policy}'s"
        )
    if not (module / "dynamics_encoder.safetensors").exists():
        raise SystemExit(f"compose_agent: no {module / 'dynamics_encoder.safetensors'}")
    out.mkdir(parents=True, exist_ok=True)
    for src, parts in (
        (policy, ("policy", "encoder")),
        (module, ("dynamics", "dynamics_encoder", "anticipation")),
    ):
        for part in parts:
            for ext in ("json", "safetensors"):
                f = src / f"{part}.{ext}"
                if f.exists():
                    shutil.copy2(f, out / f.name)
    (out / "COMPOSED.txt").write_text(f"policy: {policy}\nmodule: {module}\n")
    print(f"compose_agent: {policy} + {module} -> {out}")


if __name__ == "__main__":
    if len(sys.argv) != 4:
        raise SystemExit(__doc__)
    compose(Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3]))
