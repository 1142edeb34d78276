//! The training dataset reader: streaming windows of the last N
//! (image, action) pairs with the privileged truth of the newest frame, from
//! a set of bags, with bounded memory (one bag open at a time, N frames
//! held).
//!
//! Alignment (the bridge's rules, ARCHITECTURE.md "The graph today"): a
//! step's `/visdyn/projectiles` and `/visdyn/target_gate` carry the stamp of
//! the step's `/camera/image_raw` frame and come before it; the policy's
//! `/visdyn/velocity_target` for a frame carries the frame's stamp and comes
//! after it. So for each frame:
//! - `privileged`/`mask` are built from the truth with the frame's stamp by
//!   [`visdyn_msgs::privileged::privileged_rows`] (the layout the models and
//!   the dynamics pass-through use); a frame without it has no truth and
//!   yields no window (counted in [`DatasetStats::frames_without_truth`]);
//! - its `action_taken` is the velocity target stamped like it (for a bag
//!   without `/visdyn/velocity_target`: the last `/cmd_vel` before the next
//!   frame, which has no stamp to match);
//! - a window's `actions` are, per frame, the action taken at the frame
//!   before (zero at an episode's first frame), the pairs the dynamics node
//!   keeps (`visdyn_nodes::dynamics::Pair`).
//!
//! A window never spans an episode boundary: `/visdyn/episode` RESET and
//! DONE empty it. A window is complete once its newest frame is (at the next
//! frame, the next episode event, or the end of the bag).
//!
//! ```no_run
//! use visdyn_bags::dataset::{DatasetOptions, WindowReader};
//! let reader = WindowReader::new(vec!["bags/fake_seed3".into()], DatasetOptions::default());
//! for window in reader {
//!     let w = window?;
//!     assert_eq!(w.images.len(), 4 * w.height * w.width * 3);
//! }
//! # Ok::<(), visdyn_bags::dataset::DatasetError>(())
//! ```

use std::collections::VecDeque;
use std::path::PathBuf;

use visdyn_msgs::truth::LatestTruth;
use visdyn_msgs::{geometry_msgs, msg, privileged, sensor_msgs, topics};

use crate::reader::{BagReader, RawMessage, ReadError};

/// What the reader builds.
#[derive(Debug, Clone)]
pub struct DatasetOptions {
    /// N: frames per window.
    pub window_len: usize,
    /// P_max: projectile rows of `privileged`.
    pub max_projectiles: usize,
    /// Also yield windows from an episode's first N-1 frames, the missing
    /// older frames zero (images, actions); `frames_valid` says how many are real.
    pub pad_start: bool,
    /// The frame of `privileged` (the policy's action frame; the messages are
    /// world-frame, [`privileged::privileged_rows_in`] rotates them).
    pub frame: privileged::RowFrame,
}

impl Default for DatasetOptions {
    fn default() -> Self {
        Self {
            window_len: 4,
            max_projectiles: 3,
            pad_start: false,
            frame: privileged::RowFrame::World,
        }
    }
}

/// One training sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    /// `N * height * width * 3` bytes, rgb8, oldest frame first.
    pub images: Vec<u8>,
    /// Image height, px.
    pub height: usize,
    /// Image width, px.
    pub width: usize,
    /// `N * 3`: per frame, the velocity target (m/s, in the policy's frame as
    /// recorded: world ENU or heading, the target's `frame_id`) taken at the
    /// frame before it; oldest first.
    pub actions: Vec<f32>,
    /// The action taken for the newest frame (the label), when recorded.
    pub action_taken: Option<[f32; 3]>,
    /// `(P_max + 1) * 9`: the newest frame's privileged rows
    /// (projectiles nearest first, then the gate; docs/models.md), in `DatasetOptions::frame`.
    pub privileged: Vec<f32>,
    /// `P_max + 1`: 1 for a present row.
    pub mask: Vec<f32>,
    /// The newest frame's header stamp, ns.
    pub stamp_nanos: u64,
    /// `episode_index` of the episode (from its RESET event).
    pub episode_index: u32,
    /// `episode_seed` of the episode.
    pub episode_seed: u64,
    /// Frames that are real (N unless `pad_start`).
    pub frames_valid: usize,
    /// The bag it came from.
    pub bag: PathBuf,
}

