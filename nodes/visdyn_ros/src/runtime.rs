//! What every visdyn node binary does around its logic: parse the ROS
//! arguments, join the domain (loopback by default), create the node with its
//! name and namespace (remappable), run the spinner, keep the clock
//! (`use_sim_time` from a standard `/clock`), take only valid messages, and
//! stop cleanly on SIGINT/SIGTERM.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context as _, Result};
use ros2_client::{Context, Node, NodeName, NodeOptions, Publisher, Subscription};
use visdyn_msgs::{rosgraph_msgs, topic::TopicSpec, topics, RosMessage};

use crate::args::RosArgs;
use crate::clock::{ClockVerdict, NodeClock};
use crate::logging::Throttle;
use crate::{
    create_publisher, create_subscription, domain_id_from_env, make_context, NetworkScope,
};

/// A running node: ROS args, the ros2-client node, its clock and shutdown flag.
pub struct NodeRuntime {
    /// The ROS arguments (parameters resolved for this node).
    pub args: RosArgs,
    /// The application's own arguments (for clap).
    pub app_args: Vec<String>,
    /// The ros2-client node.
    pub node: Node,
    /// Wall or simulated time.
    pub clock: NodeClock,
    clock_sub: Option<Subscription<rosgraph_msgs::Clock>>,
    spinner: Option<std::thread::JoinHandle<()>>,
    shutdown: Arc<AtomicBool>,
    // Keeps the DomainParticipant alive as long as the node.
    _context: Context,
    /// Dropped (malformed or invalid) messages: counted, logged at most
    /// once a second, so a flood of bad input cannot flood the log.
    dropped: Throttle,
    /// Refused `/clock` messages (backwards, far ahead, a second publisher):
    /// logged at most once a second.
    clock_refusals: Throttle,
    started: Instant,
}

