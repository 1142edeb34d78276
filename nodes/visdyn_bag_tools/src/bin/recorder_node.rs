//! `recorder_node`: records topics into a ROS 2 mcap bag (rosbag2's layout).
//!
//! Parameters:
//! - `output` (bag directory; default `bag_<unix time>`; must not exist or be empty),
//! - `topics` (comma-separated; default every topic of `visdyn_msgs::topics::ALL`),
//! - `compression` (`zstd` default, `lz4`, `none`), `chunk_size_bytes` (default 1048576),
//! - `max_bag_size` (bytes per file, 0 = no split), `max_bag_duration` (s per file, 0 = no split),
//! - `queue_messages` (messages between the DDS thread and the writer, default 2000).
//!
//! Each topic is subscribed with the QoS of the topic table (remaps apply)
//! and stored as the raw CDR bytes that arrived; log time = the time the
//! recorder took it (receive time, as rosbag2), publish time = the sender's
//! source timestamp; across topics, messages are stored in send order
//! (a 250 ms reorder buffer: a reliable sample repaired later than that
//! can still land after a newer one of another topic). SIGINT/SIGTERM finish the
//! bag (metadata.yaml) and exit 0; a write error (disk full...) is reported
//! and exits 1. Dropped messages (writer queue full) are counted, logged and
//! reported in the final line (JSON on stdout), and so are the samples lost
//! before they reached the recorder (`lost_in_transport`: gaps in the
//! writers' sequence numbers, e.g. best-effort samples).

use std::sync::mpsc::{sync_channel, TrySendError};
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::{Context as _, Result};
use rustdds::no_key::SimpleDataReader;
use rustdds::QosPolicies;
use visdyn_bag_tools::dds::{raw_readers, RawAdapter, RawSample};
use visdyn_bags::writer::{BagWriter, Compression, TopicId, TopicInfo, WriterOptions};
use visdyn_ros::runtime::NodeRuntime;

const PARAMS: &[&str] = &[
    "output",
    "topics",
    "compression",
    "chunk_size_bytes",
    "max_bag_size",
    "max_bag_duration",
    "queue_messages",
];

/// How long a sample waits in the reorder buffer, ns (see the main loop).
const REORDER_NANOS: u64 = 250_000_000;

struct Item {
    topic: TopicId,
    log_time: u64,
    publish_time: u64,
    data: Vec<u8>,
}

fn now_nanos() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_nanos() as u64)
        .unwrap_or(0)
}

/// RTPS time (32.32 fixed point seconds since the epoch) in ns.
fn ticks_to_nanos(ticks: u64) -> u64 {
    (ticks >> 32) * 1_000_000_000 + (((ticks & 0xffff_ffff) * 1_000_000_000) >> 32)
}

