"""The scripted expert: flies courses and side-steps throws on a collision course."""

import math

import pytest

from visdyn_bridge.sim import Expert, SimConfig, World, with_overrides
from visdyn_bridge.sim.expert import frame_clearance
from visdyn_bridge.sim.projectiles import LaunchPlan, ballistic_velocity, intercept_time


def quiet(**extra) -> SimConfig:
    return with_overrides(SimConfig(), {"camera.enabled": False, **extra})


def fly(world: World, expert: Expert, max_steps: int = 900):
    for _ in range(max_steps):
        r = world.step(expert.act(world.truth()))
        if r.terminated or r.truncated:
            return r
    raise AssertionError("episode did not end")


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_without_projectiles_the_expert_passes_every_gate(seed):
    cfg = quiet(**{"projectiles.enabled": False})
    with World(cfg) as w:
        w.reset(seed)
        r = fly(w, Expert(cfg))
    assert r.info["episode"]["outcome"] == "success"
    assert r.info["episode"]["mean_time_between_gates_s"] < 3.0


class SteerOnly(Expert):
    def _dodge(self, truth):
        return None


def throw_ahead(w: World, side: float) -> None:
    """A 6 m/s throw from the side at where the drone will be."""
    launch = (w.pos[0] + 1.5, w.pos[1] + side, w.pos[2] + 0.2)
    t = intercept_time(launch, w.pos, w.vel, 6.0)
    aim = tuple(w.pos[i] + w.vel[i] * t for i in range(3))
    w.projectiles.launch(LaunchPlan(launch, ballistic_velocity(launch, aim, t), t, aim), w.time_s)


def cruise_then_throw(w: World, expert: Expert, side: float) -> None:
    """Seed 2 without random throws: 30 steps towards the first gate (steady
    speed by then), then one throw from `side` at where the drone will be."""
    w.reset(2)
    for _ in range(30):
        w.step(expert.act(w.truth()))
    throw_ahead(w, side)


def no_throws() -> SimConfig:
    return quiet(**{"projectiles.launch_rate_hz": 0.0})


def outcome_with(expert_cls, side: float) -> tuple[str, int]:
    cfg = no_throws()
    expert = expert_cls(cfg)
    with World(cfg) as w:
        cruise_then_throw(w, expert, side)
        hits = 0
        for _ in range(40):
            r = w.step(expert.act(w.truth()))
            hits += "hit" in r.events
            if r.terminated:
                break
    return (r.info.get("episode") or {}).get("outcome", "flying"), hits


@pytest.mark.parametrize("side", [3.0, -3.0])
def test_a_throw_that_hits_a_steering_only_drone_is_dodged_by_the_expert(side):
    assert outcome_with(SteerOnly, side) == ("hit", 1)
    outcome, hits = outcome_with(Expert, side)
    assert hits == 0 and outcome in ("flying", "success")


def test_expert_commands_respect_the_speed_cap():
    cfg = quiet(**{"projectiles.launch_rate_hz": 3.0})
    with World(cfg) as w:
        w.reset(7)
        ex = Expert(cfg)
        for _ in range(200):
            a = ex.act(w.truth())
            assert math.hypot(*a) <= cfg.control.speed_cap_mps + 1e-5
            r = w.step(a)
            assert w.stats.actions_clamped == 0
            if r.terminated or r.truncated:
                break


def test_frame_clearance_measures_the_distance_to_the_bars():
    with World(quiet()) as w:
        w.reset(0)
        g = w.gates[0]
    assert frame_clearance(g, g.centre) == pytest.approx(0.4)  # half the opening
    on_bar = g.to_world((0.0, 0.45, 0.0))
    assert frame_clearance(g, on_bar) == 0.0
    assert frame_clearance(g, g.to_world((1.0, 0.0, 0.0))) == pytest.approx(math.hypot(0.95, 0.4))


def test_fly_expert_steps_the_expert_until_the_episode_ends_and_refuses_noise_without_rng():
    import numpy as np

    from visdyn_bridge.sim import fly_expert

    cfg = quiet(**{"time_limit_s": 3.0, "projectiles.first_launch_s": 0.1})
    e = Expert(cfg)
    with World(cfg) as w:
        with pytest.raises(ValueError, match="needs an rng"):
            next(fly_expert(w, e, 3, noise_mps=0.5))
        steps = list(fly_expert(w, e, 3))
        assert steps and all(not (s.result.terminated or s.result.truncated) for s in steps[:-1])
        last = steps[-1].result
        assert last.terminated or last.truncated
        # the labels are the expert's on each step's truth; nothing added without noise
        again = Expert(cfg)
        for s in steps:
            assert np.array_equal(s.action, again.act(s.truth)) and s.dodging == again.dodging
            assert s.flown is s.action
        # with noise: the same labels' kind, the flown action differs from the label
        rng = np.random.default_rng(0)
        noisy = list(fly_expert(w, e, 3, noise_mps=0.5, rng=rng))
        assert not np.array_equal(noisy[0].flown, noisy[0].action)
        assert np.array_equal(noisy[0].action, steps[0].action)  # same first state
