//! The bag writer: a ROS 2 mcap bag directory like rosbag2's
//! (`<bag>/<bag>_0.mcap`, `_1.mcap`, ..., `metadata.yaml`).
//!
//! Each file: profile `ros2`; one schema per type (encoding `ros2msg`, name
//! `pkg/msg/Type`, the `.msg` text with its dependencies); one channel per
//! topic (message encoding `cdr`, metadata `offered_qos_profiles` as YAML);
//! messages in chunks compressed by [`Compression`]; the CDR bytes stored as
//! given (encapsulation header included).
//!
//! Crash safety: chunks are built in memory and written whole when full
//! (the file is unbuffered past that point), so a process that dies loses at
//! most the chunk being filled; the reader ([`crate::reader`]) yields every
//! complete chunk of a file that has no summary, footer or `metadata.yaml`.
//! [`BagWriter::finish`] must be called and its result checked: dropping an
//! unfinished writer logs an error (the mcap crate then closes the file as
//! best it can; that error cannot be reported from `Drop`).

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use crate::metadata::{self, BagInfo, FileInfo, MetadataFile, Nanos, Since, TopicMetadata};
use crate::qos::{profiles_yaml, OfferedQos};

/// Chunk compression.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    /// Chunks stored as is.
    None,
    /// LZ4 frames.
    Lz4,
    /// Zstandard, level 1 (rosbag2's `fastest` preset).
    Zstd,
}

impl std::str::FromStr for Compression {
    type Err = WriteError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "none" | "" => Ok(Self::None),
            "lz4" => Ok(Self::Lz4),
            "zstd" => Ok(Self::Zstd),
            other => Err(WriteError::BadOption {
                option: "compression",
                reason: format!("{other:?}: expected none, lz4 or zstd"),
            }),
        }
    }
}

impl Compression {
    fn to_mcap(self) -> Option<mcap::Compression> {
        match self {
            Self::None => None,
            Self::Lz4 => Some(mcap::Compression::Lz4),
            Self::Zstd => Some(mcap::Compression::Zstd),
        }
    }
}

/// How the writer chunks, compresses and splits.
#[derive(Debug, Clone)]
pub struct WriterOptions {
    /// Chunk compression.
    pub compression: Compression,
    /// A chunk is written when its uncompressed size passes this (bytes).
    pub chunk_size_bytes: u64,
    /// Start a new file once the current one is this big (bytes); `None`: never.
    pub max_file_bytes: Option<u64>,
    /// Start a new file once the current one spans this much log time; `None`: never.
    pub max_file_duration_nanos: Option<u64>,
}

impl Default for WriterOptions {
    fn default() -> Self {
        Self {
            compression: Compression::Zstd,
            chunk_size_bytes: 1 << 20,
            max_file_bytes: None,
            max_file_duration_nanos: None,
        }
    }
}

/// A topic of the bag.
#[derive(Debug, Clone, PartialEq)]
pub struct TopicInfo {
    /// ROS topic name.
    pub name: String,
    /// ROS type name `pkg/msg/T`.
    pub type_name: String,
    /// The `ros2msg` schema text.
    pub schema: String,
    /// The QoS offered by its publishers.
    pub qos: Vec<OfferedQos>,
}

impl TopicInfo {
    /// One of the system's topics (schema from `visdyn_msgs`).
    pub fn of(spec: &visdyn_msgs::topic::TopicSpec) -> Self {
        Self {
            name: spec.name.to_string(),
            type_name: spec.type_name.to_string(),
            schema: spec.schema().unwrap_or_default().to_string(),
            qos: vec![OfferedQos::of(spec.qos)],
        }
    }
}

/// Handle of a topic added to a [`BagWriter`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct TopicId(pub usize);

