//! Anticipation heads on the dynamics module's decoder queries: where each
//! object is now and where it will be, in metres (issue 27).
//!
//! The dynamics module predicts the policy's privileged *tokens*; its decoder
//! has one query per projectile slot and one for the target gate
//! ([`crate::dynamics`]). This head reads each query's output together with
//! the drone's last velocity command (the newest action of the window) and
//! predicts, per query, in the frame of the present step's privileged rows
//! (the heading frame of the shipped agents: x forward, y left, z up):
//!
//! - columns 0-2: the object's position relative to the drone now (m);
//! - columns 3-5: its velocity relative to the drone now (m/s);
//! - then 3 columns per horizon `h` of [`AnticipationConfig::horizons_s`]: the
//!   object's position at `t + h` minus the drone's position at `t + h`,
//!   still in the present step's frame.
//!
//! The present state is what ballistic extrapolation "from the module's own
//! estimate" starts from ([`ballistic`]); the future columns are what the
//! module learned beyond it. A two-layer MLP shared by all queries:
//! `fc1` (`d_model + action_dim` -> `hidden`), GELU, `fc2` (-> `6 + 3 H`).

use serde::{Deserialize, Serialize};
use tch::{nn, Tensor};

use crate::check::{self, Dim};
use crate::error::{ConfigError, ModelError, Result};

/// Gravity the projectiles fall with (m/s^2; the simulator's `GRAVITY`).
pub const GRAVITY_MPS2: f64 = 9.8;
/// Columns of the present state: relative position (3), relative velocity (3).
pub const STATE_WIDTH: i64 = 6;
/// The longest horizon a head may be configured for, s.
pub const MAX_HORIZON_S: f64 = 5.0;

/// Each `(name, value)` must be > 0 (an error naming `prefix.name`).
fn positive_fields(prefix: &str, fields: &[(&str, i64)]) -> Result<(), ConfigError> {
    for &(name, v) in fields {
        if v <= 0 {
            return Err(ConfigError::new(
                format!("{prefix}.{name}"),
                format!("must be > 0, got {v}"),
            ));
        }
    }
    Ok(())
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AnticipationConfig {
    /// Horizons, s, strictly increasing, each in (0, MAX_HORIZON_S].
    pub horizons_s: Vec<f64>,
    /// Width of the decoder queries (the dynamics module's d_model).
    pub d_model: i64,
    pub action_dim: i64,
    /// P_max projectile queries (+ the gate query).
    pub p_max: i64,
    pub hidden: i64,
}

impl Default for AnticipationConfig {
    fn default() -> Self {
        Self {
            horizons_s: vec![0.25, 0.5, 1.0],
            d_model: 64,
            action_dim: 3,
            p_max: 3,
            hidden: 128,
        }
    }
}

impl AnticipationConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        let f = "anticipation";
        positive_fields(
            f,
            &[
                ("d_model", self.d_model),
                ("action_dim", self.action_dim),
                ("p_max", self.p_max),
                ("hidden", self.hidden),
            ],
        )?;
        if self.horizons_s.is_empty() {
            return Err(ConfigError::new(
                format!("{f}.horizons_s"),
                "must list at least one horizon",
            ));
        }
        let mut last = 0.0;
        for &h in &self.horizons_s {
            if !(h.is_finite() && h > last && h <= MAX_HORIZON_S) {
                return Err(ConfigError::new(
                    format!("{f}.horizons_s"),
                    format!(
                        "must be strictly increasing, each in (0, {MAX_HORIZON_S}] s, got {:?}",
                        self.horizons_s
                    ),
                ));
            }
            last = h;
        }
        Ok(())
    }

    /// Width of one query's prediction: `6 + 3 * horizons`.
    pub fn out_width(&self) -> i64 {
        STATE_WIDTH + 3 * self.horizons_s.len() as i64
    }

    /// The column block of horizon `h` (s): its index in `horizons_s`, or an
    /// error naming the horizons this head was trained for.
    pub fn horizon_index(&self, h: f64) -> Result<usize> {
        self.horizons_s
            .iter()
            .position(|&x| (x - h).abs() < 1e-9)
            .ok_or_else(|| ModelError::Input {
                input: "horizon",
                message: format!(
                    "{h} s: this anticipation head was trained for the horizons {:?} s only",
                    self.horizons_s
                ),
            })
    }
}

#[derive(Debug)]
pub struct Anticipation {
    config: AnticipationConfig,
    fc1: nn::Linear,
    fc2: nn::Linear,
}

impl Anticipation {
    /// Variables under `p`: `fc1.{weight,bias}`, `fc2.{weight,bias}`.
    pub fn new(p: &nn::Path, config: &AnticipationConfig) -> Result<Self> {
        config.validate()?;
        let c = config;
        Ok(Self {
            config: c.clone(),
            fc1: nn::linear(
                p / "fc1",
                c.d_model + c.action_dim,
                c.hidden,
                Default::default(),
            ),
            fc2: nn::linear(p / "fc2", c.hidden, c.out_width(), Default::default()),
        })
    }

