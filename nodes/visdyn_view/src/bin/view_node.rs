//! `view_node`: the graph served live to Foxglove (WebSocket protocol,
//! `foxglove.sdk.v1`), loopback by default.
//!
//! Parameters:
//! - `host` (default `127.0.0.1`), `port` (default 8765, 0 = any free port);
//!   a non-loopback host is refused unless `allow_remote:=true`;
//! - `topics` (comma-separated; default every topic of `visdyn_msgs::topics::ALL`);
//! - `queue_messages` (between the DDS thread and the view, default 1000),
//!   `backlog_messages` (per viewer, in the server; default 256);
//! - `estimate_decoder` (default none): a `decoder.json` of `train tracks`
//!   for the agent flying, to draw the dynamics module's estimates in metres;
//! - `bind_retry_s` (default 5): a port in use is reported and retried this
//!   often while the node keeps running, so the graph it watches is never
//!   taken down by its view (0: exit with code 2 instead).
//!
//! Not in the loop: it reads with the topic table's QoS and publishes
//! nothing. A viewer slower than the graph loses its oldest messages in the
//! server's per-viewer queue (the SDK logs "outbox for client ... full"); a
//! view slower than the graph loses messages at the DDS side's queue, counted
//! and logged. Neither waits. SIGINT/SIGTERM stop it; its last line (stdout)
//! is a JSON summary.

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, TrySendError};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _, Result};
use foxglove::websocket::{Client, ServerListener};
use foxglove::{Context, WebSocketServerHandle};
use rustdds::no_key::SimpleDataReader;
use rustdds::QosPolicies;
use visdyn_bag_tools::dds::{raw_readers, RawAdapter, RawSample};
use visdyn_ros::runtime::NodeRuntime;
use visdyn_view::view::{TopicMap, View};

const PARAMS: &[&str] = &[
    "host",
    "port",
    "allow_remote",
    "topics",
    "queue_messages",
    "backlog_messages",
    "bind_retry_s",
    "estimate_decoder",
];

/// Logs viewers coming and going.
struct Viewers(AtomicUsize);

impl ServerListener for Viewers {
    fn on_client_connect(&self) {
        let n = self.0.fetch_add(1, Ordering::SeqCst) + 1;
        tracing::info!(viewers = n, "a viewer connected");
    }
    fn on_client_disconnect(&self) {
        let n = self.0.fetch_sub(1, Ordering::SeqCst).saturating_sub(1);
        tracing::info!(viewers = n, "a viewer disconnected");
    }
    fn on_subscribe(&self, _client: Client, channel: foxglove::websocket::ChannelView) {
        tracing::debug!(topic = channel.topic(), "viewer subscribed");
    }
}

