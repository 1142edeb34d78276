//! `visdyn_wire_probe`: a ROS 2 node that proves the wire works with a peer.
//!
//! It publishes a 224x224 rgb8 `sensor_msgs/Image` and a
//! `geometry_msgs/Twist` on `<ns>/image_rust_to_py` and `<ns>/twist_rust_to_py`,
//! subscribes to `<ns>/image_py_to_rust` and `<ns>/twist_py_to_rust`, checks
//! every byte of what arrives against the pattern the peer is expected to
//! send (see `tests/test_ros2_wire_live.py`), and watches the ROS graph for
//! the peer's node name. It prints one JSON line per observation and a final
//! summary line, and exits 0 when it received both messages and saw the
//! peer, 1 on timeout. DDS stays on loopback unless `VISDYN_DDS_NETWORK`
//! says otherwise.

use std::collections::BTreeSet;
use std::time::{Duration, Instant};

use anyhow::{Context as _, Result};
use clap::Parser;
use ros2_client::{
    entities_info::ParticipantEntitiesInfo,
    qos::{Durability, History, WhenFull},
    MessageTypeName, NodeEvent, NodeName, NodeOptions, QosProfile,
};
use serde_json::json;
use visdyn_msgs::{builtin_interfaces::Time, geometry_msgs, sensor_msgs, std_msgs, topics};
use visdyn_ros::{
    create_publisher, create_subscription, domain_id_from_env, make_context, NetworkScope,
};

/// QoS of our `ros_discovery_info` reader: reliable and transient local like
/// the writers (so announcements made before we joined arrive), and deep
/// enough that one participant's entry does not displace another's before
/// it is read (the topic has no key).
const DISCOVERY_QOS: QosProfile = QosProfile::subscription_default()
    .reliability_reliable(WhenFull::DEFAULT)
    .durability(Durability::TransientLocal)
    .history(History::KeepLast { depth: 64 });

/// Side length of the test image, pixels.
const IMAGE_SIZE: u32 = 224;

#[derive(Parser, Debug)]
#[command(about = "Exchange an Image and a Twist with a peer node and check both arrive intact")]
struct Args {
    /// DDS domain id (default: ROS_DOMAIN_ID, else 0).
    #[arg(long)]
    domain: Option<u16>,
    /// This node's name.
    #[arg(long, default_value = "visdyn_wire_probe")]
    node_name: String,
    /// Namespace of the node and of the test topics.
    #[arg(long, default_value = "/visdyn_test")]
    namespace: String,
    /// Name of the peer node that must show up in the ROS graph.
    #[arg(long)]
    peer_node: String,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 20.0)]
    timeout_secs: f64,
    /// Keep publishing this long after everything arrived, so the peer gets ours too.
    #[arg(long, default_value_t = 2.0)]
    linger_secs: f64,
}

/// The byte at index `i` of the image the peer sends.
fn peer_pattern(i: usize) -> u8 {
    ((i * 7 + 3) % 256) as u8
}

/// The byte at index `i` of the image this probe sends.
fn own_pattern(i: usize) -> u8 {
    ((i * 13 + 1) % 256) as u8
}

fn own_image(seq: u32) -> sensor_msgs::Image {
    let step = IMAGE_SIZE * 3;
    sensor_msgs::Image {
        header: std_msgs::Header {
            stamp: Time {
                sec: seq as i32,
                nanosec: 500_000_000,
            },
            frame_id: "camera_link".into(),
        },
        height: IMAGE_SIZE,
        width: IMAGE_SIZE,
        encoding: "rgb8".into(),
        is_bigendian: 0,
        step,
        data: (0..(IMAGE_SIZE * step) as usize).map(own_pattern).collect(),
    }
}

fn own_twist() -> geometry_msgs::Twist {
    geometry_msgs::Twist {
        linear: geometry_msgs::Vector3 {
            x: 1.5,
            y: -0.25,
            z: 0.125,
        },
        angular: geometry_msgs::Vector3 {
            x: 0.0,
            y: 0.0,
            z: -0.5,
        },
    }
}

fn check_peer_image(img: &sensor_msgs::Image) -> Result<(), String> {
    if (img.height, img.width, img.encoding.as_str()) != (IMAGE_SIZE, IMAGE_SIZE, "rgb8") {
        return Err(format!("got {}x{} {}", img.height, img.width, img.encoding));
    }
    match img
        .data
        .iter()
        .enumerate()
        .find(|(i, b)| **b != peer_pattern(*i))
    {
        Some((i, b)) => Err(format!("byte {i} is {b}, expected {}", peer_pattern(i))),
        None => Ok(()),
    }
}

fn check_peer_twist(t: &geometry_msgs::Twist) -> Result<(), String> {
    let got = [
        t.linear.x,
        t.linear.y,
        t.linear.z,
        t.angular.x,
        t.angular.y,
        t.angular.z,
    ];
    if got == [0.5, -1.0, 2.0, 0.0, 0.0, 0.25] {
        Ok(())
    } else {
        Err(format!("got {got:?}"))
    }
}

