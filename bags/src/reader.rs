//! The bag reader: a bag directory (its `metadata.yaml`, or every `*.mcap`
//! in it when the recorder died before writing one) or a single `.mcap`
//! file, read as a stream with bounded memory.
//!
//! - Each file is read front to back with mcap's sans-io linear reader,
//!   which hands over whole chunk records (limited to
//!   [`ReaderOptions::max_record_bytes`], compressed and uncompressed); it
//!   needs no summary or footer, so it reads a file whose writer was killed.
//! - Each chunk is decompressed once into a buffer of its own; a message's
//!   [`RawMessage::data`] is a [`Bytes`] slice of it (no per-message copy).
//!   Chunk buffers are recycled once no message uses them. With
//!   [`ReaderOptions::read_threads`] = k (default 0) k threads per file read
//!   and decompress the next chunks (chunk i on thread i mod k) while the
//!   caller parses and decodes: memory is the chunk being parsed plus at
//!   most k x [`READ_AHEAD_CHUNKS`] more per file.
//! - A chunk's CRC (crc32fast) is checked before any of its messages is
//!   yielded: a truncated or corrupt chunk never yields a partial or wrong
//!   message.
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
use std::sync::mpsc::Receiver;
use std::sync::Arc;

use bytes::Bytes;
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
    /// CDR bytes, encapsulation header included: a slice of the
    /// decompressed chunk it came in (no copy; cloning is cheap, and the
    /// chunk's buffer lives as long as one of its messages does).
    pub data: Bytes,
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
    /// Threads per file that read and decompress (and CRC-check) chunks
    /// while the caller parses and decodes: 0 (default) = all in the
    /// caller's thread; k >= 1: each reads the file and decompresses every
    /// k-th chunk, at most [`READ_AHEAD_CHUNKS`] ahead (k = 2 uses two
    /// cores for zstd). On the shared 2-core machine, with its other core
    /// busy, threads measured slower than 0 (hand-offs wait on wake-ups),
    /// so the default is 0.
    pub read_threads: usize,
}

impl Default for ReaderOptions {
    fn default() -> Self {
        Self {
            max_record_bytes: 256 << 20,
            allow_truncated: true,
            read_threads: 0,
        }
    }
}

const READ_BLOCK: usize = 1 << 20;

/// What a file's producer (the part that reads, decompresses and checks
/// chunks) hands to the record parser.
enum Produced {
    /// A run of whole records (opcode, length, body): a chunk's content,
    /// decompressed and CRC-checked, or one record outside any chunk.
    Records {
        /// The records.
        data: Bytes,
        /// Bytes read from the file when they were produced (for errors).
        offset: u64,
    },
    /// The data end record.
    DataEnd,
    /// Footer and end magic.
    Complete,
    /// The file ended inside a record or before the footer.
    Eof {
        /// Bytes in the file.
        offset: u64,
    },
    /// Unreadable or corrupt.
    Failed(ReadError),
}

/// Reads a file with mcap's sans-io linear reader set to hand out whole
/// chunk records, and decompresses each chunk once into a buffer of its
/// own (which the messages' [`Bytes`] then share: no per-message copy).
struct Producer<R: Read> {
    path: PathBuf,
    source: R,
    reader: LinearReader,
    offset: u64,
    max_record_bytes: usize,
    zstd: Option<zstd::bulk::Decompressor<'static>>,
    pool: BufferPool,
    /// (i, k): this producer yields items i, i+k, i+2k... of the file (an
    /// item is a chunk, a record outside chunks or the data end), skipping
    /// the others undecompressed; the end of the file goes to every one.
    stripe: (u64, u64),
    item: u64,
    after_data_end: bool,
    done: bool,
}

impl<R: Read> Producer<R> {
    fn new(path: PathBuf, source: R, options: &ReaderOptions) -> Self {
        let opts = LinearReaderOptions::default()
            .with_emit_chunks(true)
            .with_record_length_limit(options.max_record_bytes);
        Self {
            path,
            source,
            reader: LinearReader::new_with_options(opts),
            offset: 0,
            max_record_bytes: options.max_record_bytes,
            zstd: None,
            pool: BufferPool::default(),
            stripe: (0, 1),
            item: 0,
            after_data_end: false,
            done: false,
        }
    }

    fn corrupt(&mut self, reason: String) -> Produced {
        self.done = true;
        Produced::Failed(ReadError::Corrupt {
            path: self.path.clone(),
            offset: self.offset,
            reason,
        })
    }

