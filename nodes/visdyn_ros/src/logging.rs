//! Logging through `tracing`, with RustDDS's per-datagram warnings quieted.

/// The default filter: warnings, without RustDDS's per-datagram noise.
pub const DEFAULT_FILTER: &str =
    "info,rustdds=warn,rustdds::rtps::writer=error,rustdds::network=error,ros2_client=warn";

/// Starts logging to stderr; `RUST_LOG` overrides [`DEFAULT_FILTER`].
pub fn init() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(DEFAULT_FILTER));
    // A second init (tests) keeps the first subscriber.
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}
