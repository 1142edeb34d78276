//! The scripted expert, ported from `bridge_py/visdyn_bridge/sim/expert.py`
//! (see there and docs/sim.md for the reasoning): a classical baseline that
//! flies from privileged truth.
//!
//! - Gate steering: a carrot on the target gate's axis, `lookahead_m` ahead
//!   of the drone's projection, held behind the plane while the drone is off
//!   the axis; slower near the plane when misaligned; round the frame after
//!   a miss.
//! - Dodging: projectiles propagated ballistically against the drone's
//!   constant-velocity motion over `horizon_s`; when one comes within the
//!   safety radius, a full-speed side step is chosen among a ring of
//!   directions perpendicular to the threat's relative path (plus forward
//!   and back along the gate normal), scored by clearance from every threat
//!   under a first-order velocity response, minus penalties for the ground,
//!   the ceiling and the target gate's frame.
//!
//! Differences from the Python expert, because the ROS topics carry only the
//! target gate: frame clearance is checked against the target gate alone,
//! with the default bar size (0.1 m) and its post; the answer is in the world
//! frame. `tests/expert_fixture.rs` checks this port against the Python expert
//! on a shared fixture of situations (`tests/fixtures/expert_situations.json`):
//! the same actions within 1e-9 m/s, and where the other gates change the
//! Python answer (dodges next to a second gate), exactly there.

use std::f64::consts::PI;

/// Gravity, m/s^2 (as the simulator's projectiles use).
pub const GRAVITY: f64 = 9.8;

type V3 = [f64; 3];

fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
fn scale(a: V3, k: f64) -> V3 {
    [a[0] * k, a[1] * k, a[2] * k]
}
fn dot(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn norm(a: V3) -> f64 {
    dot(a, a).sqrt()
}
fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// The target gate as the expert sees it (world frame).
#[derive(Debug, Clone, PartialEq)]
pub struct GateView {
    /// Centre of the opening, m.
    pub centre: V3,
    /// Yaw of the passage direction (+x of the gate), rad.
    pub yaw: f64,
    /// Opening width, m.
    pub width_m: f64,
    /// Opening height, m.
    pub height_m: f64,
}

impl GateView {
    fn normal(&self) -> V3 {
        [self.yaw.cos(), self.yaw.sin(), 0.0]
    }

    /// (along the normal, lateral, vertical) of a world point.
    fn to_local(&self, p: V3) -> V3 {
        let d = sub(p, self.centre);
        let (c, s) = (self.yaw.cos(), self.yaw.sin());
        [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]]
    }

    fn to_world(&self, l: V3) -> V3 {
        let (c, s) = (self.yaw.cos(), self.yaw.sin());
        [
            self.centre[0] + c * l[0] - s * l[1],
            self.centre[1] + s * l[0] + c * l[1],
            self.centre[2] + l[2],
        ]
    }
}

/// One projectile (world frame).
#[derive(Debug, Clone, PartialEq)]
pub struct ProjectileView {
    /// Position, m.
    pub position: V3,
    /// Velocity, m/s.
    pub velocity: V3,
    /// Radius, m.
    pub radius_m: f64,
}

/// Everything the expert flies from.
#[derive(Debug, Clone, PartialEq)]
pub struct Situation {
    /// Drone position, m.
    pub drone_position: V3,
    /// Drone velocity, m/s.
    pub drone_velocity: V3,
    /// The target gate.
    pub gate: GateView,
    /// Projectiles in flight.
    pub projectiles: Vec<ProjectileView>,
}

