//! Logging through `tracing`, with RustDDS's per-datagram warnings quieted
//! and the DDS stack's known false alarms left out, so that a clean run logs
//! nothing alarming and a broken one still does.

use std::fmt;
use std::sync::atomic::{AtomicU64, Ordering};

use tracing::field::{Field, Visit};
use tracing::{Event, Subscriber};
use tracing_subscriber::layer::{Context, Layer, SubscriberExt as _};
use tracing_subscriber::util::SubscriberInitExt as _;

/// The default filter: warnings, without RustDDS's per-datagram noise.
pub const DEFAULT_FILTER: &str =
    "info,rustdds=warn,rustdds::rtps::writer=error,rustdds::network=error,ros2_client=warn";

/// Messages of the DDS stack that say nothing about the run, each with the
/// module that logs it (`log.target`) and a text the message must contain
/// (all of them). Anything else from these modules is logged as usual.
pub const KNOWN_NOISE: &[(&str, &[&str], &str)] = &[
    (
        "rustdds::discovery",
        &[
            "Inconsistent topic update",
            "builtin_interfaces::msg::dds_::Time_",
            "rosgraph_msgs::msg::dds_::Clock_",
        ],
        "ros2-client's spinner always reads /clock typed builtin_interfaces/Time; \
         ROS 2 (and visdyn's own clock subscription) types it rosgraph_msgs/Clock",
    ),
    (
        "ros2_client",
        &["Simulated clock receive error"],
        "the same Time-typed /clock reader of ros2-client; visdyn keeps sim time \
         from its own rosgraph_msgs/Clock subscription (visdyn_ros::clock)",
    ),
    (
        "rustdds::network",
        &["leave_multicast_group"],
        "RustDDS leaves a multicast group joined on one interface (loopback) with \
         the unspecified address when a socket closes; the kernel leaves it at close anyway",
    ),
];

static SUPPRESSED: AtomicU64 = AtomicU64::new(0);

/// How many known false alarms ([`KNOWN_NOISE`]) were left out so far.
pub fn suppressed() -> u64 {
    SUPPRESSED.load(Ordering::Relaxed)
}

/// Whether an event with this target and message is one of [`KNOWN_NOISE`].
pub fn is_known_noise(target: &str, message: &str) -> bool {
    KNOWN_NOISE.iter().any(|(module, texts, _why)| {
        target.starts_with(module) && texts.iter().all(|t| message.contains(t))
    })
}

#[derive(Default)]
struct MessageVisitor {
    message: String,
    log_target: Option<String>,
}

impl Visit for MessageVisitor {
    fn record_str(&mut self, field: &Field, value: &str) {
        match field.name() {
            "message" => self.message = value.to_string(),
            "log.target" => self.log_target = Some(value.to_string()),
            _ => {}
        }
    }

    fn record_debug(&mut self, field: &Field, value: &dyn fmt::Debug) {
        if field.name() == "message" {
            self.message = format!("{value:?}");
        }
    }
}

/// Vetoes the events of [`KNOWN_NOISE`] for every layer (counted in
/// [`suppressed`]).
pub struct KnownNoise;

impl<S: Subscriber> Layer<S> for KnownNoise {
    fn event_enabled(&self, event: &Event<'_>, _cx: Context<'_, S>) -> bool {
        let mut v = MessageVisitor::default();
        event.record(&mut v);
        let target = v
            .log_target
            .as_deref()
            .unwrap_or_else(|| event.metadata().target());
        if is_known_noise(target, &v.message) {
            SUPPRESSED.fetch_add(1, Ordering::Relaxed);
            false
        } else {
            true
        }
    }
}

