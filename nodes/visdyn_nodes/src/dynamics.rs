//! The dynamics node's logic: keep the last N (image, action) pairs and
//! publish an estimate of the privileged tokens for every frame through a
//! [`DynamicsModel`].
//!
//! The learned module (visdyn-models) predicts the MLP-encoded tokens from
//! the window alone. Until it is wired in, [`PrivilegedPassthrough`] is the
//! model: it is *not* an estimate, it copies the privileged truth of the
//! frame into the message (raw features, not MLP-encoded; `model_id`
//! "passthrough"), so the graph can be tested end to end.
//!
//! Token layout (rows of [`ROW_FEATURES`], as the simulator's privileged
//! vector, docs/sim.md): rows 0..P_max are the projectiles, nearest first
//! (relative position 3, relative velocity 3, distance, 0, 0), row P_max the
//! target gate (relative position 3, relative velocity 3, distance, cos yaw,
//! sin yaw); absent projectiles are zero rows with presence 0.

use std::collections::VecDeque;

use visdyn_msgs::{geometry_msgs, msg, sensor_msgs};

use visdyn_msgs::time::header_secs;
use visdyn_msgs::truth::LatestTruth;

/// Features per token row (the simulator's `TOKEN_WIDTH`).
pub use visdyn_msgs::privileged::ROW_FEATURES;

/// One (observation, action) pair of the window.
#[derive(Debug, Clone)]
pub struct Pair {
    /// The camera frame.
    pub image: sensor_msgs::Image,
    /// The velocity target acted on just before this frame, m/s.
    pub action: [f64; 3],
}

/// What a model gets for one frame.
#[derive(Debug, Clone, Copy)]
pub struct DynamicsInput<'a> {
    /// The last pairs, oldest first; the newest is this frame.
    pub window: &'a VecDeque<Pair>,
    /// This frame's privileged truth, when the model may use it.
    pub truth: Option<(&'a msg::ProjectileArray, &'a msg::Gate)>,
}

/// A model's output: `rows` tokens of `dim` values, and per-token presence.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    /// Row-major (rows, dim).
    pub tokens: Vec<f32>,
    /// Presence probability per row.
    pub presence: Vec<f32>,
    /// Values per row.
    pub dim: usize,
    /// Where each row's object is now and will be (a model with anticipation
    /// heads; `DynamicsEstimate.horizons_s` / `predicted_positions`).
    pub predicted: Option<Predicted>,
}

/// Anticipated positions of every token row.
#[derive(Debug, Clone, PartialEq)]
pub struct Predicted {
    /// Horizons, s, increasing.
    pub horizons_s: Vec<f32>,
    /// Per row: the position relative to the drone now, then at each horizon
    /// (x, y, z, m, in the frame of the rows): `rows * (1 + H) * 3` values.
    pub positions: Vec<f32>,
}

/// Why a model could not estimate.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DynamicsError {
    /// The model needs the frame's truth and it is missing.
    #[error("model {model} needs the privileged truth of the frame")]
    MissingTruth {
        /// The model.
        model: &'static str,
    },
    /// The model could not run on the window (wrong image size or encoding).
    #[error("model {model}: {message}")]
    Model {
        /// The model.
        model: &'static str,
        /// What was wrong.
        message: String,
    },
    /// The model produced non-finite values (never published).
    #[error("model {model} produced a non-finite token")]
    NonFinite {
        /// The model.
        model: &'static str,
    },
}

/// A dynamics model.
pub trait DynamicsModel {
    /// `model_id` in the published message.
    fn id(&self) -> &'static str;
    /// Whether it reads the frame's privileged truth (the pass-through does).
    fn needs_truth(&self) -> bool;
    /// The estimate for the newest frame of the window.
    fn estimate(&mut self, input: &DynamicsInput<'_>) -> Result<Estimate, DynamicsError>;
    /// A new episode: forget what the estimates of the last one carried over.
    fn reset(&mut self) {}
}

impl DynamicsModel for Box<dyn DynamicsModel> {
    fn id(&self) -> &'static str {
        self.as_ref().id()
    }

    fn needs_truth(&self) -> bool {
        self.as_ref().needs_truth()
    }

    fn estimate(&mut self, input: &DynamicsInput<'_>) -> Result<Estimate, DynamicsError> {
        self.as_mut().estimate(input)
    }

    fn reset(&mut self) {
        self.as_mut().reset()
    }
}

