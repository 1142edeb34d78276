//! `player_node`: plays a bag's messages on their topics with their QoS.
//!
//! Parameters:
//! - `bag` (bag directory or `.mcap`; required),
//! - `rate` (1.0 = recorded speed, N = N times faster, 0 = as fast as possible),
//! - `loop` (false), `start_offset` (s of bag time skipped from the start, 0),
//!   `duration` (s of bag time played from there, 0 = to the end),
//! - `topics` (comma-separated filter; default every topic in the bag),
//! - `clock` (true: publish `/clock` as `rosgraph_msgs/msg/Clock` with the bag
//!   time of each message; the bag's own `/clock` is then not replayed),
//! - `delay` (s to wait after creating the writers, for discovery; 0.5),
//! - `linger_secs` (s to stay after the last message so reliable readers
//!   get it; 1.0), `timing_report` (path: JSON with the schedule error of
//!   every publish, for the benchmark).
//!
//! Remaps (`-r /camera/image_raw:=/other`) apply to the bag's topics. The
//! message bytes are sent as stored (raw CDR), so a played message is the
//! recorded one byte for byte. QoS: the profile the bag's channel offered
//! when it is one of the system's, else the topic table's, else reliable.

use std::collections::HashMap;
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _, Result};
use rustdds::no_key::DataWriter;
use rustdds::{QosPolicies, TopicKind};
use visdyn_bags::dds::{RawAdapter, RawSample};
use visdyn_bags::reader::BagReader;
use visdyn_msgs::{builtin_interfaces, rosgraph_msgs, topics, QosProfileKind};
use visdyn_ros::qos::qos_profile;
use visdyn_ros::runtime::NodeRuntime;

const PARAMS: &[&str] = &[
    "bag",
    "rate",
    "loop",
    "start_offset",
    "topics",
    "clock",
    "delay",
    "linger_secs",
    "timing_report",
    "duration",
];

