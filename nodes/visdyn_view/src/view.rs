//! The view's Foxglove channels, fed message by message (from DDS by
//! `view_node`, from a bag by `bag_view`), on a [`foxglove::Context`] whose
//! sinks are the WebSocket server and/or an MCAP file.
//!
//! Channels:
//! - every ROS topic of the graph under its own name, forwarded as the CDR
//!   bytes that arrived, with its `ros2msg` schema (Foxglove's Image, Plot
//!   and Raw Messages panels decode them: any numeric field plots);
//! - [`SCENE`] (`foxglove.SceneUpdate`), [`TF`] (`foxglove.FrameTransforms`),
//!   [`CAMERA`] (`foxglove.RawImage`, the onboard camera), [`EVENTS`]
//!   (`foxglove.Log`, the episode's events), [`SCORE`] (JSON: the running
//!   score, plottable).
//!
//! Every message is logged at its own stamp (sim time under `use_sim_time`);
//! a message without a header takes the newest stamp seen.

use std::collections::HashMap;
use std::sync::Arc;

use foxglove::messages as fx;
use foxglove::{Channel, Context, PartialMetadata, RawChannel, Schema};
use visdyn_msgs::{
    geometry_msgs, nav_msgs, rosgraph_msgs, sensor_msgs, topic::TopicSpec, visdyn_msgs as vm,
    RosMessage,
};

use crate::scene::{nanos, stamp, Scene};

pub const SCENE: &str = "/view/scene";
pub const TF: &str = "/view/tf";
pub const CAMERA: &str = "/view/camera";
pub const EVENTS: &str = "/view/events";
pub const SCORE: &str = "/view/score";

/// The JSON schema of [`SCORE`].
const SCORE_SCHEMA: &str = r#"{"type":"object","title":"visdyn.Score","properties":{
"episode_index":{"type":"integer"},"episode_seed":{"type":"integer"},"step":{"type":"integer"},
"gates_passed":{"type":"integer"},"gate_count":{"type":"integer"},"hits":{"type":"integer"},
"condition":{"type":"string"},"outcome":{"type":"string"}}}"#;

/// Why a message was not shown.
#[derive(Debug, thiserror::Error)]
pub enum FeedError {
    #[error("{topic}: {source}")]
    Decode {
        topic: String,
        source: visdyn_msgs::cdr::DecodeError,
    },
    #[error("{topic}: {source}")]
    Estimate {
        topic: String,
        source: crate::decoder::DecoderError,
    },
    #[error("{topic}: type {type_name} is not one the view knows")]
    UnknownType { topic: String, type_name: String },
}

/// The topics the view reads, and the type of each (after remaps).
#[derive(Debug, Clone)]
pub struct TopicMap {
    by_name: HashMap<String, &'static str>,
}

impl TopicMap {
    /// `specs` with their (remapped) names.
    pub fn new(specs: impl IntoIterator<Item = (String, &'static TopicSpec)>) -> Self {
        TopicMap {
            by_name: specs
                .into_iter()
                .map(|(name, s)| (name, s.type_name))
                .collect(),
        }
    }
}

/// Counts of what went through, for the node's final line and the tests.
#[derive(Debug, Clone, Default, PartialEq, Eq, serde::Serialize)]
pub struct ViewStats {
    pub messages: u64,
    pub undecodable: u64,
    pub scene_updates: u64,
    pub images: u64,
}

pub struct View {
    raw: HashMap<String, (&'static str, Arc<RawChannel>)>,
    scene_ch: Channel<fx::SceneUpdate>,
    tf_ch: Channel<fx::FrameTransforms>,
    camera_ch: Channel<fx::RawImage>,
    events_ch: Channel<fx::Log>,
    score_ch: Arc<RawChannel>,
    scene: Scene,
    decoder: Option<crate::decoder::Decoder>,
    now_ns: u64,
    pub stats: ViewStats,
}

impl View {
    /// The channels on `ctx` for the topics in `topics`.
    pub fn new(ctx: &Arc<Context>, topics: &TopicMap) -> anyhow::Result<Self> {
        let mut raw = HashMap::new();
        let mut names: Vec<_> = topics.by_name.iter().collect();
        names.sort();
        for (name, type_name) in names {
            let schema = visdyn_msgs::schema_of(type_name)
                .ok_or_else(|| anyhow::anyhow!("no ros2msg schema for {type_name}"))?;
            let ch = ctx
                .channel_builder(name.clone())
                .message_encoding("cdr")
                .schema(Schema::new(
                    *type_name,
                    "ros2msg",
                    schema.as_bytes().to_vec(),
                ))
                .build_raw()
                .map_err(|e| anyhow::anyhow!("channel {name}: {e}"))?;
            raw.insert(name.clone(), (*type_name, ch));
        }
        let score_ch = ctx
            .channel_builder(SCORE)
            .message_encoding("json")
            .schema(Schema::new(
                "visdyn.Score",
                "jsonschema",
                SCORE_SCHEMA.as_bytes().to_vec(),
            ))
            .build_raw()
            .map_err(|e| anyhow::anyhow!("channel {SCORE}: {e}"))?;
        Ok(View {
            raw,
            scene_ch: ctx.channel_builder(SCENE).build(),
            tf_ch: ctx.channel_builder(TF).build(),
            camera_ch: ctx.channel_builder(CAMERA).build(),
            events_ch: ctx.channel_builder(EVENTS).build(),
            score_ch,
            scene: Scene::default(),
            decoder: None,
            now_ns: 0,
            stats: ViewStats::default(),
        })
    }