/// Why writing failed.
#[derive(Debug, thiserror::Error)]
pub enum WriteError {
    /// A file operation failed (disk full, file too large, permissions...).
    #[error("{what} {path}: {source}")]
    Io {
        /// What was being done.
        what: &'static str,
        /// The path.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// The mcap layer failed (most often an I/O error underneath).
    #[error("writing {path}: {source}")]
    Mcap {
        /// The file.
        path: PathBuf,
        /// mcap's error.
        #[source]
        source: mcap::McapError,
    },
    /// The output directory exists and is not empty.
    #[error("bag directory {0} exists and is not empty")]
    Exists(PathBuf),
    /// An unknown topic handle.
    #[error("unknown topic id {0}")]
    UnknownTopic(usize),
    /// An option is invalid.
    #[error("option {option}: {reason}")]
    BadOption {
        /// The option.
        option: &'static str,
        /// Why.
        reason: String,
    },
    /// Used after `finish` or after an error.
    #[error("the writer has already finished or failed")]
    Closed,
    /// metadata.yaml could not be serialized.
    #[error("metadata.yaml: {0}")]
    Metadata(String),
}

struct OpenFile {
    path: PathBuf,
    relative: String,
    file: File, // a handle on the same file, for its size
    mcap: mcap::Writer<File>,
    channel_of_topic: Vec<u16>,
    sequence: Vec<u32>,
    first_nanos: Option<u64>,
    last_nanos: u64,
    message_count: u64,
}

/// Writes a bag directory; see the module docs.
pub struct BagWriter {
    dir: PathBuf,
    bag_name: String,
    options: WriterOptions,
    topics: Vec<TopicInfo>,
    counts: Vec<u64>,
    current: Option<OpenFile>,
    files: Vec<FileInfo>,
    first_nanos: Option<u64>,
    last_nanos: u64,
    bytes_in: u64,
    state: State,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum State {
    Open,
    Finished,
    Failed,
}

/// What a finished bag holds.
#[derive(Debug, Clone, PartialEq)]
pub struct BagSummary {
    /// The bag directory.
    pub dir: PathBuf,
    /// Its metadata, as written.
    pub info: BagInfo,
    /// Bytes of message data written.
    pub message_bytes: u64,
}

impl BagWriter {
    /// Creates the bag directory `dir` (it must not exist or be empty); its
    /// last component names the files.
    pub fn create(dir: impl AsRef<Path>, options: WriterOptions) -> Result<Self, WriteError> {
        let dir = dir.as_ref().to_path_buf();
        if options.chunk_size_bytes == 0 {
            return Err(WriteError::BadOption {
                option: "chunk_size_bytes",
                reason: "must be positive".into(),
            });
        }
        if dir.exists() {
            let non_empty = std::fs::read_dir(&dir)
                .map_err(|source| WriteError::Io {
                    what: "reading",
                    path: dir.clone(),
                    source,
                })?
                .next()
                .is_some();
            if non_empty {
                return Err(WriteError::Exists(dir));
            }
        }
        std::fs::create_dir_all(&dir).map_err(|source| WriteError::Io {
            what: "creating",
            path: dir.clone(),
            source,
        })?;
        let bag_name = dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "bag".into());
        Ok(Self {
            dir,
            bag_name,
            options,
            topics: Vec::new(),
            counts: Vec::new(),
            current: None,
            files: Vec::new(),
            first_nanos: None,
            last_nanos: 0,
            bytes_in: 0,
            state: State::Open,
        })
    }

    /// The bag directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Adds a topic (before or between messages).
    pub fn add_topic(&mut self, topic: TopicInfo) -> Result<TopicId, WriteError> {
        if self.state != State::Open {
            return Err(WriteError::Closed);
        }
        self.topics.push(topic);
        self.counts.push(0);
        let id = self.topics.len() - 1;
        if let Some(f) = self.current.as_mut() {
            let ch = add_channel(f, &self.topics[id])?;
            f.channel_of_topic.push(ch);
            f.sequence.push(0);
        }
        Ok(TopicId(id))
    }

    /// The topics added, by id.
    pub fn topics(&self) -> &[TopicInfo] {
        &self.topics
    }

    /// Writes one message: `data` is the CDR bytes with the encapsulation
    /// header; `log_time_nanos` the receive time (rosbag2's semantics),
    /// `publish_time_nanos` the sender's time when known (else the same).
    pub fn write(
        &mut self,
        topic: TopicId,
        log_time_nanos: u64,
        publish_time_nanos: u64,
        data: &[u8],
    ) -> Result<(), WriteError> {
        if self.state != State::Open {
            return Err(WriteError::Closed);
        }
        if topic.0 >= self.topics.len() {
            return Err(WriteError::UnknownTopic(topic.0));
        }
        let result = self.write_inner(topic.0, log_time_nanos, publish_time_nanos, data);
        if result.is_err() {
            self.state = State::Failed;
        }
        result
    }

