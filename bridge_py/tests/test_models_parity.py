"""The committed model fixtures are what the PyTorch reference generates today.

Runs ``models/parity/gen_parity.py --verify``: regenerates every fixture (weights,
inputs, outputs of each model and policy variant; DINOv2 through HF transformers) into
a temp dir and compares with models/tests/fixtures/, and re-runs the committed
checkpoints on their committed inputs. The Rust side is checked by
``cargo test -p visdyn-models``.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
GEN = ROOT / "models" / "parity" / "gen_parity.py"

pytest.importorskip("transformers")


@pytest.mark.slow
def test_committed_model_fixtures_match_the_pytorch_reference():
    proc = subprocess.run(
        [sys.executable, str(GEN), "--verify"], capture_output=True, text=True, timeout=300
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    ok = [line for line in proc.stdout.splitlines() if line.endswith(" ok")]
    # every model, variant and case compared (see models/tests/parity.rs)
    assert len(ok) >= 40, proc.stdout


def test_reference_modules_have_the_rust_parameter_counts():
    sys.path.insert(0, str(GEN.parent))
    import gen_parity as ref

    def n(m):
        return sum(t.numel() for t in m.state_dict().values())

    # the same numbers as models/tests/checkpoints.rs
    assert n(ref.PatchEncoder(ref.patch_encoder_config())) == 37_952
    counts = {v: n(ref.Policy(ref.policy_config(variant=v))) for v in ref.VARIANTS}
    assert counts == {
        "full": 109_959,
        "b1_current_image": 105_159,
        "b2_image_history": 105_351,
        "b3_no_image": 105_735,
    }
    assert n(ref.Dynamics(ref.dynamics_config())) == 243_137
