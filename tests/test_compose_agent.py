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
# the RMA agent (the shipped privileged policy, frozen, with its module): the
# warm start of the shipped vision agent's module
RMA = SHIPPED / "rma"


def _digests(d):
    return {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in d.glob("*.safetensors")}


def test_the_privileged_policy_and_the_rma_module_compose_into_the_rma_agent(tmp_path):
    # the RMA agent is exactly its frozen policy plus its module
    out = tmp_path / "agent"
    compose_agent.compose(SHIPPED / "privileged", RMA, out)
    assert _digests(out) == _digests(RMA)
    # the models' files; where a trained agent's weights came from
    # (provenance.json) is not composed: COMPOSED.txt names the two folders
    models = {f.name for f in RMA.glob("*.json")} - {"provenance.json"}
    assert {f.name for f in out.glob("*.json")} == models
    assert "privileged" in (out / "COMPOSED.txt").read_text()


def test_the_shipped_vision_agent_keeps_the_privileged_policys_token_space(tmp_path):
    # its policy was fine-tuned on noisy tokens with the patch encoder and the
    # privileged MLP frozen: the module predicts the privileged policy's tokens
    out = tmp_path / "agent"
    compose_agent.compose(SHIPPED / "vision", SHIPPED / "vision", out)
    assert _digests(out) == _digests(SHIPPED / "vision")
    compose_agent.compose(SHIPPED / "privileged", SHIPPED / "vision", tmp_path / "p")
    shipped, privileged = _digests(SHIPPED / "vision"), _digests(SHIPPED / "privileged")
    assert shipped["encoder.safetensors"] == privileged["encoder.safetensors"]
    assert shipped["policy.safetensors"] != privileged["policy.safetensors"]


def test_a_policy_with_another_privileged_mlp_is_refused_naming_it(tmp_path):
    # B3's policy has a privileged MLP of its own: another token space
    with pytest.raises(SystemExit, match=r"privileged MLP differs \(privileged\.mlp"):
        compose_agent.compose(SHIPPED / "b3", SHIPPED / "vision", tmp_path / "x")
    assert not (tmp_path / "x").exists()
    # a module folder without its encoder copy is refused too
    module = tmp_path / "module"
    shutil.copytree(RMA, module)
    (module / "dynamics_encoder.safetensors").unlink()
    with pytest.raises(SystemExit, match="dynamics_encoder"):
        compose_agent.compose(SHIPPED / "privileged", module, tmp_path / "y")