/// What the reader skipped, for people.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct DatasetStats {
    /// Frames read.
    pub frames: u64,
    /// Windows yielded.
    pub windows: u64,
    /// Frames whose truth (same stamp) was not in the bag.
    pub frames_without_truth: u64,
    /// Frames before the window filled (no window, unless `pad_start`).
    pub frames_in_warmup: u64,
}

/// Why the dataset could not be read.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// The bag could not be read.
    #[error(transparent)]
    Read(#[from] ReadError),
    /// An image is not what the models take.
    #[error("{bag}: image at {stamp_nanos} ns: {reason}")]
    BadImage {
        /// The bag.
        bag: PathBuf,
        /// Its stamp.
        stamp_nanos: u64,
        /// Why.
        reason: String,
    },
}

/// Nanoseconds of a stamp (negative times clamp to 0).
pub fn stamp_nanos(t: &visdyn_msgs::builtin_interfaces::Time) -> u64 {
    (t.sec.max(0) as u64) * 1_000_000_000 + t.nanosec as u64
}

struct Frame {
    image: Vec<u8>,
    action_before: [f32; 3],
}

struct Pending {
    stamp_nanos: u64,
    image: Vec<u8>,
    action_before: [f32; 3],
    truth: Option<privileged::PrivilegedRows>,
    action_taken: Option<[f32; 3]>,
}

/// The sans-io core: feed a bag's messages in order, get windows.
pub struct WindowBuilder {
    options: DatasetOptions,
    bag: PathBuf,
    size: Option<(usize, usize)>,
    frames: VecDeque<Frame>,
    pending: Option<Pending>,
    last_action: [f32; 3],
    truth: LatestTruth,
    episode: (u32, u64),
    stamped_actions: bool,
    /// Counters.
    pub stats: DatasetStats,
}

fn action_of(v: &geometry_msgs::Vector3) -> Option<[f32; 3]> {
    let a = [v.x as f32, v.y as f32, v.z as f32];
    a.iter().all(|x| x.is_finite()).then_some(a)
}

impl WindowBuilder {
    /// For one bag; `stamped_actions`: the bag has `/visdyn/velocity_target`
    /// (otherwise `/cmd_vel` gives the actions).
    pub fn new(options: DatasetOptions, bag: PathBuf, stamped_actions: bool) -> Self {
        Self {
            options: DatasetOptions {
                window_len: options.window_len.max(1),
                ..options
            },
            bag,
            size: None,
            frames: VecDeque::new(),
            pending: None,
            last_action: [0.0; 3],
            truth: LatestTruth::default(),
            episode: (0, 0),
            stamped_actions,
            stats: DatasetStats::default(),
        }
    }

    fn new_episode(&mut self, episode: (u32, u64)) {
        self.frames.clear();
        self.pending = None;
        self.last_action = [0.0; 3];
        self.truth.clear();
        self.episode = episode;
    }