/// Copies the frame's privileged truth (see the module docs). For graph
/// tests only: it makes the vision-only path runnable, it estimates nothing.
pub struct PrivilegedPassthrough {
    /// P_max: projectile rows.
    pub max_projectiles: usize,
}

impl DynamicsModel for PrivilegedPassthrough {
    fn id(&self) -> &'static str {
        "passthrough"
    }

    fn needs_truth(&self) -> bool {
        true
    }

    fn estimate(&mut self, input: &DynamicsInput<'_>) -> Result<Estimate, DynamicsError> {
        let (projectiles, gate) = input.truth.ok_or(DynamicsError::MissingTruth {
            model: "passthrough",
        })?;
        let rows =
            visdyn_msgs::privileged::privileged_rows(projectiles, gate, self.max_projectiles);
        Ok(Estimate {
            tokens: rows.rows,
            presence: rows.mask,
            dim: ROW_FEATURES,
            predicted: None,
        })
    }
}

/// The dynamics node's state.
pub struct DynamicsNode<M: DynamicsModel> {
    model: M,
    window_len: usize,
    match_timeout_secs: f64,
    window: VecDeque<Pair>,
    pending: Option<(f64, f64)>, // (frame stamp, wall arrival)
    last_action: [f64; 3],
    /// Stamp of the target `last_action` came with (targets carry their frame's stamp).
    last_action_stamp: Option<f64>,
    /// Stamp of the frame before the pending one (None at an episode's first frame).
    prev_frame_stamp: Option<f64>,
    /// Stamp of the last frame estimated (published): the policy acts only
    /// on those, so only their targets are worth waiting for.
    last_estimated: Option<f64>,
    truth: LatestTruth,
    /// Estimates published.
    pub published: u64,
    /// Frames replaced by a newer one before they were estimated (real time:
    /// the node drops stale frames rather than queue them).
    pub superseded: u64,
    /// Frames estimated after the match timeout without their pair's target
    /// (paired with the latest target before them instead).
    pub action_timeouts: u64,
}

impl<M: DynamicsModel> DynamicsNode<M> {
    /// A node keeping the last `window_len` pairs.
    pub fn new(model: M, window_len: usize, match_timeout_secs: f64) -> Self {
        Self {
            model,
            window_len: window_len.max(1),
            match_timeout_secs,
            window: VecDeque::new(),
            pending: None,
            last_action: [0.0; 3],
            last_action_stamp: None,
            prev_frame_stamp: None,
            last_estimated: None,
            truth: LatestTruth::default(),
            published: 0,
            superseded: 0,
            action_timeouts: 0,
        }
    }

    /// The pairs held (oldest first).
    pub fn window(&self) -> &VecDeque<Pair> {
        &self.window
    }

    /// A new episode: the window starts empty.
    pub fn reset(&mut self) {
        self.model.reset();
        self.window.clear();
        self.pending = None;
        self.last_action = [0.0; 3];
        self.last_action_stamp = None;
        self.prev_frame_stamp = None;
        self.last_estimated = None;
        self.truth.clear();
    }

    /// A new episode that started at `start_secs` (its RESET's stamp, which is
    /// the stamp of its first frame). Topics are not ordered with each other,
    /// so that first frame may be here before the RESET: it stays, as the
    /// window's only pair, with no action before it (a match is equality, so a
    /// restarted simulation whose clock starts again is no confusion).
    pub fn reset_at(&mut self, start_secs: f64) {
        let first = |t: f64| (t - start_secs).abs() < 1e-6;
        let keep = self
            .window
            .back()
            .filter(|p| first(header_secs(&p.image.header)))
            .cloned();
        let pending = self.pending.filter(|(s, _)| first(*s));
        let truth = std::mem::take(&mut self.truth);
        self.reset();
        self.truth = truth;
        self.truth.keep_only(start_secs);
        if let Some(mut pair) = keep {
            pair.action = [0.0; 3];
            self.window.push_back(pair);
            self.pending = pending;
        }
    }

    /// The policy's latest velocity target (the action of the next pair). A
    /// target for the frame before the pending one that arrives after the
    /// pending frame (the topics are not ordered with each other) is still
    /// the pending pair's action.
    pub fn on_action(&mut self, t: &geometry_msgs::TwistStamped) {
        let a = [t.twist.linear.x, t.twist.linear.y, t.twist.linear.z];
        if !a.iter().all(|x| x.is_finite()) {
            return;
        }
        let stamp = header_secs(&t.header);
        self.last_action = a;
        self.last_action_stamp = Some(stamp);
        if self.pending.is_some() && self.prev_frame_stamp == Some(stamp) {
            if let Some(pair) = self.window.back_mut() {
                pair.action = a;
            }
        }
    }

