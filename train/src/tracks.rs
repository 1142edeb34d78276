//! Predicted vs true object tracks of an agent with a dynamics module (the
//! vision-only method, B3): what the module believes about the target gate and
//! the projectiles, next to the truth, in metres.
//!
//! The module predicts the policy's privileged *tokens*, not positions. To put
//! its belief in metres, a linear probe (least squares with a bias, one per slot
//! kind: gate, projectile) is fitted from the true tokens (the policy's
//! privileged MLP on the simulator's rows) to the true relative positions, on
//! `probe_episodes` episodes the agent flies itself (seeds after the tracked
//! one, so the probe never saw the tracked episode). The probe's own accuracy on
//! the tracked episode's true tokens is reported beside the prediction's, so a
//! reader sees how much of the error is the probe's.
//!
//! Matching: the last slot (P_max) is the target gate on both sides (the
//! simulator's layout: projectiles by distance first, then the gate). Predicted projectile slots whose
//! presence is > 0.5 are matched greedily to the present true projectiles by the
//! distance of their decoded positions; the rest are false positives (or, on the
//! true side, misses).
//!
//! Output: `tracks.csv` (one row per step and slot), a JSON summary
//! (`tracks.json`: probe R^2, mean decoded position errors, counts), and the
//! probes themselves (`decoder.json`, kind `visdyn.token_decoder`: what the
//! live view draws the module's estimates in metres with; a display aid,
//! never a flight input).

use std::io::Write;
use std::path::Path;

use serde::Serialize;
use tch::{Kind, Tensor};
use visdyn_nodes::learned::{LearnedPolicy, ObjectSource};

use crate::evaluate::{evaluate_observed, EvalSpec, StepView};

/// Where and what to track.
#[derive(Debug, Clone)]
pub struct TracksSpec<'a> {
    pub agent: &'a Path,
    /// `vision` or `b3` (the variants that fly on the dynamics module).
    pub variant: &'a str,
    pub condition: &'a str,
    /// The tracked episode's seed; probe episodes use seed + 1 ...
    pub seed: u64,
    pub probe_episodes: u64,
    pub sim: serde_json::Value,
    pub dinov2_weights: Option<&'a Path>,
}

/// One step of the tracked episode, as kept in memory.
struct Step {
    step: u64,
    rows: Vec<f32>,
    mask: Vec<f32>,
    true_tokens: Vec<f32>,
    pred_tokens: Vec<f32>,
    presence: Vec<f32>,
}

/// The summary written to `tracks.json`.
#[derive(Debug, Clone, Serialize)]
pub struct TracksSummary {
    pub agent: String,
    pub variant: String,
    pub condition: String,
    pub seed: u64,
    pub probe_episodes: u64,
    pub probe_samples_gate: usize,
    pub probe_samples_projectile: usize,
    /// R^2 of the probe on the tracked episode's true tokens, per axis (x, y, z).
    pub probe_r2_gate: [f64; 3],
    pub probe_r2_projectile: [f64; 3],
    /// Mean distance (m) between the truth and the decoded *true* tokens (the probe's error).
    pub probe_error_m_gate: f64,
    pub probe_error_m_projectile: Option<f64>,
    /// Mean distance (m) between the truth and the decoded *predicted* tokens.
    pub predicted_error_m_gate: f64,
    pub predicted_error_m_projectile: Option<f64>,
    pub steps: usize,
    pub true_projectile_slots: usize,
    pub matched_projectile_slots: usize,
    pub false_positive_slots: usize,
    pub outcome: String,
}

/// A fitted linear probe: `[token, 1] @ w -> (x, y, z)`.
struct Probe {
    w: Tensor, // (d + 1, 3)
}

