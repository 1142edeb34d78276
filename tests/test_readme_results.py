"""scripts/readme_results.py: the README's results block is generated from
results/eval*, and --check catches a README that no longer matches them."""

from __future__ import annotations

import csv
import subprocess
import sys

from conftest import ROOT

from visdyn_bridge.evaluation import LABELS

SCRIPT = ROOT / "scripts" / "readme_results.py"


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=60
    )


def test_the_committed_readme_is_current():
    r = run("--check")
    assert r.returncode == 0, r.stderr


def vision_nominal_cell() -> tuple[str, str]:
    """The vision-only row's nominal cell prefix as the README shows it, from
    results/eval/summary.csv, and its gate percentage."""
    with open(ROOT / "results" / "eval" / "summary.csv") as f:
        rows = {(r["variant"], r["condition"]): r for r in csv.DictReader(f)}
    r = rows[("vision", "nominal")]
    pct = lambda k: f"{100 * float(r[k]):.0f}%"  # noqa: E731
    gate = pct("gate_success_rate")
    label = LABELS["vision"]
    return f"| {label} | {gate} [{pct('gate_success_ci_low')}-{pct('gate_success_ci_high')}]", gate


def test_a_stale_readme_fails_the_check_naming_the_line_and_is_regenerated(tmp_path):
    readme = tmp_path / "README.md"
    real = (ROOT / "README.md").read_text()
    # the vision-only row's nominal cell, edited by hand
    cell, gate = vision_nominal_cell()
    assert real.count(cell) == 1, cell
    edited = cell.replace(f"| {gate} [", "| 99% [")
    readme.write_text(real.replace(cell, edited))
    r = run("--check", "--readme", str(readme))
    assert r.returncode == 1
    line = 1 + real[: real.index(cell)].count("\n")
    assert f"line {line}:" in r.stderr and "99% [" in r.stderr, r.stderr
    assert cell[-20:] in r.stderr, r.stderr
    # without --check it rewrites the block only; then the copy is the real README
    r = run("--readme", str(readme))
    assert r.returncode == 0, r.stderr
    assert readme.read_text() == real
    assert run("--check", "--readme", str(readme)).returncode == 0


def test_the_readme_table_says_what_summary_csv_says():
    """Every full-task cell's gate rate, CI, hit and crash rate in the README
    equals results/eval/summary.csv's row (the file a script checks)."""
    readme = (ROOT / "README.md").read_text()
    block = readme.split("<!-- results:start -->")[1].split("<!-- results:end -->")[0]
    table = block.split("(outputs in [results/eval](results/eval))")[1].split("\n\n**")[0]
    with open(ROOT / "results" / "eval" / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert {r["variant"] for r in rows} >= {"expert", "privileged", "vision", "b1", "b2", "b3"}
    # the main table: from its header to the first line that is not a row (the
    # paired and training-seed tables below it repeat the labels)
    all_lines = table.splitlines()
    start = next(i for i, line in enumerate(all_lines) if line.startswith("| variant |"))
    main = []
    for line in all_lines[start:]:
        if not line.startswith("|"):
            break
        main.append(line)
    conditions = [c.strip() for c in main[0].strip("|").split("|")[1:]]
    lines = {line.split("|")[1].strip(): line for line in main}
    pct = lambda x: f"{100 * float(x):.0f}%"  # noqa: E731
    for r in rows:
        cells = [c.strip() for c in lines[LABELS[r["variant"]]].strip("|").split("|")[1:]]
        cell = cells[conditions.index(r["condition"])]
        want = (
            f"{pct(r['gate_success_rate'])} [{pct(r['gate_success_ci_low'])}-"
            f"{pct(r['gate_success_ci_high'])}], hits {pct(r['hit_rate'])},"
            f" crash {pct(r['crash_rate'])}"
        )
        assert cell.startswith(want), (r["variant"], r["condition"], cell, want)
        assert f"({r['completed']}/{r['episodes']} completed)" in cell


def test_a_readme_without_the_markers_is_refused(tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text("# visdyn\n\nno results block\n")
    r = run("--check", "--readme", str(readme))
    assert r.returncode == 2
    assert "<!-- results:start -->" in r.stderr, r.stderr
    assert readme.read_text() == "# visdyn\n\nno results block\n"
