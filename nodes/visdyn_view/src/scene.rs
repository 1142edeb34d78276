//! What the graph's topics say, kept as the view's state and drawn as
//! Foxglove's 3D scene (sans-io: no sockets, no DDS; the node and the bag
//! viewer feed it messages and log what it returns).
//!
//! Frames (REP 103 / REP 105): `map` is the simulator's world frame (ENU,
//! the messages' `world`, published as an identity child of `map` so the
//! forwarded ROS topics resolve); `odom` = `map` (the simulator's odometry
//! is its truth: identity); `base_link` follows `/odom`.
//!
//! The scene is sent whole each time (a deletion of everything, then every
//! entity), so a viewer that connects late sees all of it at the next update.
//! Gates appear as the bridge names them on `/visdyn/target_gate` (the
//! target, then the passed ones, which stay); the course's later gates are
//! not on any topic and are not drawn before they become the target.

use std::collections::BTreeMap;

use foxglove::messages as fx;
use visdyn_msgs::{builtin_interfaces::Time, geometry_msgs, nav_msgs, visdyn_msgs as vm};

pub const FRAME_MAP: &str = "map";
pub const FRAME_ODOM: &str = "odom";
pub const FRAME_BASE: &str = "base_link";
/// The frame id the simulator's messages carry for the world.
pub const FRAME_WORLD: &str = "world";

/// Bar thickness of a drawn gate, m.
const GATE_BAR_M: f64 = 0.08;
/// How many path points are kept (the oldest go first).
pub const DEFAULT_MAX_PATH: usize = 4000;
/// Command arrows: metres drawn per m/s.
const ARROW_S: f64 = 0.5;

/// Nanoseconds of a ROS time (negative times count as 0).
pub fn nanos(t: &Time) -> u64 {
    if t.sec < 0 {
        return 0;
    }
    t.sec as u64 * 1_000_000_000 + u64::from(t.nanosec)
}

/// A Foxglove timestamp from nanoseconds.
pub fn stamp(ns: u64) -> fx::Timestamp {
    let sec = (ns / 1_000_000_000).min(u64::from(u32::MAX)) as u32;
    fx::Timestamp::new(sec, (ns % 1_000_000_000) as u32)
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Quat {
    w: f64,
    x: f64,
    y: f64,
    z: f64,
}

impl Quat {
    const IDENTITY: Quat = Quat {
        w: 1.0,
        x: 0.0,
        y: 0.0,
        z: 0.0,
    };

    fn of(q: &geometry_msgs::Quaternion) -> Self {
        let n = (q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z).sqrt();
        if !(n.is_finite() && n > 1e-9) {
            return Quat::IDENTITY;
        }
        Quat {
            w: q.w / n,
            x: q.x / n,
            y: q.y / n,
            z: q.z / n,
        }
    }

    /// The rotation taking +x to `d` (no roll); identity for a zero vector.
    fn pointing(d: [f64; 3]) -> Self {
        let h = d[0].hypot(d[1]);
        let yaw = d[1].atan2(d[0]);
        let pitch = -d[2].atan2(h);
        let (sy, cy) = (yaw / 2.0).sin_cos();
        let (sp, cp) = (pitch / 2.0).sin_cos();
        Quat {
            w: cy * cp,
            x: -sy * sp,
            y: cy * sp,
            z: sy * cp,
        }
    }

    fn rotate(&self, v: [f64; 3]) -> [f64; 3] {
        // v' = v + 2 r x (r x v + w v), r = (x, y, z)
        let r = [self.x, self.y, self.z];
        let c1 = cross(r, v);
        let t = [
            c1[0] + self.w * v[0],
            c1[1] + self.w * v[1],
            c1[2] + self.w * v[2],
        ];
        let c2 = cross(r, t);
        [v[0] + 2.0 * c2[0], v[1] + 2.0 * c2[1], v[2] + 2.0 * c2[2]]
    }

    fn fx(&self) -> fx::Quaternion {
        fx::Quaternion {
            x: self.x,
            y: self.y,
            z: self.z,
            w: self.w,
        }
    }
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn v3(p: [f64; 3]) -> fx::Vector3 {
    fx::Vector3 {
        x: p[0],
        y: p[1],
        z: p[2],
    }
}

fn pose(p: [f64; 3], q: Quat) -> fx::Pose {
    fx::Pose {
        position: Some(v3(p)),
        orientation: Some(q.fx()),
    }
}

fn color(r: f64, g: f64, b: f64, a: f64) -> fx::Color {
    fx::Color { r, g, b, a }
}

fn finite3(v: [f64; 3]) -> bool {
    v.iter().all(|x| x.is_finite())
}

/// A gate the bridge has named.
#[derive(Debug, Clone, PartialEq)]
pub struct GateView {
    pub index: u32,
    /// The stamp of the message that named it last.
    pub stamp_ns: u64,
    pub position: [f64; 3],
    orientation: Quat,
    pub width: f64,
    pub height: f64,
}

/// A projectile as the truth gives it.
#[derive(Debug, Clone, PartialEq)]
pub struct ProjectileView {
    pub id: u32,
    pub position: [f64; 3],
    pub radius: f64,
}

/// The drone's pose as `/odom` gives it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DronePose {
    pub stamp_ns: u64,
    pub position: [f64; 3],
    orientation: Quat,
}

impl DronePose {
    pub fn yaw(&self) -> f64 {
        let q = self.orientation;
        (2.0 * (q.w * q.z + q.x * q.y)).atan2(1.0 - 2.0 * (q.y * q.y + q.z * q.z))
    }
}

/// The episode's running score (from `/visdyn/episode`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Score {
    pub episode_index: u32,
    pub episode_seed: u64,
    pub step: u32,
    pub gates_passed: u32,
    pub gate_count: u32,
    pub hits: u32,
    pub condition: String,
    /// The last DONE's outcome, empty while the episode runs.
    pub outcome: String,
}