impl NodeRuntime {
    /// Starts a node named `default_name` (overridable by `-r __node:=`).
    /// `known_params` are the parameters the node declares; any other
    /// parameter given is an error, so a typo does not pass silently.
    pub fn start(default_name: &str, known_params: &[&str]) -> Result<Self> {
        crate::logging::init();
        let (app_args, mut args) = RosArgs::split(std::env::args().skip(1))?;
        let name = args
            .node_name
            .clone()
            .unwrap_or_else(|| default_name.to_string());
        let namespace = args.namespace.clone().unwrap_or_else(|| "/".to_string());
        let node_name = NodeName::new(&namespace, &name)
            .map_err(|e| anyhow::anyhow!("bad node name {namespace}/{name}: {e:?}"))?;
        args.resolve_params(&node_name.fully_qualified_name())?;
        args.check_known(&name, known_params)?;
        let use_sim_time = args.param("use_sim_time", false)?;
        // before any thread starts, so the DDS and spinner threads inherit it
        crate::sched::realtime_from_env();

        let domain = domain_id_from_env()?;
        let context = make_context(domain, &NetworkScope::from_env()?)?;
        let mut node = context
            .new_node(node_name, NodeOptions::new())
            .context("creating the node")?;
        let spinner = node.spinner().context("node spinner")?;
        let spinner = std::thread::Builder::new()
            .name("ros2-spinner".into())
            .spawn(move || {
                if let Err(e) = smol::block_on(spinner.spin()) {
                    tracing::error!("the ros2-client spinner stopped: {e:?}");
                }
            })
            .context("spinner thread")?;
        let clock_sub = if use_sim_time {
            Some(create_subscription::<rosgraph_msgs::Clock>(
                &mut node,
                &topics::CLOCK,
                &args.remap(topics::CLOCK.name),
            )?)
        } else {
            None
        };

        let shutdown = Arc::new(AtomicBool::new(false));
        let flag = shutdown.clone();
        ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst)).context("signal handler")?;
        tracing::info!(
            node = %node.fully_qualified_name(),
            domain,
            use_sim_time,
            "node started"
        );
        Ok(Self {
            args,
            app_args,
            node,
            clock: NodeClock::new(use_sim_time),
            clock_sub,
            spinner: Some(spinner),
            shutdown,
            _context: context,
            dropped: Throttle::per_second(),
            clock_refusals: Throttle::per_second(),
            started: Instant::now(),
        })
    }

    /// False once SIGINT or SIGTERM arrived.
    pub fn running(&self) -> bool {
        !self.shutdown.load(Ordering::SeqCst)
    }

    /// Takes pending `/clock` messages; returns now (`None` while a
    /// sim-time node has not heard `/clock`).
    pub fn now_secs(&mut self) -> Option<f64> {
        if let Some(sub) = &self.clock_sub {
            while let Some((clock, info)) =
                take_valid_with_info(sub, &mut self.dropped, topics::CLOCK.name)
            {
                let wall = self.started.elapsed().as_secs_f64();
                let source = info.publisher_gid().to_bytes16();
                match self.clock.on_clock_from(&clock, source, wall) {
                    ClockVerdict::Accepted => {}
                    ClockVerdict::SourceChanged { from_secs, to_secs } => tracing::info!(
                        from_secs,
                        to_secs,
                        "/clock: a new publisher after the last one went silent (a restarted simulation)"
                    ),
                    refused => {
                        if let Some(left_out) = self.clock_refusals.hit() {
                            tracing::warn!(
                                left_out,
                                total_refused = self.clock.refused,
                                "/clock refused: {refused:?}"
                            );
                        }
                    }
                }
            }
        }
        self.clock.now_secs()
    }

    /// A publisher on `spec` (after remaps).
    pub fn publisher<M: RosMessage>(&mut self, spec: &TopicSpec) -> Result<Publisher<M>> {
        let name = self.args.remap(spec.name);
        Ok(create_publisher::<M>(&mut self.node, spec, &name)?)
    }

    /// A subscription to `spec` (after remaps).
    pub fn subscription<M: RosMessage + 'static>(
        &mut self,
        spec: &TopicSpec,
    ) -> Result<Subscription<M>> {
        let name = self.args.remap(spec.name);
        Ok(create_subscription::<M>(&mut self.node, spec, &name)?)
    }

    /// The next valid message of `sub`, if any: malformed and invalid ones
    /// are logged (rate-limited) and dropped; the node keeps running.
    pub fn take<M: RosMessage + 'static>(
        &mut self,
        sub: &Subscription<M>,
        topic: &str,
    ) -> Option<M> {
        take_valid(sub, &mut self.dropped, topic)
    }

    /// The ros2-client context (its DDS participant), for endpoints the
    /// typed helpers do not cover (the bag recorder's raw CDR readers).
    pub fn context(&self) -> &Context {
        &self._context
    }

    /// Messages dropped so far (malformed or invalid).
    pub fn dropped(&self) -> u64 {
        self.dropped.total()
    }

    /// Sleeps a little: the main loops poll at about 1 kHz.
    pub fn idle(&self) {
        std::thread::sleep(Duration::from_micros(500));
    }

    /// Leaves the graph cleanly, in the order the DDS stack needs to log
    /// nothing on a normal exit: first the node's own `endpoints` (its
    /// publishers and subscriptions, any value holding them, e.g. a tuple),
    /// while the participant that removes them still runs; then the node,
    /// which tells the spinner to stop once; the spinner thread is joined;
    /// the participant goes last (without waiting more than 2 s for the
    /// spinner).
    pub fn stop<E>(mut self, endpoints: E) {
        tracing::info!(node = %self.node.fully_qualified_name(), dropped = self.dropped.total(), "node stopping");
        drop(endpoints);
        drop(self.clock_sub.take());
        let Self {
            node,
            spinner,
            _context,
            ..
        } = self;
        drop(node);
        if let Some(handle) = spinner {
            // Bounded: a spinner that does not stop must not hang the exit.
            let deadline = Instant::now() + Duration::from_secs(2);
            while !handle.is_finished() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(5));
            }
            if handle.is_finished() {
                let _ = handle.join();
            } else {
                tracing::warn!("the ros2-client spinner did not stop within 2 s");
            }
        }
        tracing::debug!(
            suppressed = crate::logging::suppressed(),
            "known DDS false alarms left out"
        );
        drop(_context);
    }
}

fn take_valid<M: RosMessage + 'static>(
    sub: &Subscription<M>,
    dropped: &mut Throttle,
    topic: &str,
) -> Option<M> {
    take_valid_with_info(sub, dropped, topic).map(|(m, _)| m)
}

/// [`take_valid`] with the sample's metadata (its publisher's GID).
fn take_valid_with_info<M: RosMessage + 'static>(
    sub: &Subscription<M>,
    dropped: &mut Throttle,
    topic: &str,
) -> Option<(M, ros2_client::MessageInfo)> {
    loop {
        let reason = match sub.take() {
            Ok(None) => return None,
            Ok(Some((msg, info))) => match msg.validate() {
                Ok(()) => return Some((msg, info)),
                Err(e) => e.to_string(),
            },
            Err(e) => format!("undecodable sample: {e:?}"),
        };
        if let Some(left_out) = dropped.hit() {
            tracing::warn!(
                topic,
                left_out,
                total_dropped = dropped.total(),
                "dropped a message: {reason}"
            );
        }
    }
}
