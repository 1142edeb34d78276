//! `bench_bags`: the Rust side of `make bench-bags` (bench/bench_bags.py
//! runs it and the reference side and prints the result).
//!
//! - `write <dir> --seconds S --compression C`: the bag writer flat out,
//!   in process, on a realistic message mix: per 30 Hz step a 224x224 rgb8
//!   image, camera info, projectiles, gate, odometry, clock, dynamics
//!   estimate, velocity target, cmd_vel (an episode event every 10 s).
//!   Messages are encoded before the clock starts (30 distinct images,
//!   cycled), so the time is the writer's: chunking, compression, file
//!   writes, finish. Prints JSON: bytes, seconds, MB/s.
//! - `read <bag>`: reads every message and decodes it into its
//!   `visdyn_msgs` type (the same work as rosbags' deserialize_cdr). JSON.
//!   `--read-threads 0` (default, the reader's default): everything in
//!   this one thread; 1: a reader thread reads and decompresses the next
//!   chunks while this one parses and decodes; 2: two reader threads
//!   decompress alternate chunks.
//! - `publish --seconds S --hz 30`: publishes that mix on DDS in real time
//!   (the recorder's load test). JSON: messages published per topic.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context as _, Result};
use clap::{Parser, Subcommand};
use visdyn_bags::{BagReader, BagWriter, Compression, TopicInfo, WriterOptions};
use visdyn_msgs::{
    builtin_interfaces::Time, geometry_msgs, msg, nav_msgs, rosgraph_msgs, sensor_msgs, std_msgs,
    topics,
};

#[derive(Parser)]
struct Args {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Writer throughput.
    Write {
        /// Bag directory to create.
        dir: PathBuf,
        /// Seconds of 30 Hz data.
        #[arg(long, default_value_t = 30.0)]
        seconds: f64,
        /// none, lz4 or zstd.
        #[arg(long, default_value = "zstd")]
        compression: String,
        /// Image side, px.
        #[arg(long, default_value_t = 224)]
        image: u32,
    },
    /// Reader throughput (read + decode every message).
    Read {
        /// The bag.
        bag: PathBuf,
        /// Only read (no decode), to see where the time goes.
        #[arg(long)]
        no_decode: bool,
        /// Reader threads that read and decompress chunks while this one
        /// parses and decodes (`ReaderOptions::read_threads`); 0: all in
        /// this one thread.
        #[arg(long, default_value_t = 0)]
        read_threads: usize,
    },
    /// Publish the mix on DDS in real time.
    Publish {
        /// Seconds.
        #[arg(long, default_value_t = 25.0)]
        seconds: f64,
        /// Steps per second.
        #[arg(long, default_value_t = 30.0)]
        hz: f64,
        /// Image side, px.
        #[arg(long, default_value_t = 224)]
        image: u32,
    },
}

fn header(nanos: u64, frame: &str) -> std_msgs::Header {
    std_msgs::Header {
        stamp: Time {
            sec: (nanos / 1_000_000_000) as i32,
            nanosec: (nanos % 1_000_000_000) as u32,
        },
        frame_id: frame.into(),
    }
}

/// A camera-like frame: smooth shading that moves with `k`, plus noise
/// (rendered frames compress, but not to nothing).
fn image(nanos: u64, side: u32, k: u32) -> sensor_msgs::Image {
    let mut data = Vec::with_capacity((side * side * 3) as usize);
    let mut rng = 0x9e37_79b9_u32.wrapping_mul(k + 1);
    for y in 0..side {
        for x in 0..side {
            rng ^= rng << 13;
            rng ^= rng >> 17;
            rng ^= rng << 5;
            let noise = (rng & 7) as u8;
            let base = ((x + y + 3 * k) % 256) as u8;
            data.extend([
                base.wrapping_add(noise),
                (y as u8).wrapping_add(noise),
                128u8.wrapping_add(noise),
            ]);
        }
    }
    sensor_msgs::Image {
        header: header(nanos, "camera_link"),
        height: side,
        width: side,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step: side * 3,
        data,
    }
}

struct Step {
    image: sensor_msgs::Image,
    info: sensor_msgs::CameraInfo,
    projectiles: msg::ProjectileArray,
    gate: msg::Gate,
    odom: nav_msgs::Odometry,
    clock: rosgraph_msgs::Clock,
    dynamics: msg::DynamicsEstimate,
    target: geometry_msgs::TwistStamped,
    cmd: geometry_msgs::Twist,
}

