"""Prints the action frame of a policy checkpoint folder (``world`` or
``heading``: ``policy.json``'s ``config.frame``; world for checkpoints that
predate it), for the launch argument ``command_frame:=``.

    python scripts/policy_frame.py models/shipped/vision
"""

import sys
from pathlib import Path

from visdyn_bridge.evaluation import policy_frame


def main() -> int:
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    try:
        frame = policy_frame(Path(sys.argv[1]))
    except (OSError, ValueError, KeyError) as e:
        print(f"policy_frame: {sys.argv[1]}/policy.json: {e}", file=sys.stderr)
        return 2
    if frame not in ("world", "heading"):
        print(f"policy_frame: {sys.argv[1]}/policy.json: frame {frame!r}", file=sys.stderr)
        return 2
    print(frame)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