    fn next(&mut self) -> Produced {
        if self.done {
            return Produced::Complete;
        }
        loop {
            let event = match self.reader.next_event() {
                None => {
                    self.done = true;
                    return Produced::Complete;
                }
                Some(Err(mcap::McapError::UnexpectedEof)) => {
                    self.done = true;
                    return Produced::Eof {
                        offset: self.offset,
                    };
                }
                Some(Err(e)) => return self.corrupt(e.to_string()),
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
                                self.done = true;
                                return Produced::Failed(ReadError::Io {
                                    what: "reading",
                                    path: self.path.clone(),
                                    source,
                                });
                            }
                        }
                    };
                    self.reader.notify_read(got);
                    self.offset += got as u64;
                }
                // After the data end comes the summary section: copies of the
                // schemas and channels, indexes, statistics, no CRC that is
                // checked here. Nothing in it is read (a flipped opcode there
                // must not become a message).
                LinearReadEvent::Record { .. } if self.after_data_end => {}
                LinearReadEvent::Record { data, opcode } => match opcode {
                    mcap::records::op::CHUNK
                    | mcap::records::op::SCHEMA
                    | mcap::records::op::CHANNEL
                    | mcap::records::op::MESSAGE
                        if !mine(&mut self.item, self.stripe) => {}
                    mcap::records::op::CHUNK => {
                        let (header, compressed) = match mcap::parse_record(opcode, data) {
                            Ok(Record::Chunk { header, data }) => (header, data),
                            Ok(_) => return self.corrupt("chunk record expected".into()),
                            Err(e) => return self.corrupt(e.to_string()),
                        };
                        let size = match usize::try_from(header.uncompressed_size) {
                            Ok(n) if n <= self.max_record_bytes => n,
                            _ => {
                                return self.corrupt(format!(
                                    "chunk of {} uncompressed bytes is over the limit of {}",
                                    header.uncompressed_size, self.max_record_bytes
                                ))
                            }
                        };
                        let out = match decompress(
                            &mut self.zstd,
                            &header.compression,
                            &compressed,
                            size,
                            self.pool.take(size),
                        ) {
                            Ok(v) => v,
                            Err(reason) => return self.corrupt(reason),
                        };
                        if header.uncompressed_crc != 0 {
                            let crc = crc32fast::hash(&out);
                            if crc != header.uncompressed_crc {
                                return self.corrupt(format!(
                                    "chunk CRC {crc:08x}, expected {:08x}",
                                    header.uncompressed_crc
                                ));
                            }
                        }
                        return Produced::Records {
                            data: self.pool.share(out),
                            offset: self.offset,
                        };
                    }
                    mcap::records::op::SCHEMA
                    | mcap::records::op::CHANNEL
                    | mcap::records::op::MESSAGE => {
                        // A record outside any chunk: framed again, as in a chunk.
                        let mut v = Vec::with_capacity(9 + data.len());
                        v.push(opcode);
                        v.extend_from_slice(&(data.len() as u64).to_le_bytes());
                        v.extend_from_slice(data);
                        return Produced::Records {
                            data: Bytes::from(v),
                            offset: self.offset,
                        };
                    }
                    mcap::records::op::DATA_END => {
                        self.after_data_end = true;
                        if mine(&mut self.item, self.stripe) {
                            return Produced::DataEnd;
                        }
                    }
                    _ => {}
                },
            }
        }
    }
}

/// Chunk buffers to reuse: a buffer goes back when the last message that
/// shares it is dropped, so chunks are decompressed into memory that is
/// already mapped (a fresh 1 MiB buffer per chunk costs a page fault per
/// 4 KiB, a quarter of the decompression time here).
#[derive(Clone, Default)]
struct BufferPool(Arc<std::sync::Mutex<Vec<Vec<u8>>>>);

/// Buffers a pool keeps (more are freed): the chunk being parsed, those
/// read ahead, and a few held by messages the caller kept.
const POOL_BUFFERS: usize = 8;

impl BufferPool {
    fn take(&self, size: usize) -> Vec<u8> {
        let mut v = self
            .0
            .lock()
            .ok()
            .and_then(|mut p| p.pop())
            .unwrap_or_default();
        v.clear();
        v.reserve(size);
        v
    }

    fn share(&self, v: Vec<u8>) -> Bytes {
        Bytes::from_owner(Pooled {
            buf: v,
            pool: self.clone(),
        })
    }
}

/// A chunk's buffer, shared by its messages' [`Bytes`]; back to the pool on drop.
struct Pooled {
    buf: Vec<u8>,
    pool: BufferPool,
}

impl AsRef<[u8]> for Pooled {
    fn as_ref(&self) -> &[u8] {
        &self.buf
    }
}

impl Drop for Pooled {
    fn drop(&mut self) {
        if let Ok(mut p) = self.pool.0.lock() {
            if p.len() < POOL_BUFFERS {
                p.push(std::mem::take(&mut self.buf));
            }
        }
    }
}