    /// One message of the bag; returns the window it completes, if any.
    pub fn on_message(&mut self, m: &RawMessage) -> Result<Option<Window>, DatasetError> {
        let topic = m.topic();
        let out = if topic == topics::CAMERA_IMAGE.name {
            let img: sensor_msgs::Image = m.decode()?;
            let done = self.complete_pending();
            self.on_image(img)?;
            done
        } else if topic == topics::PROJECTILES.name {
            self.truth
                .on_projectiles(m.decode::<msg::ProjectileArray>()?);
            None
        } else if topic == topics::TARGET_GATE.name {
            self.truth.on_gate(m.decode::<msg::Gate>()?);
            None
        } else if topic == topics::VELOCITY_TARGET.name && self.stamped_actions {
            let t: geometry_msgs::TwistStamped = m.decode()?;
            if let Some(a) = action_of(&t.twist.linear) {
                let stamp = stamp_nanos(&t.header.stamp);
                if let Some(p) = self.pending.as_mut() {
                    if p.stamp_nanos == stamp {
                        p.action_taken = Some(a);
                    }
                }
                self.last_action = a;
            }
            None
        } else if topic == topics::CMD_VEL.name && !self.stamped_actions {
            let t: geometry_msgs::Twist = m.decode()?;
            if let Some(a) = action_of(&t.linear) {
                if let Some(p) = self.pending.as_mut() {
                    p.action_taken = Some(a);
                }
                self.last_action = a;
            }
            None
        } else if topic == topics::EPISODE.name {
            let e: msg::EpisodeEvent = m.decode()?;
            let done = self.complete_pending();
            match e.event {
                msg::EpisodeEvent::RESET => self.new_episode((e.episode_index, e.episode_seed)),
                msg::EpisodeEvent::DONE => self.new_episode(self.episode),
                _ => {}
            }
            done
        } else {
            None
        };
        Ok(out)
    }

    /// The end of the bag: completes the last frame.
    pub fn finish(&mut self) -> Option<Window> {
        let w = self.complete_pending();
        self.new_episode((0, 0));
        w
    }

    fn on_image(&mut self, img: sensor_msgs::Image) -> Result<(), DatasetError> {
        let stamp = stamp_nanos(&img.header.stamp);
        let bad = |reason: String| DatasetError::BadImage {
            bag: self.bag.clone(),
            stamp_nanos: stamp,
            reason,
        };
        if img.encoding != "rgb8" {
            return Err(bad(format!("encoding {:?}, expected rgb8", img.encoding)));
        }
        let (h, w) = (img.height as usize, img.width as usize);
        let row = w * 3;
        if img.step as usize != row || img.data.len() != h * row {
            return Err(bad(format!(
                "step {} / {} bytes for {w}x{h} rgb8 (padded rows are not supported)",
                img.step,
                img.data.len()
            )));
        }
        match self.size {
            None => self.size = Some((h, w)),
            Some(s) if s != (h, w) => {
                return Err(bad(format!(
                    "{w}x{h}, but the bag's first image was {}x{}",
                    s.1, s.0
                )))
            }
            Some(_) => {}
        }
        self.stats.frames += 1;
        let frame_secs = stamp as f64 * 1e-9;
        let truth = self.truth.for_frame(frame_secs).map(|(p, g)| {
            privileged::privileged_rows_in(p, g, self.options.max_projectiles, self.options.frame)
        });
        self.pending = Some(Pending {
            stamp_nanos: stamp,
            image: img.data,
            action_before: self.last_action,
            truth,
            action_taken: None,
        });
        Ok(())
    }

    fn complete_pending(&mut self) -> Option<Window> {
        let p = self.pending.take()?;
        let n = self.options.window_len;
        self.frames.push_back(Frame {
            image: p.image,
            action_before: p.action_before,
        });
        while self.frames.len() > n {
            self.frames.pop_front();
        }
        let Some(truth) = p.truth else {
            self.stats.frames_without_truth += 1;
            return None;
        };
        if self.frames.len() < n && !self.options.pad_start {
            self.stats.frames_in_warmup += 1;
            return None;
        }
        let (h, w) = self.size?;
        let frame_bytes = h * w * 3;
        let missing = n - self.frames.len();
        let mut images = vec![0u8; missing * frame_bytes];
        images.reserve(self.frames.len() * frame_bytes);
        let mut actions = vec![0f32; missing * 3];
        for f in &self.frames {
            images.extend_from_slice(&f.image);
            actions.extend_from_slice(&f.action_before);
        }
        self.stats.windows += 1;
        Some(Window {
            images,
            height: h,
            width: w,
            actions,
            action_taken: p.action_taken,
            privileged: truth.rows,
            mask: truth.mask,
            stamp_nanos: p.stamp_nanos,
            episode_index: self.episode.0,
            episode_seed: self.episode.1,
            frames_valid: self.frames.len(),
            bag: self.bag.clone(),
        })
    }
}

