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
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, SyncSender};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _, Result};
use rustdds::no_key::DataWriter;
use rustdds::QosPolicies;
use visdyn_bag_tools::dds::{raw_topic, RawAdapter, RawSample};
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
    let mut types: HashMap<String, String> = HashMap::new();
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
                let topic = raw_topic(&participant, &name, &ch.type_name, &qos)?;
                Some(
                    publisher
                        .create_datawriter_no_key::<RawSample, RawAdapter>(&topic, Some(qos))
                        .with_context(|| format!("writer {name}"))?,
                )
            } else {
                None
            };
            types.insert(ch.topic.clone(), ch.type_name.clone());
            writers.insert(ch.topic.clone(), w);
        }
    }
    eprintln!(
        "player_node: playing {bag} ({} topics) at rate {rate}{}",
        writers.values().filter(|w| w.is_some()).count(),
        if looping { ", looping" } else { "" }
    );
    std::thread::sleep(Duration::from_secs_f64(delay.max(0.0)));

    // Publishing lanes (threads), each fed in bag order by a bounded
    // channel: every topic of large messages (images, point clouds) has a
    // lane of its own, the small topics and /clock share one. A topic's
    // messages keep their order, and a large image being written does not
    // delay the other topics' messages scheduled at the same time (a
    // lane per small topic too measured worse on 2 shared cores: a step's
    // ten messages share one log time, and ten threads waking at once
    // compete for the CPU).
    let stop = Arc::new(AtomicBool::new(false));
    // The bag-order number of the last message the small lane has published:
    // a large message waits for the small ones before it in the bag (a
    // step's truth goes out before its image, as recorded), not for those
    // after it.
    let small_done = Arc::new(AtomicU64::new(0));
    // topic -> (lane, index of its writer in the lane)
    let mut routes: HashMap<String, (usize, usize)> = HashMap::new();
    let mut lane_writers: Vec<Vec<(String, Box<dyn Publish>)>> = vec![Vec::new()];
    for (topic, w) in writers.into_iter() {
        let Some(w) = w else { continue };
        let large = types
            .get(&topic)
            .is_some_and(|t| LARGE_TYPES.contains(&t.as_str()));
        let lane = if large {
            lane_writers.push(Vec::new());
            lane_writers.len() - 1
        } else {
            0
        };
        let name = topic.clone();
        let publish = move |data: Vec<u8>, ts: rustdds::Timestamp| {
            w.write(RawSample(data), Some(ts))
                .map_err(|e| tracing::warn!(topic = name, "publish failed: {e:?}"))
                .is_ok()
        };
        routes.insert(topic.clone(), (lane, lane_writers[lane].len()));
        lane_writers[lane].push((topic, Box::new(publish)));
    }
    let clock_route = clock_pub.map(|clock| {
        let publish = move |data: Vec<u8>, _ts: rustdds::Timestamp| {
            let t = u64::from_le_bytes(data[..8].try_into().expect("8 bytes"));
            let msg = rosgraph_msgs::Clock {
                clock: builtin_interfaces::Time {
                    sec: (t / 1_000_000_000) as i32,
                    nanosec: (t % 1_000_000_000) as u32,
                },
            };
            clock
                .publish(msg)
                .map_err(|e| tracing::warn!("/clock publish failed: {e:?}"))
                .is_ok()
        };
        // In the small lane (a lane of its own measured worse: p99 1.0-2.5
        // ms vs 0.4-1.1 ms, three threads waking at each step).
        lane_writers[SMALL_LANE].push((CLOCK_KEY.to_string(), Box::new(publish)));
        (SMALL_LANE, lane_writers[SMALL_LANE].len() - 1)
    });
    let mut senders: Vec<SyncSender<Job>> = Vec::new();
    let mut workers = Vec::new();
    for (i, ws) in lane_writers.into_iter().enumerate() {
        if ws.is_empty() {
            continue;
        }
        while senders.len() < i {
            // Placeholder for an empty lane 0 (no small topics, no clock).
            senders.push(std::sync::mpsc::sync_channel::<Job>(1).0);
        }
        let (tx, rx) = std::sync::mpsc::sync_channel::<Job>(LANE_DEPTH);
        let stop = stop.clone();
        let small_done = small_done.clone();
        let handle = std::thread::Builder::new()
            .name(format!("play-lane-{i}"))
            .spawn(move || {
                request_short_slice();
                lane(rx, &stop, ws, &small_done, i == SMALL_LANE)
            })
            .context("starting a publishing thread")?;
        senders.push(tx);
        workers.push(handle);
    }

    let mut source_ts = SourceClock::start();
    let mut seq: u64 = 0;
    let mut last_small: u64 = 0;
    'play: loop {
        let reader = BagReader::open(&bag).with_context(|| format!("opening bag {bag}"))?;
        let mut base: Option<(u64, Instant)> = None;
        let mut last_clock: Option<u64> = None;
        for m in reader {
            if !rt.running() {
                break 'play;
            }
            let m = m.with_context(|| format!("reading bag {bag}"))?;
            let Some(&(lane_index, writer)) = routes.get(m.topic()) else {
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
                // Hand it over a little ahead: the lane sleeps to the time itself.
                sleep_until(when.checked_sub(HANDOVER_LEAD).unwrap_or(when), &stop, &rt);
                if !rt.running() {
                    break 'play;
                }
            }
            // The source timestamp is the scheduled time on the wall clock
            // (strictly increasing in bag order), so a recorder that orders
            // topics by it sees the bag's order although lanes run in parallel.
            if let Some((clock_lane, clock_writer)) = clock_route {
                if last_clock != Some(t) {
                    last_clock = Some(t);
                    let job = Job {
                        scheduled,
                        source_ts: source_ts.stamp(scheduled),
                        seq: 0,
                        wait_for: 0,
                        writer: clock_writer,
                        data: t.to_le_bytes().to_vec(),
                    };
                    if senders[clock_lane].send(job).is_err() {
                        break 'play;
                    }
                }
            }
            seq += 1;
            let wait_for = if lane_index == SMALL_LANE {
                last_small = seq;
                0
            } else {
                last_small
            };
            let job = Job {
                scheduled,
                source_ts: source_ts.stamp(scheduled),
                seq,
                wait_for,
                writer,
                data: m.data.to_vec(),
            };
            if senders[lane_index].send(job).is_err() {
                break 'play;
            }
        }
        if !looping || !rt.running() {
            break;
        }
    }
    // Lanes finish what they were given (or stop at once on SIGINT/SIGTERM).
    let interrupted = !rt.running();
    if interrupted {
        stop.store(true, Ordering::SeqCst);
    }
    drop(senders);
    let mut errors_ns: Vec<i64> = Vec::new();
    let mut errors_by_topic: HashMap<String, Vec<i64>> = HashMap::new();
    let mut write_by_topic: HashMap<String, Vec<i64>> = HashMap::new();
    let mut clock_errors: Vec<i64> = Vec::new();
    let mut clock_writes: Vec<i64> = Vec::new();
    let mut published: u64 = 0;
    let mut failed: u64 = 0;
    let mut keep_writers = Vec::new();
    for handle in workers {
        let (reports, writers) = handle
            .join()
            .map_err(|_| anyhow::anyhow!("a publishing thread panicked"))?;
        keep_writers.push(writers);
        for (topic, r) in reports {
            if topic == CLOCK_KEY {
                clock_errors = r.errors_ns.iter().map(|e| e.abs()).collect();
                clock_writes = r.write_ns;
                continue;
            }
            published += r.published;
            failed += r.failed;
            errors_by_topic.insert(topic.clone(), r.errors_ns.iter().map(|e| e.abs()).collect());
            write_by_topic.insert(topic, r.write_ns);
            errors_ns.extend(r.errors_ns);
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
    let p99 = |mut v: Vec<i64>| -> f64 {
        if v.is_empty() {
            return 0.0;
        }
        v.sort_unstable();
        let i = ((0.99 * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1;
        v[i] as f64 * 1e-6
    };
    let per_topic: serde_json::Map<String, serde_json::Value> = errors_by_topic
        .into_iter()
        .filter(|(_, v)| !v.is_empty())
        .map(|(t, v)| (t, serde_json::json!(p99(v))))
        .collect();
    let write_p99: serde_json::Map<String, serde_json::Value> = write_by_topic
        .into_iter()
        .filter(|(_, v)| !v.is_empty())
        .map(|(t, v)| (t, serde_json::json!(p99(v))))
        .collect();
    let report = serde_json::json!({
        "published": published,
        "failed": failed,
        "rate": rate,
        "schedule_error_p50_ms": pct(0.5),
        "schedule_error_p99_ms": pct(0.99),
        "schedule_error_max_ms": pct(1.0),
        "schedule_error_p99_ms_per_topic": per_topic,
        "clock_schedule_error_p99_ms": p99(clock_errors),
        "clock_write_call_p99_ms": p99(clock_writes),
        "write_call_p99_ms_per_topic": write_p99,
    });
    if !timing_report.is_empty() {
        let full = serde_json::json!({"summary": report, "errors_ns": errors_ns});
        std::fs::write(&timing_report, full.to_string())
            .with_context(|| format!("writing {timing_report}"))?;
    }
    println!("{report}");
    rt.stop((keep_writers, publisher));
    if failed > 0 {
        bail!("{failed} messages could not be published");
    }
    Ok(())
}

/// Messages a lane may hold ahead (bounded memory; the scheduler hands a
/// message over [`HANDOVER_LEAD`] before its time, so a lane holds that
/// much of the bag: ~30 messages, 3 images at 30 Hz).
const LANE_DEPTH: usize = 256;

/// How long before its scheduled time the scheduler hands a message to its
/// lane (the lane then sleeps to the time itself): a scheduler held up by
/// a slow read or a busy CPU for less than this delays nothing.
const HANDOVER_LEAD: Duration = Duration::from_millis(100);

/// One publish for a lane.
struct Job {
    /// When to publish (`None`: at once, `rate:=0`).
    scheduled: Option<Instant>,
    /// The DDS source timestamp to send.
    source_ts: rustdds::Timestamp,
    /// Its number in bag order (1, 2, ...; 0 for /clock).
    seq: u64,
    /// Publish only once the small lane has published message `wait_for`
    /// (0: no wait).
    wait_for: u64,
    /// Which of the lane's writers.
    writer: usize,
    /// The bytes (raw CDR; for /clock the bag time, u64 little endian).
    data: Vec<u8>,
}

/// A writer of a lane: publishes bytes with a source timestamp; false on failure.
trait Publish: Send {
    fn publish(&mut self, data: Vec<u8>, ts: rustdds::Timestamp) -> bool;
}

impl<F: FnMut(Vec<u8>, rustdds::Timestamp) -> bool + Send> Publish for F {
    fn publish(&mut self, data: Vec<u8>, ts: rustdds::Timestamp) -> bool {
        self(data, ts)
    }
}

/// Types whose topics get a publishing lane of their own.
const LARGE_TYPES: &[&str] = &[
    "sensor_msgs/msg/Image",
    "sensor_msgs/msg/CompressedImage",
    "sensor_msgs/msg/PointCloud2",
];

/// The lane of the small topics.
const SMALL_LANE: usize = 0;

/// The key of the player's own /clock in the lanes' reports.
const CLOCK_KEY: &str = "(player /clock)";

/// What a lane did for one of its writers.
#[derive(Default)]
struct LaneReport {
    published: u64,
    failed: u64,
    /// Per publish: the time just before the write call minus the scheduled time.
    errors_ns: Vec<i64>,
    /// Per publish: how long the write call took.
    write_ns: Vec<i64>,
}

/// Per writer what it did, and the writers themselves: the caller keeps
/// them until the linger is over (a dropped DDS writer takes its reliable
/// samples that are not acknowledged yet with it).
type LaneResult = (Vec<(String, LaneReport)>, Vec<(String, Box<dyn Publish>)>);

/// A publishing thread: waits for each job's time, then publishes it.
fn lane(
    rx: Receiver<Job>,
    stop: &AtomicBool,
    mut writers: Vec<(String, Box<dyn Publish>)>,
    small_done: &AtomicU64,
    is_small: bool,
) -> LaneResult {
    let mut reports: Vec<LaneReport> = writers.iter().map(|_| LaneReport::default()).collect();
    while let Ok(job) = rx.recv() {
        if stop.load(Ordering::SeqCst) {
            break;
        }
        let report = &mut reports[job.writer];
        if let Some(when) = job.scheduled {
            sleep_until_flag(when, stop);
        }
        while job.wait_for > 0
            && small_done.load(Ordering::Acquire) < job.wait_for
            && !stop.load(Ordering::Relaxed)
        {
            std::thread::yield_now();
        }
        if stop.load(Ordering::SeqCst) {
            break;
        }
        if let Some(when) = job.scheduled {
            let now = Instant::now();
            report.errors_ns.push(if now >= when {
                now.duration_since(when).as_nanos() as i64
            } else {
                -(when.duration_since(now).as_nanos() as i64)
            });
        }
        let t = Instant::now();
        let ok = writers[job.writer].1.publish(job.data, job.source_ts);
        report.write_ns.push(t.elapsed().as_nanos() as i64);
        if is_small && job.seq > 0 {
            small_done.store(job.seq, Ordering::Release);
        }
        if ok {
            report.published += 1;
        } else {
            report.failed += 1;
        }
    }
    let topics = writers.iter().map(|(t, _)| t.clone()).collect::<Vec<_>>();
    (topics.into_iter().zip(reports).collect(), writers)
}

/// Source timestamps: the scheduled instant on the wall clock (now, for
/// `rate:=0`), increasing by at least 1 us from one message to the next
/// in bag order: a step's messages share a log time, and a receiver that
/// orders by source timestamp in whole nanoseconds must not see a tie.
struct SourceClock {
    origin: (Instant, u64),
    last: u64,
}

/// 1 us in DDS timestamp ticks (2^-32 s).
const MIN_STEP_TICKS: u64 = 4295;

impl SourceClock {
    /// Starts now: stamp only instants from here on.
    fn start() -> Self {
        Self {
            origin: (Instant::now(), rustdds::Timestamp::now().to_ticks()),
            last: 0,
        }
    }

    fn stamp(&mut self, scheduled: Option<Instant>) -> rustdds::Timestamp {
        let (i0, ticks0) = self.origin;
        let at = scheduled.unwrap_or_else(Instant::now);
        let nanos = at.saturating_duration_since(i0).as_nanos();
        let ticks = ticks0 + ((nanos << 32) / 1_000_000_000) as u64;
        self.last = ticks.max(self.last + MIN_STEP_TICKS);
        rustdds::Timestamp::from_ticks(self.last)
    }
}

/// Sleeps until `when` or until the node is told to stop.
fn sleep_until(when: Instant, stop: &AtomicBool, rt: &NodeRuntime) {
    loop {
        let now = Instant::now();
        if now >= when || !rt.running() || stop.load(Ordering::Relaxed) {
            return;
        }
        std::thread::sleep((when - now).min(Duration::from_millis(20)));
    }
}

/// Sleeps until `when` (or a stop): sleep to [`SPIN_BEFORE`] before, then a
/// yielding spin (a pure busy spin measured worse on this shared 2-core
/// machine; spinning 2 ms measured the same as 0.2 ms, 0.05 ms worse: the
/// timer slack is 0.05 ms).
fn sleep_until_flag(when: Instant, stop: &AtomicBool) {
    loop {
        let now = Instant::now();
        if now >= when || stop.load(Ordering::Relaxed) {
            return;
        }
        let left = when - now;
        if left > SPIN_BEFORE {
            std::thread::sleep((left - SPIN_BEFORE).min(Duration::from_millis(50)));
        } else {
            std::thread::yield_now();
        }
    }
}

/// How long before a publish a lane stops sleeping and spins.
const SPIN_BEFORE: Duration = Duration::from_micros(200);

/// The scheduler slice a lane asks for (the kernel's minimum).
const LANE_SLICE_NANOS: u64 = 100_000;

/// Asks for a short scheduler slice for this thread (Linux >= 6.12, EEVDF:
/// `sched_runtime` of a SCHED_OTHER thread is its slice; a shorter slice
/// gets an earlier deadline, so the thread runs sooner when it wakes, with
/// the same CPU share). Needs no privilege; ignored where unsupported.
fn request_short_slice() {
    #[cfg(target_os = "linux")]
    // SAFETY: sched_setattr on the calling thread (pid 0) with a zeroed,
    // sized sched_attr that lives across the call; it only reads it.
    unsafe {
        let nice = libc::getpriority(libc::PRIO_PROCESS, 0);
        let mut attr: libc::sched_attr = std::mem::zeroed();
        attr.size = std::mem::size_of::<libc::sched_attr>() as u32;
        attr.sched_policy = libc::SCHED_OTHER as u32;
        attr.sched_nice = nice;
        attr.sched_runtime = LANE_SLICE_NANOS;
        let r = libc::syscall(
            libc::SYS_sched_setattr,
            0,
            &attr as *const libc::sched_attr,
            0,
        );
        if r != 0 {
            tracing::debug!(
                "sched_setattr (short slice): {}",
                std::io::Error::last_os_error()
            );
        }
    }
}