/// The view's state.
#[derive(Debug, Clone)]
pub struct Scene {
    gates: BTreeMap<u32, GateView>,
    target: Option<u32>,
    course_complete: bool,
    drone: Option<DronePose>,
    path: Vec<[f64; 3]>,
    max_path: usize,
    projectiles: Vec<ProjectileView>,
    projectiles_stamp_ns: u64,
    /// The policy's velocity target in the world frame, m/s.
    velocity_target: Option<[f64; 3]>,
    /// The frame /cmd_vel is flown in, from the velocity target's frame_id.
    command_heading: bool,
    cmd_vel: Option<[f64; 3]>,
    /// The dynamics module's last estimate in the map frame (with a decoder).
    estimate: Option<(u64, crate::decoder::Decoded)>,
    pub score: Score,
}

impl Default for Scene {
    fn default() -> Self {
        Self::new(DEFAULT_MAX_PATH)
    }
}

impl Scene {
    pub fn new(max_path: usize) -> Self {
        Scene {
            gates: BTreeMap::new(),
            target: None,
            course_complete: false,
            drone: None,
            path: Vec::new(),
            max_path: max_path.max(2),
            projectiles: Vec::new(),
            projectiles_stamp_ns: 0,
            velocity_target: None,
            command_heading: false,
            cmd_vel: None,
            estimate: None,
            score: Score::default(),
        }
    }

    pub fn drone(&self) -> Option<&DronePose> {
        self.drone.as_ref()
    }

    pub fn gates(&self) -> impl Iterator<Item = &GateView> {
        self.gates.values()
    }

    pub fn target(&self) -> Option<u32> {
        if self.course_complete {
            None
        } else {
            self.target
        }
    }

    pub fn projectiles(&self) -> &[ProjectileView] {
        &self.projectiles
    }

    pub fn path(&self) -> &[[f64; 3]] {
        &self.path
    }

