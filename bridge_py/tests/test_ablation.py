"""visdyn_bridge.ablation: summaries of train evaluate --oracle / --hide runs."""

import json

import pytest

from visdyn_bridge.ablation import main, paired_gate_difference, read_rows, write_summary
from visdyn_bridge.evaluation import Episode, EvaluationError


def record(seed: int, gates: int, ablation: str = "") -> dict:
    source = "direct: the nodes' logic"
    if ablation:
        source += f" [ablation: {ablation}]"
    return {
        "variant": "vision",
        "condition": "nominal",
        "seed": seed,
        "outcome": "success" if gates == 5 else "crash",
        "gates_passed": gates,
        "gate_count": 5,
        "hits": 0,
        "time_s": 10.0,
        "mean_time_between_gates_s": 2.0 if gates else None,
        "source": source,
    }


def write(path, records):
    path.write_text("".join(json.dumps(r) + "\n" for r in records))


def ep(seed: int, gates: int) -> Episode:
    return Episode("v", "nominal", seed, "crash", gates, 5, 0, 1.0)


def test_the_paired_difference_uses_shared_seeds_only():
    a = [ep(1, 5), ep(2, 5), ep(3, 0)]
    b = [ep(1, 0), ep(2, 5), ep(9, 5)]
    d, lo, hi = paired_gate_difference(a, b)
    assert d == pytest.approx(0.5)  # seeds 1, 2: 10/10 vs 5/10
    assert lo <= d <= hi
    with pytest.raises(EvaluationError, match="no seeds"):
        paired_gate_difference([ep(1, 5)], [ep(2, 5)])


def test_summary_rows_name_their_ablation_and_the_difference(tmp_path):
    write(tmp_path / "nominal-vision.jsonl", [record(s, 1) for s in range(10)])
    write(
        tmp_path / "nominal-vision-oracle-gate.jsonl",
        [record(s, 4, "oracle=gate") for s in range(10)],
    )
    rows = read_rows(tmp_path)
    assert sorted(rows) == ["nominal-vision", "nominal-vision-oracle-gate"]
    sums = write_summary(tmp_path, "nominal-vision")
    assert [s.gate_success_rate for s in sums] == pytest.approx([0.2, 0.8])
    md = (tmp_path / "summary.md").read_text()
    assert "| nominal-vision-oracle-gate | oracle=gate | 80% [80%-80%]" in md
    assert "+60% [+60%, +60%]" in md
    assert "| nominal-vision | none | 20%" in md
    csv_text = (tmp_path / "summary.csv").read_text().splitlines()
    assert csv_text[0].startswith("row,ablation,condition,episodes,seed_first,seed_last")
    assert ",0.6000," in csv_text[2]


def test_bad_inputs_are_named(tmp_path, capsys):
    assert main([str(tmp_path)]) == 2
    assert "no *.jsonl" in capsys.readouterr().err
    (tmp_path / "x.jsonl").write_text('{"seed": 1}\n')
    assert main([str(tmp_path)]) == 2
    assert "x.jsonl:1: not an episode record" in capsys.readouterr().err
    write(tmp_path / "x.jsonl", [record(1, 2)])
    assert main([str(tmp_path), "--reference", "y"]) == 2
    assert "reference row 'y'" in capsys.readouterr().err
