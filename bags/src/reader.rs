//! The bag reader: a bag directory (its `metadata.yaml`, or every `*.mcap`
//! in it when the recorder died before writing one) or a single `.mcap`
//! file, read as a stream with bounded memory.
//!
//! - Each file is read front to back with mcap's sans-io linear reader; it
//!   holds at most one chunk (limited to [`ReaderOptions::max_record_bytes`])
//!   and needs no summary or footer, so it reads a file whose writer was
//!   killed.
//! - A chunk's CRC is checked before any of its messages is yielded: a
//!   truncated or corrupt chunk never yields a partial or wrong message.
//! - A file that ends early (inside a record, or without footer) is not an
//!   error: every complete chunk is yielded and [`FileEnd`] says how it ended
//!   ([`BagReader::file_ends`]). Corrupt bytes are a [`ReadError`]; no input
//!   makes the reader panic or wait: it only ever reads more of a finite file.
//! - Across split files messages come in log-time order (a merge holding
//!   one message per file); within a file, in the order written (the
//!   recorder writes in receive order, so in log-time order).

use std::cmp::Reverse;
use std::collections::{BinaryHeap, HashMap};
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::records::Record;
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};
use visdyn_msgs::RosMessage;

use crate::metadata::MetadataFile;
use crate::qos::{parse_profiles_yaml, OfferedQos};

/// A channel (topic) of a bag file.
#[derive(Debug, Clone, PartialEq)]
pub struct Channel {
    /// ROS topic name.
    pub topic: String,
    /// ROS type name (the schema name).
    pub type_name: String,
    /// Schema encoding (`ros2msg`).
    pub schema_encoding: String,
    /// Schema text.
    pub schema: String,
    /// Message encoding (`cdr`).
    pub message_encoding: String,
    /// Offered QoS profiles from the channel metadata (empty if none or unparsable).
    pub qos: Vec<OfferedQos>,
}

/// One message of a bag.
#[derive(Debug, Clone, PartialEq)]
pub struct RawMessage {
    /// Its channel.
    pub channel: Arc<Channel>,
    /// Log time (receive time), ns.
    pub log_time_nanos: u64,
    /// Publish time, ns.
    pub publish_time_nanos: u64,
    /// Per-channel sequence number in its file.
    pub sequence: u32,
    /// CDR bytes, encapsulation header included.
    pub data: Vec<u8>,
}

impl RawMessage {
    /// The ROS topic.
    pub fn topic(&self) -> &str {
        &self.channel.topic
    }

    /// Decodes into `M`, checking the type name and validating.
    pub fn decode<M: RosMessage>(&self) -> Result<M, ReadError> {
        if self.channel.type_name != M::TYPE_NAME {
            return Err(ReadError::WrongType {
                topic: self.channel.topic.clone(),
                in_bag: self.channel.type_name.clone(),
                asked: M::TYPE_NAME,
            });
        }
        visdyn_msgs::cdr::decode::<M>(&self.data).map_err(|source| ReadError::Decode {
            topic: self.channel.topic.clone(),
            source,
        })
    }

    /// Decodes with whatever type the channel names, if `visdyn_msgs` knows
    /// it (`None` otherwise), and checks the result.
    pub fn check_known(&self) -> Option<Result<(), visdyn_msgs::cdr::DecodeError>> {
        fn check<M: RosMessage>(data: &[u8]) -> Result<(), visdyn_msgs::cdr::DecodeError> {
            visdyn_msgs::cdr::decode::<M>(data).map(|_| ())
        }
        let name = self.channel.type_name.as_str();
        visdyn_msgs::dispatch_message_type!(name, check, &self.data)
    }
}

/// How a file ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FileEnd {
    /// Footer and end magic: a finished file.
    Complete,
    /// The file stops early (a writer that died, a copy cut short): every
    /// complete chunk before `offset` was read; what follows is lost.
    Truncated {
        /// Bytes in the file.
        offset: u64,
        /// Where it stopped (inside a chunk, after the data section...).
        detail: String,
    },
}

