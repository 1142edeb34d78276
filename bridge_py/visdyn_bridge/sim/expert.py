"""A scripted expert that flies the course from privileged truth.

A classical baseline (and later the source of demonstrations):

* Gate steering: a carrot on the target gate's axis. With the drone at
  (s, lateral, vertical) in the gate frame (s < 0 before the plane), the aim
  point is on the axis at s + lookahead (capped just past the plane), so the
  drone converges to the axis while it closes in; the speed is the cruise
  speed, reduced when the drone is close to the plane and still off-axis (a
  funnel). If the drone is already past the plane without having passed
  (a miss), it first moves around the frame back to the approach side.
* Dodging: each projectile is propagated ballistically against the drone's
  constant-velocity motion for ``horizon_s``; if the closest approach comes
  within the safety radius (radii plus a margin) the expert side-steps at
  full speed. The direction is chosen among a ring of directions
  perpendicular to the threat's relative path (plus forward / back along the
  gate normal) by predicting the drone's motion with a first-order velocity
  response (tau = 0.2 s) and scoring clearance from every threat, minus a
  penalty for coming near a gate frame, the ground or the ceiling; a
  quarter of the gate-steering command is kept.

The graph flies its Rust port, ``visdyn_nodes::expert``; the two are held
to the same actions by a shared fixture of situations
(``nodes/visdyn_nodes/tests/fixtures/expert_situations.json``, written from
this expert by ``nodes/visdyn_nodes/tests/fixtures/gen_expert_fixture.py``,
checked by ``nodes/visdyn_nodes/tests/expert_fixture.rs`` and
``bridge_py/tests/test_expert_fixture.py``). Where the port differs (it sees
only the target gate), the fixture says so (see the generator). The dodge
variants once tried here are in research/0021.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from .config import SimConfig
from .course import Gate
from .projectiles import GRAVITY
from .quadrotor import CF2X
from .world import Observation, StepResult, Truth, World


def _norm(v: tuple[float, float, float]) -> float:
    return math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])


class Expert:
    def __init__(
        self,
        config: SimConfig | None = None,
        cruise_mps: float = 2.5,
        lookahead_m: float = 1.2,
        horizon_s: float = 1.2,
        safety_margin_m: float = 0.22,
        dodge: bool = True,
    ) -> None:
        self.config = config if config is not None else SimConfig()
        self.cap = self.config.control.speed_cap_mps
        self.cruise = min(cruise_mps, self.cap)
        self.lookahead = lookahead_m
        self.horizon = horizon_s
        self.margin = safety_margin_m
        self.min_height = 0.35
        self.dodge_enabled = dodge  # False: gate steering only (an ablation)
        self.tau = 0.2  # s: the velocity loop's response, for the dodge model
        self.lead_s = 0.3  # s: look-ahead for the alignment check
        self._times = [i * 0.025 for i in range(int(horizon_s / 0.025) + 1)]
        self.dodging = False

    # ------------------------------------------------------------------
    def act(self, truth: Truth) -> np.ndarray:
        """The velocity command (m/s, in the configured command frame), float32."""
        return np.array(self.command(truth), dtype=np.float32)

    def command(self, truth: Truth) -> tuple[float, float, float]:
        """:meth:`act` before the float32 cast (sets :attr:`dodging`)."""
        v = self._steer(truth)
        dodge = self._dodge(truth) if self.dodge_enabled else None
        self.dodging = dodge is not None
        if dodge is not None:
            v = (
                dodge[0] * self.cap + 0.25 * v[0],
                dodge[1] * self.cap + 0.25 * v[1],
                dodge[2] * self.cap + 0.25 * v[2],
            )
        n = _norm(v)
        if n > self.cap:
            v = (v[0] * self.cap / n, v[1] * self.cap / n, v[2] * self.cap / n)
        if self.config.control.command_frame == "heading":
            # the world's action frame: ENU -> the drone's yaw frame
            cy, sy = math.cos(truth.drone_yaw), math.sin(truth.drone_yaw)
            v = (cy * v[0] + sy * v[1], -sy * v[0] + cy * v[1], v[2])
        return v

    # ------------------------------------------------------------------
    def _steer(self, truth: Truth) -> tuple[float, float, float]:
        g = truth.gate
        pos = truth.drone_position
        vel = truth.drone_velocity
        s, lat, ver = g.to_local(pos)
        hw, hh = g.width_m / 2.0, g.height_m / 2.0
        allowed = min(hw, hh) - CF2X.collision_radius_m - 0.08  # off-axis error that fits
        # judge the alignment where the drone will be after its response lag
        lead = self.lead_s
        _, lat_p, ver_p = g.to_local(
            (pos[0] + vel[0] * lead, pos[1] + vel[1] * lead, pos[2] + vel[2] * lead)
        )
        off = max(math.hypot(lat, ver), math.hypot(lat_p, ver_p))
        if s > 0.0:
            # past the plane without a pass (a miss): go round the frame
            side = 1.0 if lat >= 0.0 else -1.0
            if s < 0.5 and abs(lat) < hw + 0.6:
                aim_local = (0.8, lat, ver)  # clear the frame's depth first
            elif abs(lat) < hw + 0.6:
                aim_local = (s, side * (hw + 0.9), ver)  # then step out sideways
            else:
                aim_local = (-1.5, side * (hw + 0.9), 0.0)  # then back round the side
            speed = 1.5
        else:
            excess = max(0.0, off - allowed)
            # not lined up yet: the carrot stays behind the plane in proportion
            # to the misalignment (continuous, so no bang-bang near the gate),
            # but never falls behind the drone far from the plane (that would
            # fly it back into the gate it just passed)
            cap = max(0.8 - 10.0 * excess, min(s + 0.3, -0.3))
            along = min(s + self.lookahead, cap)
            aim_local = (along, 0.0, 0.0)
            closeness = max(0.0, 1.0 - abs(s) / 1.5)
            speed = self.cruise * max(0.4, 1.0 - closeness * excess * 3.0)
        aim = g.to_world(aim_local)
        d = (aim[0] - pos[0], aim[1] - pos[1], aim[2] - pos[2])
        n = _norm(d)
        if n < 1e-6:
            return (0.0, 0.0, 0.0)
        k = speed / n
        if n < 1.0:  # arrive gently: proportional within 1 m
            k *= n
        return (d[0] * k, d[1] * k, d[2] * k)

    def _threats(self, truth: Truth) -> list[tuple]:
        """Projectiles whose ballistic path comes within the safety radius of
        the drone's constant-velocity path within the horizon."""
        out = []
        for pr in truth.projectiles:
            safety = self.safety_radius(pr)
            dist, t = self.closest_approach(pr, truth)
            if dist < safety:
                out.append((pr, t, safety))
        return out

    def safety_radius(self, pr) -> float:
        """Distance (m) below which a projectile's closest approach is a threat."""
        return pr.radius_m + CF2X.collision_radius_m + self.margin

    def closest_approach(self, pr, truth: Truth) -> tuple[float, float]:
        """The projectile's ballistic path against the drone's constant-velocity
        motion over the horizon: (closest distance, m; its time, s)."""
        pd, vd = truth.drone_position, truth.drone_velocity
        best_d, best_t = math.inf, 0.0
        for t in self._times:
            rx = pr.position[0] + pr.velocity[0] * t - pd[0] - vd[0] * t
            ry = pr.position[1] + pr.velocity[1] * t - pd[1] - vd[1] * t
            rz = pr.position[2] + (pr.velocity[2] - 0.5 * GRAVITY * t) * t - pd[2] - vd[2] * t
            d = rx * rx + ry * ry + rz * rz
            if d < best_d:
                best_d, best_t = d, t
        return math.sqrt(best_d), best_t

    def _dodge(self, truth: Truth) -> tuple[float, float, float] | None:
        """Pick the side-step direction that best clears every threat while
        keeping off the frames and the ground (first-order velocity model)."""
        threats = self._threats(truth)
        if not threats:
            return None
        pd, vd = truth.drone_position, truth.drone_velocity
        t_last = min(self.horizon, max(t for _, t, _ in threats) + 0.3)
        times = [t for t in self._times if t <= t_last]
        # candidate directions: a ring perpendicular to the nearest threat's
        # relative path, plus forward / back along the target gate's normal
        pr0, t0, _ = min(threats, key=lambda th: th[1])
        u = (
            pr0.velocity[0] - vd[0],
            pr0.velocity[1] - vd[1],
            pr0.velocity[2] - GRAVITY * t0 - vd[2],
        )
        un = _norm(u) or 1.0
        u = (u[0] / un, u[1] / un, u[2] / un)
        ref = (0.0, 0.0, 1.0) if abs(u[2]) < 0.9 else (1.0, 0.0, 0.0)
        e1 = _cross(u, ref)
        n1 = _norm(e1)
        e1 = (e1[0] / n1, e1[1] / n1, e1[2] / n1)
        e2 = _cross(u, e1)
        cands = []
        for k in range(12):
            a = 2.0 * math.pi * k / 12.0
            c, s_ = math.cos(a), math.sin(a)
            cands.append(tuple(c * e1[i] + s_ * e2[i] for i in range(3)))
        gn = truth.gate.normal
        cands += [gn, (-gn[0], -gn[1], -gn[2])]
        steer = self._steer(truth)
        sn = _norm(steer) or 1.0
        near_gates = [g for g in truth.gates if math.dist(g.centre, pd) < 3.0 + g.width_m] or [
            truth.gate
        ]
        best, best_score = None, -math.inf
        for d in cands:
            clear, hazard = self._predict(truth, d, threats, times, near_gates)
            along = (d[0] * steer[0] + d[1] * steer[1] + d[2] * steer[2]) / sn
            score = min(clear, 0.3) - 4.0 * hazard + 0.05 * along
            if score > best_score:
                best, best_score = d, score
        return best

    def _predict(self, truth: Truth, d, threats, times, near_gates) -> tuple[float, float]:
        """Side-stepping along ``d`` at full speed (first-order velocity
        response): (least clearance from the threats, m; worst intrusion into
        a frame of ``near_gates``, the ground or the ceiling, m)."""
        pd, vd = truth.drone_position, truth.drone_velocity
        tau = self.tau
        vc = (d[0] * self.cap, d[1] * self.cap, d[2] * self.cap)
        clear = math.inf
        hazard = 0.0
        for t in times:
            f = tau * (1.0 - math.exp(-t / tau))
            q = (
                pd[0] + vc[0] * t + (vd[0] - vc[0]) * f,
                pd[1] + vc[1] * t + (vd[1] - vc[1]) * f,
                pd[2] + vc[2] * t + (vd[2] - vc[2]) * f,
            )
            for pr, _, safety in threats:
                rz = pr.position[2] + (pr.velocity[2] - 0.5 * GRAVITY * t) * t - q[2]
                rx = pr.position[0] + pr.velocity[0] * t - q[0]
                ry = pr.position[1] + pr.velocity[1] * t - q[1]
                clear = min(clear, math.sqrt(rx * rx + ry * ry + rz * rz) - safety)
            if q[2] < self.min_height:
                hazard = max(hazard, self.min_height - q[2])
            for g in near_gates:
                fc = frame_clearance(g, q, truth.post) - CF2X.collision_radius_m - 0.05
                if fc < 0.0:
                    hazard = max(hazard, -fc)
            if q[2] > self.config.course.ceiling_m - 0.3:
                hazard = max(hazard, q[2] - self.config.course.ceiling_m + 0.3)
        return clear, hazard


