"""The DSL PID cascade (Crazyflie), used as a velocity controller.

Published gains (``../shared/design/sim-facts.md``):

* position/velocity loop: thrust vector (N) = P e_p + I int(e_p) + D e_v
  + (0, 0, m g), P = (0.4, 0.4, 1.25), I = (0.05, 0.05, 0.05),
  D = (0.2, 0.2, 0.5), integral clipped to +-2 m (z +-0.15 m);
* scalar thrust = max(0, thrust . body_z), base PWM = (sqrt(thrust / 4 kf)
  - 4070.3) / 0.2685; desired attitude: body z along the thrust vector,
  yaw = the yaw set-point;
* attitude loop: rot_e = vee(R_d^T R - R^T R_d); torques = -Pt rot_e
  + Dt rate_e + It int, Pt = (70000, 70000, 60000), It = (0, 0, 500),
  Dt = (20000, 20000, 12000), clipped to +-3200 (PWM units);
* X mixer, PWM clipped to [20000, 65535], rpm = 0.2685 PWM + 4070.3.

Velocity mode: the target position is the current position and the target
velocity the command, so only the D (velocity) and attitude terms act.

Deliberate differences from the DSL code: the rate error uses the body
angular velocity from the simulator instead of a finite difference of Euler
angles (the same thing near hover, and no spike when yaw wraps at +-pi); and
the thrust vector is guarded: its vertical part is kept >= 0.3 m g and its
tilt <= 60 deg. Without the guard a fast descent command (D_z (v_z* - v_z)
< -m g) points the vector below the horizon and the attitude loop flips the
drone upside down, a failure the DSL code never meets because it is never
asked to descend faster than ~2 m/s.
Finally the mixer desaturates: when a motor would leave the PWM range
[20000, 65535] all four are shifted together (clipping each motor alone, as
the DSL code does, erases the torque when the thrust demand is low, and a
drone that has just braked hard then tumbles).

Speed cap. The action is a world-frame velocity target clipped per axis to
+-cap and then in norm to cap (default 3 m/s). gym-pybullet-drones caps at 3%
of the 30 km/h spec (0.25 m/s), far too slow to dodge anything; a Crazyflie
flies 1-3 m/s comfortably, and 3 m/s with a ~0.15 s velocity time constant
lets it side-step ~0.3 m in the 0.3-0.5 s warning of a fast throw.
"""

from __future__ import annotations

import math

from .quadrotor import CF2X, Airframe

P_FOR = (0.4, 0.4, 1.25)
I_FOR = (0.05, 0.05, 0.05)
D_FOR = (0.2, 0.2, 0.5)
P_TOR = (70000.0, 70000.0, 60000.0)
I_TOR = (0.0, 0.0, 500.0)
D_TOR = (20000.0, 20000.0, 12000.0)
PWM2RPM_SCALE = 0.2685
PWM2RPM_CONST = 4070.3
MIN_PWM = 20000.0
MAX_PWM = 65535.0
TORQUE_CLIP = 3200.0
#: Thrust-vector guards: vertical part >= this fraction of the weight, tilt <= MAX_TILT.
MIN_VERTICAL_FRAC = 0.3
MAX_TILT_RAD = math.radians(60.0)
TAN_MAX_TILT = math.tan(MAX_TILT_RAD)
MIXER = ((-0.5, -0.5, -1.0), (-0.5, 0.5, 1.0), (0.5, 0.5, -1.0), (0.5, -0.5, 1.0))


def _clip(v: float, lo: float, hi: float) -> float:
    return lo if v < lo else hi if v > hi else v


