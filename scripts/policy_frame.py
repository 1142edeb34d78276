"""Prints the action frame of a policy checkpoint folder (``world`` or
``heading``: ``policy.json``'s ``config.frame``; world for checkpoints that
predate it), for the launch argument ``command_frame:=``.

    python scripts/policy_frame.py models/shipped/vision
"""

import json
import sys
from pathlib import Path


def main() -> int:
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    path = Path(sys.argv[1]) / "policy.json"
    try:
        frame = json.loads(path.read_text())["config"].get("frame", "world")
    except (OSError, ValueError, KeyError) as e:
        print(f"policy_frame: {path}: {e}", file=sys.stderr)
        return 2
    if frame not in ("world", "heading"):
        print(f"policy_frame: {path}: frame {frame!r}", file=sys.stderr)
        return 2
    print(frame)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