fn main() -> Result<()> {
    let rt = NodeRuntime::start("recorder_node", PARAMS)?;
    let output: String = rt.args.param("output", String::new())?;
    let output = if output.is_empty() {
        format!("bag_{}", now_nanos() / 1_000_000_000)
    } else {
        output
    };
    let topic_list: String = rt.args.param("topics", String::new())?;
    let compression: Compression = rt.args.param("compression", "zstd".to_string())?.parse()?;
    let chunk_size: u64 = rt.args.param("chunk_size_bytes", 1u64 << 20)?;
    let max_size: u64 = rt.args.param("max_bag_size", 0u64)?;
    let max_secs: f64 = rt.args.param("max_bag_duration", 0.0)?;
    let queue: u64 = rt.args.param("queue_messages", 2000u64)?;

    let specs = visdyn_bag_tools::dds::topic_specs(&topic_list)?;

    let mut writer = BagWriter::create(
        &output,
        WriterOptions {
            compression,
            chunk_size_bytes: chunk_size,
            max_file_bytes: (max_size > 0).then_some(max_size),
            max_file_duration_nanos: (max_secs > 0.0).then_some((max_secs * 1e9) as u64),
        },
    )
    .with_context(|| format!("creating bag {output}"))?;

    // Raw readers on the node's participant, one per topic.
    let participant = rt.context().domain_participant();
    let subscriber = participant
        .create_subscriber(&QosPolicies::qos_none())
        .context("DDS subscriber")?;
    let names: Vec<String> = specs.iter().map(|s| rt.args.remap(s.name)).collect();
    let mut ids = Vec::new();
    for (spec, name) in specs.iter().zip(&names) {
        let mut info = TopicInfo::of(spec);
        info.name = name.clone();
        ids.push(writer.add_topic(info)?);
    }
    let readers: Vec<(
        TopicId,
        &'static str,
        SimpleDataReader<RawSample, RawAdapter>,
    )> = ids
        .into_iter()
        .zip(specs.iter().map(|s| s.name))
        .zip(raw_readers(&participant, &subscriber, &specs, &names)?)
        .map(|((id, name), reader)| (id, name, reader))
        .collect();

    // The writer runs on its own thread behind a bounded queue: a slow disk
    // shows as counted drops, never as unbounded memory.
    let (tx, rx) = sync_channel::<Item>(queue.max(1) as usize);
    let writer_thread = std::thread::Builder::new()
        .name("bag-writer".into())
        .spawn(move || -> Result<visdyn_bags::writer::BagSummary> {
            for item in rx {
                writer.write(item.topic, item.log_time, item.publish_time, &item.data)?;
            }
            Ok(writer.finish()?)
        })
        .context("writer thread")?;

    tracing::info!(bag = %output, topics = specs.len(), "recording");
    eprintln!(
        "recorder_node: recording {} topics to {output}",
        specs.len()
    );
    let mut dropped: u64 = 0;
    let mut received: u64 = 0;
    let mut writer_gone = false;
    let mut full_log = visdyn_ros::logging::Throttle::per_second();
    // A step's truth and image arrive on different readers and must be
    // stored in the order they were sent (truth first). Samples go through a
    // reorder buffer sorted by the sender's source timestamp (the receive
    // time when a sender gives none) and leave it once they are REORDER_NANOS older than
    // the current poll: a sample in transit longer than that on loopback
    // could still come out of order. The log time is the time the recorder
    // took the sample (rosbag2: receive time), kept non-decreasing.
    let mut reorder: std::collections::BinaryHeap<std::cmp::Reverse<(u64, u64, usize)>> =
        Default::default();
    let mut held: std::collections::HashMap<u64, Item> = Default::default();
    let mut order: u64 = 0;
    let mut last_seq: std::collections::HashMap<rustdds::GUID, i64> = Default::default();
    let mut lost_in_transport: u64 = 0;
    let mut last_log_time: u64 = 0;
    let mut flush =
        |upto: u64,
         reorder: &mut std::collections::BinaryHeap<std::cmp::Reverse<(u64, u64, usize)>>,
         held: &mut std::collections::HashMap<u64, Item>,
         dropped: &mut u64|
         -> bool {
            while let Some(std::cmp::Reverse((t, k, _))) = reorder.peek().copied() {
                if t >= upto {
                    break;
                }
                reorder.pop();
                let Some(mut item) = held.remove(&k) else {
                    continue;
                };
                item.log_time = item.log_time.max(last_log_time);
                last_log_time = item.log_time;
                match tx.try_send(item) {
                    Ok(()) => {}
                    Err(TrySendError::Full(_)) => {
                        *dropped += 1;
                        if let Some(left_out) = full_log.hit() {
                            tracing::warn!(
                                dropped = *dropped,
                                left_out,
                                "writer queue full: message dropped"
                            );
                        }
                    }
                    Err(TrySendError::Disconnected(_)) => return false,
                }
            }
            true
        };
    // Undecodable samples logged at most once a second, with what was left out.
    let mut undecodable_log = visdyn_ros::logging::Throttle::per_second();
    while rt.running() {
        let poll_start = now_nanos();
        let mut any = false;
        for (id, name, reader) in &readers {
            reader.drain_read_notifications();
            loop {
                match reader.try_take_one() {
                    Ok(Some(change)) => {
                        any = true;
                        received += 1;
                        // Gaps in a writer's sequence numbers: samples lost in
                        // transport (best effort) or replaced in a full history.
                        let seq = i64::from(change.sequence_number);
                        let last = last_seq.entry(change.writer_guid).or_insert(seq - 1);
                        if seq > *last + 1 {
                            lost_in_transport += (seq - *last - 1) as u64;
                        }
                        *last = (*last).max(seq);
                        let log_time = now_nanos();
                        let source_time = change
                            .write_options
                            .source_timestamp()
                            .map(|t| ticks_to_nanos(t.to_ticks()));
                        let receive_time = match ticks_to_nanos(change.receive_instant.to_ticks()) {
                            0 => log_time,
                            t => t,
                        };
                        let publish_time = source_time.unwrap_or(receive_time);
                        let sort_key = publish_time;
                        order += 1;
                        reorder.push(std::cmp::Reverse((sort_key, order, id.0)));
                        held.insert(
                            order,
                            Item {
                                topic: *id,
                                log_time,
                                publish_time,
                                data: change.sample.0,
                            },
                        );
                    }
                    Ok(None) => break,
                    Err(e) => {
                        dropped += 1;
                        if let Some(left_out) = undecodable_log.hit() {
                            tracing::warn!(
                                topic = name,
                                left_out,
                                total = undecodable_log.total(),
                                "undecodable sample dropped: {e:?}"
                            );
                        }
                    }
                }
            }
        }
        if !flush(
            poll_start.saturating_sub(REORDER_NANOS),
            &mut reorder,
            &mut held,
            &mut dropped,
        ) {
            writer_gone = true;
            break;
        }
        if writer_thread.is_finished() {
            // The writer stopped on an error (disk full...): report it now.
            writer_gone = true;
            break;
        }
        if !any {
            rt.idle();
        }
    }
    if !writer_gone && !flush(u64::MAX, &mut reorder, &mut held, &mut dropped) {
        writer_gone = true;
    }
    drop(tx);
    let result = writer_thread
        .join()
        .map_err(|_| anyhow::anyhow!("bag writer thread panicked"))?;
    rt.stop((readers, subscriber));
    match result {
        Ok(summary) => {
            println!(
                "{}",
                serde_json::json!({
                    "bag": summary.dir,
                    "messages": summary.info.message_count,
                    "received": received,
                    "dropped": dropped,
                    "lost_in_transport": lost_in_transport,
                    "files": summary.info.relative_file_paths,
                    "message_bytes": summary.message_bytes,
                })
            );
            eprintln!(
                "recorder_node: {} messages in {output}, {dropped} dropped, {lost_in_transport} lost in transport",
                summary.info.message_count
            );
            Ok(())
        }
        Err(e) => {
            eprintln!("recorder_node: recording failed: {e:#} (received {received}, dropped {dropped}, writer stopped: {writer_gone})");
            Err(e.context(format!("recording to {output}")))
        }
    }
}