    /// `/odom`: the drone's pose; returns the frame transforms to log.
    pub fn on_odom(&mut self, m: &nav_msgs::Odometry) -> Option<fx::FrameTransforms> {
        let p = &m.pose.pose.position;
        let position = [p.x, p.y, p.z];
        if !finite3(position) {
            return None;
        }
        let stamp_ns = nanos(&m.header.stamp);
        let orientation = Quat::of(&m.pose.pose.orientation);
        self.drone = Some(DronePose {
            stamp_ns,
            position,
            orientation,
        });
        if self.path.len() >= self.max_path {
            let drop = self.path.len() + 1 - self.max_path;
            self.path.drain(..drop);
        }
        self.path.push(position);
        let ident = Quat::IDENTITY;
        let tf = |parent: &str, child: &str, t: [f64; 3], q: Quat| fx::FrameTransform {
            timestamp: Some(stamp(stamp_ns)),
            parent_frame_id: parent.into(),
            child_frame_id: child.into(),
            translation: Some(v3(t)),
            rotation: Some(q.fx()),
        };
        Some(fx::FrameTransforms {
            transforms: vec![
                tf(FRAME_MAP, FRAME_WORLD, [0.0; 3], ident),
                tf(FRAME_MAP, FRAME_ODOM, [0.0; 3], ident),
                tf(FRAME_ODOM, FRAME_BASE, position, orientation),
            ],
        })
    }

    /// `/visdyn/target_gate`.
    pub fn on_gate(&mut self, m: &vm::Gate) {
        let p = &m.pose.position;
        let position = [p.x, p.y, p.z];
        if !(finite3(position) && m.opening_width.is_finite() && m.opening_height.is_finite()) {
            return;
        }
        self.gates.insert(
            m.gate_index,
            GateView {
                index: m.gate_index,
                stamp_ns: nanos(&m.header.stamp),
                position,
                orientation: Quat::of(&m.pose.orientation),
                width: m.opening_width.max(0.0),
                height: m.opening_height.max(0.0),
            },
        );
        self.target = Some(m.gate_index);
        self.course_complete = m.course_complete;
        self.score.gate_count = m.gate_count;
    }

    /// `/visdyn/projectiles`.
    pub fn on_projectiles(&mut self, m: &vm::ProjectileArray) {
        self.projectiles_stamp_ns = nanos(&m.header.stamp);
        self.projectiles = m
            .projectiles
            .iter()
            .filter(|p| finite3([p.position.x, p.position.y, p.position.z]))
            .map(|p| ProjectileView {
                id: p.projectile_id,
                position: [p.position.x, p.position.y, p.position.z],
                radius: if p.radius.is_finite() {
                    p.radius.max(0.0)
                } else {
                    0.0
                },
            })
            .collect();
    }

    /// `/visdyn/velocity_target` (world or heading frame by its frame_id).
    pub fn on_velocity_target(&mut self, m: &geometry_msgs::TwistStamped) {
        self.command_heading = m.header.frame_id == "heading";
        let l = &m.twist.linear;
        self.velocity_target = self.to_world([l.x, l.y, l.z]);
    }

    /// `/cmd_vel` (in the frame of the velocity targets).
    pub fn on_cmd_vel(&mut self, m: &geometry_msgs::Twist) {
        let l = &m.linear;
        self.cmd_vel = self.to_world([l.x, l.y, l.z]);
    }

    fn to_world(&self, v: [f64; 3]) -> Option<[f64; 3]> {
        if !finite3(v) {
            return None;
        }
        if !self.command_heading {
            return Some(v);
        }
        let yaw = self.drone.as_ref()?.yaw();
        let (s, c) = yaw.sin_cos();
        Some([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])
    }

    /// `/visdyn/dynamics` decoded to metres (see [`crate::decoder`]).
    pub fn on_estimate(&mut self, stamp_ns: u64, decoded: crate::decoder::Decoded) {
        self.estimate = Some((stamp_ns, decoded));
    }

