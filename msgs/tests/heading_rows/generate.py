"""Writes heading_rows.json: frames of a seeded heading-frame flight (the
expert, projectiles on) as the bridge's /visdyn/target_gate and
/visdyn/projectiles messages carry them (the fields the rows use), with the
simulator's own heading-frame rows. msgs/tests/heading_rows.rs checks that
`privileged_rows_in(.., RowFrame::Heading)` on the messages gives the same
f32 bits, so the graph and the direct evaluation feed a policy the same
rows. Regenerate (the venv of scripts/setup.sh):

    python msgs/tests/heading_rows/generate.py
"""

import json
from pathlib import Path

from visdyn_bridge import bridge_node
from visdyn_bridge.sim import Expert, SimConfig, World, fly_expert, with_overrides

OUT = Path(__file__).with_name("heading_rows.json")
SEED, STEPS, EVERY = 1000, 600, 3


def vec(v) -> list[float]:
    return [v.x, v.y, v.z]


def main() -> None:
    cfg = with_overrides(SimConfig(), {"camera.enabled": False, "control.command_frame": "heading"})
    world, expert = World(cfg), Expert(cfg)
    frames = []
    try:
        for k, st in enumerate(fly_expert(world, expert, SEED)):
            truth, obs = st.truth, st.observation
            if k % EVERY == 0:
                g = bridge_node.gate_msg(truth, None)
                p = bridge_node.projectiles_msg(truth, world.p_max, None)
                o = g.pose.orientation
                frames.append(
                    {
                        "gate": {
                            "orientation": [o.x, o.y, o.z, o.w],
                            "relative_position": vec(g.relative_position),
                            "relative_velocity": vec(g.relative_velocity),
                            "relative_yaw": g.relative_yaw,
                            "distance": g.distance,
                        },
                        "projectiles": [
                            {
                                "relative_position": vec(q.relative_position),
                                "relative_velocity": vec(q.relative_velocity),
                                "distance": q.distance,
                            }
                            for q in p.projectiles
                        ],
                        "rows": [float(v) for v in obs.privileged],
                        "mask": [float(v) for v in obs.privileged_mask],
                    }
                )
            if k + 1 >= STEPS:
                break
    finally:
        world.close()
    data = {"seed": SEED, "p_max": world.p_max, "frames": frames}
    OUT.write_text(json.dumps(data) + "\n")
    n = sum(len(f["projectiles"]) > 0 for f in frames)
    print(f"{OUT}: {len(frames)} frames, {n} with projectiles")


if __name__ == "__main__":
    main()