    /// Draw the dynamics module's estimates with `decoder`.
    pub fn with_decoder(mut self, decoder: Option<crate::decoder::Decoder>) -> Self {
        self.decoder = decoder;
        self
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    fn decode<M: RosMessage>(topic: &str, cdr: &[u8]) -> Result<M, FeedError> {
        visdyn_msgs::cdr::decode::<M>(cdr).map_err(|source| FeedError::Decode {
            topic: topic.to_string(),
            source,
        })
    }

    fn at(&mut self, t: &visdyn_msgs::builtin_interfaces::Time) -> u64 {
        let ns = nanos(t);
        self.now_ns = self.now_ns.max(ns);
        ns
    }

    /// One message of `topic` as CDR bytes (encapsulation header included).
    /// A message that does not decode is not forwarded and changes nothing.
    pub fn feed(&mut self, topic: &str, cdr: &[u8]) -> Result<(), FeedError> {
        let Some((type_name, ch)) = self.raw.get(topic).map(|(t, c)| (*t, c.clone())) else {
            return Ok(());
        };
        let result = self.feed_typed(topic, type_name, cdr);
        match result {
            Ok(t) => {
                ch.log_with_meta(cdr, PartialMetadata::with_log_time(t));
                self.stats.messages += 1;
                Ok(())
            }
            Err(e) => {
                self.stats.undecodable += 1;
                Err(e)
            }
        }
    }

    /// Decodes, updates the scene, logs the derived channels; returns the
    /// log time of the forwarded message.
    fn feed_typed(&mut self, topic: &str, type_name: &str, cdr: &[u8]) -> Result<u64, FeedError> {
        match type_name {
            nav_msgs::Odometry::TYPE_NAME => {
                let m: nav_msgs::Odometry = Self::decode(topic, cdr)?;
                let t = self.at(&m.header.stamp);
                if let Some(tf) = self.scene.on_odom(&m) {
                    self.tf_ch.log_with_time(&tf, t);
                    self.scene_ch.log_with_time(&self.scene.update(t), t);
                    self.stats.scene_updates += 1;
                }
                Ok(t)
            }
            vm::Gate::TYPE_NAME => {
                let m: vm::Gate = Self::decode(topic, cdr)?;
                let t = self.at(&m.header.stamp);
                self.scene.on_gate(&m);
                Ok(t)
            }
            vm::ProjectileArray::TYPE_NAME => {
                let m: vm::ProjectileArray = Self::decode(topic, cdr)?;
                let t = self.at(&m.header.stamp);
                self.scene.on_projectiles(&m);
                Ok(t)
            }
            vm::EpisodeEvent::TYPE_NAME => {
                let m: vm::EpisodeEvent = Self::decode(topic, cdr)?;
                let t = self.at(&m.header.stamp);
                let log = self.scene.on_event(&m);
                self.events_ch.log_with_time(&log, t);
                let s = &self.scene.score;
                let json = serde_json::json!({
                    "episode_index": s.episode_index, "episode_seed": s.episode_seed,
                    "step": s.step, "gates_passed": s.gates_passed, "gate_count": s.gate_count,
                    "hits": s.hits, "condition": s.condition, "outcome": s.outcome,
                });
                self.score_ch.log_with_meta(
                    json.to_string().as_bytes(),
                    PartialMetadata::with_log_time(t),
                );
                if m.event == vm::EpisodeEvent::RESET {
                    // the cleared scene at once, before the new episode's first pose
                    self.scene_ch.log_with_time(&self.scene.update(t), t);
                    self.stats.scene_updates += 1;
                }
                Ok(t)
            }
            geometry_msgs::TwistStamped::TYPE_NAME => {
                let m: geometry_msgs::TwistStamped = Self::decode(topic, cdr)?;
                let t = self.at(&m.header.stamp);
                self.scene.on_velocity_target(&m);
                Ok(t)
            }
            geometry_msgs::Twist::TYPE_NAME => {
                let m: geometry_msgs::Twist = Self::decode(topic, cdr)?;
                self.scene.on_cmd_vel(&m);
                Ok(self.now_ns)
            }
            sensor_msgs::Image::TYPE_NAME => {
                let m: sensor_msgs::Image = Self::decode(topic, cdr)?;
                let t = self.at(&m.header.stamp);
                let img = fx::RawImage {
                    timestamp: Some(stamp(t)),
                    frame_id: m.header.frame_id.clone(),
                    width: m.width,
                    height: m.height,
                    encoding: m.encoding.clone(),
                    step: m.step,
                    data: m.data.into(),
                };
                self.camera_ch.log_with_time(&img, t);
                self.stats.images += 1;
                Ok(t)
            }
            rosgraph_msgs::Clock::TYPE_NAME => {
                let m: rosgraph_msgs::Clock = Self::decode(topic, cdr)?;
                Ok(self.at(&m.clock))
            }
            sensor_msgs::CameraInfo::TYPE_NAME => {
                let m: sensor_msgs::CameraInfo = Self::decode(topic, cdr)?;
                Ok(self.at(&m.header.stamp))
            }
            vm::DynamicsEstimate::TYPE_NAME => {
                let m: vm::DynamicsEstimate = Self::decode(topic, cdr)?;
                let t = self.at(&m.header.stamp);
                if let (Some(dec), Some(drone)) = (&self.decoder, self.scene.drone()) {
                    let decoded =
                        dec.decode(&m, drone.position, drone.yaw())
                            .map_err(|source| FeedError::Estimate {
                                topic: topic.to_string(),
                                source,
                            })?;
                    self.scene.on_estimate(t, decoded);
                }
                Ok(t)
            }
            other => Err(FeedError::UnknownType {
                topic: topic.to_string(),
                type_name: other.to_string(),
            }),
        }
    }
}