    pub fn config(&self) -> &AnticipationConfig {
        &self.config
    }

    /// queries `(batch, p_max + 1, d_model)` (the dynamics module's
    /// [`crate::DynamicsOutput::queries`]) and the last command `(batch,
    /// action_dim)` -> `(batch, p_max + 1, 6 + 3 H)` (see the module docs).
    pub fn forward(&self, queries: &Tensor, last_action: &Tensor) -> Result<Tensor> {
        let c = &self.config;
        let q = check::float_input(
            "queries",
            queries,
            &[
                ("batch", Dim::Any),
                ("p_max+1", Dim::Is(c.p_max + 1)),
                ("d_model", Dim::Is(c.d_model)),
            ],
        )?;
        let a = check::float_input(
            "last_action",
            last_action,
            &[("batch", Dim::Any), ("action_dim", Dim::Is(c.action_dim))],
        )?;
        check::same_batch(&[("queries", q[0]), ("last_action", a[0])])?;
        Ok(self.forward_unchecked(queries, last_action))
    }

    /// [`Self::forward`] without the input checks.
    pub fn forward_unchecked(&self, queries: &Tensor, last_action: &Tensor) -> Tensor {
        let s = queries.size();
        let a = last_action.unsqueeze(1).expand([s[0], s[1], -1], false);
        Tensor::cat(&[queries.shallow_clone(), a], 2)
            .apply(&self.fc1)
            .gelu("none")
            .apply(&self.fc2)
    }
}

/// Forecasting the image tokens of the frame `k` control steps ahead (issue
/// 27, item 3): what the camera will see. Per image-token position `i`, from
/// its present token `x_i`, the mean of the module's decoder queries (what
/// it believes about the objects) and the last command: `x_i + fc2(gelu(fc1(
/// [x_i, mean(queries), a])))` for every horizon (a residual on "the next
/// frame looks like this one", the reference it is scored against).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TokenForecastConfig {
    /// Horizons in control steps (30 Hz: 8, 15, 30 = 0.27, 0.5, 1 s), increasing.
    pub horizons_steps: Vec<i64>,
    /// Width of the image tokens (the module's image encoder).
    pub image_dim: i64,
    /// Width of the decoder queries.
    pub d_model: i64,
    pub action_dim: i64,
    pub hidden: i64,
}

impl TokenForecastConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        let f = "token_forecast";
        positive_fields(
            f,
            &[
                ("image_dim", self.image_dim),
                ("d_model", self.d_model),
                ("action_dim", self.action_dim),
                ("hidden", self.hidden),
            ],
        )?;
        let ok = !self.horizons_steps.is_empty()
            && self.horizons_steps.windows(2).all(|w| w[0] < w[1])
            && self.horizons_steps.iter().all(|&k| (1..=300).contains(&k));
        if !ok {
            return Err(ConfigError::new(
                format!("{f}.horizons_steps"),
                format!(
                    "must be strictly increasing, each in 1..=300, got {:?}",
                    self.horizons_steps
                ),
            ));
        }
        Ok(())
    }
}

#[derive(Debug)]
pub struct TokenForecast {
    config: TokenForecastConfig,
    fc1: nn::Linear,
    fc2: nn::Linear,
}

impl TokenForecast {
    /// Variables under `p`: `fc1.{weight,bias}`, `fc2.{weight,bias}`.
    pub fn new(p: &nn::Path, config: &TokenForecastConfig) -> Result<Self> {
        config.validate()?;
        let c = config;
        let h = c.horizons_steps.len() as i64;
        Ok(Self {
            config: c.clone(),
            fc1: nn::linear(
                p / "fc1",
                c.image_dim + c.d_model + c.action_dim,
                c.hidden,
                Default::default(),
            ),
            fc2: nn::linear(p / "fc2", c.hidden, h * c.image_dim, Default::default()),
        })
    }

    pub fn config(&self) -> &TokenForecastConfig {
        &self.config
    }

    /// image tokens `(batch, n, image_dim)` of the present frame, queries
    /// `(batch, q, d_model)`, last command `(batch, action_dim)` ->
    /// `(batch, horizons, n, image_dim)`.
    pub fn forward(
        &self,
        tokens: &Tensor,
        queries: &Tensor,
        last_action: &Tensor,
    ) -> Result<Tensor> {
        let c = &self.config;
        let t = check::float_input(
            "image_tokens",
            tokens,
            &[
                ("batch", Dim::Any),
                ("tokens", Dim::Any),
                ("image_dim", Dim::Is(c.image_dim)),
            ],
        )?;
        let q = check::float_input(
            "queries",
            queries,
            &[
                ("batch", Dim::Any),
                ("queries", Dim::Any),
                ("d_model", Dim::Is(c.d_model)),
            ],
        )?;
        let a = check::float_input(
            "last_action",
            last_action,
            &[("batch", Dim::Any), ("action_dim", Dim::Is(c.action_dim))],
        )?;
        check::same_batch(&[
            ("image_tokens", t[0]),
            ("queries", q[0]),
            ("last_action", a[0]),
        ])?;
        Ok(self.forward_unchecked(tokens, queries, last_action))
    }

