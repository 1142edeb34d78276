//! The privileged-truth rows the models take (docs/models.md "Privileged
//! inputs", the simulator's layout): `P_max` projectile rows in message order
//! (the bridge sends them nearest first), then the target-gate row, each of
//! [`ROW_FEATURES`] values; absent projectiles are zero rows with mask 0.
//!
//! | column | projectile row | gate row |
//! |---|---|---|
//! | 0-2 | relative position | relative position of the gate centre |
//! | 3-5 | relative velocity | minus the drone's velocity |
//! | 6 | distance | distance |
//! | 7-8 | 0 | gate yaw as (cos, sin) |
//!
//! One function for everything that builds these rows from messages: the
//! dynamics node's pass-through, the bag dataset reader, the replay evaluation.
//!
//! The messages carry world-frame (ENU) vectors; [`privileged_rows_in`] with
//! [`RowFrame::Heading`] gives the rows of a heading-frame policy (the
//! simulator's `control.command_frame = "heading"`): positions and velocities
//! rotated by minus the drone's yaw, which the gate message fixes (the gate's
//! yaw minus `relative_yaw`), and the gate yaw taken relative to the heading.

use crate::{geometry_msgs, visdyn_msgs};

/// Features per token row (the simulator's `TOKEN_WIDTH`).
pub const ROW_FEATURES: usize = 9;

/// Rows `(P_max + 1) x ROW_FEATURES` (row-major) and their mask `P_max + 1`.
#[derive(Debug, Clone, PartialEq)]
pub struct PrivilegedRows {
    /// Row-major `(P_max + 1, ROW_FEATURES)`.
    pub rows: Vec<f32>,
    /// 1 for a present row, 0 for an absent projectile; the gate row is 1.
    pub mask: Vec<f32>,
}

fn row(
    rel: &geometry_msgs::Vector3,
    vel: &geometry_msgs::Vector3,
    dist: f64,
    extra: [f64; 2],
) -> [f32; ROW_FEATURES] {
    [
        rel.x, rel.y, rel.z, vel.x, vel.y, vel.z, dist, extra[0], extra[1],
    ]
    .map(|v| v as f32)
}

/// Yaw (rad) of a quaternion, about +z.
pub fn yaw_of(q: &geometry_msgs::Quaternion) -> f64 {
    (2.0 * (q.w * q.z + q.x * q.y)).atan2(1.0 - 2.0 * (q.y * q.y + q.z * q.z))
}

/// The frame of the rows: the policy's action frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum RowFrame {
    /// World ENU, as the messages carry them.
    #[default]
    World,
    /// The drone's yaw frame (x along the heading, y left, z up).
    Heading,
}

/// [`privileged_rows`] in `frame`. The heading rotation works on the
/// messages' f64 values and rounds once, with the arithmetic the simulator
/// uses for its own heading-frame rows (`World._observation`), so that the
/// graph and the direct path feed a policy the same f32 rows.
pub fn privileged_rows_in(
    projectiles: &visdyn_msgs::ProjectileArray,
    gate: &visdyn_msgs::Gate,
    max_projectiles: usize,
    frame: RowFrame,
) -> PrivilegedRows {
    match frame {
        RowFrame::World => privileged_rows(projectiles, gate, max_projectiles),
        RowFrame::Heading => {
            let yaw = yaw_of(&gate.pose.orientation) - gate.relative_yaw;
            let (c, s) = (yaw.cos(), yaw.sin());
            let turn = |v: &geometry_msgs::Vector3| geometry_msgs::Vector3 {
                x: c * v.x + s * v.y,
                y: -s * v.x + c * v.y,
                z: v.z,
            };
            rows_with(projectiles, gate, max_projectiles, turn, gate.relative_yaw)
        }
    }
}

/// The rows of one step's truth, with `max_projectiles` (P_max) projectile
/// rows: projectiles beyond P_max are left out.
pub fn privileged_rows(
    projectiles: &visdyn_msgs::ProjectileArray,
    gate: &visdyn_msgs::Gate,
    max_projectiles: usize,
) -> PrivilegedRows {
    let gate_yaw = yaw_of(&gate.pose.orientation);
    rows_with(projectiles, gate, max_projectiles, |v| v.clone(), gate_yaw)
}

