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

/// The rows of one step's truth, with `max_projectiles` (P_max) projectile
/// rows: projectiles beyond P_max are left out.
pub fn privileged_rows(
    projectiles: &visdyn_msgs::ProjectileArray,
    gate: &visdyn_msgs::Gate,
    max_projectiles: usize,
) -> PrivilegedRows {
    let mut rows = Vec::with_capacity((max_projectiles + 1) * ROW_FEATURES);
    let mut mask = Vec::with_capacity(max_projectiles + 1);
    for i in 0..max_projectiles {
        match projectiles.projectiles.get(i) {
            Some(p) => {
                rows.extend(row(
                    &p.relative_position,
                    &p.relative_velocity,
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
    let yaw = yaw_of(&gate.pose.orientation);
    rows.extend(row(
        &gate.relative_position,
        &gate.relative_velocity,
        gate.distance,
        [yaw.cos(), yaw.sin()],
    ));
    mask.push(1.0);
    PrivilegedRows { rows, mask }
}