/// Why a bag could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// A file could not be opened or read.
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
    /// `metadata.yaml` is not rosbag2 metadata.
    #[error("{path}: not rosbag2 metadata: {reason}")]
    Metadata {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// Nothing to read at the path.
    #[error("{0}: no mcap files (not a bag?)")]
    NoFiles(PathBuf),
    /// The bytes are not a valid mcap file.
    #[error("{path}: corrupt mcap at or before byte {offset}: {reason}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// Bytes read from the file when the problem showed.
        offset: u64,
        /// What the parser found.
        reason: String,
    },
    /// A file ended early and the reader was told not to accept that.
    #[error("{path}: truncated at byte {offset}: {detail}")]
    Truncated {
        /// The file.
        path: PathBuf,
        /// Where.
        offset: u64,
        /// Where it stopped.
        detail: String,
    },
    /// A message's type is not the one asked for.
    #[error("{topic} carries {in_bag}, not {asked}")]
    WrongType {
        /// The topic.
        topic: String,
        /// Its type in the bag.
        in_bag: String,
        /// The type asked for.
        asked: &'static str,
    },
    /// A message's bytes do not decode.
    #[error("{topic}: {source}")]
    Decode {
        /// The topic.
        topic: String,
        /// Why.
        #[source]
        source: visdyn_msgs::cdr::DecodeError,
    },
}

/// Reader limits and policies.
#[derive(Debug, Clone)]
pub struct ReaderOptions {
    /// Largest record (chunk, compressed or not) accepted, bytes: a corrupt
    /// length cannot make the reader allocate more.
    pub max_record_bytes: usize,
    /// Accept files that end early ([`FileEnd::Truncated`]); if false, an
    /// early end is a [`ReadError::Truncated`].
    pub allow_truncated: bool,
}

impl Default for ReaderOptions {
    fn default() -> Self {
        Self {
            max_record_bytes: 256 << 20,
            allow_truncated: true,
        }
    }
}

const READ_BLOCK: usize = 1 << 20;

/// Reads one `.mcap` file as a stream of messages.
pub struct McapFileReader<R: Read> {
    path: PathBuf,
    source: R,
    reader: LinearReader,
    channels: HashMap<u16, Arc<Channel>>,
    schemas: HashMap<u16, (String, String, String)>,
    offset: u64,
    end: Option<FileEnd>,
    failed: bool,
    allow_truncated: bool,
    seen_data_end: bool,
}

impl McapFileReader<File> {
    /// Opens a file.
    pub fn open(path: impl AsRef<Path>, options: &ReaderOptions) -> Result<Self, ReadError> {
        let path = path.as_ref().to_path_buf();
        let file = File::open(&path).map_err(|source| ReadError::Io {
            what: "opening",
            path: path.clone(),
            source,
        })?;
        Ok(Self::new(path, file, options))
    }
}

impl<R: Read> McapFileReader<R> {
    /// Reads from any source; `path` names it in errors.
    pub fn new(path: PathBuf, source: R, options: &ReaderOptions) -> Self {
        let opts = LinearReaderOptions::default()
            .with_prevalidate_chunk_crcs(true)
            .with_record_length_limit(options.max_record_bytes);
        Self {
            path,
            source,
            reader: LinearReader::new_with_options(opts),
            channels: HashMap::new(),
            schemas: HashMap::new(),
            offset: 0,
            end: None,
            failed: false,
            allow_truncated: options.allow_truncated,
            seen_data_end: false,
        }
    }

    /// How the file ended, once the stream is exhausted.
    pub fn end(&self) -> Option<&FileEnd> {
        self.end.as_ref()
    }

    /// The channels seen so far.
    pub fn channels(&self) -> impl Iterator<Item = &Arc<Channel>> {
        self.channels.values()
    }

    fn corrupt(&mut self, reason: String) -> ReadError {
        self.failed = true;
        ReadError::Corrupt {
            path: self.path.clone(),
            offset: self.offset,
            reason,
        }
    }