fn main() -> Result<()> {
    // The server's own note on a slow viewer ("outbox for client ... full",
    // oldest messages dropped) is an info line of the SDK: shown.
    let filter = std::env::var("RUST_LOG")
        .unwrap_or_else(|_| visdyn_ros::logging::DEFAULT_FILTER.to_string());
    std::env::set_var("RUST_LOG", format!("{filter},foxglove::websocket=info"));
    let rt = NodeRuntime::start("view_node", PARAMS)?;
    let host: String = rt.args.param("host", "127.0.0.1".to_string())?;
    let port: i64 = rt.args.param("port", 8765i64)?;
    let allow_remote: bool = rt.args.param("allow_remote", false)?;
    let topic_list: String = rt.args.param("topics", String::new())?;
    let queue: u64 = rt.args.param("queue_messages", 1000u64)?;
    let backlog: u64 = rt.args.param("backlog_messages", 256u64)?;
    let retry_s: f64 = rt.args.param("bind_retry_s", 5.0)?;
    let decoder_path: String = rt.args.param("estimate_decoder", String::new())?;
    let decoder = if decoder_path.is_empty() {
        None
    } else {
        Some(
            visdyn_view::decoder::Decoder::load(std::path::Path::new(&decoder_path))
                .map_err(|e| anyhow::anyhow!("parameter estimate_decoder: {e}"))?,
        )
    };
    if !(retry_s.is_finite() && retry_s >= 0.0) {
        bail!("parameter bind_retry_s: must be >= 0, got {retry_s}");
    }
    let (host, port) = match visdyn_view::bind::check(&host, port, allow_remote) {
        Ok(hp) => hp,
        Err(e) => {
            println!("view_node: refusing to serve: {e}");
            eprintln!("view_node: refusing to serve: {e}");
            rt.stop(());
            std::process::exit(2);
        }
    };

    let specs = visdyn_bag_tools::dds::topic_specs(&topic_list)?;
    let names: Vec<String> = specs.iter().map(|s| rt.args.remap(s.name)).collect();
    let ctx = Context::new();
    let topic_map = TopicMap::new(names.iter().cloned().zip(specs.iter().copied()));
    let mut view = View::new(&ctx, &topic_map)?.with_decoder(decoder);

    // The server starts on its own thread: a port in use is retried there
    // while the node reads on (and drops: no viewer, nothing to send).
    let stop = Arc::new(AtomicBool::new(false));
    let handle: Arc<Mutex<Option<WebSocketServerHandle>>> = Arc::default();
    let mut server_thread = Some({
        let (stop, handle, ctx) = (stop.clone(), handle.clone(), ctx.clone());
        let listener = Arc::new(Viewers(AtomicUsize::new(0)));
        std::thread::Builder::new()
            .name("view-server".into())
            .spawn(move || -> Result<()> {
                let mut reported = false;
                while !stop.load(Ordering::SeqCst) {
                    let started = ctx
                        .websocket_server()
                        .name("visdyn view")
                        .bind(host.clone(), port)
                        .message_backlog_size(backlog.max(1) as usize)
                        .listener(listener.clone())
                        .start_blocking();
                    match started {
                        Ok(h) => {
                            let url = format!("ws://{host}:{}", h.port());
                            // stdout: what a launch shows on the screen
                            println!(
                                "view_node: serving on {url} (Foxglove: Open connection -> Foxglove WebSocket -> {url}; \
                                 layout: ros_ws/src/visdyn_bringup/foxglove/visdyn.layout.json)"
                            );
                            tracing::info!(%url, "view serving");
                            *handle.lock().unwrap() = Some(h);
                            return Ok(());
                        }
                        Err(e) => {
                            let what = format!(
                                "view_node: cannot listen on {host}:{port}: {e} \
                                 (another view or program holds the port; port:=... picks another, port:=0 any free one)"
                            );
                            if retry_s == 0.0 {
                                bail!("{what}");
                            }
                            if !reported {
                                let line = format!("{what}; serving nothing, retrying every {retry_s} s; the graph is not affected");
                                println!("{line}");
                                tracing::error!("{line}");
                                reported = true;
                            }
                            let until = Instant::now() + Duration::from_secs_f64(retry_s);
                            while Instant::now() < until && !stop.load(Ordering::SeqCst) {
                                std::thread::sleep(Duration::from_millis(50));
                            }
                        }
                    }
                }
                Ok(())
            })
            .context("server thread")?
    });

    // Raw readers, one per topic, on the node's participant.
    let participant = rt.context().domain_participant();
    let subscriber = participant
        .create_subscriber(&QosPolicies::qos_none())
        .context("DDS subscriber")?;
    let readers: Vec<(usize, SimpleDataReader<RawSample, RawAdapter>)> =
        raw_readers(&participant, &subscriber, &specs, &names)?
            .into_iter()
            .enumerate()
            .collect();

    // The view runs behind a bounded queue: a view slower than the graph
    // drops (counted), the DDS side never waits for it.
    let (tx, rx) = sync_channel::<(usize, Vec<u8>)>(queue.max(1) as usize);
    let view_thread = {
        let names = names.clone();
        std::thread::Builder::new()
            .name("view".into())
            .spawn(move || {
                let mut bad = visdyn_ros::logging::Throttle::per_second();
                for (k, data) in rx {
                    if let Err(e) = view.feed(&names[k], &data) {
                        if let Some(left_out) = bad.hit() {
                            tracing::warn!(left_out, "message not shown: {e}");
                        }
                    }
                }
                view.stats
            })
            .context("view thread")?
    };

    let mut dropped: u64 = 0;
    let mut full_log = visdyn_ros::logging::Throttle::new(Duration::from_secs(5));
    let mut raw_errors = visdyn_ros::logging::Throttle::per_second();
    while rt.running() {
        let mut any = false;
        for (k, reader) in &readers {
            reader.drain_read_notifications();
            loop {
                match reader.try_take_one() {
                    Ok(Some(change)) => {
                        any = true;
                        match tx.try_send((*k, change.sample.0)) {
                            Ok(()) => {}
                            Err(TrySendError::Full(_)) => {
                                dropped += 1;
                                if let Some(left_out) = full_log.hit() {
                                    tracing::warn!(
                                        dropped,
                                        left_out,
                                        "the view is behind the graph: messages dropped (the graph is not slowed)"
                                    );
                                }
                            }
                            Err(TrySendError::Disconnected(_)) => bail!("the view thread stopped"),
                        }
                    }
                    Ok(None) => break,
                    Err(e) => {
                        if let Some(left_out) = raw_errors.hit() {
                            tracing::warn!(topic = %names[*k], left_out, "undecodable sample dropped: {e:?}");
                        }
                    }
                }
            }
        }
        let server_gone = server_thread.as_ref().is_some_and(|t| t.is_finished());
        if server_gone && handle.lock().unwrap().is_none() {
            // bind_retry_s = 0 and the port was taken: report and exit 2.
            let err = server_thread
                .take()
                .expect("checked above")
                .join()
                .map_err(|_| anyhow::anyhow!("server thread panicked"))?
                .err();
            if let Some(e) = err {
                eprintln!("{e:#}");
                drop(tx);
                rt.stop((readers, subscriber));
                std::process::exit(2);
            }
        }
        if !any {
            rt.idle();
        }
    }
    stop.store(true, Ordering::SeqCst);
    drop(tx);
    let stats = view_thread
        .join()
        .map_err(|_| anyhow::anyhow!("view thread panicked"))?;
    if let Some(h) = handle.lock().unwrap().take() {
        // Viewers get a close frame; one that reads too slowly to take it
        // is not waited for longer than a second (the node must stop when asked).
        let shutdown = h.stop();
        let (done_tx, done_rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            shutdown.wait_blocking();
            let _ = done_tx.send(());
        });
        if done_rx.recv_timeout(Duration::from_secs(1)).is_err() {
            tracing::warn!("a viewer still reading at shutdown was cut off");
        }
    }
    rt.stop((readers, subscriber));
    println!(
        "{}",
        serde_json::json!({
            "view": stats,
            "dropped_before_view": dropped,
        })
    );
    Ok(())
}