/// Counts an item; true when it is stripe `i` of `k`'s.
fn mine(item: &mut u64, (i, k): (u64, u64)) -> bool {
    let n = *item;
    *item += 1;
    n % k == i
}

/// Decompresses a chunk's records into `out` (empty, with capacity), which
/// must come to exactly `size` bytes.
fn decompress(
    zstd: &mut Option<zstd::bulk::Decompressor<'static>>,
    compression: &str,
    src: &[u8],
    size: usize,
    mut out: Vec<u8>,
) -> Result<Vec<u8>, String> {
    match compression {
        "" => out.extend_from_slice(src),
        "zstd" => {
            if zstd.is_none() {
                *zstd = Some(
                    zstd::bulk::Decompressor::new().map_err(|e| format!("zstd context: {e}"))?,
                );
            }
            let d = zstd.as_mut().expect("zstd context was just made");
            d.decompress_to_buffer(src, &mut out)
                .map_err(|e| format!("zstd chunk: {e}"))?;
        }
        "lz4" => {
            let mut dec = lz4::Decoder::new(src).map_err(|e| format!("lz4 chunk: {e}"))?;
            out.resize(size, 0);
            dec.read_exact(&mut out)
                .map_err(|e| format!("lz4 chunk: {e}"))?;
            let mut extra = [0u8; 1];
            if matches!(dec.read(&mut extra), Ok(n) if n > 0) {
                return Err(format!("lz4 chunk decompresses to more than {size} bytes"));
            }
        }
        other => return Err(format!("unsupported chunk compression {other:?}")),
    }
    if out.len() != size {
        return Err(format!(
            "chunk decompressed to {} bytes, its header says {size}",
            out.len()
        ));
    }
    Ok(out)
}

/// Where a file reader gets its records: in the calling thread, or from k
/// read threads that each read the whole file (cheap: no decompression)
/// and decompress every k-th item (chunk or record outside chunks) into
/// a channel; the caller takes them round robin, so in file order.
enum Source<R: Read> {
    Inline(Box<Producer<R>>),
    Threads {
        receivers: Vec<Receiver<Produced>>,
        next: usize,
    },
}

/// Reads one `.mcap` file as a stream of messages.
pub struct McapFileReader<R: Read> {
    path: PathBuf,
    source: Source<R>,
    current: Bytes,
    pos: usize,
    current_offset: u64,
    channels: HashMap<u16, Arc<Channel>>,
    schemas: HashMap<u16, (String, String, String)>,
    end: Option<FileEnd>,
    failed: bool,
    allow_truncated: bool,
    seen_data_end: bool,
}

impl McapFileReader<File> {
    /// Opens a file; with `options.read_threads` = k > 0, k threads read it
    /// and decompress its chunks (see [`ReaderOptions::read_threads`]).
    pub fn open(path: impl AsRef<Path>, options: &ReaderOptions) -> Result<Self, ReadError> {
        let path = path.as_ref().to_path_buf();
        let open = || {
            File::open(&path).map_err(|source| ReadError::Io {
                what: "opening",
                path: path.clone(),
                source,
            })
        };
        if options.read_threads == 0 {
            return Ok(Self::new(path.clone(), open()?, options));
        }
        let k = options.read_threads;
        let mut receivers = Vec::with_capacity(k);
        for stripe in 0..k {
            let mut producer = Producer::new(path.clone(), open()?, options);
            producer.stripe = (stripe as u64, k as u64);
            let (tx, rx) = std::sync::mpsc::sync_channel(READ_AHEAD_CHUNKS - 1);
            let spawned = std::thread::Builder::new()
                .name(format!("bag-read-{stripe}"))
                .spawn(move || loop {
                    let p = producer.next();
                    let last = !matches!(p, Produced::Records { .. } | Produced::DataEnd);
                    if tx.send(p).is_err() || last {
                        return;
                    }
                });
            if let Err(source) = spawned {
                return Err(ReadError::Io {
                    what: "starting a read thread for",
                    path,
                    source,
                });
            }
            receivers.push(rx);
        }
        Ok(Self::with_source(
            path,
            Source::Threads { receivers, next: 0 },
            options,
        ))
    }
}

/// Chunks each read thread holds at most beyond the ones the caller has:
/// one in its channel and one being decompressed.
pub const READ_AHEAD_CHUNKS: usize = 2;

impl<R: Read> McapFileReader<R> {
    /// Reads from any source in the calling thread; `path` names it in errors.
    pub fn new(path: PathBuf, source: R, options: &ReaderOptions) -> Self {
        let producer = Producer::new(path.clone(), source, options);
        Self::with_source(path, Source::Inline(Box::new(producer)), options)
    }

