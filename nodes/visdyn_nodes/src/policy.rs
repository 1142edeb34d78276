//! The policy node's logic: one velocity target per camera frame, from the
//! image, the privileged truth (or the dynamics estimate) of that frame and
//! the previous action, through a [`Policy`].
//!
//! Inputs of one control step arrive on different topics, so in any order:
//! the node holds the newest image and acts once the privileged truth with
//! the same stamp is in (the bridge publishes it first; a truth that stays
//! missing for `match_timeout_secs` makes it act on the newest it has). The
//! target carries the image's stamp, so the safety layer ages it from the
//! moment the frame was taken.

use visdyn_msgs::{geometry_msgs, msg, sensor_msgs, std_msgs};

use crate::expert::{Expert, ExpertConfig, GateView, ProjectileView, Situation};
use visdyn_msgs::time::header_secs;
use visdyn_msgs::truth::LatestTruth;

/// What a policy sees at one control step.
#[derive(Debug, Clone, Copy)]
pub struct PolicyInput<'a> {
    /// The camera frame.
    pub image: &'a sensor_msgs::Image,
    /// Privileged truth: projectiles.
    pub projectiles: Option<&'a msg::ProjectileArray>,
    /// Privileged truth: the target gate.
    pub gate: Option<&'a msg::Gate>,
    /// The dynamics module's estimate, when one runs.
    pub dynamics: Option<&'a msg::DynamicsEstimate>,
    /// The previous velocity target, m/s (world frame).
    pub prev_action: [f64; 3],
}

/// Why a policy could not act.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PolicyError {
    /// An input this policy needs is missing.
    #[error("policy {policy} needs {input}, which has not arrived")]
    MissingInput {
        /// The policy.
        policy: &'static str,
        /// The input.
        input: &'static str,
    },
    /// The model could not run on this frame's inputs (wrong image size or
    /// encoding, malformed estimate); nothing is published.
    #[error("policy {policy}: {message}")]
    Model {
        /// The policy.
        policy: &'static str,
        /// What was wrong.
        message: String,
    },
    /// The policy produced a non-finite action (never published).
    #[error("policy {policy} produced a non-finite action {action:?}")]
    NonFinite {
        /// The policy.
        policy: &'static str,
        /// The action.
        action: [f64; 3],
    },
}

/// A velocity policy: the learned transformer policy and the scripted expert
/// implement it.
pub trait Policy {
    /// A short name for logs and results.
    fn name(&self) -> &'static str;
    /// The velocity target (m/s, in [`Policy::frame`]).
    fn act(&mut self, input: &PolicyInput<'_>) -> Result<[f64; 3], PolicyError>;
    /// The frame of the velocity target (its `frame_id`): `world` (ENU) or
    /// `heading` (the drone's yaw frame, the sim's `control.command_frame`).
    fn frame(&self) -> &'static str {
        "world"
    }
    /// Whether a frame waits for its privileged truth (same stamp) before acting.
    fn needs_truth(&self) -> bool {
        true
    }
    /// Whether a frame waits for its dynamics estimate (same stamp) before acting.
    fn needs_dynamics(&self) -> bool {
        false
    }
    /// A new episode starts (a policy with memory forgets it).
    fn reset(&mut self) {}
}

impl Policy for Box<dyn Policy> {
    fn name(&self) -> &'static str {
        self.as_ref().name()
    }

    fn frame(&self) -> &'static str {
        self.as_ref().frame()
    }

    fn act(&mut self, input: &PolicyInput<'_>) -> Result<[f64; 3], PolicyError> {
        self.as_mut().act(input)
    }

    fn needs_truth(&self) -> bool {
        self.as_ref().needs_truth()
    }

    fn needs_dynamics(&self) -> bool {
        self.as_ref().needs_dynamics()
    }

    fn reset(&mut self) {
        self.as_mut().reset()
    }
}

/// Hover: always zero velocity. The null policy: a baseline, and what the
/// latency benchmark runs to measure the graph without model time.
pub struct HoverPolicy;

impl Policy for HoverPolicy {
    fn name(&self) -> &'static str {
        "hover"
    }

    fn act(&mut self, _input: &PolicyInput<'_>) -> Result<[f64; 3], PolicyError> {
        Ok([0.0; 3])
    }

    fn needs_truth(&self) -> bool {
        false
    }
}

/// The scripted expert as a policy (privileged truth in, no image needed).
pub struct ExpertPolicy {
    expert: Expert,
}

impl ExpertPolicy {
    /// The expert with its default constants.
    pub fn new(cfg: ExpertConfig) -> Self {
        Self {
            expert: Expert::new(cfg),
        }
    }
}

fn v3(v: &geometry_msgs::Vector3) -> [f64; 3] {
    [v.x, v.y, v.z]
}