impl Probe {
    fn fit(x: &[Vec<f32>], y: &[[f32; 3]], what: &str) -> anyhow::Result<Self> {
        let d = x.first().map(|r| r.len()).unwrap_or(0);
        anyhow::ensure!(
            x.len() > d + 1,
            "the {what} probe needs more than {} samples, got {} (fly more probe episodes)",
            d + 1,
            x.len()
        );
        let n = x.len() as i64;
        let flat: Vec<f64> = x
            .iter()
            .flat_map(|r| r.iter().map(|&v| f64::from(v)).chain(std::iter::once(1.0)))
            .collect();
        let a = Tensor::from_slice(&flat).view([n, d as i64 + 1]);
        let b = Tensor::from_slice(
            &y.iter()
                .flat_map(|p| p.iter().map(|&v| f64::from(v)))
                .collect::<Vec<f64>>(),
        )
        .view([n, 3]);
        // ridge-regularized normal equations (tokens can be collinear)
        let ata = a.transpose(0, 1).matmul(&a);
        let eye = Tensor::eye(d as i64 + 1, (Kind::Double, tch::Device::Cpu)) * 1e-6;
        let w = Tensor::linalg_solve(&(ata + eye), &a.transpose(0, 1).matmul(&b), true);
        Ok(Self { w })
    }

    /// The weights, row-major (d + 1 rows of x, y, z; the last row the bias).
    fn weights(&self) -> Vec<[f64; 3]> {
        let flat = Vec::<f64>::try_from(&self.w.reshape([-1])).expect("double tensor");
        flat.chunks(3).map(|c| [c[0], c[1], c[2]]).collect()
    }

    fn apply(&self, token: &[f32]) -> [f32; 3] {
        let mut v: Vec<f64> = token.iter().map(|&t| f64::from(t)).collect();
        v.push(1.0);
        let out = Tensor::from_slice(&v).view([1, -1]).matmul(&self.w);
        let o = Vec::<f64>::try_from(&out.view([-1])).expect("double tensor");
        [o[0] as f32, o[1] as f32, o[2] as f32]
    }
}

fn slot(v: &[f32], k: usize, width: usize) -> &[f32] {
    &v[k * width..(k + 1) * width]
}

fn pos(rows: &[f32], k: usize) -> [f32; 3] {
    let r = slot(rows, k, 9);
    [r[0], r[1], r[2]]
}

fn dist(a: [f32; 3], b: [f32; 3]) -> f64 {
    (0..3)
        .map(|i| f64::from(a[i] - b[i]).powi(2))
        .sum::<f64>()
        .sqrt()
}