    /// `/visdyn/episode`: the score, and the event as a log line to show.
    pub fn on_event(&mut self, m: &vm::EpisodeEvent) -> fx::Log {
        if m.event == vm::EpisodeEvent::RESET {
            let keep = self.max_path;
            *self = Scene::new(keep);
        }
        let s = &mut self.score;
        s.episode_index = m.episode_index;
        s.episode_seed = m.episode_seed;
        s.step = m.step;
        s.gates_passed = m.gates_passed;
        s.hits = m.hits;
        s.condition = m.condition.clone();
        s.outcome = if m.event == vm::EpisodeEvent::DONE {
            m.outcome.clone()
        } else {
            String::new()
        };
        let (what, level) = match m.event {
            vm::EpisodeEvent::RESET => ("reset", fx::log::Level::Info),
            vm::EpisodeEvent::GATE_PASSED => ("gate passed", fx::log::Level::Info),
            vm::EpisodeEvent::HIT => ("hit", fx::log::Level::Warning),
            vm::EpisodeEvent::CRASH => ("crash", fx::log::Level::Error),
            vm::EpisodeEvent::DONE => ("done", fx::log::Level::Info),
            _ => ("unknown event", fx::log::Level::Warning),
        };
        let mut message = format!(
            "episode {} (seed {}) step {}: {what}; gate {} ; gates {} hits {}",
            m.episode_index, m.episode_seed, m.step, m.gate_index, m.gates_passed, m.hits
        );
        if !m.outcome.is_empty() {
            message.push_str(&format!("; outcome {}", m.outcome));
        }
        if !m.detail.is_empty() {
            message.push_str(&format!(" ({})", m.detail));
        }
        fx::Log {
            timestamp: Some(stamp(nanos(&m.header.stamp))),
            level: level as i32,
            message,
            name: "visdyn_bridge".into(),
            file: String::new(),
            line: 0,
        }
    }