    fn next_message(&mut self) -> Option<Result<RawMessage, ReadError>> {
        if self.failed || self.end.is_some() {
            return None;
        }
        loop {
            let event = match self.reader.next_event() {
                None => {
                    self.end = Some(FileEnd::Complete);
                    return None;
                }
                Some(Err(mcap::McapError::UnexpectedEof)) => {
                    let detail = if self.seen_data_end {
                        "in the summary section (all messages were read)".to_string()
                    } else {
                        "before the end of the data section (the chunk being written is lost)"
                            .to_string()
                    };
                    if !self.allow_truncated {
                        self.failed = true;
                        return Some(Err(ReadError::Truncated {
                            path: self.path.clone(),
                            offset: self.offset,
                            detail,
                        }));
                    }
                    self.end = Some(FileEnd::Truncated {
                        offset: self.offset,
                        detail,
                    });
                    return None;
                }
                Some(Err(e)) => return Some(Err(self.corrupt(e.to_string()))),
                Some(Ok(ev)) => ev,
            };
            match event {
                LinearReadEvent::ReadRequest(n) => {
                    let want = n.clamp(1, READ_BLOCK);
                    let buf = self.reader.insert(want);
                    let got = loop {
                        match self.source.read(buf) {
                            Ok(k) => break k,
                            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                            Err(source) => {
                                self.failed = true;
                                return Some(Err(ReadError::Io {
                                    what: "reading",
                                    path: self.path.clone(),
                                    source,
                                }));
                            }
                        }
                    };
                    self.reader.notify_read(got);
                    self.offset += got as u64;
                }
                LinearReadEvent::Record { data, opcode } => {
                    let record = match mcap::parse_record(opcode, data) {
                        Ok(r) => r,
                        Err(e) => return Some(Err(self.corrupt(e.to_string()))),
                    };
                    match record {
                        Record::Schema { header, data } => {
                            let text = String::from_utf8_lossy(&data).into_owned();
                            self.schemas
                                .insert(header.id, (header.name, header.encoding, text));
                        }
                        Record::Channel(ch) => {
                            let (type_name, schema_encoding, schema) =
                                match self.schemas.get(&ch.schema_id) {
                                    Some(s) => s.clone(),
                                    None if ch.schema_id == 0 => Default::default(),
                                    None => {
                                        return Some(Err(self.corrupt(format!(
                                            "channel {} ({}) names schema {}, which is not defined",
                                            ch.id, ch.topic, ch.schema_id
                                        ))))
                                    }
                                };
                            let qos = ch
                                .metadata
                                .get("offered_qos_profiles")
                                .and_then(|t| parse_profiles_yaml(t))
                                .unwrap_or_default();
                            let new = Channel {
                                topic: ch.topic,
                                type_name,
                                schema_encoding,
                                schema,
                                message_encoding: ch.message_encoding,
                                qos,
                            };
                            match self.channels.get(&ch.id) {
                                Some(old) if **old == new => {}
                                _ => {
                                    self.channels.insert(ch.id, Arc::new(new));
                                }
                            }
                        }
                        Record::Message { header, data } => {
                            let Some(channel) = self.channels.get(&header.channel_id) else {
                                return Some(Err(self.corrupt(format!(
                                    "message on channel {}, which is not defined",
                                    header.channel_id
                                ))));
                            };
                            return Some(Ok(RawMessage {
                                channel: channel.clone(),
                                log_time_nanos: header.log_time,
                                publish_time_nanos: header.publish_time,
                                sequence: header.sequence,
                                data: data.into_owned(),
                            }));
                        }
                        Record::DataEnd(_) => self.seen_data_end = true,
                        _ => {}
                    }
                }
            }
        }
    }
}

impl<R: Read> Iterator for McapFileReader<R> {
    type Item = Result<RawMessage, ReadError>;
    fn next(&mut self) -> Option<Self::Item> {
        self.next_message()
    }
}

