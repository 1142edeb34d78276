"""How every benchmark ends (../shared/design/benchmarks.md): the result
stamped with the machine's load over the run, written to
bench/results/<name>.json and printed as ONE JSON line."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


class Stamp:
    """Taken when a benchmark starts: the 1-minute load then, and the clock."""

    def __init__(self) -> None:
        self.load_1min_start = os.getloadavg()[0]
        self.started = time.time()

    def finish(self, name: str, result: dict) -> None:
        """Adds the load at start and end, the CPU count and the wall time to
        `result`, writes bench/results/<name>.json and prints the JSON line."""
        result.update(
            load_1min_start=round(self.load_1min_start, 2),
            load_1min_end=round(os.getloadavg()[0], 2),
            cpus=os.cpu_count(),
            wall_s=round(time.time() - self.started, 1),
        )
        RESULTS.mkdir(parents=True, exist_ok=True)
        (RESULTS / f"{name}.json").write_text(json.dumps(result, indent=2) + "\n")
        print(json.dumps(result))