    fn write_inner(
        &mut self,
        topic: usize,
        log_time: u64,
        publish_time: u64,
        data: &[u8],
    ) -> Result<(), WriteError> {
        if let Some(f) = &self.current {
            let too_big = match self.options.max_file_bytes {
                Some(max) => {
                    f.file
                        .metadata()
                        .map_err(|source| WriteError::Io {
                            what: "stat",
                            path: f.path.clone(),
                            source,
                        })?
                        .len()
                        >= max
                }
                None => false,
            };
            let too_long = match (self.options.max_file_duration_nanos, f.first_nanos) {
                (Some(max), Some(first)) => log_time.saturating_sub(first) >= max,
                _ => false,
            };
            if too_big || too_long {
                self.close_file()?;
            }
        }
        if self.current.is_none() {
            self.open_file()?;
        }
        let Some(f) = self.current.as_mut() else {
            return Err(WriteError::Closed);
        };
        let header = mcap::records::MessageHeader {
            channel_id: f.channel_of_topic[topic],
            sequence: f.sequence[topic],
            log_time,
            publish_time,
        };
        f.sequence[topic] = f.sequence[topic].wrapping_add(1);
        f.mcap
            .write_to_known_channel(&header, data)
            .map_err(|e| mcap_error(&f.path, e))?;
        f.first_nanos = Some(f.first_nanos.map_or(log_time, |t| t.min(log_time)));
        f.last_nanos = f.last_nanos.max(log_time);
        f.message_count += 1;
        self.counts[topic] += 1;
        self.first_nanos = Some(self.first_nanos.map_or(log_time, |t| t.min(log_time)));
        self.last_nanos = self.last_nanos.max(log_time);
        self.bytes_in += data.len() as u64;
        Ok(())
    }

    fn open_file(&mut self) -> Result<(), WriteError> {
        let relative = format!("{}_{}.mcap", self.bag_name, self.files.len());
        let path = self.dir.join(&relative);
        let io = |what, source| WriteError::Io {
            what,
            path: path.clone(),
            source,
        };
        let file = File::create(&path).map_err(|e| io("creating", e))?;
        let stat_handle = file.try_clone().map_err(|e| io("opening", e))?;
        let mut mcap_options = mcap::WriteOptions::new();
        if self.options.compression == Compression::Zstd {
            // zstd level 1: rosbag2's "fastest" preset; the recorder must keep
            // up with 224x224 frames on a small shared machine.
            mcap_options = mcap_options.compression_level(1);
        }
        let mcap = mcap_options
            .profile("ros2")
            .library(concat!("visdyn-bags ", env!("CARGO_PKG_VERSION")))
            .compression(self.options.compression.to_mcap())
            .chunk_size(Some(self.options.chunk_size_bytes))
            // Chunks are built in memory and written whole: a crash never
            // leaves a half-written chunk header behind.
            .disable_seeking(true)
            .create(file)
            .map_err(|e| mcap_error(&path, e))?;
        let mut f = OpenFile {
            path,
            relative,
            file: stat_handle,
            mcap,
            channel_of_topic: Vec::new(),
            sequence: Vec::new(),
            first_nanos: None,
            last_nanos: 0,
            message_count: 0,
        };
        for t in &self.topics {
            let ch = add_channel(&mut f, t)?;
            f.channel_of_topic.push(ch);
            f.sequence.push(0);
        }
        self.current = Some(f);
        Ok(())
    }

    fn close_file(&mut self) -> Result<(), WriteError> {
        if let Some(mut f) = self.current.take() {
            f.mcap.finish().map_err(|e| mcap_error(&f.path, e))?;
            f.file.sync_data().map_err(|source| WriteError::Io {
                what: "syncing",
                path: f.path.clone(),
                source,
            })?;
            let first = f.first_nanos.unwrap_or(0);
            self.files.push(FileInfo {
                path: f.relative.clone(),
                starting_time: Since {
                    nanoseconds_since_epoch: first,
                },
                duration: Nanos {
                    nanoseconds: f.last_nanos.saturating_sub(first),
                },
                message_count: f.message_count,
            });
        }
        Ok(())
    }