fn step(nanos: u64, side: u32, k: u32, img: &sensor_msgs::Image) -> Step {
    let h = header(nanos, "world");
    let mut image = img.clone();
    image.header = header(nanos, "camera_link");
    let p = |i: u32| msg::Projectile {
        projectile_id: i,
        distance: 3.0 + i as f64,
        radius: 0.1,
        ..Default::default()
    };
    let mut gate = msg::Gate {
        header: h.clone(),
        gate_count: 5,
        distance: 4.0,
        opening_width: 1.0,
        opening_height: 1.0,
        ..Default::default()
    };
    gate.pose.orientation.w = 1.0;
    let mut odom = nav_msgs::Odometry {
        header: h.clone(),
        child_frame_id: "base_link".into(),
        ..Default::default()
    };
    odom.pose.pose.orientation.w = 1.0;
    let mut target = geometry_msgs::TwistStamped {
        header: h.clone(),
        ..Default::default()
    };
    target.twist.linear.x = 1.0 + (k % 7) as f64 * 0.1;
    Step {
        image,
        info: sensor_msgs::CameraInfo {
            header: header(nanos, "camera_link"),
            height: side,
            width: side,
            distortion_model: "plumb_bob".into(),
            d: vec![0.0; 5],
            ..Default::default()
        },
        projectiles: msg::ProjectileArray {
            header: h.clone(),
            max_projectiles: 3,
            projectiles: (0..(k % 4)).map(p).collect(),
        },
        gate,
        odom,
        clock: rosgraph_msgs::Clock {
            clock: h.stamp.clone(),
        },
        dynamics: msg::DynamicsEstimate {
            header: h,
            window_length: 4,
            token_count: 4,
            token_dim: 9,
            tokens: vec![0.5; 36],
            token_presence: vec![1.0; 4],
            inference_ms: 1.0,
            model_id: "passthrough".into(),
            horizons_s: Vec::new(),
            predicted_positions: Vec::new(),
        },
        target,
        cmd: geometry_msgs::Twist::default(),
    }
}

fn write(dir: PathBuf, seconds: f64, compression: &str, side: u32) -> Result<()> {
    let compression: Compression = compression.parse()?;
    let specs = topics::ALL;
    let steps = (seconds * 30.0) as u64;
    let images: Vec<_> = (0..30).map(|k| image(0, side, k)).collect();
    // Encoded up front: (topic index, log time, bytes).
    let mut encoded: Vec<(usize, u64, Vec<u8>)> = Vec::new();
    let idx = |name: &str| specs.iter().position(|t| t.name == name).unwrap_or(0);
    for k in 0..steps {
        let t = 1_000_000_000 + k * 33_333_333;
        let s = step(t, side, k as u32, &images[(k % 30) as usize]);
        use visdyn_msgs::cdr::encode as e;
        if k % 300 == 0 {
            let ev = msg::EpisodeEvent {
                header: header(t, "world"),
                ..Default::default()
            };
            encoded.push((idx(topics::EPISODE.name), t, e(&ev)?));
        }
        encoded.push((idx(topics::CLOCK.name), t, e(&s.clock)?));
        encoded.push((idx(topics::PROJECTILES.name), t + 1, e(&s.projectiles)?));
        encoded.push((idx(topics::TARGET_GATE.name), t + 2, e(&s.gate)?));
        encoded.push((idx(topics::ODOM.name), t + 3, e(&s.odom)?));
        encoded.push((idx(topics::CAMERA_INFO.name), t + 4, e(&s.info)?));
        encoded.push((idx(topics::CAMERA_IMAGE.name), t + 5, e(&s.image)?));
        encoded.push((idx(topics::DYNAMICS.name), t + 6, e(&s.dynamics)?));
        encoded.push((idx(topics::VELOCITY_TARGET.name), t + 7, e(&s.target)?));
        encoded.push((idx(topics::CMD_VEL.name), t + 8, e(&s.cmd)?));
    }
    let bytes: u64 = encoded.iter().map(|(_, _, d)| d.len() as u64).sum();
    let started = Instant::now();
    let mut w = BagWriter::create(
        &dir,
        WriterOptions {
            compression,
            ..Default::default()
        },
    )?;
    let ids = specs
        .iter()
        .map(|s| w.add_topic(TopicInfo::of(s)))
        .collect::<Result<Vec<_>, _>>()?;
    for (i, t, d) in &encoded {
        w.write(ids[*i], *t, *t, d)?;
    }
    let summary = w.finish()?;
    let secs = started.elapsed().as_secs_f64();
    let file_bytes: u64 = summary
        .info
        .relative_file_paths
        .iter()
        .filter_map(|p| std::fs::metadata(dir.join(p)).ok())
        .map(|m| m.len())
        .sum();
    println!(
        "{}",
        serde_json::json!({
            "messages": encoded.len(),
            "message_bytes": bytes,
            "file_bytes": file_bytes,
            "seconds": secs,
            "mb_per_s": bytes as f64 / 1e6 / secs,
            "compression": format!("{compression:?}").to_lowercase(),
        })
    );
    Ok(())
}