    /// A camera frame: it joins the window with the latest action. A frame
    /// still pending is superseded (the newest frame is the one worth
    /// estimating; its image stays in the window as history).
    pub fn on_image(&mut self, image: sensor_msgs::Image, arrived_wall_secs: f64) {
        let stamp = header_secs(&image.header);
        if self.pending.is_some() {
            self.superseded += 1;
        }
        self.prev_frame_stamp = self.window.back().map(|p| header_secs(&p.image.header));
        self.window.push_back(Pair {
            image,
            action: self.last_action,
        });
        while self.window.len() > self.window_len {
            self.window.pop_front();
        }
        self.pending = Some((stamp, arrived_wall_secs));
    }

    /// Whether the model reads the privileged truth (only the pass-through
    /// does; the node subscribes to the truth topics only then).
    pub fn needs_truth(&self) -> bool {
        self.model.needs_truth()
    }

    /// Privileged truth: projectiles (dropped unless the model reads it).
    pub fn on_projectiles(&mut self, p: msg::ProjectileArray) {
        if self.model.needs_truth() {
            self.truth.on_projectiles(p);
        }
    }

    /// Privileged truth: the target gate (dropped unless the model reads it).
    pub fn on_gate(&mut self, g: msg::Gate) {
        if self.model.needs_truth() {
            self.truth.on_gate(g);
        }
    }

