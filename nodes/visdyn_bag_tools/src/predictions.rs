//! The dynamics module's anticipated positions as a bag recorded them
//! (`DynamicsEstimate.horizons_s` / `predicted_positions`), scored against
//! the bag's own truth (issue 27, item 5): `bag_eval --predictions`.
//!
//! For every estimate at frame time t that carries predictions:
//! - the frame's rows' yaw (the heading frame: the target gate's pose yaw
//!   minus its `relative_yaw`, as `privileged_rows_in` rotates; 0 in the
//!   world frame);
//! - the projectiles in flight at t (`ProjectileArray` of the same stamp) are
//!   tied to the predicted projectile rows by the predicted *present*
//!   positions (the assignment of least summed distance);
//! - at each horizon h, the same projectile (by id) at t + h relative to the
//!   drone at t + h (`relative_position`, interpolated between the frames
//!   around t + h of the same episode), rotated into the frame at t; no truth
//!   once it has landed or hit, or past the episode's end;
//! - the gate row against the target gate of t (fixed in the world) relative
//!   to the drone at t + h (the drone's position from each later frame's gate
//!   message: its pose minus its relative position).
//!
//! Medians per horizon. A bag without any prediction is an error ("no
//! predictions in this bag"), never a table of zeros.

use std::collections::BTreeMap;

use serde::Serialize;
use visdyn_bags::dataset::stamp_nanos;
use visdyn_bags::reader::{RawMessage, ReadError};
use visdyn_msgs::privileged::yaw_of;
use visdyn_msgs::{msg, topics};

/// Why the predictions could not be scored.
#[derive(Debug, thiserror::Error)]
pub enum PredictionError {
    #[error(
        "no predictions in this bag: no /visdyn/dynamics estimate carries horizons_s \
         (a module without anticipation heads)"
    )]
    None,
    #[error(
        "no predictions in this bag: it was recorded before DynamicsEstimate had \
         horizons_s / predicted_positions (its schema lacks them)"
    )]
    OldSchema,
    #[error("horizon {asked} s: the recorded module was trained for the horizons {have:?} s only")]
    Horizon { asked: f32, have: Vec<f32> },
    #[error("estimate at {stamp_nanos} ns: {message}")]
    Malformed { stamp_nanos: u64, message: String },
    #[error(transparent)]
    Read(#[from] ReadError),
}

#[derive(Debug, Clone)]
struct Frame {
    horizons_s: Vec<f32>,
    /// rows * (1 + H) * 3
    positions: Vec<f32>,
    rows: usize,
}

#[derive(Debug, Clone)]
struct Truth {
    /// (id, relative position, world axes)
    projectiles: Vec<(u32, [f64; 3])>,
    /// The target gate: world position, relative position, the rows' yaw.
    gate: Option<([f64; 3], [f64; 3], f64)>,
}

/// Medians per horizon.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct PredictionSummary {
    pub horizons_s: Vec<f32>,
    pub estimates_with_predictions: usize,
    pub projectile_error_m: Vec<Option<f64>>,
    pub projectile_pairs: Vec<usize>,
    pub gate_error_m: Vec<Option<f64>>,
    pub gate_pairs: Vec<usize>,
    /// The predicted present positions against the truth now.
    pub projectile_present_error_m: Option<f64>,
    pub gate_present_error_m: Option<f64>,
}

impl PredictionSummary {
    /// The scores of one horizon only (an error naming the horizons there are).
    pub fn at_horizon(&self, h: f32) -> Result<PredictionSummary, PredictionError> {
        let k = self
            .horizons_s
            .iter()
            .position(|&x| (x - h).abs() < 1e-4)
            .ok_or_else(|| PredictionError::Horizon {
                asked: h,
                have: self.horizons_s.clone(),
            })?;
        Ok(PredictionSummary {
            horizons_s: vec![self.horizons_s[k]],
            projectile_error_m: vec![self.projectile_error_m[k]],
            projectile_pairs: vec![self.projectile_pairs[k]],
            gate_error_m: vec![self.gate_error_m[k]],
            gate_pairs: vec![self.gate_pairs[k]],
            ..self.clone()
        })
    }
}

