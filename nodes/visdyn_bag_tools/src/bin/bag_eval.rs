//! `bag_eval`: replays a recorded bag through the dynamics and policy logic
//! (visdyn_bag_tools::eval) and scores them against the bag's privileged truth
//! and recorded actions. Writes `<out>/frames.csv` (one row per frame) and
//! `<out>/summary.json`, and prints the summary as one JSON line.
//! `bench/plot_bag_eval.py <out>` draws the plots.

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::{Context as _, Result};
use clap::Parser;
use visdyn_bag_tools::eval::{dynamics_model, policy, Replay};
use visdyn_bag_tools::predictions::PredictionScorer;
use visdyn_bags::BagReader;

/// Replay a bag through a dynamics model and a policy; report the errors.
#[derive(Parser, Debug)]
struct Args {
    /// Bag directory or .mcap file.
    bag: PathBuf,
    /// Policy: scripted_expert (expert) or hover.
    #[arg(long, default_value = "scripted_expert")]
    policy: String,
    /// Dynamics model: passthrough.
    #[arg(long, default_value = "passthrough")]
    dynamics: String,
    /// N: (image, action) pairs in the dynamics window.
    #[arg(long, default_value_t = 4)]
    window: usize,
    /// P_max: projectile rows.
    #[arg(long, default_value_t = 3)]
    max_projectiles: usize,
    /// Also score the anticipated positions the recorded module published
    /// (`DynamicsEstimate.horizons_s` / `predicted_positions`) against the
    /// bag's truth: `predictions` in summary.json. A bag without them is an error.
    #[arg(long)]
    predictions: bool,
    /// With --predictions: report this horizon only (s; refused when the
    /// recorded module has no such horizon).
    #[arg(long)]
    horizon: Option<f32>,
    /// The frame of the recorded rows and predictions: heading or world.
    #[arg(long, default_value = "heading")]
    frame: String,
    /// Output directory for frames.csv and summary.json.
    #[arg(long, default_value = "bag_eval_out")]
    out: PathBuf,
}

fn opt(v: Option<f64>) -> String {
    v.map(|x| format!("{x:.9}")).unwrap_or_default()
}

fn main() -> Result<()> {
    let args = Args::parse();
    let model = dynamics_model(&args.dynamics, args.max_projectiles)?;
    let pol = policy(&args.policy)?;
    let heading = match args.frame.as_str() {
        "heading" => true,
        "world" => false,
        other => anyhow::bail!("--frame {other:?}: expected heading or world"),
    };
    let mut replay = Replay::new(model, pol, args.window, args.max_projectiles);
    let mut scorer = args.predictions.then(|| PredictionScorer::new(heading));
    let reader = BagReader::open(&args.bag)
        .with_context(|| format!("opening bag {}", args.bag.display()))?;
    for m in reader {
        let m = m.with_context(|| format!("reading {}", args.bag.display()))?;
        replay.on_message(&m)?;
        if let Some(s) = scorer.as_mut() {
            s.on_message(&m)?;
        }
    }
    replay.finish();
    anyhow::ensure!(
        args.horizon.is_none() || args.predictions,
        "--horizon needs --predictions"
    );
    let predictions = scorer
        .map(|s| {
            let all = s.summary()?;
            match args.horizon {
                Some(h) => all.at_horizon(h),
                None => Ok(all),
            }
        })
        .transpose()
        .with_context(|| format!("bag {}", args.bag.display()))?;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let csv_path = args.out.join("frames.csv");
    let mut csv = std::io::BufWriter::new(
        std::fs::File::create(&csv_path)
            .with_context(|| format!("creating {}", csv_path.display()))?,
    );
    let rows = args.max_projectiles + 1;
    let mut head = vec!["stamp_nanos".to_string(), "episode_index".into()];
    for r in 0..rows {
        let name = if r < args.max_projectiles {
            format!("projectile{r}")
        } else {
            "gate".into()
        };
        head.push(format!("{name}_position_error_m"));
        head.push(format!("{name}_row_error"));
    }
    for k in ["vx", "vy", "vz"] {
        head.push(format!("replayed_{k}_mps"));
    }
    for k in ["vx", "vy", "vz"] {
        head.push(format!("recorded_{k}_mps"));
    }
    head.push("action_l2_mps".into());
    head.push("action_cosine".into());
    writeln!(csv, "{}", head.join(","))?;
    for f in &replay.frames {
        let mut cells = vec![f.stamp_nanos.to_string(), f.episode_index.to_string()];
        for r in 0..rows {
            cells.push(opt(f.position_error_m.get(r).copied().flatten()));
            cells.push(opt(f.row_error.get(r).copied().flatten()));
        }
        for a in [f.action, f.recorded] {
            for k in 0..3 {
                cells.push(opt(a.map(|v| v[k])));
            }
        }
        cells.push(opt(f.action_l2()));
        cells.push(opt(f.action_cosine()));
        writeln!(csv, "{}", cells.join(","))?;
    }
    csv.flush()
        .with_context(|| format!("writing {}", csv_path.display()))?;
    let summary = serde_json::json!({
        "bag": args.bag,
        "policy": args.policy,
        "dynamics": args.dynamics,
        "window": args.window,
        "max_projectiles": args.max_projectiles,
        "summary": replay.summary(),
        "predictions": predictions,
    });
    let summary_path = args.out.join("summary.json");
    std::fs::write(&summary_path, serde_json::to_string_pretty(&summary)?)
        .with_context(|| format!("writing {}", summary_path.display()))?;
    println!("{summary}");
    Ok(())
}
