"""scripts/ship_model.sh: an agent folder gets the checkpoint's weights, the
run's files and the trainer's provenance.json (with "shipped" added); a
checkpoint without provenance is refused, nothing copied."""

import json
import subprocess

from conftest import ROOT

SHIP = ROOT / "scripts" / "ship_model.sh"


def make_run(tmp_path, provenance: bool):
    run = tmp_path / "runs" / "r"
    ck = run / "checkpoints" / "iter-000004"
    ck.mkdir(parents=True)
    (run / "checkpoints" / "latest").write_text("iter-000004")
    for f in ("policy.safetensors", "policy.json", "encoder.safetensors", "encoder.json"):
        (ck / f).write_bytes(b"weights of " + f.encode())
    (run / "config.toml").write_text('[run]\nname = "r"\n')
    (run / "metrics.csv").write_text("iteration\n1\n")
    if provenance:
        (ck / "provenance.json").write_text(
            json.dumps(
                {
                    "format": "visdyn-train/provenance",
                    "version": 1,
                    "phase": "phase1",
                    "run": str(run),
                    "checkpoint": "iter-000004",
                    "seed": 3,
                    "imitation_iterations": 2,
                    "ppo_iterations": 2,
                    "env_steps": 128,
                }
            )
        )
    return run, ck


def test_the_agent_folder_carries_the_trainers_provenance(tmp_path):
    run, ck = make_run(tmp_path, provenance=True)
    dest = tmp_path / "agent"
    subprocess.run(["bash", str(SHIP), str(run), str(dest)], check=True, capture_output=True)
    p = json.loads((dest / "provenance.json").read_text())
    assert (p["imitation_iterations"], p["ppo_iterations"], p["env_steps"]) == (2, 2, 128)
    assert p["shipped"] == {"checkpoint_dir": str(ck)}
    assert (dest / "policy.safetensors").read_bytes() == b"weights of policy.safetensors"
    assert (dest / "phase1_config.toml").exists()


def test_a_checkpoint_without_provenance_is_refused(tmp_path):
    run, _ = make_run(tmp_path, provenance=False)
    dest = tmp_path / "agent"
    proc = subprocess.run(["bash", str(SHIP), str(run), str(dest)], capture_output=True, text=True)
    assert proc.returncode == 2
    assert "no provenance.json" in proc.stderr
    assert not (dest / "policy.safetensors").exists()