/// Collects a bag's estimates and truth, then scores them.
#[derive(Debug)]
pub struct PredictionScorer {
    heading: bool,
    episode: u32,
    /// A /visdyn/dynamics channel whose schema predates the predictions.
    old_schema: bool,
    /// per episode: stamp -> frame / truth
    estimates: BTreeMap<u32, BTreeMap<u64, Frame>>,
    truth: BTreeMap<u32, BTreeMap<u64, Truth>>,
}

fn v3(v: &visdyn_msgs::geometry_msgs::Vector3) -> [f64; 3] {
    [v.x, v.y, v.z]
}

fn to_frame(v: [f64; 3], yaw: f64) -> [f64; 3] {
    let (s, c) = yaw.sin_cos();
    [c * v[0] + s * v[1], -s * v[0] + c * v[1], v[2]]
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn lerp(a: [f64; 3], b: [f64; 3], w: f64) -> [f64; 3] {
    [
        a[0] + (b[0] - a[0]) * w,
        a[1] + (b[1] - a[1]) * w,
        a[2] + (b[2] - a[2]) * w,
    ]
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let k = v.len() / 2;
    Some(if v.len() % 2 == 1 {
        v[k]
    } else {
        0.5 * (v[k - 1] + v[k])
    })
}

/// The assignment of `n` true objects to `rows` predicted rows (injective)
/// with the least summed distance; exact enumeration (P_max is small).
fn assign(pred: &[[f64; 3]], truth: &[[f64; 3]]) -> Vec<(usize, usize)> {
    fn go(
        k: usize,
        pred: &[[f64; 3]],
        truth: &[[f64; 3]],
        used: &mut Vec<bool>,
        cur: &mut Vec<(usize, usize)>,
        cost: f64,
        best: &mut (f64, Vec<(usize, usize)>),
    ) {
        if cost >= best.0 {
            return;
        }
        if k == truth.len() {
            *best = (cost, cur.clone());
            return;
        }
        for r in 0..pred.len() {
            if used[r] {
                continue;
            }
            used[r] = true;
            cur.push((r, k));
            go(
                k + 1,
                pred,
                truth,
                used,
                cur,
                cost + dist(pred[r], truth[k]),
                best,
            );
            cur.pop();
            used[r] = false;
        }
    }
    let truth = &truth[..truth.len().min(pred.len())];
    let mut best = (f64::INFINITY, Vec::new());
    go(
        0,
        pred,
        truth,
        &mut vec![false; pred.len()],
        &mut Vec::new(),
        0.0,
        &mut best,
    );
    best.1
}

impl PredictionScorer {
    /// `heading`: the rows (and predictions) are in the heading frame.
    pub fn new(heading: bool) -> Self {
        Self {
            heading,
            episode: 0,
            old_schema: false,
            estimates: BTreeMap::new(),
            truth: BTreeMap::new(),
        }
    }

    /// One message of the bag, in bag order.
    pub fn on_message(&mut self, m: &RawMessage) -> Result<(), PredictionError> {
        let topic = m.topic();
        if topic == topics::EPISODE.name {
            let e: msg::EpisodeEvent = m.decode()?;
            if e.event == msg::EpisodeEvent::RESET {
                self.episode = e.episode_index;
            }
        } else if topic == topics::DYNAMICS.name {
            if !m.channel.schema.contains("predicted_positions") {
                self.old_schema = true;
                return Ok(());
            }
            let d: msg::DynamicsEstimate = m.decode()?;
            if d.horizons_s.is_empty() {
                return Ok(());
            }
            let stamp = stamp_nanos(&d.header.stamp);
            let rows = d.token_count as usize;
            let want = rows * (1 + d.horizons_s.len()) * 3;
            if d.predicted_positions.len() != want {
                return Err(PredictionError::Malformed {
                    stamp_nanos: stamp,
                    message: format!(
                        "predicted_positions has {} values, token_count {rows} x (1 + {} \
                         horizons) x 3 = {want}",
                        d.predicted_positions.len(),
                        d.horizons_s.len()
                    ),
                });
            }
            self.estimates.entry(self.episode).or_default().insert(
                stamp,
                Frame {
                    horizons_s: d.horizons_s,
                    positions: d.predicted_positions,
                    rows,
                },
            );
        } else if topic == topics::PROJECTILES.name {
            let p: msg::ProjectileArray = m.decode()?;
            let stamp = stamp_nanos(&p.header.stamp);
            let t = self.truth_at(stamp);
            t.projectiles = p
                .projectiles
                .iter()
                .map(|q| (q.projectile_id, v3(&q.relative_position)))
                .collect();
        } else if topic == topics::TARGET_GATE.name {
            let g: msg::Gate = m.decode()?;
            let stamp = stamp_nanos(&g.header.stamp);
            let yaw = if self.heading {
                yaw_of(&g.pose.orientation) - g.relative_yaw
            } else {
                0.0
            };
            let p = &g.pose.position;
            let gate = ([p.x, p.y, p.z], v3(&g.relative_position), yaw);
            self.truth_at(stamp).gate = Some(gate);
        }
        Ok(())
    }

    fn truth_at(&mut self, stamp: u64) -> &mut Truth {
        self.truth
            .entry(self.episode)
            .or_default()
            .entry(stamp)
            .or_insert(Truth {
                projectiles: Vec::new(),
                gate: None,
            })
    }

    /// The scores; an error when the bag had no predictions.
    pub fn summary(&self) -> Result<PredictionSummary, PredictionError> {
        let first = self
            .estimates
            .values()
            .flat_map(|e| e.values())
            .next()
            .ok_or(if self.old_schema {
                PredictionError::OldSchema
            } else {
                PredictionError::None
            })?;
        let hz = first.horizons_s.clone();
        let nh = hz.len();
        let mut proj: Vec<Vec<f64>> = vec![Vec::new(); nh];
        let mut gate: Vec<Vec<f64>> = vec![Vec::new(); nh];
        let (mut proj_now, mut gate_now) = (Vec::new(), Vec::new());
        let mut count = 0;
        let empty = BTreeMap::new();
        for (ep, frames) in &self.estimates {
            let truth = self.truth.get(ep).unwrap_or(&empty);
            let stamps: Vec<u64> = truth.keys().copied().collect();
            for (&t, f) in frames {
                count += 1;
                if f.horizons_s != hz {
                    return Err(PredictionError::Malformed {
                        stamp_nanos: t,
                        message: format!("horizons {:?}, the bag's first {hz:?}", f.horizons_s),
                    });
                }
                let Some(now) = truth.get(&t) else { continue };
                let Some((gate_world, gate_rel, yaw)) = now.gate else {
                    continue;
                };
                let at = |r: usize, k: usize| -> [f64; 3] {
                    let o = (r * (1 + nh) + k) * 3;
                    let p = &f.positions[o..o + 3];
                    [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])]
                };
                // the truth at t + h: the frames around it, and the weight of the later
                let around = |h: f32| -> Option<(&Truth, &Truth, f64)> {
                    let target = t + (f64::from(h) * 1e9).round() as u64;
                    let i = stamps.partition_point(|&s| s < target);
                    let s1 = *stamps.get(i)?;
                    if s1 == target {
                        return Some((&truth[&s1], &truth[&s1], 0.0));
                    }
                    let s0 = *stamps.get(i.checked_sub(1)?)?;
                    let w = (target - s0) as f64 / (s1 - s0) as f64;
                    Some((&truth[&s0], &truth[&s1], w))
                };
                let p_rows = f.rows - 1;
                let present: Vec<[f64; 3]> = now
                    .projectiles
                    .iter()
                    .map(|(_, r)| to_frame(*r, yaw))
                    .collect();
                let pred_now: Vec<[f64; 3]> = (0..p_rows).map(|r| at(r, 0)).collect();
                for (row, k) in assign(&pred_now, &present) {
                    let id = now.projectiles[k].0;
                    proj_now.push(dist(pred_now[row], present[k]));
                    for (j, &h) in hz.iter().enumerate() {
                        let Some((a, b, w)) = around(h) else { continue };
                        let find = |x: &Truth| {
                            x.projectiles
                                .iter()
                                .find(|(i, _)| *i == id)
                                .map(|(_, r)| *r)
                        };
                        let (Some(ra), Some(rb)) = (find(a), find(b)) else {
                            continue;
                        };
                        let truth_h = to_frame(lerp(ra, rb, w), yaw);
                        proj[j].push(dist(at(row, 1 + j), truth_h));
                    }
                }
                gate_now.push(dist(at(p_rows, 0), to_frame(gate_rel, yaw)));
                for (j, &h) in hz.iter().enumerate() {
                    let Some((a, b, w)) = around(h) else { continue };
                    let drone = |x: &Truth| {
                        x.gate
                            .map(|(g, r, _)| [g[0] - r[0], g[1] - r[1], g[2] - r[2]])
                    };
                    let (Some(da), Some(db)) = (drone(a), drone(b)) else {
                        continue;
                    };
                    let d = lerp(da, db, w);
                    let rel = [
                        gate_world[0] - d[0],
                        gate_world[1] - d[1],
                        gate_world[2] - d[2],
                    ];
                    gate[j].push(dist(at(p_rows, 1 + j), to_frame(rel, yaw)));
                }
            }
        }
        Ok(PredictionSummary {
            horizons_s: hz,
            estimates_with_predictions: count,
            projectile_pairs: proj.iter().map(Vec::len).collect(),
            gate_pairs: gate.iter().map(Vec::len).collect(),
            projectile_error_m: proj.into_iter().map(median).collect(),
            gate_error_m: gate.into_iter().map(median).collect(),
            projectile_present_error_m: median(proj_now),
            gate_present_error_m: median(gate_now),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_assignment_takes_the_least_total_distance() {
        let pred = [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [5.0, 0.0, 0.0]];
        let truth = [[9.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let mut a = assign(&pred, &truth);
        a.sort();
        assert_eq!(a, vec![(0, 1), (1, 0)]);
        // more true objects than rows: only as many as there are rows
        assert_eq!(assign(&pred[..1], &truth).len(), 1);
    }

    #[test]
    fn a_horizon_the_module_was_not_trained_for_is_refused_with_the_ones_it_has() {
        let s = PredictionSummary {
            horizons_s: vec![0.25, 0.5],
            estimates_with_predictions: 3,
            projectile_error_m: vec![Some(1.0), Some(2.0)],
            projectile_pairs: vec![3, 2],
            gate_error_m: vec![Some(0.5), None],
            gate_pairs: vec![3, 0],
            projectile_present_error_m: Some(0.1),
            gate_present_error_m: Some(0.2),
        };
        let one = s.at_horizon(0.5).unwrap();
        assert_eq!(one.horizons_s, vec![0.5]);
        assert_eq!(one.projectile_error_m, vec![Some(2.0)]);
        let e = s.at_horizon(0.3).unwrap_err().to_string();
        assert!(e.contains("0.3 s") && e.contains("[0.25, 0.5]"), "{e}");
    }

    #[test]
    fn a_bag_without_predictions_is_an_error_not_zeros() {
        let s = PredictionScorer::new(true);
        let e = s.summary().unwrap_err().to_string();
        assert!(e.starts_with("no predictions in this bag"), "{e}");
    }
}