/// Windows from a list of bags, one bag after the other.
pub struct WindowReader {
    bags: VecDeque<PathBuf>,
    options: DatasetOptions,
    current: Option<(BagReader, WindowBuilder)>,
    stats: DatasetStats,
    failed: bool,
}

impl WindowReader {
    /// Reads `bags` (directories or `.mcap` files) in order.
    pub fn new(bags: Vec<PathBuf>, options: DatasetOptions) -> Self {
        Self {
            bags: bags.into(),
            options,
            current: None,
            stats: DatasetStats::default(),
            failed: false,
        }
    }

    /// Counters over the bags finished so far and the current one.
    pub fn stats(&self) -> DatasetStats {
        let mut s = self.stats.clone();
        if let Some((_, b)) = &self.current {
            s.frames += b.stats.frames;
            s.windows += b.stats.windows;
            s.frames_without_truth += b.stats.frames_without_truth;
            s.frames_in_warmup += b.stats.frames_in_warmup;
        }
        s
    }

    fn open_next(&mut self) -> Result<bool, DatasetError> {
        let Some(bag) = self.bags.pop_front() else {
            return Ok(false);
        };
        let reader = BagReader::open(&bag)?;
        let stamped = has_topic(&bag, topics::VELOCITY_TARGET.name)?;
        self.current = Some((
            reader,
            WindowBuilder::new(self.options.clone(), bag, stamped),
        ));
        Ok(true)
    }

    fn close_current(&mut self) -> Option<Window> {
        let (_, mut b) = self.current.take()?;
        let w = b.finish();
        self.stats.frames += b.stats.frames;
        self.stats.windows += b.stats.windows;
        self.stats.frames_without_truth += b.stats.frames_without_truth;
        self.stats.frames_in_warmup += b.stats.frames_in_warmup;
        w
    }

    fn step(&mut self) -> Result<Option<Window>, DatasetError> {
        loop {
            if self.current.is_none() && !self.open_next()? {
                return Ok(None);
            }
            let Some((reader, builder)) = self.current.as_mut() else {
                continue;
            };
            match reader.next() {
                Some(m) => {
                    if let Some(w) = builder.on_message(&m?)? {
                        return Ok(Some(w));
                    }
                }
                None => {
                    if let Some(w) = self.close_current() {
                        return Ok(Some(w));
                    }
                }
            }
        }
    }
}

/// Whether a bag has a channel on `topic` (from metadata.yaml when there is
/// one, else by scanning the first file's channels up to its first message).
fn has_topic(bag: &std::path::Path, topic: &str) -> Result<bool, ReadError> {
    if bag.is_dir() && bag.join("metadata.yaml").exists() {
        let m = crate::reader::read_metadata(bag)?;
        return Ok(m
            .rosbag2_bagfile_information
            .topics_with_message_count
            .iter()
            .any(|t| t.topic_metadata.name == topic && t.message_count > 0));
    }
    // No metadata (a killed recorder): look at the messages themselves.
    for m in BagReader::open(bag)? {
        if m?.topic() == topic {
            return Ok(true);
        }
    }
    Ok(false)
}

impl Iterator for WindowReader {
    type Item = Result<Window, DatasetError>;
    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        match self.step() {
            Ok(w) => w.map(Ok),
            Err(e) => {
                self.failed = true;
                Some(Err(e))
            }
        }
    }
}

/// The message type of a topic of the system (for tools).
pub fn type_of_topic(topic: &str) -> Option<&'static str> {
    topics::ALL
        .iter()
        .find(|t| t.name == topic)
        .map(|t| t.type_name)
}