fn main() -> Result<()> {
    let mut rt = NodeRuntime::start("player_node", PARAMS)?;
    let bag: String = rt.args.param("bag", String::new())?;
    if bag.is_empty() {
        bail!("parameter bag is required (-p bag:=<dir or .mcap>)");
    }
    let rate: f64 = rt.args.param("rate", 1.0)?;
    if !(rate >= 0.0 && rate.is_finite()) {
        bail!("parameter rate: {rate} must be >= 0 (0 = as fast as possible)");
    }
    let looping: bool = rt.args.param("loop", false)?;
    let start_offset: f64 = rt.args.param("start_offset", 0.0)?;
    let filter: String = rt.args.param("topics", String::new())?;
    let publish_clock: bool = rt.args.param("clock", true)?;
    let delay: f64 = rt.args.param("delay", 0.5)?;
    let linger: f64 = rt.args.param("linger_secs", 1.0)?;
    let timing_report: String = rt.args.param("timing_report", String::new())?;
    let duration: f64 = rt.args.param("duration", 0.0)?;
    let filter: Vec<String> = filter
        .split(',')
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .collect();

    // First pass over the metadata-free channel list: open once to learn the
    // channels as messages come (writers are made lazily, see below).
    let participant = rt.context().domain_participant();
    let publisher = participant
        .create_publisher(&QosPolicies::qos_none())
        .context("DDS publisher")?;
    let clock_pub = if publish_clock {
        Some(rt.publisher::<rosgraph_msgs::Clock>(&topics::CLOCK)?)
    } else {
        None
    };
    let mut writers: HashMap<String, Option<DataWriter<RawSample, RawAdapter>>> = HashMap::new();
    // Create the writers up front (from a scan of the channels), so discovery
    // happens during `delay`, not during playback.
    {
        let mut scan = BagReader::open(&bag).with_context(|| format!("opening bag {bag}"))?;
        let mut seen = 0usize;
        for m in scan.by_ref() {
            let m = m.with_context(|| format!("reading bag {bag}"))?;
            if writers.contains_key(m.topic()) {
                seen += 1;
                if seen > 10_000 {
                    break;
                }
                continue;
            }
            let ch = &m.channel;
            let wanted = (filter.is_empty() || filter.iter().any(|f| f == &ch.topic))
                && !(publish_clock && ch.topic == topics::CLOCK.name);
            let w = if wanted {
                let kind = ch
                    .qos
                    .first()
                    .and_then(|q| q.kind())
                    .or_else(|| {
                        topics::ALL
                            .iter()
                            .find(|t| t.name == ch.topic)
                            .map(|t| t.qos)
                    })
                    .unwrap_or(QosProfileKind::Reliable);
                let qos: QosPolicies = (&qos_profile(kind)).into();
                let name = rt.args.remap(&ch.topic);
                let (pkg, ty) = ch
                    .type_name
                    .split_once("/msg/")
                    .with_context(|| format!("type name {:?} without /msg/", ch.type_name))?;
                let topic = participant
                    .create_topic(
                        format!("rt{name}"),
                        format!("{pkg}::msg::dds_::{ty}_"),
                        &qos,
                        TopicKind::NoKey,
                    )
                    .with_context(|| format!("topic {name}"))?;
                Some(
                    publisher
                        .create_datawriter_no_key::<RawSample, RawAdapter>(&topic, Some(qos))
                        .with_context(|| format!("writer {name}"))?,
                )
            } else {
                None
            };
            writers.insert(ch.topic.clone(), w);
        }
    }
    eprintln!(
        "player_node: playing {bag} ({} topics) at rate {rate}{}",
        writers.values().filter(|w| w.is_some()).count(),
        if looping { ", looping" } else { "" }
    );
    std::thread::sleep(Duration::from_secs_f64(delay.max(0.0)));

    let mut errors_ns: Vec<i64> = Vec::new();
    let mut errors_by_topic: HashMap<String, Vec<i64>> = HashMap::new();
    let mut published: u64 = 0;
    let mut failed: u64 = 0;
    'play: loop {
        let reader = BagReader::open(&bag).with_context(|| format!("opening bag {bag}"))?;
        let mut base: Option<(u64, Instant)> = None;
        let mut last_clock: Option<u64> = None;
        for m in reader {
            if !rt.running() {
                break 'play;
            }
            let m = m.with_context(|| format!("reading bag {bag}"))?;
            let Some(Some(writer)) = writers.get(m.topic()) else {
                continue;
            };
            let t = m.log_time_nanos;
            let (bag_t0, wall_t0) = *base
                .get_or_insert_with(|| (t + (start_offset.max(0.0) * 1e9) as u64, Instant::now()));
            if t < bag_t0 {
                continue;
            }
            if duration > 0.0 && (t - bag_t0) as f64 * 1e-9 > duration {
                break;
            }
            let scheduled = (rate > 0.0)
                .then(|| wall_t0 + Duration::from_secs_f64((t - bag_t0) as f64 * 1e-9 / rate));
            if let Some(when) = scheduled {
                sleep_until(when, &rt);
            }
            if let Some(clock) = &clock_pub {
                if last_clock != Some(t) {
                    last_clock = Some(t);
                    let msg = rosgraph_msgs::Clock {
                        clock: builtin_interfaces::Time {
                            sec: (t / 1_000_000_000) as i32,
                            nanosec: (t % 1_000_000_000) as u32,
                        },
                    };
                    if let Err(e) = clock.publish(msg) {
                        tracing::warn!("/clock publish failed: {e:?}");
                    }
                }
            }
            if let Some(when) = scheduled {
                let now = Instant::now();
                let err = if now >= when {
                    now.duration_since(when).as_nanos() as i64
                } else {
                    -(when.duration_since(now).as_nanos() as i64)
                };
                errors_ns.push(err);
                errors_by_topic
                    .entry(m.channel.topic.clone())
                    .or_default()
                    .push(err.abs());
            }
            // With a source timestamp, as ros2-client publishers send: recorders
            // order topics by it.
            match writer.write(RawSample(m.data), Some(rustdds::Timestamp::now())) {
                Ok(()) => published += 1,
                Err(e) => {
                    failed += 1;
                    tracing::warn!(topic = m.channel.topic, "publish failed: {e:?}");
                }
            }
        }
        if !looping || !rt.running() {
            break;
        }
    }
    let end = Instant::now() + Duration::from_secs_f64(linger.max(0.0));
    while rt.running() && Instant::now() < end {
        std::thread::sleep(Duration::from_millis(10));
    }
    let mut abs: Vec<i64> = errors_ns.iter().map(|e| e.abs()).collect();
    abs.sort_unstable();
    let pct = |p: f64| -> f64 {
        if abs.is_empty() {
            return 0.0;
        }
        let i = ((p * abs.len() as f64).ceil() as usize).clamp(1, abs.len()) - 1;
        abs[i] as f64 * 1e-6
    };
    let per_topic: serde_json::Map<String, serde_json::Value> = errors_by_topic
        .into_iter()
        .map(|(t, mut v)| {
            v.sort_unstable();
            let i = ((0.99 * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
            (t, serde_json::json!(v[i] as f64 * 1e-6))
        })
        .collect();
    let report = serde_json::json!({
        "published": published,
        "failed": failed,
        "rate": rate,
        "schedule_error_p50_ms": pct(0.5),
        "schedule_error_p99_ms": pct(0.99),
        "schedule_error_max_ms": pct(1.0),
        "schedule_error_p99_ms_per_topic": per_topic,
    });
    if !timing_report.is_empty() {
        let full = serde_json::json!({"summary": report, "errors_ns": errors_ns});
        std::fs::write(&timing_report, full.to_string())
            .with_context(|| format!("writing {timing_report}"))?;
    }
    println!("{report}");
    rt.stop();
    if failed > 0 {
        bail!("{failed} messages could not be published");
    }
    Ok(())
}

/// Sleeps until `when`: coarse sleep to 2 ms before, then a yielding spin
/// (a pure busy spin measured worse on this shared 2-core machine).
fn sleep_until(when: Instant, rt: &NodeRuntime) {
    loop {
        let now = Instant::now();
        if now >= when || !rt.running() {
            return;
        }
        let left = when - now;
        if left > Duration::from_micros(2500) {
            std::thread::sleep(left - Duration::from_micros(2000));
        } else {
            std::thread::yield_now();
        }
    }
}
