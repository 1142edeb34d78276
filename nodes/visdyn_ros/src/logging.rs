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

/// The DDS stack's modules, whose own per-message warnings (a malformed
/// sample's field, say) are rate limited like visdyn's.
pub const DDS_STACK: &[&str] = &["rustdds", "ros2_client"];

static DDS_LEFT_OUT: AtomicU64 = AtomicU64::new(0);

/// How many lines of the DDS stack the rate limit left out so far.
pub fn dds_left_out() -> u64 {
    DDS_LEFT_OUT.load(Ordering::Relaxed)
}

/// Vetoes the events of [`KNOWN_NOISE`] for every layer (counted in
/// [`suppressed`]), and rate limits the rest of the DDS stack's
/// ([`DDS_STACK`]): at most one line a second per module, the next line
/// preceded by one saying how many were left out (counted in
/// [`dds_left_out`]).
#[derive(Default)]
pub struct KnownNoise {
    dds: std::sync::Mutex<std::collections::HashMap<String, Throttle>>,
}

thread_local! {
    /// Set while this layer logs its own "left out" line (no recursion).
    static IN_SUMMARY: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

impl<S: Subscriber> Layer<S> for KnownNoise {
    fn event_enabled(&self, event: &Event<'_>, _cx: Context<'_, S>) -> bool {
        if IN_SUMMARY.with(|f| f.get()) {
            return true;
        }
        let mut v = MessageVisitor::default();
        event.record(&mut v);
        let target = v
            .log_target
            .as_deref()
            .unwrap_or_else(|| event.metadata().target());
        if is_known_noise(target, &v.message) {
            SUPPRESSED.fetch_add(1, Ordering::Relaxed);
            return false;
        }
        let Some(module) = DDS_STACK.iter().find(|m| target.starts_with(**m)) else {
            return true;
        };
        let key = target.split("::").take(2).collect::<Vec<_>>().join("::");
        let verdict = {
            let mut map = self.dds.lock().unwrap_or_else(|p| p.into_inner());
            map.entry(key.clone())
                .or_insert_with(Throttle::per_second)
                .hit()
        };
        match verdict {
            None => {
                DDS_LEFT_OUT.fetch_add(1, Ordering::Relaxed);
                false
            }
            Some(0) => true,
            Some(left_out) => {
                IN_SUMMARY.with(|f| f.set(true));
                tracing::warn!(
                    target: "visdyn_ros::logging",
                    left_out,
                    total_left_out = dds_left_out(),
                    "{key} ({module}): {left_out} more lines in the last second were left out"
                );
                IN_SUMMARY.with(|f| f.set(false));
                true
            }
        }
    }
}

/// A per-message warning's rate limit: at most one line per period, each
/// saying how many occurrences the lines before it left out, so a flood of
/// bad input (NaN targets, junk samples) cannot flood the log and loses no
/// count.
#[derive(Debug, Clone)]
pub struct Throttle {
    period: std::time::Duration,
    last_line: Option<std::time::Instant>,
    suppressed: u64,
    total: u64,
}

impl Throttle {
    /// At most one line a second.
    pub fn per_second() -> Self {
        Self::new(std::time::Duration::from_secs(1))
    }

    /// At most one line per `period`.
    pub fn new(period: std::time::Duration) -> Self {
        Self {
            period,
            last_line: None,
            suppressed: 0,
            total: 0,
        }
    }

    /// One occurrence now: `Some(n)` when it may be logged, `n` being how
    /// many occurrences since the last line were left out; `None` otherwise.
    pub fn hit(&mut self) -> Option<u64> {
        self.hit_at(std::time::Instant::now())
    }

    /// [`Self::hit`] at `now` (tests).
    pub fn hit_at(&mut self, now: std::time::Instant) -> Option<u64> {
        self.total += 1;
        match self.last_line {
            Some(t) if now.saturating_duration_since(t) < self.period => {
                self.suppressed += 1;
                None
            }
            _ => {
                self.last_line = Some(now);
                Some(std::mem::take(&mut self.suppressed))
            }
        }
    }

    /// Occurrences so far, logged or not.
    pub fn total(&self) -> u64 {
        self.total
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
        .with(KnownNoise::default())
        .with(output)
}

/// Starts logging to stderr; `RUST_LOG` overrides [`DEFAULT_FILTER`].
pub fn init() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(DEFAULT_FILTER));
    // Colours only on a terminal: a log file or a pipe gets plain text.
    let ansi = std::io::IsTerminal::is_terminal(&std::io::stderr());
    let fmt = tracing_subscriber::fmt::layer()
        .with_writer(std::io::stderr)
        .with_ansi(ansi);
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

    #[test]
    fn a_throttle_logs_once_per_period_and_counts_what_it_left_out() {
        let t0 = std::time::Instant::now();
        let ms = std::time::Duration::from_millis;
        let mut t = Throttle::per_second();
        assert_eq!(t.hit_at(t0), Some(0));
        for i in 1..1000 {
            assert_eq!(t.hit_at(t0 + ms(i)), None, "{i}");
        }
        // the next line says how many the first second left out
        assert_eq!(t.hit_at(t0 + ms(1000)), Some(999));
        assert_eq!(t.hit_at(t0 + ms(1500)), None);
        assert_eq!(t.hit_at(t0 + ms(2600)), Some(1));
        assert_eq!(t.total(), 1003);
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

    #[test]
    fn the_dds_stacks_own_per_message_warnings_are_rate_limited_and_counted() {
        let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let sub = subscriber(
            tracing_subscriber::EnvFilter::new(DEFAULT_FILTER),
            Collect(seen.clone()),
        );
        let before = dds_left_out();
        tracing::subscriber::with_default(sub, || {
            for i in 0..500 {
                tracing::warn!(
                    target: "ros2_client::builtin_interfaces",
                    "Time fractional part at 1 or greater: {i}"
                );
                tracing::warn!(target: "visdyn_nodes", "our own line {i}");
            }
        });
        let seen = seen.lock().unwrap();
        let dds: Vec<_> = seen
            .iter()
            .filter(|m| m.starts_with("Time fractional"))
            .collect();
        assert!(!dds.is_empty() && dds.len() <= 2, "{dds:?}");
        assert_eq!(
            seen.iter().filter(|m| m.starts_with("our own")).count(),
            500
        );
        assert!(dds_left_out() - before >= 498);
    }
}