/// The expert's view of the world from the privileged topics: the drone's
/// position is the gate centre minus the relative position; its velocity is
/// minus the gate's relative velocity (the gate is static).
pub fn situation(gate: &msg::Gate, projectiles: &msg::ProjectileArray) -> Situation {
    let q = &gate.pose.orientation;
    let yaw = (2.0 * (q.w * q.z + q.x * q.y)).atan2(1.0 - 2.0 * (q.y * q.y + q.z * q.z));
    let c = &gate.pose.position;
    let rel = v3(&gate.relative_position);
    let drone_position = [c.x - rel[0], c.y - rel[1], c.z - rel[2]];
    let rv = v3(&gate.relative_velocity);
    Situation {
        drone_position,
        drone_velocity: [-rv[0], -rv[1], -rv[2]],
        gate: GateView {
            centre: [c.x, c.y, c.z],
            yaw,
            width_m: gate.opening_width,
            height_m: gate.opening_height,
        },
        projectiles: projectiles
            .projectiles
            .iter()
            .map(|p| ProjectileView {
                position: [p.position.x, p.position.y, p.position.z],
                velocity: v3(&p.velocity),
                radius_m: p.radius,
            })
            .collect(),
    }
}

impl Policy for ExpertPolicy {
    fn name(&self) -> &'static str {
        "scripted_expert"
    }

    fn act(&mut self, input: &PolicyInput<'_>) -> Result<[f64; 3], PolicyError> {
        let missing = |input| PolicyError::MissingInput {
            policy: "scripted_expert",
            input,
        };
        let gate = input.gate.ok_or(missing("/visdyn/target_gate"))?;
        let projectiles = input.projectiles.ok_or(missing("/visdyn/projectiles"))?;
        if gate.course_complete {
            return Ok([0.0; 3]); // all gates passed: hover
        }
        Ok(self.expert.act(&situation(gate, projectiles)))
    }
}

/// Model-time samples a policy node keeps (an hour at 30 Hz).
pub const ACT_SAMPLES_KEPT: usize = 108_000;

/// The policy node's state.
pub struct PolicyNode<P: Policy> {
    policy: P,
    /// Time spent in `Policy::act` per frame, s (for the latency benchmark):
    /// the last [`ACT_SAMPLES_KEPT`] frames, so a long-running node stays bounded.
    pub act_secs: std::collections::VecDeque<f64>,
    match_timeout_secs: f64,
    image: Option<(sensor_msgs::Image, f64)>,
    truth: LatestTruth,
    dynamics: Option<msg::DynamicsEstimate>,
    prev_action: [f64; 3],
    /// Targets published.
    pub published: u64,
    /// Frames for which the policy failed (logged, nothing published).
    pub failures: u64,
    /// Frames acted on without their own truth (it did not come in time).
    pub truth_timeouts: u64,
    /// Frames replaced by a newer one before they were acted on (real time:
    /// stale frames are dropped, not queued).
    pub superseded: u64,
    /// Stamp of the last frame acted on.
    last_acted_secs: Option<f64>,
}

impl<P: Policy> PolicyNode<P> {
    /// A node around `policy`.
    pub fn new(policy: P, match_timeout_secs: f64) -> Self {
        Self {
            policy,
            act_secs: std::collections::VecDeque::new(),
            match_timeout_secs,
            image: None,
            truth: LatestTruth::default(),
            dynamics: None,
            prev_action: [0.0; 3],
            published: 0,
            failures: 0,
            truth_timeouts: 0,
            superseded: 0,
            last_acted_secs: None,
        }
    }

