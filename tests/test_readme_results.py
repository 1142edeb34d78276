"""scripts/readme_results.py: the README's results block is generated from
results/eval*, and --check catches a README that no longer matches them."""

from __future__ import annotations

import subprocess
import sys

from conftest import ROOT

SCRIPT = ROOT / "scripts" / "readme_results.py"


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=60
    )


def test_the_committed_readme_is_current():
    r = run("--check")
    assert r.returncode == 0, r.stderr


def test_a_stale_readme_fails_the_check_naming_the_line_and_is_regenerated(tmp_path):
    readme = tmp_path / "README.md"
    real = (ROOT / "README.md").read_text()
    # the vision-only row's nominal cell, edited by hand
    cell = "| vision-only (policy + dynamics module) | 64% [58%-71%]"
    assert real.count(cell) == 1
    readme.write_text(real.replace(cell, cell.replace("64%", "70%")))
    r = run("--check", "--readme", str(readme))
    assert r.returncode == 1
    line = 1 + real[: real.index(cell)].count("\n")
    assert f"line {line}:" in r.stderr and "70% [58%-71%]" in r.stderr, r.stderr
    assert "64% [58%-71%]" in r.stderr, r.stderr
    # without --check it rewrites the block only; then the copy is the real README
    r = run("--readme", str(readme))
    assert r.returncode == 0, r.stderr
    assert readme.read_text() == real
    assert run("--check", "--readme", str(readme)).returncode == 0


def test_a_readme_without_the_markers_is_refused(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("# visdyn\n\nno results block\n")
    r = run("--check", "--readme", str(readme))
    assert r.returncode == 2
    assert "<!-- results:start -->" in r.stderr, r.stderr
    assert readme.read_text() == "# visdyn\n\nno results block\n"
