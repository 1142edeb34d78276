"""scripts/compose_agent.py: a phase-1 policy beside another agent's phase-2
module, only when the module predicts that policy's token space."""

import hashlib
import shutil
import sys

import pytest
from conftest import ROOT

sys.path.insert(0, str(ROOT / "scripts"))
import compose_agent  # noqa: E402

SHIPPED = ROOT / "models" / "shipped"


def _digests(d):
    return {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in d.glob("*.safetensors")}


def test_the_privileged_policy_and_the_vision_module_compose_into_the_vision_agent(tmp_path):
    # the shipped vision agent is exactly its frozen policy plus its module
    out = tmp_path / "agent"
    compose_agent.compose(SHIPPED / "privileged", SHIPPED / "vision", out)
    assert _digests(out) == _digests(SHIPPED / "vision")
    assert {f.name for f in out.glob("*.json")} == {
        f.name for f in (SHIPPED / "vision").glob("*.json")
    }
    assert "privileged" in (out / "COMPOSED.txt").read_text()


def test_a_policy_with_another_privileged_mlp_is_refused_naming_it(tmp_path):
    # B3's policy has a privileged MLP of its own: another token space
    with pytest.raises(SystemExit, match=r"privileged MLP differs \(privileged\.mlp"):
        compose_agent.compose(SHIPPED / "b3", SHIPPED / "vision", tmp_path / "x")
    assert not (tmp_path / "x").exists()
    # a module folder without its encoder copy is refused too
    module = tmp_path / "module"
    shutil.copytree(SHIPPED / "vision", module)
    (module / "dynamics_encoder.safetensors").unlink()
    with pytest.raises(SystemExit, match="dynamics_encoder"):
        compose_agent.compose(SHIPPED / "privileged", module, tmp_path / "y")