    /// The whole scene at `stamp_ns`.
    pub fn update(&self, stamp_ns: u64) -> fx::SceneUpdate {
        let ts = Some(stamp(stamp_ns));
        let entity = |id: &str, frame: &str| fx::SceneEntity {
            timestamp: ts,
            frame_id: frame.into(),
            id: id.into(),
            ..Default::default()
        };
        let mut entities = Vec::new();
        for g in self.gates.values() {
            let target = self.target() == Some(g.index);
            let passed = self.course_complete || self.target.is_some_and(|t| g.index < t);
            let c = if target {
                color(0.1, 0.9, 0.2, 1.0)
            } else if passed {
                color(0.6, 0.6, 0.6, 0.5)
            } else {
                color(1.0, 0.6, 0.1, 1.0)
            };
            let mut e = entity(&format!("gate/{}", g.index), FRAME_MAP);
            e.timestamp = Some(stamp(g.stamp_ns));
            let (hw, hh, t) = (g.width / 2.0, g.height / 2.0, GATE_BAR_M);
            // The opening spans the gate's y (width) and z (height); +x is the passage.
            let bars = [
                ([0.0, 0.0, hh + t / 2.0], [t, g.width + 2.0 * t, t]),
                ([0.0, 0.0, -hh - t / 2.0], [t, g.width + 2.0 * t, t]),
                ([0.0, hw + t / 2.0, 0.0], [t, t, g.height]),
                ([0.0, -hw - t / 2.0, 0.0], [t, t, g.height]),
            ];
            for (off, size) in bars {
                let o = g.orientation.rotate(off);
                let p = [
                    g.position[0] + o[0],
                    g.position[1] + o[1],
                    g.position[2] + o[2],
                ];
                e.cubes.push(fx::CubePrimitive {
                    pose: Some(pose(p, g.orientation)),
                    size: Some(v3(size)),
                    color: Some(c),
                });
            }
            e.texts.push(fx::TextPrimitive {
                pose: Some(pose(
                    [g.position[0], g.position[1], g.position[2] + hh + 0.3],
                    g.orientation,
                )),
                billboard: true,
                font_size: 14.0,
                scale_invariant: true,
                color: Some(c),
                text: if target {
                    format!("gate {} (target)", g.index)
                } else {
                    format!("gate {}", g.index)
                },
            });
            entities.push(e);
        }
        if let Some(d) = &self.drone {
            let mut e = entity("drone", FRAME_BASE);
            e.timestamp = Some(stamp(d.stamp_ns));
            e.frame_locked = true;
            let ident = Quat::IDENTITY;
            e.cubes.push(fx::CubePrimitive {
                pose: Some(pose([0.0; 3], ident)),
                size: Some(v3([0.3, 0.3, 0.06])),
                color: Some(color(0.2, 0.4, 1.0, 1.0)),
            });
            e.arrows.push(fx::ArrowPrimitive {
                pose: Some(pose([0.0; 3], ident)),
                shaft_length: 0.35,
                shaft_diameter: 0.03,
                head_length: 0.1,
                head_diameter: 0.08,
                color: Some(color(0.2, 0.4, 1.0, 1.0)),
            });
            entities.push(e);

            let mut cmds = entity("commands", FRAME_MAP);
            for (v, c) in [
                (self.velocity_target, color(1.0, 0.9, 0.1, 1.0)),
                (self.cmd_vel, color(0.1, 0.9, 0.9, 1.0)),
            ] {
                let Some(v) = v else { continue };
                let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
                if n < 1e-6 {
                    continue;
                }
                cmds.arrows.push(fx::ArrowPrimitive {
                    pose: Some(pose(d.position, Quat::pointing(v))),
                    shaft_length: (n * ARROW_S - 0.08).max(0.01),
                    shaft_diameter: 0.025,
                    head_length: 0.08,
                    head_diameter: 0.06,
                    color: Some(c),
                });
            }
            let s = &self.score;
            let mut text = format!(
                "episode {} · gates {}/{} · hits {} · {}",
                s.episode_index, s.gates_passed, s.gate_count, s.hits, s.condition
            );
            if !s.outcome.is_empty() {
                text.push_str(&format!(" · {}", s.outcome));
            }
            cmds.texts.push(fx::TextPrimitive {
                pose: Some(pose(
                    [d.position[0], d.position[1], d.position[2] + 0.5],
                    ident,
                )),
                billboard: true,
                font_size: 14.0,
                scale_invariant: true,
                color: Some(color(1.0, 1.0, 1.0, 1.0)),
                text,
            });
            entities.push(cmds);
        }
        if self.path.len() >= 2 {
            let mut e = entity("path", FRAME_MAP);
            e.lines.push(fx::LinePrimitive {
                r#type: fx::line_primitive::Type::LineStrip as i32,
                pose: Some(pose([0.0; 3], Quat::IDENTITY)),
                thickness: 2.0,
                scale_invariant: true,
                points: self
                    .path
                    .iter()
                    .map(|p| fx::Point3 {
                        x: p[0],
                        y: p[1],
                        z: p[2],
                    })
                    .collect(),
                color: Some(color(0.2, 0.4, 1.0, 0.8)),
                colors: Vec::new(),
                indices: Vec::new(),
            });
            entities.push(e);
        }
        // Each entity carries the stamp of the message it shows: the topics
        // of one step arrive in any order, so an update may hold the
        // projectiles of the step before its pose.
        let mut e = entity("projectiles/truth", FRAME_MAP);
        e.timestamp = Some(stamp(self.projectiles_stamp_ns));
        for p in &self.projectiles {
            e.spheres.push(fx::SpherePrimitive {
                pose: Some(pose(p.position, Quat::IDENTITY)),
                size: Some(v3([2.0 * p.radius; 3])),
                color: Some(color(1.0, 0.15, 0.15, 0.9)),
            });
        }
        entities.push(e);
        if let Some((t, est)) = &self.estimate {
            // the module's belief beside the truth: translucent, in the
            // truth's colours (projectiles orange-red, the gate green)
            let mut e = entity("estimates", FRAME_MAP);
            e.timestamp = Some(stamp(*t));
            let ident = Quat::IDENTITY;
            for (_slot, presence, p) in &est.projectiles {
                e.spheres.push(fx::SpherePrimitive {
                    pose: Some(pose(*p, ident)),
                    size: Some(v3([0.25; 3])),
                    color: Some(color(1.0, 0.5, 0.1, 0.25 + 0.5 * f64::from(*presence))),
                });
            }
            e.spheres.push(fx::SpherePrimitive {
                pose: Some(pose(est.gate, ident)),
                size: Some(v3([0.3; 3])),
                color: Some(color(0.1, 0.9, 0.2, 0.5)),
            });
            entities.push(e);
        }
        fx::SceneUpdate {
            deletions: vec![fx::SceneEntityDeletion {
                timestamp: ts,
                r#type: fx::scene_entity_deletion::Type::All as i32,
                id: String::new(),
            }],
            entities,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn odom(t: f64, p: [f64; 3], yaw: f64) -> nav_msgs::Odometry {
        let mut m = nav_msgs::Odometry::default();
        m.header.stamp = visdyn_msgs::time::time_from_secs(t);
        m.pose.pose.position = geometry_msgs::Point {
            x: p[0],
            y: p[1],
            z: p[2],
        };
        m.pose.pose.orientation = geometry_msgs::Quaternion {
            x: 0.0,
            y: 0.0,
            z: (yaw / 2.0).sin(),
            w: (yaw / 2.0).cos(),
        };
        m
    }

    #[test]
    fn pointing_takes_x_to_the_direction() {
        for d in [
            [1.0, 0.0, 0.0],
            [0.0, 2.0, 0.0],
            [1.0, -1.0, 0.5],
            [0.0, 0.0, -1.0],
        ] {
            let q = Quat::pointing(d);
            let r = q.rotate([1.0, 0.0, 0.0]);
            let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            for k in 0..3 {
                assert!((r[k] - d[k] / n).abs() < 1e-9, "{d:?} -> {r:?}");
            }
        }
    }

    #[test]
    fn odom_gives_rep105_transforms_and_a_bounded_path() {
        let mut s = Scene::new(3);
        for k in 0..5 {
            let tf = s
                .on_odom(&odom(k as f64 * 0.1, [k as f64, 0.0, 1.0], 0.3))
                .unwrap();
            let base = &tf.transforms[2];
            assert_eq!(
                (base.parent_frame_id.as_str(), base.child_frame_id.as_str()),
                ("odom", "base_link")
            );
            assert_eq!(base.translation.as_ref().unwrap().x, k as f64);
        }
        assert_eq!(
            s.path(),
            &[[2.0, 0.0, 1.0], [3.0, 0.0, 1.0], [4.0, 0.0, 1.0]]
        );
        assert!((s.drone().unwrap().yaw() - 0.3).abs() < 1e-12);
        assert!(s.on_odom(&odom(1.0, [f64::NAN, 0.0, 0.0], 0.0)).is_none());
        assert_eq!(s.path().len(), 3);
    }

    #[test]
    fn heading_commands_are_drawn_in_the_world_frame() {
        let mut s = Scene::default();
        s.on_odom(&odom(0.0, [0.0; 3], std::f64::consts::FRAC_PI_2));
        let mut vt = geometry_msgs::TwistStamped::default();
        vt.header.frame_id = "heading".into();
        vt.twist.linear.x = 2.0;
        s.on_velocity_target(&vt);
        let w = s.velocity_target.unwrap();
        assert!(w[0].abs() < 1e-9 && (w[1] - 2.0).abs() < 1e-9, "{w:?}");
        let mut cmd = geometry_msgs::Twist::default();
        cmd.linear.x = f64::NAN;
        s.on_cmd_vel(&cmd);
        assert!(s.cmd_vel.is_none());
    }

    #[test]
    fn gates_accumulate_and_a_reset_clears_the_scene() {
        let mut s = Scene::default();
        s.on_odom(&odom(0.0, [0.0; 3], 0.0));
        for i in 0..2 {
            let mut g = vm::Gate {
                gate_index: i,
                gate_count: 5,
                ..Default::default()
            };
            g.pose.position.x = 3.0 * (i + 1) as f64;
            g.pose.orientation.w = 1.0;
            g.opening_width = 1.0;
            g.opening_height = 0.8;
            s.on_gate(&g);
        }
        assert_eq!(s.target(), Some(1));
        let u = s.update(0);
        let ids: Vec<_> = u.entities.iter().map(|e| e.id.as_str()).collect();
        assert!(ids.contains(&"gate/0") && ids.contains(&"gate/1") && ids.contains(&"drone"));
        let gate1 = u.entities.iter().find(|e| e.id == "gate/1").unwrap();
        assert_eq!(gate1.cubes.len(), 4);
        assert_eq!(
            gate1.cubes[0].color.unwrap().g,
            0.9,
            "the target is drawn green"
        );
        let reset = vm::EpisodeEvent {
            event: vm::EpisodeEvent::RESET,
            episode_index: 1,
            ..Default::default()
        };
        let log = s.on_event(&reset);
        assert!(log.message.contains("reset"));
        assert_eq!(s.gates().count(), 0);
        assert_eq!(s.score.episode_index, 1);
        assert_eq!(s.update(0).deletions.len(), 1);
    }
}