/// The files of a bag at `path`: from `metadata.yaml` when there is one,
/// otherwise every `*.mcap` in the directory (in split order), or `path`
/// itself when it is a file.
pub fn bag_files(path: &Path) -> Result<Vec<PathBuf>, ReadError> {
    if path.is_file() {
        return Ok(vec![path.to_path_buf()]);
    }
    let meta = path.join("metadata.yaml");
    if meta.exists() {
        let m = read_metadata(path)?;
        let files: Vec<PathBuf> = m
            .rosbag2_bagfile_information
            .relative_file_paths
            .iter()
            .map(|p| path.join(p))
            .collect();
        if files.is_empty() {
            return Err(ReadError::NoFiles(path.to_path_buf()));
        }
        return Ok(files);
    }
    let entries = std::fs::read_dir(path).map_err(|source| ReadError::Io {
        what: "listing",
        path: path.to_path_buf(),
        source,
    })?;
    let mut files: Vec<(u64, PathBuf)> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "mcap"))
        .map(|p| {
            let index = p
                .file_stem()
                .and_then(|s| s.to_str())
                .and_then(|s| s.rsplit('_').next())
                .and_then(|n| n.parse().ok())
                .unwrap_or(u64::MAX);
            (index, p)
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(ReadError::NoFiles(path.to_path_buf()));
    }
    Ok(files.into_iter().map(|(_, p)| p).collect())
}

/// Reads a bag directory's `metadata.yaml`.
pub fn read_metadata(dir: &Path) -> Result<MetadataFile, ReadError> {
    let path = dir.join("metadata.yaml");
    let text = std::fs::read_to_string(&path).map_err(|source| ReadError::Io {
        what: "reading",
        path: path.clone(),
        source,
    })?;
    serde_yaml::from_str(&text).map_err(|e| ReadError::Metadata {
        path,
        reason: e.to_string(),
    })
}

/// A bag's messages in log-time order across its files.
pub struct BagReader {
    readers: Vec<McapFileReader<File>>,
    heads: BinaryHeap<Reverse<(u64, usize, u64)>>,
    pending: Vec<Option<RawMessage>>,
    order: u64,
    started: bool,
    failed: bool,
    deferred: Option<ReadError>,
}

impl BagReader {
    /// Opens the bag at `path` (directory or `.mcap` file).
    pub fn open(path: impl AsRef<Path>) -> Result<Self, ReadError> {
        Self::open_with(path, &ReaderOptions::default())
    }

    /// Opens with explicit options.
    pub fn open_with(path: impl AsRef<Path>, options: &ReaderOptions) -> Result<Self, ReadError> {
        let files = bag_files(path.as_ref())?;
        let readers = files
            .iter()
            .map(|f| McapFileReader::open(f, options))
            .collect::<Result<Vec<_>, _>>()?;
        let n = readers.len();
        Ok(Self {
            readers,
            heads: BinaryHeap::new(),
            pending: vec![None; n],
            order: 0,
            started: false,
            failed: false,
            deferred: None,
        })
    }

    /// How each file ended (`None` for a file not read to its end yet).
    pub fn file_ends(&self) -> Vec<(PathBuf, Option<FileEnd>)> {
        self.readers
            .iter()
            .map(|r| (r.path.clone(), r.end().cloned()))
            .collect()
    }

    /// True when every file was read to a footer.
    pub fn complete(&self) -> bool {
        self.readers
            .iter()
            .all(|r| r.end() == Some(&FileEnd::Complete))
    }

    fn refill(&mut self, i: usize) -> Result<(), ReadError> {
        if let Some(m) = self.readers[i].next().transpose()? {
            self.heads.push(Reverse((m.log_time_nanos, i, self.order)));
            self.order += 1;
            self.pending[i] = Some(m);
        }
        Ok(())
    }
}

impl Iterator for BagReader {
    type Item = Result<RawMessage, ReadError>;
    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        if let Some(e) = self.deferred.take() {
            self.failed = true;
            return Some(Err(e));
        }
        if !self.started {
            self.started = true;
            for i in 0..self.readers.len() {
                if let Err(e) = self.refill(i) {
                    self.failed = true;
                    return Some(Err(e));
                }
            }
        }
        let Reverse((_, i, _)) = self.heads.pop()?;
        let msg = self.pending[i].take()?;
        if let Err(e) = self.refill(i) {
            // Yield what we have; the error comes next.
            self.deferred = Some(e);
        }
        Some(Ok(msg))
    }
}