class DSLPIDController:
    """The cascade with plain-float state; one instance per drone."""

    def __init__(self, airframe: Airframe = CF2X) -> None:
        self.af = airframe
        self.reset()

    def reset(self) -> None:
        self._int_pos = [0.0, 0.0, 0.0]
        self._int_rot = [0.0, 0.0, 0.0]

    def compute(
        self,
        dt_s: float,
        pos: tuple[float, float, float],
        world_from_body: tuple[float, ...],
        vel: tuple[float, float, float],
        ang_vel_world: tuple[float, float, float],
        target_pos: tuple[float, float, float],
        target_vel: tuple[float, float, float],
        target_yaw: float,
    ) -> tuple[float, float, float, float]:
        """Motor speeds (rpm) for the four propellers."""
        m = world_from_body
        af = self.af
        # ---- position / velocity loop -> thrust vector
        ip = self._int_pos
        ex = target_pos[0] - pos[0]
        ey = target_pos[1] - pos[1]
        ez = target_pos[2] - pos[2]
        ip[0] = _clip(ip[0] + ex * dt_s, -2.0, 2.0)
        ip[1] = _clip(ip[1] + ey * dt_s, -2.0, 2.0)
        ip[2] = _clip(ip[2] + ez * dt_s, -0.15, 0.15)
        tx = P_FOR[0] * ex + I_FOR[0] * ip[0] + D_FOR[0] * (target_vel[0] - vel[0])
        ty = P_FOR[1] * ey + I_FOR[1] * ip[1] + D_FOR[1] * (target_vel[1] - vel[1])
        tz = P_FOR[2] * ez + I_FOR[2] * ip[2] + D_FOR[2] * (target_vel[2] - vel[2]) + af.weight_n
        # guards (not in the DSL code, which is never asked for fast descents):
        # keep the thrust vector pointing up (a vector below the horizon makes
        # the attitude loop flip the drone over) and its tilt bounded
        if tz < MIN_VERTICAL_FRAC * af.weight_n:
            tz = MIN_VERTICAL_FRAC * af.weight_n
        h2 = tx * tx + ty * ty
        h_max = tz * TAN_MAX_TILT
        if h2 > h_max * h_max:
            k = h_max / math.sqrt(h2)
            tx *= k
            ty *= k
        scalar = tx * m[2] + ty * m[5] + tz * m[8]
        if scalar < 0.0:
            scalar = 0.0
        thrust_pwm = (math.sqrt(scalar / (4.0 * af.kf)) - PWM2RPM_CONST) / PWM2RPM_SCALE
        # ---- desired attitude: z along the thrust vector, yaw held
        n = math.sqrt(tx * tx + ty * ty + tz * tz)
        if n < 1e-9:
            zx, zy, zz = 0.0, 0.0, 1.0
        else:
            zx, zy, zz = tx / n, ty / n, tz / n
        cx, cy = math.cos(target_yaw), math.sin(target_yaw)
        # y = z x c (c = (cx, cy, 0))
        yx = -zz * cy
        yy = zz * cx
        yz = zx * cy - zy * cx
        yn = math.sqrt(yx * yx + yy * yy + yz * yz)
        if yn < 1e-9:  # thrust horizontal along the yaw direction: degenerate
            yx, yy, yz = -cy, cx, 0.0
        else:
            yx, yy, yz = yx / yn, yy / yn, yz / yn
        # x = y x z
        xx = yy * zz - yz * zy
        xy = yz * zx - yx * zz
        xz = yx * zy - yy * zx
        # ---- attitude loop: rot_e = vee(R_d^T R - R^T R_d)
        bx = (m[0], m[3], m[6])
        by = (m[1], m[4], m[7])
        bz = (m[2], m[5], m[8])
        e0 = (zx * by[0] + zy * by[1] + zz * by[2]) - (yx * bz[0] + yy * bz[1] + yz * bz[2])
        e1 = (xx * bz[0] + xy * bz[1] + xz * bz[2]) - (zx * bx[0] + zy * bx[1] + zz * bx[2])
        e2 = (yx * bx[0] + yy * bx[1] + yz * bx[2]) - (xx * by[0] + xy * by[1] + xz * by[2])
        # body rates = R^T omega
        wx, wy, wz = ang_vel_world
        p = m[0] * wx + m[3] * wy + m[6] * wz
        q = m[1] * wx + m[4] * wy + m[7] * wz
        r = m[2] * wx + m[5] * wy + m[8] * wz
        ir = self._int_rot
        ir[0] = _clip(ir[0] - e0 * dt_s, -1.0, 1.0)
        ir[1] = _clip(ir[1] - e1 * dt_s, -1.0, 1.0)
        ir[2] = _clip(ir[2] - e2 * dt_s, -1500.0, 1500.0)
        t0 = _clip(-P_TOR[0] * e0 - D_TOR[0] * p + I_TOR[0] * ir[0], -TORQUE_CLIP, TORQUE_CLIP)
        t1 = _clip(-P_TOR[1] * e1 - D_TOR[1] * q + I_TOR[1] * ir[1], -TORQUE_CLIP, TORQUE_CLIP)
        t2 = _clip(-P_TOR[2] * e2 - D_TOR[2] * r + I_TOR[2] * ir[2], -TORQUE_CLIP, TORQUE_CLIP)
        pwm = [thrust_pwm + mx[0] * t0 + mx[1] * t1 + mx[2] * t2 for mx in MIXER]
        # desaturation: shift all four together so the differential (the
        # torque) survives the PWM limits; thrust gives way first
        lo, hi = min(pwm), max(pwm)
        if lo < MIN_PWM:
            shift = MIN_PWM - lo
        elif hi > MAX_PWM:
            shift = MAX_PWM - hi
        else:
            shift = 0.0
        out = []
        for v in pwm:
            v += shift
            v = MIN_PWM if v < MIN_PWM else MAX_PWM if v > MAX_PWM else v
            out.append(PWM2RPM_SCALE * v + PWM2RPM_CONST)
        return out[0], out[1], out[2], out[3]


def clamp_velocity(
    vx: float, vy: float, vz: float, cap: float
) -> tuple[float, float, float, bool, bool]:
    """(vx, vy, vz, non_finite, out_of_box): non-finite components become 0,
    components are clipped to +-cap, then the norm is scaled down to cap."""
    non_finite = False
    out_of_box = False
    vals = []
    for v in (vx, vy, vz):
        if not math.isfinite(v):
            non_finite = True
            v = 0.0
        elif v > cap:
            out_of_box = True
            v = cap
        elif v < -cap:
            out_of_box = True
            v = -cap
        vals.append(v)
    n2 = vals[0] * vals[0] + vals[1] * vals[1] + vals[2] * vals[2]
    if n2 > cap * cap:
        s = cap / math.sqrt(n2)
        vals = [v * s for v in vals]
    return vals[0], vals[1], vals[2], non_finite, out_of_box