fn main() -> Result<()> {
    visdyn_ros::logging::init();
    let args = Args::parse();
    let domain = match args.domain {
        Some(d) => d,
        None => domain_id_from_env()?,
    };
    let scope = NetworkScope::from_env()?;
    let context = make_context(domain, &scope)?;
    let mut node = context
        .new_node(
            NodeName::new(&args.namespace, &args.node_name)?,
            NodeOptions::new(),
        )
        .context("creating the node")?;
    // The spinner must exist before the status receiver (ros2-client).
    let spinner = node.spinner().context("node spinner")?;
    std::thread::spawn(move || smol::block_on(spinner.spin()));
    let status = node.status_receiver().context("node status events")?;
    // The status channel is bounded (8 events) and drops what does not fit,
    // so a peer's one latched announcement can be lost in a burst of
    // matching events. A reader of our own on `ros_discovery_info` keeps
    // every participant's latest entry until it is taken.
    let discovery_topic = context
        .create_topic(
            "ros_discovery_info".to_string(),
            MessageTypeName::new("rmw_dds_common", "ParticipantEntitiesInfo"),
            &DISCOVERY_QOS,
        )
        .context("creating the ros_discovery_info topic")?;
    let discovery_sub = node
        .create_subscription::<ParticipantEntitiesInfo>(&discovery_topic, Some(DISCOVERY_QOS))
        .context("subscribing to ros_discovery_info")?;

    let ns = args.namespace.trim_end_matches('/');
    let image_pub = create_publisher::<sensor_msgs::Image>(
        &mut node,
        &topics::CAMERA_IMAGE,
        &format!("{ns}/image_rust_to_py"),
    )?;
    let twist_pub = create_publisher::<geometry_msgs::Twist>(
        &mut node,
        &topics::CMD_VEL,
        &format!("{ns}/twist_rust_to_py"),
    )?;
    let image_sub = create_subscription::<sensor_msgs::Image>(
        &mut node,
        &topics::CAMERA_IMAGE,
        &format!("{ns}/image_py_to_rust"),
    )?;
    let twist_sub = create_subscription::<geometry_msgs::Twist>(
        &mut node,
        &topics::CMD_VEL,
        &format!("{ns}/twist_py_to_rust"),
    )?;

    let start = Instant::now();
    let timeout = Duration::from_secs_f64(args.timeout_secs);
    let (mut got_image, mut got_twist) = (false, false);
    let mut errors: Vec<String> = Vec::new();
    let mut nodes_seen: BTreeSet<String> = BTreeSet::new();
    let mut done_at: Option<Instant> = None;
    let mut seq = 0u32;
    let mut next_pub = Instant::now();

    while start.elapsed() < timeout {
        if Instant::now() >= next_pub {
            seq += 1;
            if let Err(e) = image_pub.publish(own_image(seq)) {
                tracing::warn!("image publish failed: {e:?}");
            }
            if let Err(e) = twist_pub.publish(own_twist()) {
                tracing::warn!("twist publish failed: {e:?}");
            }
            next_pub += Duration::from_millis(100);
        }
        let mut announced: Vec<ParticipantEntitiesInfo> = Vec::new();
        while let Ok(event) = status.try_recv() {
            if let NodeEvent::ParticipantEntities(info) = event {
                announced.push(info);
            }
        }
        while let Ok(Some((info, _))) = discovery_sub.take() {
            announced.push(info);
        }
        for info in &announced {
            for n in info.nodes() {
                if nodes_seen.insert(n.fully_qualified_name()) {
                    println!(
                        "{}",
                        json!({"event": "node", "name": n.fully_qualified_name()})
                    );
                }
            }
        }
        while let Ok(Some((img, _))) = image_sub.take() {
            match check_peer_image(&img) {
                Ok(()) if !got_image => {
                    got_image = true;
                    println!(
                        "{}",
                        json!({"event": "image", "height": img.height, "width": img.width, "bytes": img.data.len()})
                    );
                }
                Ok(()) => {}
                Err(e) => errors.push(format!("image: {e}")),
            }
        }
        while let Ok(Some((t, _))) = twist_sub.take() {
            match check_peer_twist(&t) {
                Ok(()) if !got_twist => {
                    got_twist = true;
                    println!("{}", json!({"event": "twist", "linear_x": t.linear.x}));
                }
                Ok(()) => {}
                Err(e) => errors.push(format!("twist: {e}")),
            }
        }
        let saw_peer = nodes_seen
            .iter()
            .any(|n| n.rsplit('/').next() == Some(args.peer_node.as_str()));
        if got_image && got_twist && saw_peer && done_at.is_none() {
            done_at = Some(Instant::now());
        }
        if done_at.is_some_and(|t| t.elapsed().as_secs_f64() >= args.linger_secs) {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }

    let saw_peer = nodes_seen
        .iter()
        .any(|n| n.rsplit('/').next() == Some(args.peer_node.as_str()));
    let ok = got_image && got_twist && saw_peer && errors.is_empty();
    println!(
        "{}",
        json!({
            "event": "summary", "ok": ok, "got_image": got_image, "got_twist": got_twist,
            "saw_peer": saw_peer, "errors": errors.len(), "nodes": nodes_seen,
            "elapsed_s": start.elapsed().as_secs_f64(),
        })
    );
    for e in errors.iter().take(5) {
        eprintln!("wire probe: {e}");
    }
    node.stop_spinner();
    std::process::exit(if ok { 0 } else { 1 });
}