fn read(bag: PathBuf, no_decode: bool, read_threads: usize) -> Result<()> {
    let options = visdyn_bags::reader::ReaderOptions {
        read_threads,
        ..Default::default()
    };
    let started = Instant::now();
    let mut n = 0u64;
    let mut bytes = 0u64;
    let mut undecodable = 0u64;
    for m in BagReader::open_with(&bag, &options)? {
        let m = m?;
        n += 1;
        bytes += m.data.len() as u64;
        if no_decode {
            continue;
        }
        match m.check_known() {
            Some(Ok(())) => {}
            _ => undecodable += 1,
        }
    }
    let secs = started.elapsed().as_secs_f64();
    println!(
        "{}",
        serde_json::json!({
            "messages": n,
            "message_bytes": bytes,
            "undecodable": undecodable,
            "decoded": !no_decode,
            "read_threads": read_threads,
            "seconds": secs,
            "mb_per_s": bytes as f64 / 1e6 / secs,
        })
    );
    Ok(())
}

fn publish(seconds: f64, hz: f64, side: u32) -> Result<()> {
    let domain = visdyn_ros::domain_id_from_env()?;
    let context = visdyn_ros::make_context(domain, &visdyn_ros::NetworkScope::from_env()?)?;
    let mut node = context
        .new_node(
            ros2_client::NodeName::new("/", "bench_publisher")
                .map_err(|e| anyhow::anyhow!("{e:?}"))?,
            ros2_client::NodeOptions::new(),
        )
        .context("node")?;
    macro_rules! publisher {
        ($t:ty, $spec:expr) => {
            visdyn_ros::create_publisher::<$t>(&mut node, &$spec, $spec.name)?
        };
    }
    let p_img = publisher!(sensor_msgs::Image, topics::CAMERA_IMAGE);
    let p_info = publisher!(sensor_msgs::CameraInfo, topics::CAMERA_INFO);
    let p_proj = publisher!(msg::ProjectileArray, topics::PROJECTILES);
    let p_gate = publisher!(msg::Gate, topics::TARGET_GATE);
    let p_odom = publisher!(nav_msgs::Odometry, topics::ODOM);
    let p_ep = publisher!(msg::EpisodeEvent, topics::EPISODE);
    let p_dyn = publisher!(msg::DynamicsEstimate, topics::DYNAMICS);
    let p_tgt = publisher!(geometry_msgs::TwistStamped, topics::VELOCITY_TARGET);
    let p_cmd = publisher!(geometry_msgs::Twist, topics::CMD_VEL);
    let p_clock = publisher!(rosgraph_msgs::Clock, topics::CLOCK);
    std::thread::sleep(Duration::from_secs(2)); // discovery
    let images: Vec<_> = (0..30).map(|k| image(0, side, k)).collect();
    let mut counts: BTreeMap<&str, u64> = BTreeMap::new();
    let mut failed = 0u64;
    let steps = (seconds * hz) as u64;
    let t0 = Instant::now();
    let stamp0 = 1_000_000_000u64;
    for k in 0..steps {
        let when = t0 + Duration::from_secs_f64(k as f64 / hz);
        if let Some(d) = when.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
        let t = stamp0 + k * (1e9 / hz) as u64;
        let s = step(t, side, k as u32, &images[(k % 30) as usize]);
        let mut ok = |name: &'static str, r: bool| {
            if r {
                *counts.entry(name).or_default() += 1;
            } else {
                failed += 1;
            }
        };
        if k % 300 == 0 {
            let ev = msg::EpisodeEvent {
                header: header(t, "world"),
                ..Default::default()
            };
            ok(topics::EPISODE.name, p_ep.publish(ev).is_ok());
        }
        ok(topics::CLOCK.name, p_clock.publish(s.clock).is_ok());
        ok(
            topics::PROJECTILES.name,
            p_proj.publish(s.projectiles).is_ok(),
        );
        ok(topics::TARGET_GATE.name, p_gate.publish(s.gate).is_ok());
        ok(topics::ODOM.name, p_odom.publish(s.odom).is_ok());
        ok(topics::CAMERA_INFO.name, p_info.publish(s.info).is_ok());
        ok(topics::CAMERA_IMAGE.name, p_img.publish(s.image).is_ok());
        ok(topics::DYNAMICS.name, p_dyn.publish(s.dynamics).is_ok());
        ok(
            topics::VELOCITY_TARGET.name,
            p_tgt.publish(s.target).is_ok(),
        );
        ok(topics::CMD_VEL.name, p_cmd.publish(s.cmd).is_ok());
    }
    let late_secs = t0.elapsed().as_secs_f64() - seconds;
    std::thread::sleep(Duration::from_secs(1)); // reliable samples get out
    println!(
        "{}",
        serde_json::json!({"published": counts, "failed": failed, "overrun_s": late_secs})
    );
    Ok(())
}

fn main() -> Result<()> {
    match Args::parse().cmd {
        Cmd::Write {
            dir,
            seconds,
            compression,
            image,
        } => write(dir, seconds, &compression, image),
        Cmd::Read {
            bag,
            no_decode,
            read_threads,
        } => read(bag, no_decode, read_threads),
        Cmd::Publish { seconds, hz, image } => publish(seconds, hz, image),
    }
}
