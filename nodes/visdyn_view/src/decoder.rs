//! The dynamics module's estimate in metres, for drawing it beside the truth.
//!
//! The module predicts the policy's privileged *tokens*; `train tracks`
//! fits linear probes from tokens to each slot's relative position and
//! writes them as `decoder.json` (kind `visdyn.token_decoder`). The view
//! applies them: slot k's token `t` gives `[t, 1] @ W` in the rows' frame
//! (world, or the drone's heading frame), turned into the map frame with the
//! drone's pose. A display aid, fitted on the agent's own flights: the
//! probe's own error (in `tracks.json`) is part of what is drawn.

use std::path::Path;

use serde::Deserialize;
use visdyn_msgs::visdyn_msgs as vm;

#[derive(Debug, thiserror::Error)]
pub enum DecoderError {
    #[error("{path}: {why}")]
    File { path: String, why: String },
    #[error("estimate of {count} tokens x {dim}: the decoder is for {want_count} x {want_dim} (another agent's?)")]
    Shape {
        count: u32,
        dim: u32,
        want_count: usize,
        want_dim: usize,
    },
}

#[derive(Debug, Clone, Deserialize)]
struct File {
    kind: String,
    token_dim: usize,
    p_max: usize,
    frame: String,
    gate: Vec<[f64; 3]>,
    projectile: Option<Vec<[f64; 3]>>,
}

/// The probes of one agent.
#[derive(Debug, Clone)]
pub struct Decoder {
    token_dim: usize,
    p_max: usize,
    heading: bool,
    gate: Vec<[f64; 3]>,
    projectile: Option<Vec<[f64; 3]>>,
}

/// What an estimate says, in the map frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Decoded {
    pub gate: [f64; 3],
    /// (slot, presence, position) of the slots the module says are occupied.
    pub projectiles: Vec<(usize, f32, [f64; 3])>,
}

fn apply(w: &[[f64; 3]], token: &[f32]) -> [f64; 3] {
    let mut out = w[token.len()]; // the bias row
    for (t, row) in token.iter().zip(w) {
        for k in 0..3 {
            out[k] += f64::from(*t) * row[k];
        }
    }
    out
}

impl Decoder {
    pub fn load(path: &Path) -> Result<Self, DecoderError> {
        let err = |why: String| DecoderError::File {
            path: path.display().to_string(),
            why,
        };
        let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
        let f: File = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
        if f.kind != "visdyn.token_decoder" {
            return Err(err(format!("kind {:?}, not visdyn.token_decoder", f.kind)));
        }
        let rows = f.token_dim + 1;
        if f.gate.len() != rows || f.projectile.as_ref().is_some_and(|p| p.len() != rows) {
            return Err(err(format!(
                "weights must have token_dim + 1 = {rows} rows"
            )));
        }
        let finite = |w: &[[f64; 3]]| w.iter().flatten().all(|x| x.is_finite());
        if !finite(&f.gate) || f.projectile.as_deref().is_some_and(|p| !finite(p)) {
            return Err(err("weights are not finite".into()));
        }
        let heading = match f.frame.as_str() {
            "heading" => true,
            "world" => false,
            other => return Err(err(format!("frame {other:?}: world or heading"))),
        };
        Ok(Decoder {
            token_dim: f.token_dim,
            p_max: f.p_max,
            heading,
            gate: f.gate,
            projectile: f.projectile,
        })
    }

    /// `m` decoded around the drone at `position` with `yaw`.
    pub fn decode(
        &self,
        m: &vm::DynamicsEstimate,
        position: [f64; 3],
        yaw: f64,
    ) -> Result<Decoded, DecoderError> {
        let (count, dim) = (self.p_max + 1, self.token_dim);
        if m.token_count as usize != count
            || m.token_dim as usize != dim
            || m.tokens.len() != count * dim
            || m.token_presence.len() != count
        {
            return Err(DecoderError::Shape {
                count: m.token_count,
                dim: m.token_dim,
                want_count: count,
                want_dim: dim,
            });
        }
        let (s, c) = if self.heading {
            yaw.sin_cos()
        } else {
            (0.0, 1.0)
        };
        let to_map = |r: [f64; 3]| {
            [
                position[0] + c * r[0] - s * r[1],
                position[1] + s * r[0] + c * r[1],
                position[2] + r[2],
            ]
        };
        let slot = |k: usize| &m.tokens[k * dim..(k + 1) * dim];
        let gate = to_map(apply(&self.gate, slot(self.p_max)));
        let mut projectiles = Vec::new();
        if let Some(w) = &self.projectile {
            for k in 0..self.p_max {
                let p = m.token_presence[k];
                if p > 0.5 {
                    projectiles.push((k, p, to_map(apply(w, slot(k)))));
                }
            }
        }
        Ok(Decoded { gate, projectiles })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn decodes_in_the_heading_frame_and_refuses_other_shapes() {
        let dir = std::env::temp_dir().join(format!("visdyn_decoder_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("decoder.json");
        // token (a, b) -> relative (a, b, 1)
        let w = serde_json::json!([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
        std::fs::write(
            &path,
            serde_json::json!({"kind": "visdyn.token_decoder", "token_dim": 2, "p_max": 1,
                "frame": "heading", "gate": w, "projectile": w})
            .to_string(),
        )
        .unwrap();
        let d = Decoder::load(&path).unwrap();
        let m = vm::DynamicsEstimate {
            token_count: 2,
            token_dim: 2,
            tokens: vec![2.0, 0.0, 1.0, 0.0],
            token_presence: vec![0.9, 1.0],
            ..Default::default()
        };
        let out = d
            .decode(&m, [10.0, 0.0, 1.0], std::f64::consts::FRAC_PI_2)
            .unwrap();
        // heading x is map +y at yaw 90 deg
        assert!((out.gate[0] - 10.0).abs() < 1e-9 && (out.gate[1] - 1.0).abs() < 1e-9);
        assert_eq!(out.projectiles.len(), 1);
        assert!((out.projectiles[0].2[1] - 2.0).abs() < 1e-9);
        let mut wrong = m.clone();
        wrong.token_dim = 3;
        assert!(matches!(
            d.decode(&wrong, [0.0; 3], 0.0),
            Err(DecoderError::Shape { .. })
        ));
        std::fs::write(&path, "{\"kind\": \"other\"}").unwrap();
        assert!(Decoder::load(&path).is_err());
        std::fs::remove_dir_all(&dir).ok();
    }
}