/// The expert's constants (the Python expert's defaults).
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertConfig {
    /// Speed cap of the simulator's velocity controller, m/s (default: the
    /// system's one cap, `visdyn_msgs::limits::SPEED_CAP_MPS`).
    pub speed_cap_mps: f64,
    /// Cruise speed, m/s.
    pub cruise_mps: f64,
    /// Carrot distance ahead of the drone along the gate axis, m.
    pub lookahead_m: f64,
    /// Threat prediction horizon, s.
    pub horizon_s: f64,
    /// Safety margin on top of the radii, m.
    pub safety_margin_m: f64,
    /// Collision radius of the drone, m.
    pub drone_radius_m: f64,
    /// Lowest height the dodge may aim for, m.
    pub min_height_m: f64,
    /// Ceiling of the course, m.
    pub ceiling_m: f64,
    /// Time constant of the drone's velocity response (dodge model), s.
    pub tau_s: f64,
    /// Look-ahead for the alignment check, s.
    pub lead_s: f64,
    /// Gate frame bar thickness and depth, m (not on the topics: defaults).
    pub bar_thickness_m: f64,
    /// See `bar_thickness_m`.
    pub bar_depth_m: f64,
}

impl Default for ExpertConfig {
    fn default() -> Self {
        Self {
            speed_cap_mps: visdyn_msgs::limits::SPEED_CAP_MPS,
            cruise_mps: 2.5,
            lookahead_m: 1.2,
            horizon_s: 1.2,
            safety_margin_m: 0.22,
            drone_radius_m: 0.06,
            min_height_m: 0.35,
            ceiling_m: 4.0,
            tau_s: 0.2,
            lead_s: 0.3,
            bar_thickness_m: 0.1,
            bar_depth_m: 0.1,
        }
    }
}

/// The scripted expert.
#[derive(Debug, Clone)]
pub struct Expert {
    cfg: ExpertConfig,
    times: Vec<f64>,
    /// Whether the last action was a dodge.
    pub dodging: bool,
}

impl Expert {
    /// An expert with the given constants.
    pub fn new(cfg: ExpertConfig) -> Self {
        let n = (cfg.horizon_s / 0.025) as usize + 1;
        let times = (0..n).map(|i| i as f64 * 0.025).collect();
        Self {
            cfg,
            times,
            dodging: false,
        }
    }

    /// The velocity target (world frame, m/s) for this situation.
    pub fn act(&mut self, s: &Situation) -> V3 {
        let cap = self.cfg.speed_cap_mps;
        let mut v = self.steer(s);
        let dodge = self.dodge(s);
        self.dodging = dodge.is_some();
        if let Some(d) = dodge {
            v = add(scale(d, cap), scale(v, 0.25));
        }
        let n = norm(v);
        if n > cap {
            v = scale(v, cap / n);
        }
        v
    }

    fn steer(&self, s: &Situation) -> V3 {
        let g = &s.gate;
        let (pos, vel) = (s.drone_position, s.drone_velocity);
        let [along_s, lat, ver] = g.to_local(pos);
        let (hw, hh) = (g.width_m / 2.0, g.height_m / 2.0);
        let allowed = hw.min(hh) - self.cfg.drone_radius_m - 0.08;
        let [_, lat_p, ver_p] = g.to_local(add(pos, scale(vel, self.cfg.lead_s)));
        let off = lat.hypot(ver).max(lat_p.hypot(ver_p));
        let (aim_local, speed) = if along_s > 0.0 {
            let side = if lat >= 0.0 { 1.0 } else { -1.0 };
            let aim = if along_s < 0.5 && lat.abs() < hw + 0.6 {
                [0.8, lat, ver]
            } else if lat.abs() < hw + 0.6 {
                [along_s, side * (hw + 0.9), ver]
            } else {
                [-1.5, side * (hw + 0.9), 0.0]
            };
            (aim, 1.5)
        } else {
            let excess = (off - allowed).max(0.0);
            let cap = (0.8 - 10.0 * excess).max((along_s + 0.3).min(-0.3));
            let along = (along_s + self.cfg.lookahead_m).min(cap);
            let closeness = (1.0 - along_s.abs() / 1.5).max(0.0);
            let cruise = self.cfg.cruise_mps.min(self.cfg.speed_cap_mps);
            (
                [along, 0.0, 0.0],
                cruise * (1.0 - closeness * excess * 3.0).max(0.4),
            )
        };
        let d = sub(g.to_world(aim_local), pos);
        let n = norm(d);
        if n < 1e-6 {
            return [0.0; 3];
        }
        let mut k = speed / n;
        if n < 1.0 {
            k *= n;
        }
        scale(d, k)
    }