    fn with_source(path: PathBuf, source: Source<R>, options: &ReaderOptions) -> Self {
        Self {
            path,
            source,
            current: Bytes::new(),
            pos: 0,
            current_offset: 0,
            channels: HashMap::new(),
            schemas: HashMap::new(),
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
            offset: self.current_offset,
            reason,
        }
    }

    fn produce(&mut self) -> Produced {
        match &mut self.source {
            Source::Inline(p) => p.next(),
            Source::Threads { receivers, next } => {
                let got = receivers[*next].recv();
                *next = (*next + 1) % receivers.len();
                got.unwrap_or_else(|_| {
                    Produced::Failed(ReadError::Corrupt {
                        path: self.path.clone(),
                        offset: self.current_offset,
                        reason: "a read thread stopped".into(),
                    })
                })
            }
        }
    }

    fn next_message(&mut self) -> Option<Result<RawMessage, ReadError>> {
        if self.failed || self.end.is_some() {
            return None;
        }
        loop {
            if self.pos >= self.current.len() {
                match self.produce() {
                    Produced::Records { data, offset } => {
                        self.current = data;
                        self.pos = 0;
                        self.current_offset = offset;
                        continue;
                    }
                    Produced::DataEnd => {
                        self.seen_data_end = true;
                        continue;
                    }
                    Produced::Complete => {
                        self.end = Some(FileEnd::Complete);
                        return None;
                    }
                    Produced::Eof { offset } => {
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
                                offset,
                                detail,
                            }));
                        }
                        self.end = Some(FileEnd::Truncated { offset, detail });
                        return None;
                    }
                    Produced::Failed(e) => {
                        self.failed = true;
                        return Some(Err(e));
                    }
                }
            }
            // One record of the current run: opcode u8, length u64, body.
            let buf = &self.current[self.pos..];
            if buf.len() < 9 {
                return Some(Err(
                    self.corrupt("record header cut short in a chunk".into())
                ));
            }
            let opcode = buf[0];
            let len = u64::from_le_bytes(buf[1..9].try_into().expect("8 bytes"));
            let body_start = self.pos + 9;
            let body_end = match usize::try_from(len)
                .ok()
                .and_then(|l| body_start.checked_add(l))
            {
                Some(e) if e <= self.current.len() => e,
                _ => {
                    return Some(Err(self.corrupt(format!(
                        "record of {len} bytes runs past the end of its chunk"
                    ))))
                }
            };
            self.pos = body_end;
            match opcode {
                mcap::records::op::MESSAGE => {
                    let body = &self.current[body_start..body_end];
                    if body.len() < 22 {
                        return Some(Err(self.corrupt(format!(
                            "message record of {} bytes (at least 22 expected)",
                            body.len()
                        ))));
                    }
                    let channel_id = u16::from_le_bytes([body[0], body[1]]);
                    let sequence = u32::from_le_bytes(body[2..6].try_into().expect("4 bytes"));
                    let log_time = u64::from_le_bytes(body[6..14].try_into().expect("8 bytes"));
                    let publish_time =
                        u64::from_le_bytes(body[14..22].try_into().expect("8 bytes"));
                    let Some(channel) = self.channels.get(&channel_id) else {
                        return Some(Err(self.corrupt(format!(
                            "message on channel {channel_id}, which is not defined"
                        ))));
                    };
                    return Some(Ok(RawMessage {
                        channel: channel.clone(),
                        log_time_nanos: log_time,
                        publish_time_nanos: publish_time,
                        sequence,
                        data: self.current.slice(body_start + 22..body_end),
                    }));
                }
                mcap::records::op::SCHEMA | mcap::records::op::CHANNEL => {
                    let current = self.current.clone();
                    let record = match mcap::parse_record(opcode, &current[body_start..body_end]) {
                        Ok(r) => r,
                        Err(e) => return Some(Err(self.corrupt(e.to_string()))),
                    };
                    if let Err(e) = self.define(record) {
                        return Some(Err(e));
                    }
                }
                _ => {}
            }
        }
    }

    fn define(&mut self, record: Record<'_>) -> Result<(), ReadError> {
        match record {
            Record::Schema { header, data } => {
                let text = String::from_utf8_lossy(&data).into_owned();
                self.schemas
                    .insert(header.id, (header.name, header.encoding, text));
            }
            Record::Channel(ch) => {
                let (type_name, schema_encoding, schema) = match self.schemas.get(&ch.schema_id) {
                    Some(s) => s.clone(),
                    None if ch.schema_id == 0 => Default::default(),
                    None => {
                        return Err(self.corrupt(format!(
                            "channel {} ({}) names schema {}, which is not defined",
                            ch.id, ch.topic, ch.schema_id
                        )))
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
            _ => {}
        }
        Ok(())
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