    /// [`Self::forward`] without the input checks.
    pub fn forward_unchecked(
        &self,
        tokens: &Tensor,
        queries: &Tensor,
        last_action: &Tensor,
    ) -> Tensor {
        let s = tokens.size();
        let (b, n, di) = (s[0], s[1], s[2]);
        let h = self.config.horizons_steps.len() as i64;
        let ctx = queries
            .mean_dim(1, false, tch::Kind::Float)
            .unsqueeze(1)
            .expand([b, n, -1], false);
        let a = last_action.unsqueeze(1).expand([b, n, -1], false);
        let delta = Tensor::cat(&[tokens.shallow_clone(), ctx, a], 2)
            .apply(&self.fc1)
            .gelu("none")
            .apply(&self.fc2)
            .view([b, n, h, di])
            .permute([0, 2, 1, 3]);
        delta + tokens.unsqueeze(1)
    }
}

/// Ballistic extrapolation of a relative state by `h` seconds: the drone
/// keeps its velocity, a projectile falls (`falls`), the gate does not.
pub fn ballistic(position: [f64; 3], velocity: [f64; 3], h: f64, falls: bool) -> [f64; 3] {
    let g = if falls { GRAVITY_MPS2 } else { 0.0 };
    [
        position[0] + velocity[0] * h,
        position[1] + velocity[1] * h,
        position[2] + velocity[2] * h - 0.5 * g * h * h,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn shapes_and_bad_inputs() {
        let c = AnticipationConfig {
            d_model: 8,
            hidden: 16,
            ..Default::default()
        };
        let vs = nn::VarStore::new(Device::Cpu);
        let m = Anticipation::new(&vs.root(), &c).unwrap();
        let q = Tensor::randn([2, 4, 8], (Kind::Float, Device::Cpu));
        let a = Tensor::zeros([2, 3], (Kind::Float, Device::Cpu));
        assert_eq!(m.forward(&q, &a).unwrap().size(), vec![2, 4, 15]);
        let bad = Tensor::zeros([2, 3, 8], (Kind::Float, Device::Cpu));
        assert!(m
            .forward(&bad, &a)
            .unwrap_err()
            .to_string()
            .contains("p_max+1"));
        let nan = q.copy();
        let _ = nan.get(0).get(0).get(0).fill_(f64::NAN);
        assert!(m.forward(&nan, &a).is_err());
    }

    #[test]
    fn an_untrained_horizon_is_refused_with_the_trained_ones() {
        let c = AnticipationConfig::default();
        assert_eq!(c.horizon_index(0.5).unwrap(), 1);
        let e = c.horizon_index(0.3).unwrap_err().to_string();
        assert!(e.contains("0.3 s") && e.contains("[0.25, 0.5, 1.0]"), "{e}");
    }

    #[test]
    fn impossible_horizons_are_refused_naming_the_key() {
        for h in [
            vec![],
            vec![0.5, 0.25],
            vec![0.0],
            vec![f64::NAN],
            vec![9.0],
        ] {
            let c = AnticipationConfig {
                horizons_s: h,
                ..Default::default()
            };
            let e = c.validate().unwrap_err();
            assert_eq!(e.field, "anticipation.horizons_s");
        }
    }

    #[test]
    fn the_token_forecast_starts_from_the_present_frame() {
        let c = TokenForecastConfig {
            horizons_steps: vec![8, 15],
            image_dim: 4,
            d_model: 6,
            action_dim: 3,
            hidden: 8,
        };
        let vs = nn::VarStore::new(Device::Cpu);
        let m = TokenForecast::new(&vs.root(), &c).unwrap();
        let x = Tensor::randn([2, 5, 4], (Kind::Float, Device::Cpu));
        let q = Tensor::randn([2, 4, 6], (Kind::Float, Device::Cpu));
        let a = Tensor::zeros([2, 3], (Kind::Float, Device::Cpu));
        let y = m.forward(&x, &q, &a).unwrap();
        assert_eq!(y.size(), vec![2, 2, 5, 4]);
        let bad = TokenForecastConfig {
            horizons_steps: vec![15, 8],
            ..c
        };
        assert_eq!(
            bad.validate().unwrap_err().field,
            "token_forecast.horizons_steps"
        );
    }

    #[test]
    fn ballistic_falls_only_for_projectiles() {
        let p = ballistic([1.0, 2.0, 3.0], [1.0, 0.0, 0.0], 1.0, true);
        assert_eq!(p, [2.0, 2.0, 3.0 - 0.5 * GRAVITY_MPS2]);
        assert_eq!(
            ballistic([1.0, 2.0, 3.0], [0.0, -1.0, 0.0], 2.0, false),
            [1.0, 0.0, 3.0]
        );
    }
}