    /// Messages written so far.
    pub fn message_count(&self) -> u64 {
        self.counts.iter().sum()
    }

    /// Closes the current file (summary, footer) and writes `metadata.yaml`.
    /// Every error is returned; nothing is swallowed.
    pub fn finish(mut self) -> Result<BagSummary, WriteError> {
        if self.state != State::Open {
            self.state = State::Finished;
            return Err(WriteError::Closed);
        }
        self.state = State::Finished;
        if self.current.is_none() && self.files.is_empty() {
            // An empty bag still gets a (valid, empty) file, like rosbag2.
            self.open_file()?;
        }
        self.close_file()?;
        let first = self.first_nanos.unwrap_or(0);
        let info = BagInfo {
            version: metadata::METADATA_VERSION,
            storage_identifier: "mcap".into(),
            relative_file_paths: self.files.iter().map(|f| f.path.clone()).collect(),
            duration: Nanos {
                nanoseconds: self.last_nanos.saturating_sub(first),
            },
            starting_time: Since {
                nanoseconds_since_epoch: first,
            },
            message_count: self.message_count(),
            topics_with_message_count: self
                .topics
                .iter()
                .zip(&self.counts)
                .map(|(t, &n)| metadata::TopicWithCount {
                    topic_metadata: TopicMetadata {
                        name: t.name.clone(),
                        type_name: t.type_name.clone(),
                        serialization_format: "cdr".into(),
                        offered_qos_profiles: t.qos.clone(),
                        type_description_hash: String::new(),
                    },
                    message_count: n,
                })
                .collect(),
            compression_format: String::new(),
            compression_mode: String::new(),
            files: self.files.clone(),
            custom_data: None,
            ros_distro: std::env::var("ROS_DISTRO").unwrap_or_else(|_| "jazzy".into()),
        };
        let text = serde_yaml::to_string(&MetadataFile {
            rosbag2_bagfile_information: info.clone(),
        })
        .map_err(|e| WriteError::Metadata(e.to_string()))?;
        let path = self.dir.join("metadata.yaml");
        let tmp = self.dir.join(".metadata.yaml.tmp");
        let io = |what, source| WriteError::Io {
            what,
            path: path.clone(),
            source,
        };
        std::fs::write(&tmp, text).map_err(|e| io("writing", e))?;
        std::fs::rename(&tmp, &path).map_err(|e| io("renaming", e))?;
        Ok(BagSummary {
            dir: self.dir.clone(),
            info,
            message_bytes: self.bytes_in,
        })
    }
}

/// An mcap error, with the OS error brought forward when there is one
/// (disk full reads "No space left on device", not "I/O error").
fn mcap_error(path: &Path, source: mcap::McapError) -> WriteError {
    match source {
        mcap::McapError::Io(e) => WriteError::Io {
            what: "writing",
            path: path.to_path_buf(),
            source: e,
        },
        source => WriteError::Mcap {
            path: path.to_path_buf(),
            source,
        },
    }
}

fn add_channel(f: &mut OpenFile, t: &TopicInfo) -> Result<u16, WriteError> {
    let schema = f
        .mcap
        .add_schema(&t.type_name, "ros2msg", t.schema.as_bytes())
        .map_err(|e| mcap_error(&f.path, e))?;
    let mut meta = BTreeMap::new();
    meta.insert("offered_qos_profiles".to_string(), profiles_yaml(&t.qos));
    f.mcap
        .add_channel(schema, &t.name, "cdr", &meta)
        .map_err(|e| mcap_error(&f.path, e))
}

impl Drop for BagWriter {
    fn drop(&mut self) {
        if self.state == State::Open {
            tracing::error!(
                bag = %self.dir.display(),
                "bag writer dropped without finish(): metadata.yaml not written; \
                 the files stay readable up to their last complete chunk"
            );
        }
    }
}