fn r2(truth: &[[f32; 3]], pred: &[[f32; 3]]) -> [f64; 3] {
    let mut out = [f64::NAN; 3];
    if truth.is_empty() {
        return out;
    }
    for (ax, o) in out.iter_mut().enumerate() {
        let mean = truth.iter().map(|p| f64::from(p[ax])).sum::<f64>() / truth.len() as f64;
        let ss_tot: f64 = truth
            .iter()
            .map(|p| (f64::from(p[ax]) - mean).powi(2))
            .sum();
        let ss_res: f64 = truth
            .iter()
            .zip(pred)
            .map(|(p, q)| f64::from(p[ax] - q[ax]).powi(2))
            .sum();
        *o = if ss_tot > 0.0 {
            1.0 - ss_res / ss_tot
        } else {
            f64::NAN
        };
    }
    out
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// Flies the probe episodes and the tracked one; writes `out_dir/tracks.csv` and
/// `out_dir/tracks.json`; returns the summary.
pub fn tracks(spec: &TracksSpec<'_>, out_dir: &Path) -> anyhow::Result<TracksSummary> {
    anyhow::ensure!(
        matches!(spec.variant, "vision" | "b3"),
        "tracks: variant {:?} has no dynamics module (vision or b3)",
        spec.variant
    );
    anyhow::ensure!(
        spec.probe_episodes >= 1,
        "tracks: probe_episodes must be >= 1"
    );
    // the policy's privileged MLP makes the true tokens
    let encoder = LearnedPolicy::load(
        spec.agent,
        ObjectSource::Predicted,
        spec.dinov2_weights,
        3.0,
    )
    .map_err(|e| anyhow::anyhow!("{}: {e}", spec.agent.display()))?;
    let rows_n = encoder.p_max() + 1;
    let gate = rows_n - 1; // slots 0..P_max are projectiles, P_max the gate
    let eval = |first_seed: u64, episodes: u64| EvalSpec {
        agent: spec.agent,
        variant: spec.variant,
        condition: spec.condition,
        first_seed,
        episodes,
        num_envs: 1,
        sim: spec.sim.clone(),
        dinov2_weights: spec.dinov2_weights,
        ablation: crate::evaluate::Ablation::none(),
    };

    // ---- probe data: the agent's own flights, true tokens -> true positions
    let (mut gx, mut gy, mut px, mut py) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    evaluate_observed(
        &eval(spec.seed + 1, spec.probe_episodes),
        &mut |v: &StepView<'_>| {
            let t = encoder
                .privileged_tokens(v.rows, v.mask)
                .map_err(anyhow::Error::msg)?;
            let d = t.len() / rows_n;
            gx.push(slot(&t, gate, d).to_vec());
            gy.push(pos(v.rows, gate));
            for k in 0..gate {
                if v.mask[k] > 0.5 {
                    px.push(slot(&t, k, d).to_vec());
                    py.push(pos(v.rows, k));
                }
            }
            Ok(())
        },
    )?;
    let gate_probe = Probe::fit(&gx, &gy, "gate")?;
    let proj_probe = (px.len() > gx.first().map_or(0, |r| r.len()) + 1)
        .then(|| Probe::fit(&px, &py, "projectile"))
        .transpose()?;

    std::fs::create_dir_all(out_dir)?;
    let decoder = serde_json::json!({
        "kind": "visdyn.token_decoder",
        "version": 1,
        "what": "linear probes from the policy's privileged tokens to the slot's relative \
                 position (m, in `frame`): [token, 1] @ weights; for drawing the dynamics \
                 module's estimates, not a flight input",
        "agent": spec.agent.display().to_string(),
        "token_dim": gx.first().map_or(0, |r| r.len()),
        "p_max": gate,
        "frame": encoder.frame().name(),
        "gate": gate_probe.weights(),
        "projectile": proj_probe.as_ref().map(Probe::weights),
        "fitted_on": {
            "condition": spec.condition,
            "first_seed": spec.seed + 1,
            "episodes": spec.probe_episodes,
            "samples_gate": gx.len(),
            "samples_projectile": px.len(),
        },
    });
    std::fs::write(
        out_dir.join("decoder.json"),
        serde_json::to_string_pretty(&decoder)? + "\n",
    )?;

    // ---- the tracked episode
    let mut steps: Vec<Step> = Vec::new();
    let records = evaluate_observed(&eval(spec.seed, 1), &mut |v: &StepView<'_>| {
        let (pred, presence) = v
            .estimate
            .cloned()
            .ok_or_else(|| anyhow::anyhow!("no dynamics estimate at step {}", v.step))?;
        steps.push(Step {
            step: v.step,
            rows: v.rows.to_vec(),
            mask: v.mask.to_vec(),
            true_tokens: encoder
                .privileged_tokens(v.rows, v.mask)
                .map_err(anyhow::Error::msg)?,
            pred_tokens: pred,
            presence,
        });
        Ok(())
    })?;
    let outcome = records
        .first()
        .map(|r| r.outcome.clone())
        .unwrap_or_default();

    let mut csv = std::io::BufWriter::new(std::fs::File::create(out_dir.join("tracks.csv"))?);
    writeln!(
        csv,
        "step,t_s,slot,kind,true_present,true_x,true_y,true_z,probe_x,probe_y,probe_z,\
         pred_slot,pred_presence,pred_x,pred_y,pred_z"
    )?;
    let dt = 1.0 / 30.0;
    let fmt = |p: Option<[f32; 3]>| match p {
        Some(p) => format!("{},{},{}", p[0], p[1], p[2]),
        None => ",,".into(),
    };
    let (mut g_true, mut g_probe, mut p_true, mut p_probe) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut g_probe_err, mut g_pred_err, mut p_probe_err, mut p_pred_err) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut true_slots, mut matched, mut false_pos) = (0usize, 0usize, 0usize);
    for s in &steps {
        let d = s.true_tokens.len() / rows_n;
        let t_s = s.step as f64 * dt;
        // gate
        let truth = pos(&s.rows, gate);
        let probe = gate_probe.apply(slot(&s.true_tokens, gate, d));
        let pred = gate_probe.apply(slot(&s.pred_tokens, gate, d));
        g_true.push(truth);
        g_probe.push(probe);
        g_probe_err.push(dist(truth, probe));
        g_pred_err.push(dist(truth, pred));
        writeln!(
            csv,
            "{},{t_s},{gate},gate,1,{},{},{gate},{},{}",
            s.step,
            fmt(Some(truth)),
            fmt(Some(probe)),
            s.presence[gate],
            fmt(Some(pred))
        )?;
        // projectiles: greedy matching by decoded distance
        // (without a projectile probe, too few samples: the truth alone is written)
        let truths: Vec<usize> = (0..gate).filter(|&k| s.mask[k] > 0.5).collect();
        let mut preds: Vec<(usize, [f32; 3])> = match &proj_probe {
            Some(pp) => (0..gate)
                .filter(|&k| s.presence[k] > 0.5)
                .map(|k| (k, pp.apply(slot(&s.pred_tokens, k, d))))
                .collect(),
            None => Vec::new(),
        };
        for &k in &truths {
            true_slots += 1;
            let truth = pos(&s.rows, k);
            let probe = proj_probe
                .as_ref()
                .map(|pp| pp.apply(slot(&s.true_tokens, k, d)));
            if let Some(probe) = probe {
                p_true.push(truth);
                p_probe.push(probe);
                p_probe_err.push(dist(truth, probe));
            }
            let best = preds
                .iter()
                .enumerate()
                .min_by(|a, b| dist(truth, a.1 .1).total_cmp(&dist(truth, b.1 .1)))
                .map(|(i, _)| i);
            let m = best.map(|i| preds.remove(i));
            if let Some((_, p)) = m {
                matched += 1;
                p_pred_err.push(dist(truth, p));
            }
            writeln!(
                csv,
                "{},{t_s},{k},projectile,1,{},{},{},{},{}",
                s.step,
                fmt(Some(truth)),
                fmt(probe),
                m.map_or(String::new(), |(j, _)| j.to_string()),
                m.map_or(String::new(), |(j, _)| s.presence[j].to_string()),
                fmt(m.map(|(_, p)| p))
            )?;
        }
        for (j, p) in preds {
            false_pos += 1;
            writeln!(
                csv,
                "{},{t_s},,projectile,0,,,,,,,{j},{},{}",
                s.step,
                s.presence[j],
                fmt(Some(p))
            )?;
        }
    }
    csv.flush()?;
    let summary = TracksSummary {
        agent: spec.agent.display().to_string(),
        variant: spec.variant.into(),
        condition: spec.condition.into(),
        seed: spec.seed,
        probe_episodes: spec.probe_episodes,
        probe_samples_gate: gx.len(),
        probe_samples_projectile: px.len(),
        probe_r2_gate: r2(&g_true, &g_probe),
        probe_r2_projectile: r2(&p_true, &p_probe),
        probe_error_m_gate: mean(&g_probe_err).unwrap_or(f64::NAN),
        probe_error_m_projectile: mean(&p_probe_err),
        predicted_error_m_gate: mean(&g_pred_err).unwrap_or(f64::NAN),
        predicted_error_m_projectile: mean(&p_pred_err),
        steps: steps.len(),
        true_projectile_slots: true_slots,
        matched_projectile_slots: matched,
        false_positive_slots: false_pos,
        outcome,
    };
    std::fs::write(
        out_dir.join("tracks.json"),
        serde_json::to_string_pretty(&summary)? + "\n",
    )?;
    Ok(summary)
}