    /// The policy's name.
    pub fn policy_name(&self) -> &'static str {
        self.policy.name()
    }

    /// Whether the policy acts on `/visdyn/dynamics` (the node subscribes then).
    pub fn needs_dynamics(&self) -> bool {
        self.policy.needs_dynamics()
    }

    /// A new camera frame (replaces one not yet acted on); `arrived_secs`
    /// is wall time, as is `poll`'s (waiting is about messages in transit).
    pub fn on_image(&mut self, img: sensor_msgs::Image, arrived_secs: f64) {
        if self.image.is_some() {
            self.superseded += 1;
        }
        self.image = Some((img, arrived_secs));
    }

    /// Whether the policy reads the privileged truth (the node subscribes to
    /// `/visdyn/projectiles` and `/visdyn/target_gate` only then, and a
    /// policy that does not gets none: no vision-only agent can read it).
    pub fn needs_truth(&self) -> bool {
        self.policy.needs_truth()
    }

    /// New privileged truth: projectiles (dropped unless the policy reads it).
    pub fn on_projectiles(&mut self, p: msg::ProjectileArray) {
        if self.policy.needs_truth() {
            self.truth.on_projectiles(p);
        }
    }

    /// New privileged truth: the target gate (dropped unless the policy reads it).
    pub fn on_gate(&mut self, g: msg::Gate) {
        if self.policy.needs_truth() {
            self.truth.on_gate(g);
        }
    }

    /// A new dynamics estimate.
    pub fn on_dynamics(&mut self, d: msg::DynamicsEstimate) {
        self.dynamics = Some(d);
    }

    /// Forgets the previous action and everything heard (a new episode).
    pub fn reset(&mut self) {
        self.prev_action = [0.0; 3];
        self.image = None;
        self.truth.clear();
        self.dynamics = None;
        self.last_acted_secs = None;
        self.policy.reset();
    }

    /// A new episode that started at `start_secs` (its RESET's stamp, which is
    /// the stamp of its first frame). Topics are not ordered with each other,
    /// so that first frame, its truth or its estimate may be here before the
    /// RESET: they stay (a match is equality, so a restarted simulation whose
    /// clock starts again is no confusion); everything else goes.
    pub fn reset_at(&mut self, start_secs: f64) {
        let first = |t: f64| (t - start_secs).abs() < 1e-6;
        if !self.last_acted_secs.is_some_and(first) {
            self.prev_action = [0.0; 3];
            self.last_acted_secs = None;
            self.policy.reset();
        }
        if !self
            .image
            .as_ref()
            .is_some_and(|(img, _)| first(header_secs(&img.header)))
        {
            self.image = None;
        }
        self.truth.keep_only(start_secs);
        if !self
            .dynamics
            .as_ref()
            .is_some_and(|d| first(header_secs(&d.header)))
        {
            self.dynamics = None;
        }
    }

    /// Whether everything the policy waits for has come in for this frame.
    fn inputs_match(&self, frame_secs: f64) -> bool {
        let truth = !self.policy.needs_truth() || self.truth.for_frame(frame_secs).is_some();
        let dynamics = !self.policy.needs_dynamics()
            || self
                .dynamics
                .as_ref()
                .is_some_and(|d| header_secs(&d.header) == frame_secs);
        truth && dynamics
    }

    /// The velocity target for the pending frame, when it is time to act.
    pub fn poll(
        &mut self,
        now_secs: f64,
    ) -> Option<Result<geometry_msgs::TwistStamped, PolicyError>> {
        let (img, arrived) = self.image.as_ref()?;
        let frame = header_secs(&img.header);
        if !self.inputs_match(frame) && now_secs - arrived < self.match_timeout_secs {
            return None; // wait for this frame's truth / estimate
        }
        if !self.inputs_match(frame) {
            self.truth_timeouts += 1;
            tracing::warn!(
                frame_secs = frame,
                "acting without this frame's privileged truth or dynamics estimate"
            );
        }
        let (img, _) = self.image.take()?;
        let input = PolicyInput {
            image: &img,
            projectiles: self.truth.projectiles(),
            gate: self.truth.gate(),
            dynamics: self.dynamics.as_ref(),
            prev_action: self.prev_action,
        };
        let started = std::time::Instant::now();
        let result = self.policy.act(&input);
        if self.act_secs.len() == ACT_SAMPLES_KEPT {
            self.act_secs.pop_front();
        }
        self.act_secs.push_back(started.elapsed().as_secs_f64());
        let action = match result {
            Ok(a) if a.iter().all(|x| x.is_finite()) => a,
            Ok(a) => {
                self.failures += 1;
                return Some(Err(PolicyError::NonFinite {
                    policy: self.policy.name(),
                    action: a,
                }));
            }
            Err(e) => {
                self.failures += 1;
                return Some(Err(e));
            }
        };
        self.prev_action = action;
        self.last_acted_secs = Some(frame);
        self.published += 1;
        Some(Ok(geometry_msgs::TwistStamped {
            header: std_msgs::Header {
                stamp: img.header.stamp.clone(),
                frame_id: self.policy.frame().into(),
            },
            twist: geometry_msgs::Twist {
                linear: geometry_msgs::Vector3 {
                    x: action[0],
                    y: action[1],
                    z: action[2],
                },
                angular: Default::default(),
            },
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use visdyn_msgs::builtin_interfaces::Time;

    fn header(sec: i32) -> std_msgs::Header {
        std_msgs::Header {
            stamp: Time { sec, nanosec: 0 },
            frame_id: "world".into(),
        }
    }

    fn gate(sec: i32) -> msg::Gate {
        let mut g = msg::Gate {
            header: header(sec),
            gate_count: 1,
            opening_width: 0.8,
            opening_height: 0.8,
            ..Default::default()
        };
        g.pose.position = geometry_msgs::Point {
            x: 3.0,
            y: 0.0,
            z: 1.0,
        };
        g.relative_position = geometry_msgs::Vector3 {
            x: 3.0,
            y: 0.0,
            z: 0.0,
        };
        g
    }

    fn image(sec: i32) -> sensor_msgs::Image {
        sensor_msgs::Image {
            header: header(sec),
            height: 1,
            width: 1,
            encoding: "rgb8".into(),
            step: 3,
            data: vec![0; 3],
            ..Default::default()
        }
    }

    fn arr(sec: i32) -> msg::ProjectileArray {
        msg::ProjectileArray {
            header: header(sec),
            max_projectiles: 3,
            projectiles: vec![],
        }
    }

    #[test]
    fn the_situation_is_rebuilt_from_the_privileged_topics() {
        let mut g = gate(0);
        g.relative_velocity = geometry_msgs::Vector3 {
            x: -1.0,
            y: 0.5,
            z: 0.0,
        };
        let s = situation(&g, &arr(0));
        assert_eq!(s.drone_position, [0.0, 0.0, 1.0]);
        assert_eq!(s.drone_velocity, [1.0, -0.5, -0.0]);
        assert!(s.gate.yaw.abs() < 1e-12);
    }

    #[test]
    fn the_node_waits_for_the_frames_truth_then_acts_once_with_the_image_stamp() {
        let mut n = PolicyNode::new(ExpertPolicy::new(ExpertConfig::default()), 0.5);
        n.on_gate(gate(4));
        n.on_projectiles(arr(4));
        n.on_image(image(5), 100.0);
        assert!(n.poll(100.1).is_none(), "truth of frame 5 not in yet");
        n.on_gate(gate(5));
        n.on_projectiles(arr(5));
        let t = n.poll(100.2).unwrap().unwrap();
        assert_eq!(t.header.stamp.sec, 5);
        assert!(t.twist.linear.x > 2.0);
        assert!(n.poll(100.3).is_none(), "one target per frame");
    }

    #[test]
    fn truth_from_another_time_does_not_match_and_a_reset_forgets_it() {
        let mut n = PolicyNode::new(ExpertPolicy::new(ExpertConfig::default()), 0.5);
        n.on_gate(gate(8));
        n.on_projectiles(arr(8));
        n.on_image(image(0), 0.0); // a new simulation: its time starts again
        assert!(n.poll(0.1).is_none(), "newer truth is not this frame's");
        n.reset();
        assert!(n.poll(1.0).is_none(), "the pending frame is gone too");
    }

    #[test]
    fn a_missing_truth_is_an_error_after_the_match_timeout_not_a_hang() {
        let mut n = PolicyNode::new(ExpertPolicy::new(ExpertConfig::default()), 0.05);
        n.on_image(image(1), 10.0);
        assert!(n.poll(10.0).is_none());
        let err = n.poll(10.1).unwrap().unwrap_err();
        assert!(matches!(err, PolicyError::MissingInput { .. }), "{err}");
        assert_eq!(n.failures, 1);
    }

    /// A camera-only policy that reports what truth it was handed.
    struct Blind(std::rc::Rc<std::cell::Cell<(bool, bool)>>);
    impl Policy for Blind {
        fn name(&self) -> &'static str {
            "blind"
        }
        fn act(&mut self, input: &PolicyInput<'_>) -> Result<[f64; 3], PolicyError> {
            self.0
                .set((input.projectiles.is_some(), input.gate.is_some()));
            Ok([0.0; 3])
        }
        fn needs_truth(&self) -> bool {
            false
        }
    }

    #[test]
    fn a_policy_that_does_not_read_the_truth_is_never_handed_it() {
        let seen = std::rc::Rc::new(std::cell::Cell::new((true, true)));
        let mut n = PolicyNode::new(Blind(seen.clone()), 0.5);
        assert!(
            !n.needs_truth(),
            "the binary subscribes to the truth topics only then"
        );
        n.on_gate(gate(5));
        n.on_projectiles(arr(5));
        n.on_image(image(5), 0.0);
        n.poll(0.0).unwrap().unwrap();
        assert_eq!(
            seen.get(),
            (false, false),
            "truth reached a camera-only policy"
        );
        let expert = PolicyNode::new(ExpertPolicy::new(ExpertConfig::default()), 0.5);
        assert!(expert.needs_truth());
    }

    struct NanPolicy;
    impl Policy for NanPolicy {
        fn name(&self) -> &'static str {
            "nan"
        }
        fn act(&mut self, _: &PolicyInput<'_>) -> Result<[f64; 3], PolicyError> {
            Ok([f64::NAN, 0.0, 0.0])
        }
    }

    #[test]
    fn a_non_finite_action_is_never_published() {
        let mut n = PolicyNode::new(NanPolicy, 0.0);
        n.on_image(image(1), 0.0);
        assert!(matches!(
            n.poll(1.0),
            Some(Err(PolicyError::NonFinite { .. }))
        ));
        assert_eq!(n.published, 0);
    }
}
