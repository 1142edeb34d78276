"""The README's results block, generated from what the evaluation harness
wrote (``results/eval/``, ``results/eval_reduced/``: ``results.md`` for the
table, ``eval.json`` for when and how it was flown). Never edit the block by
hand: re-run the evaluation, then this.

    python scripts/readme_results.py          # rewrite the block in README.md
    python scripts/readme_results.py --check  # exit 1, naming the difference, if README.md is stale

The block is everything between ``<!-- results:start -->`` and
``<!-- results:end -->``; the rest of the README is left as it is.
"""

from __future__ import annotations

import argparse
import datetime
import json
import shlex
import sys
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bridge_py"))
from visdyn_bridge import seeds  # noqa: E402
from visdyn_bridge.evaluation import CONDITIONS, VARIANTS  # noqa: E402

START = "<!-- results:start -->"
END = "<!-- results:end -->"
DEFAULT_WEIGHTS = "models/shipped"  # the harness's --weights default
DEFAULT_SEED0 = seeds.block("test").first  # the harness's --seed0 default


@dataclass(frozen=True)
class Section:
    title: str
    out: str  # the harness's --out, relative to the repository root
    weights: str  # the --weights it flew (eval.json's config has no such field)
    note: str = ""  # what a reader must know before reading the table


TABLE_NOTE = (
    "Every agent here was trained, and is flown, under the yaw rule that reads nothing"
    ' but the pilot\'s own command (`control.yaw_mode = "command"`;'
    " [research/0026](research/0026-yaw-rule.md)), rebuilt by `python scripts/retrain.py`"
    " ([docs/training.md](docs/training.md); where each agent's weights came from:"
    " its `provenance.json`). `vision_s2`, `vision_s3`, `b2_s2`, `b2_s3` are the same"
    " recipes with training seeds 2 and 3; the `vision*` and `b2*` rows of the paired"
    " table compare their mean over the three training seeds."
)

WORTH_NOTE = (
    "The agents of 2026-12-21, trained and flown with the yaw that turned the camera"
    " towards the true gate (`face_gate`, an oracle; their flights:"
    " [results/eval_oracle_yaw](results/eval_oracle_yaw), their weights: `models/shipped/`"
    " at commit 6671e7d), against the same rows of the table above on the same seeds."
    " A positive difference is what the recipe took from the oracle. The recipe was also"
    " re-chosen under the new rule, on validation seeds (16-pixel patches and N = 8:"
    " [research/0032](research/0032-fewer-tokens.md),"
    " [0036](research/0036-retrain.md)), so the difference is the oracle and that"
    " change together."
)

SECTIONS = (
    Section("Full task (5 gates, projectiles)", "results/eval", DEFAULT_WEIGHTS, TABLE_NOTE),
    Section(
        "What the oracle yaw was worth (the recipe trained and flown with `face_gate`,"
        " against its agents retrained without it)",
        "results/oracle_yaw_worth",
        DEFAULT_WEIGHTS,
        WORTH_NOTE,
    ),
    Section(
        "Reduced task (one gate, no projectiles)",
        "results/eval_reduced",
        "models/shipped/reduced",
        "Trained and flown under the command yaw, in the world frame"
        " (`retrain.py` steps `reduced_privileged`, `bags_reduced`, `reduced_rma`;"
        " [research/0045](research/0045-reduced-retrain.md)). The vision-only agent is"
        " RMA as written: the privileged policy frozen, on its module's predictions.",
    ),
)


class ReadmeError(Exception):
    pass


