//! The privileged truth of the latest step, matched to a camera frame by
//! stamp (the bridge stamps a step's truth and image alike).

use crate::time::header_secs;
use crate::{msg, std_msgs};

/// The newest `/visdyn/projectiles` and `/visdyn/target_gate` heard.
#[derive(Debug, Clone, Default)]
pub struct LatestTruth {
    projectiles: Option<msg::ProjectileArray>,
    gate: Option<msg::Gate>,
}

impl LatestTruth {
    /// New projectiles.
    pub fn on_projectiles(&mut self, p: msg::ProjectileArray) {
        self.projectiles = Some(p);
    }

    /// A new target gate.
    pub fn on_gate(&mut self, g: msg::Gate) {
        self.gate = Some(g);
    }

    /// Forgets everything (a new episode).
    pub fn clear(&mut self) {
        *self = Self::default();
    }

    /// Forgets all but the truth stamped `start_secs` (a new episode that
    /// started then: its first step's truth may come before its RESET).
    pub fn keep_only(&mut self, start_secs: f64) {
        let other = |h: &std_msgs::Header| (header_secs(h) - start_secs).abs() >= 1e-6;
        if self.projectiles.as_ref().is_some_and(|p| other(&p.header)) {
            self.projectiles = None;
        }
        if self.gate.as_ref().is_some_and(|g| other(&g.header)) {
            self.gate = None;
        }
    }

    /// The newest projectiles, whatever their stamp.
    pub fn projectiles(&self) -> Option<&msg::ProjectileArray> {
        self.projectiles.as_ref()
    }

    /// The newest gate, whatever its stamp.
    pub fn gate(&self) -> Option<&msg::Gate> {
        self.gate.as_ref()
    }

    /// The truth of the frame stamped `frame_secs`: both messages carry
    /// exactly that stamp (a match is equality).
    pub fn for_frame(&self, frame_secs: f64) -> Option<(&msg::ProjectileArray, &msg::Gate)> {
        let same = |h: &std_msgs::Header| (header_secs(h) - frame_secs).abs() < 1e-6;
        match (&self.projectiles, &self.gate) {
            (Some(p), Some(g)) if same(&p.header) && same(&g.header) => Some((p, g)),
            _ => None,
        }
    }
}