@dataclass(frozen=True)
class ExpertStep:
    """One control step of :func:`fly_expert`."""

    #: What the world showed before the step (what a policy would act on).
    observation: Observation
    #: The privileged truth the expert acted on.
    truth: Truth
    #: The expert's action (the imitation label).
    action: np.ndarray
    #: Whether that action is a dodge (``Expert.dodging``).
    dodging: bool
    #: What was flown: the action, plus the noise when asked.
    flown: np.ndarray
    #: The world's answer; ``world.truth()`` is the state after the step.
    result: StepResult


def fly_expert(
    world: World,
    expert: Expert,
    seed: int,
    condition: str | None = None,
    noise_mps: float = 0.0,
    rng: np.random.Generator | None = None,
) -> Iterator[ExpertStep]:
    """The expert flies the episode ``seed`` defines (``condition``: a preset),
    one :class:`ExpertStep` per control step until it ends. With ``noise_mps``
    > 0, N(0, noise_mps) per axis from ``rng`` is added to what is flown (the
    label stays the expert's), for states off the expert's own line."""
    if noise_mps > 0.0 and rng is None:
        raise ValueError("fly_expert: noise_mps > 0 needs an rng")
    obs = world.reset(seed, condition=condition)
    while True:
        truth = world.truth()
        action = expert.act(truth)
        flown = action
        if noise_mps > 0.0:
            flown = action + rng.normal(0.0, noise_mps, 3).astype(np.float32)
        res = world.step(flown)
        yield ExpertStep(obs, truth, action, expert.dodging, flown, res)
        obs = res.observation
        if res.terminated or res.truncated:
            return


def _cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def frame_clearance(g: Gate, q: tuple[float, float, float], post: bool = True) -> float:
    """Approximate distance from point ``q`` to the solid of gate ``g``
    (frame bars and post), m; 0 inside."""
    s, a, b = g.to_local(q)
    hw, hh = g.width_m / 2.0, g.height_m / 2.0
    t, dd = g.bar_thickness_m, g.bar_depth_m / 2.0
    ow, oh = hw + t, hh + t
    ds = max(0.0, abs(s) - dd)
    aa, bb = abs(a), abs(b)
    # in-plane distance to the ring hw..ow x hh..oh
    if aa <= hw and bb <= hh:
        plane = min(hw - aa, hh - bb)
    else:
        plane = math.hypot(max(0.0, aa - ow), max(0.0, bb - oh))
    dist = math.hypot(ds, plane)
    if post:
        bottom = -(oh)
        ground = -g.centre[2]
        if b < bottom:
            post_plane = max(0.0, aa - t / 2.0)
            below = 0.0 if b >= ground else ground - b
            dist = min(dist, math.hypot(ds, math.hypot(post_plane, below)))
    return dist