    /// The estimate for the pending frame, when it is time.
    pub fn poll(
        &mut self,
        now_wall_secs: f64,
    ) -> Option<Result<msg::DynamicsEstimate, DynamicsError>> {
        let (frame, arrived) = self.pending?;
        let truth = self.truth.for_frame(frame);
        let truth_ready = !self.model.needs_truth() || truth.is_some();
        // the pair's action: the target of the frame before, when that frame
        // was estimated (a frame that was not is never acted on, so its
        // target never comes: one missed frame costs one estimate, not a run)
        let action_ready = self.prev_frame_stamp.is_none()
            || self.last_estimated != self.prev_frame_stamp
            || self.last_action_stamp == self.prev_frame_stamp;
        if !(truth_ready && action_ready) && now_wall_secs - arrived < self.match_timeout_secs {
            return None;
        }
        if !action_ready {
            self.action_timeouts += 1;
        }
        self.pending = None;
        let header = self.window.back()?.image.header.clone();
        let started = std::time::Instant::now();
        let input = DynamicsInput {
            window: &self.window,
            truth,
        };
        let finite = |e: &Estimate| {
            e.tokens.iter().all(|v| v.is_finite())
                && e.predicted
                    .as_ref()
                    .is_none_or(|p| p.positions.iter().all(|v| v.is_finite()))
        };
        let est = match self.model.estimate(&input) {
            Ok(e) if finite(&e) => e,
            Ok(_) => {
                return Some(Err(DynamicsError::NonFinite {
                    model: self.model.id(),
                }))
            }
            Err(e) => return Some(Err(e)),
        };
        self.published += 1;
        self.last_estimated = Some(frame);
        let (horizons_s, predicted_positions) = est
            .predicted
            .map(|p| (p.horizons_s, p.positions))
            .unwrap_or_default();
        Some(Ok(msg::DynamicsEstimate {
            header,
            window_length: self.window.len() as u32,
            token_count: est.presence.len() as u32,
            token_dim: est.dim as u32,
            tokens: est.tokens,
            token_presence: est.presence,
            inference_ms: (started.elapsed().as_secs_f64() * 1e3) as f32,
            model_id: self.model.id().to_string(),
            horizons_s,
            predicted_positions,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use visdyn_msgs::{builtin_interfaces::Time, std_msgs, RosMessage};

    fn header(sec: i32) -> std_msgs::Header {
        std_msgs::Header {
            stamp: Time { sec, nanosec: 0 },
            frame_id: "world".into(),
        }
    }

    fn image(sec: i32) -> sensor_msgs::Image {
        sensor_msgs::Image {
            header: header(sec),
            height: 1,
            width: 1,
            encoding: "rgb8".into(),
            step: 3,
            data: vec![1, 2, 3],
            ..Default::default()
        }
    }

    fn truth(sec: i32) -> (msg::ProjectileArray, msg::Gate) {
        let p = msg::Projectile {
            relative_position: geometry_msgs::Vector3 {
                x: 1.0,
                y: 2.0,
                z: 3.0,
            },
            relative_velocity: geometry_msgs::Vector3 {
                x: -4.0,
                y: 0.0,
                z: 0.5,
            },
            distance: 14f64.sqrt(),
            ..Default::default()
        };
        let arr = msg::ProjectileArray {
            header: header(sec),
            max_projectiles: 3,
            projectiles: vec![p],
        };
        let mut g = msg::Gate {
            header: header(sec),
            distance: 3.0,
            ..Default::default()
        };
        g.relative_position.x = 3.0;
        (arr, g)
    }

    #[test]
    fn the_window_keeps_the_last_n_pairs_with_the_action_before_each_frame() {
        let mut n = DynamicsNode::new(PrivilegedPassthrough { max_projectiles: 3 }, 2, 0.1);
        for (sec, vx) in [(1, 0.5), (2, 1.0), (3, 1.5)] {
            let mut t = geometry_msgs::TwistStamped::default();
            t.twist.linear.x = vx;
            n.on_action(&t);
            n.on_image(image(sec), 0.0);
        }
        let w: Vec<_> = n
            .window()
            .iter()
            .map(|p| (p.image.header.stamp.sec, p.action[0]))
            .collect();
        assert_eq!(w, [(2, 1.0), (3, 1.5)]);
        n.reset();
        assert!(n.window().is_empty());
    }

    /// A camera-only model that reports whether it was handed the truth.
    struct Blind(std::rc::Rc<std::cell::Cell<bool>>);
    impl DynamicsModel for Blind {
        fn id(&self) -> &'static str {
            "blind"
        }
        fn needs_truth(&self) -> bool {
            false
        }
        fn estimate(&mut self, input: &DynamicsInput<'_>) -> Result<Estimate, DynamicsError> {
            self.0.set(input.truth.is_some());
            Ok(Estimate {
                tokens: vec![0.0; 2],
                presence: vec![1.0],
                dim: 2,
                predicted: None,
            })
        }
    }

    #[test]
    fn a_model_that_does_not_read_the_truth_is_never_handed_it() {
        let seen = std::rc::Rc::new(std::cell::Cell::new(true));
        let mut n = DynamicsNode::new(Blind(seen.clone()), 2, 0.5);
        assert!(
            !n.needs_truth(),
            "the binary subscribes to the truth topics only then"
        );
        let (arr, gate) = truth(1);
        n.on_projectiles(arr);
        n.on_gate(gate);
        n.on_image(image(1), 0.0);
        n.poll(0.0).unwrap().unwrap();
        assert!(!seen.get(), "truth reached a camera-only module");
    }

    /// Real time: a frame every 33 ms, the policy's target for each estimated
    /// frame 10 ms after it; `drop` loses the target of that frame.
    fn fly_real_time(drop: Option<i32>) -> (DynamicsNode<Blind>, Vec<(i32, f64)>) {
        let mut n = DynamicsNode::new(Blind(Default::default()), 4, 0.25);
        let mut estimated = Vec::new();
        let mut pending_target: Option<(f64, i32)> = None;
        for k in 1..=12 {
            let t = k as f64 * 0.033;
            // the target of the last estimate lands before this frame
            if let Some((_, frame)) = pending_target.take() {
                if Some(frame) != drop {
                    n.on_action(&target(frame, frame as f64));
                }
            }
            n.on_image(image(k), t);
            for dt in [0.0, 0.005, 0.02] {
                if let Some(Ok(est)) = n.poll(t + dt) {
                    let frame = est.header.stamp.sec;
                    let action = n.window().back().unwrap().action[0];
                    estimated.push((frame, action));
                    pending_target = Some((t + 0.01, frame));
                }
            }
        }
        (n, estimated)
    }

    #[test]
    fn a_lost_target_costs_one_estimate_never_a_run_of_them() {
        let (n, all) = fly_real_time(None);
        assert_eq!(all.len(), 12);
        for (frame, action) in &all[1..] {
            assert_eq!(
                *action,
                (*frame - 1) as f64,
                "each pair holds the frame before's target"
            );
        }
        assert_eq!((n.superseded, n.action_timeouts), (0, 0));
        let (n, lost) = fly_real_time(Some(4));
        let frames: Vec<i32> = lost.iter().map(|e| e.0).collect();
        assert_eq!(
            frames,
            [1, 2, 3, 4, 6, 7, 8, 9, 10, 11, 12],
            "only frame 5 is lost"
        );
        assert_eq!((n.superseded, n.action_timeouts), (1, 0));
        // frame 6 follows a frame that was never estimated: it takes the latest target
        assert_eq!(lost[4], (6, 3.0));
        assert_eq!(lost[5], (7, 6.0));
    }

    fn target(sec: i32, vx: f64) -> geometry_msgs::TwistStamped {
        let mut t = geometry_msgs::TwistStamped {
            header: header(sec),
            ..Default::default()
        };
        t.twist.linear.x = vx;
        t
    }

    #[test]
    fn a_reset_that_comes_after_the_new_episodes_first_frame_keeps_that_frame() {
        let mut n = DynamicsNode::new(PrivilegedPassthrough { max_projectiles: 3 }, 4, 0.5);
        for sec in 1..=3 {
            n.on_image(image(sec), 0.0);
        }
        n.on_action(&target(3, 2.0));
        n.on_image(image(10), 0.0); // the new episode's first frame, before its RESET
        n.reset_at(10.0);
        let w: Vec<_> = n
            .window()
            .iter()
            .map(|p| (p.image.header.stamp.sec, p.action))
            .collect();
        assert_eq!(
            w,
            [(10, [0.0; 3])],
            "only the new first frame, with no action before it"
        );
        let (arr, gate) = truth(10);
        n.on_projectiles(arr);
        n.on_gate(gate);
        assert!(
            n.poll(0.0).unwrap().is_ok(),
            "it is estimated without waiting for a target"
        );
        // a restarted simulation (its clock starts again): nothing of the old one stays
        n.on_image(image(11), 0.0);
        n.reset_at(0.0);
        assert!(n.window().is_empty());
    }

    #[test]
    fn a_frame_waits_for_the_target_of_the_frame_before_even_when_it_comes_late() {
        let mut n = DynamicsNode::new(PrivilegedPassthrough { max_projectiles: 3 }, 4, 0.5);
        let (arr, gate) = truth(1);
        n.on_projectiles(arr);
        n.on_gate(gate);
        n.on_image(image(1), 0.0);
        assert!(
            n.poll(0.0).is_some(),
            "an episode's first frame needs no target"
        );
        let (arr, gate) = truth(2);
        n.on_projectiles(arr);
        n.on_gate(gate);
        n.on_image(image(2), 0.1); // frame 2 overtook the target of frame 1
        assert!(n.poll(0.1).is_none(), "waits for frame 1's target");
        n.on_action(&target(1, 0.75));
        assert!(n.poll(0.12).unwrap().is_ok());
        assert_eq!(n.window().back().unwrap().action, [0.75, 0.0, 0.0]);
        // a target that never comes: the frame goes on after the timeout
        n.on_image(image(3), 1.0);
        assert!(n.poll(1.1).is_none());
        assert!(n.poll(1.6).is_some());
    }

    #[test]
    fn the_passthrough_publishes_the_frames_truth_as_padded_rows() {
        let mut n = DynamicsNode::new(PrivilegedPassthrough { max_projectiles: 3 }, 4, 0.1);
        n.on_image(image(5), 0.0);
        assert!(n.poll(0.0).is_none(), "waits for the frame's truth");
        let (arr, gate) = truth(5);
        n.on_projectiles(arr);
        n.on_gate(gate);
        let est = n.poll(0.01).unwrap().unwrap();
        est.validate().unwrap();
        assert_eq!(
            (est.token_count, est.token_dim, est.window_length),
            (4, 9, 1)
        );
        assert_eq!(est.model_id, "passthrough");
        assert_eq!(
            &est.tokens[..7],
            &[1.0, 2.0, 3.0, -4.0, 0.0, 0.5, 14f32.sqrt()]
        );
        assert_eq!(est.token_presence, [1.0, 0.0, 0.0, 1.0]);
        assert!(
            est.tokens[9..27].iter().all(|v| *v == 0.0),
            "absent projectiles are zero rows"
        );
        assert_eq!(
            &est.tokens[27..36],
            &[3.0, 0.0, 0.0, 0.0, 0.0, 0.0, 3.0, 1.0, 0.0]
        );
        assert_eq!(est.header.stamp.sec, 5);
    }

    #[test]
    fn without_truth_the_passthrough_reports_an_error_after_the_timeout() {
        let mut n = DynamicsNode::new(PrivilegedPassthrough { max_projectiles: 3 }, 4, 0.1);
        n.on_image(image(1), 0.0);
        assert!(n.poll(0.05).is_none());
        assert!(matches!(
            n.poll(0.2),
            Some(Err(DynamicsError::MissingTruth { .. }))
        ));
    }
}