/// The subscriber every node logs through: the level `filter`, global and
/// innermost, so a disabled callsite (RustDDS's per-datagram debug and trace
/// lines) is never built into an event and the log crate's max level stays
/// the filter's; then the veto of [`KNOWN_NOISE`], which so sees only what
/// would be printed; then `output`.
pub fn subscriber<L>(
    filter: tracing_subscriber::EnvFilter,
    output: L,
) -> impl Subscriber + Send + Sync
where
    L: Layer<
            tracing_subscriber::layer::Layered<
                KnownNoise,
                tracing_subscriber::layer::Layered<
                    tracing_subscriber::EnvFilter,
                    tracing_subscriber::Registry,
                >,
            >,
        > + Send
        + Sync,
{
    tracing_subscriber::registry()
        .with(filter)
        .with(KnownNoise)
        .with(output)
}

/// Starts logging to stderr; `RUST_LOG` overrides [`DEFAULT_FILTER`].
pub fn init() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(DEFAULT_FILTER));
    let fmt = tracing_subscriber::fmt::layer().with_writer(std::io::stderr);
    // A second init (tests) keeps the first subscriber.
    let _ = subscriber(filter, fmt).try_init();
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_clock_type_clash_is_known_noise_and_other_type_clashes_are_not() {
        let clock = "Inconsistent topic update from GUID: type was: \
                     \"builtin_interfaces::msg::dds_::Time_\" new type: \
                     \"rosgraph_msgs::msg::dds_::Clock_\"";
        assert!(is_known_noise("rustdds::discovery::discovery_db", clock));
        let other = "Inconsistent topic update from GUID: type was: \
                     \"sensor_msgs::msg::dds_::Image_\" new type: \
                     \"geometry_msgs::msg::dds_::Twist_\"";
        assert!(!is_known_noise("rustdds::discovery::discovery_db", other));
        // The same text from another module is not the known case.
        assert!(!is_known_noise("visdyn_nodes", clock));
    }

    #[test]
    fn real_network_errors_are_still_logged() {
        assert!(is_known_noise(
            "rustdds::network::udp_listener",
            "leave_multicast_group: Os { code: 99 }"
        ));
        assert!(!is_known_noise(
            "rustdds::network::udp_listener",
            "cannot bind socket: address in use"
        ));
    }

    struct Collect(std::sync::Arc<std::sync::Mutex<Vec<String>>>);
    impl<S: Subscriber> Layer<S> for Collect {
        fn on_event(&self, event: &Event<'_>, _cx: Context<'_, S>) {
            let mut v = MessageVisitor::default();
            event.record(&mut v);
            self.0.lock().unwrap().push(v.message);
        }
    }

    #[test]
    fn a_vetoed_event_reaches_no_layer_and_is_counted() {
        let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let sub = subscriber(
            tracing_subscriber::EnvFilter::new(DEFAULT_FILTER),
            Collect(seen.clone()),
        );
        let before = suppressed();
        tracing::subscriber::with_default(sub, || {
            tracing::error!(target: "ros2_client::node", "Simulated clock receive error Foo");
            tracing::error!(target: "ros2_client::node", "Cannot create a reader");
        });
        assert_eq!(
            *seen.lock().unwrap(),
            vec!["Cannot create a reader".to_string()]
        );
        assert_eq!(suppressed() - before, 1);
    }

    #[test]
    fn the_level_filter_still_disables_the_dds_stacks_chatter_before_any_event_is_built() {
        let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let sub = subscriber(
            tracing_subscriber::EnvFilter::new(DEFAULT_FILTER),
            Collect(seen.clone()),
        );
        assert_eq!(
            sub.max_level_hint(),
            Some(tracing::level_filters::LevelFilter::INFO)
        );
        let dispatch = tracing::Dispatch::new(sub);
        tracing::dispatcher::with_default(&dispatch, || {
            assert!(!tracing::enabled!(target: "rustdds::rtps::writer", tracing::Level::WARN));
            assert!(!tracing::enabled!(target: "rustdds::discovery", tracing::Level::DEBUG));
            assert!(tracing::enabled!(target: "rustdds::discovery", tracing::Level::WARN));
            tracing::debug!(target: "rustdds::discovery", "per-datagram detail");
        });
        assert!(seen.lock().unwrap().is_empty());
    }
}
