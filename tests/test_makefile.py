"""A bare `make` prints the help and starts nothing (issue 21: backticks in
the help text's double quotes used to run `make demo`)."""

import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(shutil.which("make") is None, reason="no make")
def test_a_bare_make_prints_the_help_quickly_and_runs_nothing():
    # As a user types it: not a sub-make of `make test` (which would print
    # "Entering directory" lines and pass its flags on).
    env = {k: v for k, v in os.environ.items() if k not in ("MAKEFLAGS", "MFLAGS", "MAKELEVEL")}
    t0 = time.monotonic()
    proc = subprocess.Popen(
        ["make"],
        cwd=ROOT,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,  # on a timeout the whole group goes
    )
    try:
        out, _ = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        pytest.fail(f"`make` still ran after 20 s (it started something):\n{out[-2000:]}")
    elapsed = time.monotonic() - t0
    assert proc.returncode == 0, out
    assert elapsed < 10.0, f"`make` took {elapsed:.1f} s"
    lines = out.splitlines()
    # every line is a help line `make <target> ...`, nothing else printed
    assert lines and all(re.match(r"make [a-z0-9-]+ ", ln) for ln in lines), out
    targets = {ln.split()[1] for ln in lines}
    assert {"demo", "test", "bench-demo"} <= targets, targets
    bench_demo = next(ln for ln in lines if ln.startswith("make bench-demo "))
    assert "wall time of 'make demo'" in bench_demo, bench_demo


def test_no_help_line_has_a_shell_substitution():
    text = (ROOT / "Makefile").read_text()
    echoes = [ln for ln in text.splitlines() if ln.strip().startswith("@echo")]
    assert echoes
    for ln in echoes:
        assert "`" not in ln and "$(" not in ln.replace("$$(", ""), ln