/// The rows with every message vector passed through `turn` (the frame) and
/// the gate's yaw columns from `gate_yaw`.
fn rows_with(
    projectiles: &visdyn_msgs::ProjectileArray,
    gate: &visdyn_msgs::Gate,
    max_projectiles: usize,
    turn: impl Fn(&geometry_msgs::Vector3) -> geometry_msgs::Vector3,
    gate_yaw: f64,
) -> PrivilegedRows {
    let mut rows = Vec::with_capacity((max_projectiles + 1) * ROW_FEATURES);
    let mut mask = Vec::with_capacity(max_projectiles + 1);
    for i in 0..max_projectiles {
        match projectiles.projectiles.get(i) {
            Some(p) => {
                rows.extend(row(
                    &turn(&p.relative_position),
                    &turn(&p.relative_velocity),
                    p.distance,
                    [0.0, 0.0],
                ));
                mask.push(1.0);
            }
            None => {
                rows.extend([0.0f32; ROW_FEATURES]);
                mask.push(0.0);
            }
        }
    }
    rows.extend(row(
        &turn(&gate.relative_position),
        &turn(&gate.relative_velocity),
        gate.distance,
        [gate_yaw.cos(), gate_yaw.sin()],
    ));
    mask.push(1.0);
    PrivilegedRows { rows, mask }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    fn v(x: f64, y: f64, z: f64) -> geometry_msgs::Vector3 {
        geometry_msgs::Vector3 { x, y, z }
    }

    /// The drone at yaw +90 deg (facing world +y); the gate 3 m north of it,
    /// facing north-east (yaw 45 deg); one projectile 1 m east coming from the east.
    fn scene() -> (visdyn_msgs::ProjectileArray, visdyn_msgs::Gate) {
        let gate_yaw = FRAC_PI_2 / 2.0;
        let gate = visdyn_msgs::Gate {
            pose: geometry_msgs::Pose {
                orientation: geometry_msgs::Quaternion {
                    x: 0.0,
                    y: 0.0,
                    z: (gate_yaw / 2.0).sin(),
                    w: (gate_yaw / 2.0).cos(),
                },
                ..Default::default()
            },
            relative_position: v(0.0, 3.0, 0.5),
            relative_velocity: v(0.0, -2.0, 0.0),
            relative_yaw: gate_yaw - FRAC_PI_2,
            distance: 3.04,
            ..Default::default()
        };
        let p = visdyn_msgs::Projectile {
            relative_position: v(1.0, 0.0, 0.0),
            relative_velocity: v(-4.0, 0.0, 1.0),
            distance: 1.0,
            ..Default::default()
        };
        let arr = visdyn_msgs::ProjectileArray {
            max_projectiles: 2,
            projectiles: vec![p],
            ..Default::default()
        };
        (arr, gate)
    }

    #[test]
    fn heading_rows_are_the_world_rows_seen_from_the_drone() {
        let (arr, gate) = scene();
        let world = privileged_rows_in(&arr, &gate, 2, RowFrame::World);
        assert_eq!(world, privileged_rows(&arr, &gate, 2));
        let h = privileged_rows_in(&arr, &gate, 2, RowFrame::Heading);
        assert_eq!(h.mask, vec![1.0, 0.0, 1.0]);
        let row = |r: &PrivilegedRows, i: usize| r.rows[i * 9..(i + 1) * 9].to_vec();
        let close = |a: Vec<f32>, b: [f32; 9]| {
            for (x, y) in a.iter().zip(b) {
                assert!((x - y).abs() < 1e-6, "{a:?} vs {b:?}");
            }
        };
        // the gate straight ahead, the drone flying forward, the gate turned 45 deg right
        let s = std::f32::consts::FRAC_1_SQRT_2;
        close(row(&h, 2), [3.0, 0.0, 0.5, -2.0, 0.0, 0.0, 3.04, s, -s]);
        // the projectile on the right (east = -y for a drone facing north), coming at it
        close(row(&h, 0), [0.0, -1.0, 0.0, 0.0, 4.0, 1.0, 1.0, 0.0, 0.0]);
        close(row(&h, 1), [0.0; 9]);
    }
}