    fn projectile_at(p: &ProjectileView, t: f64) -> V3 {
        [
            p.position[0] + p.velocity[0] * t,
            p.position[1] + p.velocity[1] * t,
            p.position[2] + (p.velocity[2] - 0.5 * GRAVITY * t) * t,
        ]
    }

    /// Threats: (projectile, time of closest approach, safety radius).
    fn threats<'a>(&self, s: &'a Situation) -> Vec<(&'a ProjectileView, f64, f64)> {
        let (pd, vd) = (s.drone_position, s.drone_velocity);
        let mut out = Vec::new();
        for pr in &s.projectiles {
            let safety = pr.radius_m + self.cfg.drone_radius_m + self.cfg.safety_margin_m;
            let (mut best_d, mut best_t) = (f64::INFINITY, 0.0);
            for &t in &self.times {
                let r = sub(Self::projectile_at(pr, t), add(pd, scale(vd, t)));
                let d = dot(r, r);
                if d < best_d {
                    (best_d, best_t) = (d, t);
                }
            }
            if best_d.sqrt() < safety {
                out.push((pr, best_t, safety));
            }
        }
        out
    }

    fn dodge(&self, s: &Situation) -> Option<V3> {
        let threats = self.threats(s);
        let (pr0, t0, _) = *threats.iter().min_by(|a, b| a.1.total_cmp(&b.1))?;
        let (pd, vd) = (s.drone_position, s.drone_velocity);
        let t_last = self
            .cfg
            .horizon_s
            .min(threats.iter().map(|t| t.1).fold(f64::MIN, f64::max) + 0.3);
        let times: Vec<f64> = self
            .times
            .iter()
            .copied()
            .filter(|t| *t <= t_last)
            .collect();
        let u = [
            pr0.velocity[0] - vd[0],
            pr0.velocity[1] - vd[1],
            pr0.velocity[2] - GRAVITY * t0 - vd[2],
        ];
        let un = match norm(u) {
            n if n > 0.0 => n,
            _ => 1.0,
        };
        let u = scale(u, 1.0 / un);
        let reference = if u[2].abs() < 0.9 {
            [0.0, 0.0, 1.0]
        } else {
            [1.0, 0.0, 0.0]
        };
        let e1 = cross(u, reference);
        let e1 = scale(e1, 1.0 / norm(e1));
        let e2 = cross(u, e1);
        let mut candidates: Vec<V3> = (0..12)
            .map(|k| {
                let a = 2.0 * PI * k as f64 / 12.0;
                add(scale(e1, a.cos()), scale(e2, a.sin()))
            })
            .collect();
        let gn = s.gate.normal();
        candidates.push(gn);
        candidates.push(scale(gn, -1.0));
        let steer = self.steer(s);
        let sn = match norm(steer) {
            n if n > 0.0 => n,
            _ => 1.0,
        };
        let (cap, tau) = (self.cfg.speed_cap_mps, self.cfg.tau_s);
        let mut best: Option<V3> = None;
        let mut best_score = f64::NEG_INFINITY;
        for d in candidates {
            let vc = scale(d, cap);
            let mut clear = f64::INFINITY;
            let mut hazard: f64 = 0.0;
            for &t in &times {
                let f = tau * (1.0 - (-t / tau).exp());
                let q = add(add(pd, scale(vc, t)), scale(sub(vd, vc), f));
                for (pr, _, safety) in &threats {
                    clear = clear.min(norm(sub(Self::projectile_at(pr, t), q)) - safety);
                }
                if q[2] < self.cfg.min_height_m {
                    hazard = hazard.max(self.cfg.min_height_m - q[2]);
                }
                let fc = self.frame_clearance(&s.gate, q) - self.cfg.drone_radius_m - 0.05;
                if fc < 0.0 {
                    hazard = hazard.max(-fc);
                }
                if q[2] > self.cfg.ceiling_m - 0.3 {
                    hazard = hazard.max(q[2] - self.cfg.ceiling_m + 0.3);
                }
            }
            let along = dot(d, steer) / sn;
            let score = clear.min(0.3) - 4.0 * hazard + 0.05 * along;
            if score > best_score {
                (best, best_score) = (Some(d), score);
            }
        }
        best
    }

    /// Approximate distance from `q` to the gate's frame and post, m.
    fn frame_clearance(&self, g: &GateView, q: V3) -> f64 {
        let [s, a, b] = g.to_local(q);
        let (hw, hh) = (g.width_m / 2.0, g.height_m / 2.0);
        let (t, dd) = (self.cfg.bar_thickness_m, self.cfg.bar_depth_m / 2.0);
        let (ow, oh) = (hw + t, hh + t);
        let ds = (s.abs() - dd).max(0.0);
        let (aa, bb) = (a.abs(), b.abs());
        let plane = if aa <= hw && bb <= hh {
            (hw - aa).min(hh - bb)
        } else {
            (aa - ow).max(0.0).hypot((bb - oh).max(0.0))
        };
        let mut dist = ds.hypot(plane);
        let (bottom, ground) = (-oh, -g.centre[2]);
        if b < bottom {
            let post_plane = (aa - t / 2.0).max(0.0);
            let below = if b >= ground { 0.0 } else { ground - b };
            dist = dist.min(ds.hypot(post_plane.hypot(below)));
        }
        dist
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gate_ahead() -> GateView {
        GateView {
            centre: [3.0, 0.0, 1.0],
            yaw: 0.0,
            width_m: 0.8,
            height_m: 0.8,
        }
    }

    fn situation(pos: V3, vel: V3, projectiles: Vec<ProjectileView>) -> Situation {
        Situation {
            drone_position: pos,
            drone_velocity: vel,
            gate: gate_ahead(),
            projectiles,
        }
    }

    #[test]
    fn on_the_gate_axis_the_expert_flies_straight_at_cruise_speed() {
        let mut e = Expert::new(ExpertConfig::default());
        let v = e.act(&situation([0.0, 0.0, 1.0], [0.0; 3], vec![]));
        assert!(
            (v[0] - 2.5).abs() < 1e-9 && v[1].abs() < 1e-9 && v[2].abs() < 1e-9,
            "{v:?}"
        );
        assert!(!e.dodging);
    }

    #[test]
    fn off_axis_the_expert_steers_back_towards_the_axis() {
        let mut e = Expert::new(ExpertConfig::default());
        let v = e.act(&situation([0.0, 1.0, 1.5], [0.0; 3], vec![]));
        assert!(v[0] > 0.0 && v[1] < 0.0 && v[2] < 0.0, "{v:?}");
    }

    #[test]
    fn a_projectile_on_a_collision_course_triggers_a_full_speed_side_step() {
        let mut e = Expert::new(ExpertConfig::default());
        // Thrown from 3 m to the side at 8 m/s, at the drone's height (gravity compensated).
        let flight = 3.0 / 8.0;
        let p = ProjectileView {
            position: [0.0, 3.0, 1.0],
            velocity: [0.0, -8.0, 0.5 * GRAVITY * flight],
            radius_m: 0.05,
        };
        let v = e.act(&situation([0.0, 0.0, 1.0], [0.0; 3], vec![p]));
        assert!(e.dodging);
        assert!(norm(v) > 2.9, "{v:?}");
    }

    #[test]
    fn a_projectile_that_misses_by_far_is_ignored() {
        let mut e = Expert::new(ExpertConfig::default());
        let p = ProjectileView {
            position: [0.0, 3.0, 1.0],
            velocity: [0.0, 0.0, -5.0],
            radius_m: 0.05,
        };
        e.act(&situation([0.0, 0.0, 1.0], [0.0; 3], vec![p]));
        assert!(!e.dodging);
    }

    #[test]
    fn frame_clearance_is_zero_on_the_bar_and_positive_in_the_opening() {
        let e = Expert::new(ExpertConfig::default());
        let g = gate_ahead();
        assert!((e.frame_clearance(&g, [3.0, 0.0, 1.0]) - 0.4).abs() < 1e-9);
        assert_eq!(e.frame_clearance(&g, [3.0, 0.45, 1.0]), 0.0);
    }
}