def command(config: dict, section: Section) -> str:
    """The harness command that wrote ``section.out``, from its eval.json config."""
    parts = ["python -m visdyn_bridge.evaluation"]
    if list(config["variants"]) != list(VARIANTS):
        parts.append("--variants " + ",".join(config["variants"]))
    if list(config["conditions"]) != list(CONDITIONS):
        parts.append("--conditions " + ",".join(config["conditions"]))
    weights = config.get("weights", section.weights)
    if weights != DEFAULT_WEIGHTS:
        parts.append(f"--weights {weights}")
    parts.append(f"--episodes {config['episodes_per_condition']}")
    if config["seeds"][0] != DEFAULT_SEED0:
        parts.append(f"--seed0 {config['seeds'][0]}")
    parts.append(f"--out {section.out}")
    ablation = config.get("ablation", "")
    if ablation:
        parts.append(f"--ablation {ablation}")
    if config.get("episodes_from"):
        parts.append(f"--episodes-from {config['episodes_from']}")
    if config.get("reference"):
        parts.append(f"--reference {config['reference']}")
    if config.get("label"):
        parts.append(f"--label {shlex.quote(config['label'])}")
    implied = _ablation_overrides(ablation)
    for key, value in config.get("overrides", {}).items():
        if implied.get(key, object()) != value:
            parts.append(f"--set {key}={json.dumps(value)}")
    return " ".join(parts)


def _ablation_overrides(ablation: str) -> dict:
    from visdyn_bridge.sim.config import ORACLE_YAW_OVERRIDES, YAW_ORACLE_ABLATION

    return dict(ORACLE_YAW_OVERRIDES) if ablation == YAW_ORACLE_ABLATION else {}


def section_text(root: Path, section: Section) -> str:
    d = root / section.out
    try:
        table = (d / "results.md").read_text().strip()
        config = json.loads((d / "eval.json").read_text())["config"]
    except (OSError, json.JSONDecodeError, KeyError) as e:
        raise ReadmeError(f"{section.out}: not a complete evaluation output ({e})") from e
    flown = datetime.datetime.fromtimestamp(config["unix_s"], datetime.UTC)
    lines = [
        f"**{section.title}**: {config['episodes_per_condition']} seeded episodes per preset"
        f" (seeds {config['seeds'][0]}..{config['seeds'][-1]}),"
        f" {'paired' if config.get('episodes_from') else 'flown'}"
        f" {flown:%Y-%m-%d %H:%M} UTC by",
        f"`{command(config, section)}`",
        f"(outputs in [{section.out}]({section.out})):",
        "",
    ]
    if section.note:
        lines += [section.note, ""]
    lines.append(table)
    if (d / "bars.png").exists():
        lines += ["", f"![gate success per variant and preset]({section.out}/bars.png)"]
    return "\n".join(lines)


def block(root: Path = ROOT) -> str:
    """The generated block, markers included."""
    parts = [
        START,
        "<!-- generated by `python scripts/readme_results.py` from "
        + ", ".join(s.out for s in SECTIONS)
        + "; do not edit by hand -->",
    ]
    for s in SECTIONS:
        parts += [section_text(root, s), ""]
    return "\n".join(parts) + END


def split(readme: str, name: str) -> tuple[str, str, str]:
    """(before, block, after) of a README text."""
    if readme.count(START) != 1 or readme.count(END) != 1:
        raise ReadmeError(f"{name}: needs exactly one {START} and one {END}")
    head, rest = readme.split(START)
    body, tail = rest.split(END)
    return head, START + body + END, tail


def first_difference(found: str, wanted: str, offset: int) -> str:
    a, b = found.splitlines(), wanted.splitlines()
    for i in range(max(len(a), len(b))):
        x = a[i] if i < len(a) else "<end of block>"
        y = b[i] if i < len(b) else "<end of block>"
        if x != y:
            return f"line {offset + i}:\n  README:    {x[:200]}\n  generated: {y[:200]}"
    return "whitespace at the end of the block"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if the README's block is stale")
    ap.add_argument("--readme", type=Path, default=ROOT / "README.md")
    args = ap.parse_args(argv)
    try:
        text = args.readme.read_text()
        head, current, tail = split(text, str(args.readme))
        wanted = block()
    except (OSError, ReadmeError) as e:
        print(f"readme_results: {e}", file=sys.stderr)
        return 2
    if current == wanted:
        print(f"readme_results: {args.readme} is current")
        return 0
    if args.check:
        where = first_difference(current, wanted, head.count("\n") + 1)
        print(
            f"readme_results: {args.readme}'s results block is stale ({where})\n"
            "  run: python scripts/readme_results.py",
            file=sys.stderr,
        )
        return 1
    args.readme.write_text(head + wanted + tail)
    print(f"readme_results: rewrote the results block of {args.readme}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
