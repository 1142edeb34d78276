//! `bag_view`: a recorded bag seen the way `view_node` shows a live graph.
//!
//! ```text
//! bag_view BAG                       # serve it on ws://127.0.0.1:8765 at its recorded pace
//! bag_view BAG --scene-out out.mcap  # write the view's channels (scene, tf, camera, ...) to an MCAP file
//! ```
//!
//! Serving waits for the first viewer (`--no-wait` starts at once), plays the
//! bag at `--rate` times its recorded pace, then holds the last scene until
//! Ctrl-C (`--then exit` ends, `--then loop` starts over). `--scene-out`
//! writes everything as fast as it reads, for the Foxglove app's file
//! viewer (a timeline to scrub, where `bag_eval`'s failures can be looked at).
//! A truncated bag is shown up to where it breaks, and the break is reported.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _, Result};
use clap::{Parser, ValueEnum};
use foxglove::Context;
use visdyn_bags::reader::BagReader;
use visdyn_msgs::topics;
use visdyn_view::view::{TopicMap, View};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Then {
    Hold,
    Exit,
    Loop,
}

#[derive(Debug, Parser)]
#[command(
    about = "A recorded bag served to Foxglove like the live graph, or written as an MCAP scene file"
)]
struct Args {
    /// The bag (folder or .mcap file).
    bag: PathBuf,
    #[arg(long, default_value = "127.0.0.1")]
    host: String,
    /// 0 = any free port (printed).
    #[arg(long, default_value_t = 8765)]
    port: i64,
    /// Allow a non-loopback host.
    #[arg(long)]
    allow_remote: bool,
    /// Playback speed relative to the recording.
    #[arg(long, default_value_t = 1.0)]
    rate: f64,
    /// Start at once instead of waiting for the first viewer.
    #[arg(long)]
    no_wait: bool,
    /// What to do at the end of the bag.
    #[arg(long, value_enum, default_value_t = Then::Hold)]
    then: Then,
    /// Per-viewer queue in the server, messages.
    #[arg(long, default_value_t = 256)]
    backlog_messages: usize,
    /// A `decoder.json` of `train tracks` for the bag's agent: the dynamics
    /// module's estimates drawn in metres.
    #[arg(long)]
    estimate_decoder: Option<PathBuf>,
    /// Write the view's channels to this MCAP file instead of serving.
    #[arg(long)]
    scene_out: Option<PathBuf>,
}

/// Feeds the whole bag to `view`; `pace` is called with each message's log
/// time before it is fed. Returns (messages fed, the error that ended it).
fn play(
    bag: &std::path::Path,
    view: &mut View,
    mut pace: impl FnMut(u64) -> bool,
) -> Result<(u64, Option<String>)> {
    let mut reader =
        BagReader::open(bag).with_context(|| format!("opening bag {}", bag.display()))?;
    let mut fed = 0;
    let mut bad = 0u64;
    for m in reader.by_ref() {
        let m = match m {
            Ok(m) => m,
            Err(e) => return Ok((fed, Some(format!("{e}")))),
        };
        if !pace(m.log_time_nanos) {
            break;
        }
        match view.feed(m.topic(), &m.data) {
            Ok(()) => fed += 1,
            Err(e) => {
                bad += 1;
                if bad <= 5 {
                    eprintln!("bag_view: message not shown: {e}");
                }
            }
        }
    }
    if !reader.complete() {
        return Ok((
            fed,
            Some("a file ends without its footer (truncated: the recorder was killed?)".into()),
        ));
    }
    Ok((fed, None))
}

fn main() -> Result<()> {
    let args = Args::parse();
    if !(args.rate.is_finite() && args.rate > 0.0) {
        bail!("--rate must be > 0, got {}", args.rate);
    }
    let ctx = Context::new();
    let topic_map = TopicMap::new(topics::ALL.iter().map(|s| (s.name.to_string(), s)));
    let decoder = match &args.estimate_decoder {
        Some(p) => Some(visdyn_view::decoder::Decoder::load(p)?),
        None => None,
    };
    let mut view = View::new(&ctx, &topic_map)?.with_decoder(decoder);

    if let Some(out) = &args.scene_out {
        let writer = ctx
            .mcap_writer()
            .create_new_buffered_file(out)
            .with_context(|| format!("creating {}", out.display()))?;
        let (fed, broke) = play(&args.bag, &mut view, |_| true)?;
        writer.close().context("finishing the MCAP file")?;
        if let Some(e) = &broke {
            eprintln!("bag_view: the bag breaks after {fed} messages ({e}); the file holds what came before");
        }
        println!(
            "{}",
            serde_json::json!({"scene_out": out, "fed": fed, "truncated": broke, "view": view.stats})
        );
        return Ok(());
    }

    let (host, port) = match visdyn_view::bind::check(&args.host, args.port, args.allow_remote) {
        Ok(hp) => hp,
        Err(e) => {
            eprintln!("bag_view: refusing to serve: {e}");
            std::process::exit(2);
        }
    };
    let server = match ctx
        .websocket_server()
        .name("visdyn bag view")
        .bind(host.clone(), port)
        .message_backlog_size(args.backlog_messages.max(1))
        .start_blocking()
    {
        Ok(s) => s,
        Err(e) => {
            eprintln!("bag_view: cannot listen on {host}:{port}: {e} (--port picks another, --port 0 any free one)");
            std::process::exit(2);
        }
    };
    let url = format!("ws://{host}:{}", server.port());
    eprintln!("bag_view: serving {} on {url}", args.bag.display());
    let stop = Arc::new(AtomicBool::new(false));
    {
        let stop = stop.clone();
        if let Err(e) = ctrlc::set_handler(move || stop.store(true, Ordering::SeqCst)) {
            eprintln!("bag_view: no signal handler ({e}); Ctrl-C kills it");
        }
    }
    if !args.no_wait {
        eprintln!("bag_view: waiting for a viewer (Foxglove: Open connection -> Foxglove WebSocket -> {url})");
        while server.client_count() == 0 && !stop.load(Ordering::SeqCst) {
            std::thread::sleep(Duration::from_millis(20));
        }
        // the viewer subscribes after it connects: give it a moment
        std::thread::sleep(Duration::from_millis(500));
    }
    loop {
        let mut first: Option<(u64, Instant)> = None;
        let rate = args.rate;
        let stop2 = stop.clone();
        let (fed, broke) = play(&args.bag, &mut view, |t| {
            let (t0, w0) = *first.get_or_insert((t, Instant::now()));
            let due = w0 + Duration::from_secs_f64(t.saturating_sub(t0) as f64 / 1e9 / rate);
            while Instant::now() < due {
                if stop2.load(Ordering::SeqCst) {
                    return false;
                }
                std::thread::sleep((due - Instant::now()).min(Duration::from_millis(20)));
            }
            !stop2.load(Ordering::SeqCst)
        })?;
        match &broke {
            Some(e) => {
                eprintln!("bag_view: the bag breaks after {fed} messages ({e}); shown up to there")
            }
            None => eprintln!("bag_view: end of bag ({fed} messages)"),
        }
        if stop.load(Ordering::SeqCst) || args.then != Then::Loop {
            break;
        }
    }
    if args.then == Then::Hold && !stop.load(Ordering::SeqCst) {
        eprintln!("bag_view: holding the last scene; Ctrl-C stops");
        while !stop.load(Ordering::SeqCst) {
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    println!(
        "{}",
        serde_json::json!({"bag": args.bag, "view": view.stats})
    );
    server.stop().wait_blocking();
    Ok(())
}
