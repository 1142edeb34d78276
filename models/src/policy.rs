//! The transformer policy (phase 1 PPO actor-critic; unchanged in phase 2).
//!
//! Token layout (one sequence per sample), each token `d_model` wide:
//!
//! | position | tokens | made from | type embedding |
//! |---|---|---|---|
//! | 0 | 1 readout | learned `readout_token` | none |
//! | 1.. | frames x n image tokens | `image_proj(image tokens) + frame_embed[f]` | `IMAGE` |
//! | .. | P_max projectile tokens | privileged MLP or dynamics prediction | `PROJECTILE` |
//! | .. | 1 gate token | privileged MLP or dynamics prediction | `GATE` |
//! | .. | P_max + 1 future tokens (only with `future_horizons_s`) | `future_proj(future positions)` | `future_type` |
//! | last | 1 previous-action token | `action_proj(prev_action)` | `ACTION` |
//!
//! Absent projectiles are masked out of attention (key mask). Projectile tokens share
//! one type embedding and carry no slot embedding, so the policy is invariant to their
//! order. Future tokens (issue 27, item 6) hold each object row's position relative
//! to the drone at `future_horizons_s`: extrapolated by the policy itself from
//! privileged rows ([`Policy::privileged_futures`]), the dynamics module's
//! anticipation heads' predictions with predicted tokens; each shares its
//! object's key mask. A pre-LN transformer runs over the sequence; the readout token's output
//! (after LayerNorm) gives the Gaussian mean over (vx, vy, vz) (`actor_mean`) and the
//! value (`critic`); the log standard deviation is a learned state-independent
//! vector (`log_std`).
//!
//! Variants ([`PolicyVariant`]): `full` image + objects; `b1_current_image` image only;
//! `b2_image_history` the last N images; `b3_no_image` objects only. PyTorch
//! reference: `Policy` in models/parity/gen_parity.py.

use tch::{nn, Kind, Tensor};

use crate::anticipation::GRAVITY_MPS2;
use crate::check::{self, Dim};
use crate::config::{PolicyConfig, PolicyVariant};
use crate::error::{ModelError, Result};
use crate::layers::{attention_mask, layer_norm, Block, LN_EPS};
use crate::privileged::PrivilegedEncoder;

/// Rows of `type_embed`.
pub const TYPE_IMAGE: i64 = 0;
pub const TYPE_PROJECTILE: i64 = 1;
pub const TYPE_GATE: i64 = 2;
pub const TYPE_ACTION: i64 = 3;
pub const NUM_TOKEN_TYPES: i64 = 4;

/// The object tokens the policy sees (variants `full` and `b3_no_image`).
#[derive(Debug, Clone, Copy)]
pub enum ObjectTokens<'a> {
    /// Phase 1: the simulator's privileged rows, encoded by the policy's own
    /// privileged MLP. features `(batch, p_max + 1, row_features)`, mask
    /// `(batch, p_max + 1)`.
    Privileged {
        features: &'a Tensor,
        mask: &'a Tensor,
    },
    /// Phase 2 / inference: the dynamics module's prediction. tokens
    /// `(batch, p_max + 1, d_model)`, mask `(batch, p_max + 1)`.
    Predicted {
        tokens: &'a Tensor,
        mask: &'a Tensor,
    },
}

/// One forward pass's inputs.
#[derive(Debug, Clone, Copy)]
pub struct PolicyInput<'a> {
    /// `(batch, action_dim)`: the previous velocity command, m/s.
    pub prev_action: &'a Tensor,
    /// `(batch, frames, tokens, image_dim)`, oldest frame first; frames = 1 (`full`,
    /// `b1`) or `history_frames` (`b2`); `None` for `b3`.
    pub image_tokens: Option<&'a Tensor>,
    /// Object tokens for `full` and `b3`; `None` for `b1`, `b2`.
    pub objects: Option<ObjectTokens<'a>>,
    /// `(batch, p_max + 1, 3 x horizons)`: each object row's predicted relative
    /// position at `future_horizons_s` (x, y, z per horizon, in the policy's
    /// frame), for a policy with future tokens flown on predicted tokens; `None`
    /// otherwise (from privileged rows the policy extrapolates them itself).
    pub futures: Option<&'a Tensor>,
}

/// The Gaussian over the action and the value.
#[derive(Debug)]
pub struct PolicyOutput {
    /// `(batch, action_dim)`
    pub mean: Tensor,
    /// `(batch, action_dim)`
    pub log_std: Tensor,
    /// `(batch,)`
    pub value: Tensor,
}

#[derive(Debug)]
pub struct Policy {
    config: PolicyConfig,
    readout_token: Tensor,
    type_embed: nn::Embedding,
    image_proj: Option<nn::Linear>,
    frame_embed: Option<nn::Embedding>,
    privileged: Option<PrivilegedEncoder>,
    action_proj: nn::Linear,
    blocks: Vec<Block>,
    norm: nn::LayerNorm,
    actor_mean: nn::Linear,
    critic: nn::Linear,
    log_std: Tensor,
    /// `(p_max + 1,)` int64: the type of each object row (projectiles, then gate).
    object_types: Tensor,
    /// Future tokens, when `future_horizons_s` is not empty.
    futures: Option<FutureTokens>,
}

/// The parts of a policy's future tokens.
#[derive(Debug)]
struct FutureTokens {
    /// An object row's future positions `(3 x horizons)` -> a token.
    proj: nn::Linear,
    /// Their type embedding `(d_model,)`.
    type_embed: Tensor,
    /// `(1, 1, horizons, 1)`: the horizons, s.
    h: Tensor,
    /// `(1, p_max + 1, horizons, 3)`: each row's fall by each horizon
    /// (projectiles fall by `g h^2 / 2`, the gate does not).
    fall: Tensor,
}

impl FutureTokens {
    fn new(p: &nn::Path, horizons_s: &[f64], p_max: i64, d: i64) -> Self {
        let n = horizons_s.len() as i64;
        let hs: Vec<f32> = horizons_s.iter().map(|h| *h as f32).collect();
        let mut fall = vec![0f32; ((p_max + 1) * n * 3) as usize];
        for r in 0..p_max {
            for (k, hk) in horizons_s.iter().enumerate() {
                fall[((r * n + k as i64) * 3 + 2) as usize] =
                    (-0.5 * GRAVITY_MPS2 * hk * hk) as f32;
            }
        }
        Self {
            proj: nn::linear(p / "future_proj", 3 * n, d, Default::default()),
            type_embed: p.var(
                "future_type",
                &[d],
                nn::Init::Randn {
                    mean: 0.0,
                    stdev: 0.02,
                },
            ),
            h: Tensor::from_slice(&hs)
                .view([1, 1, n, 1])
                .to_device(p.device()),
            fall: Tensor::from_slice(&fall)
                .view([1, p_max + 1, n, 3])
                .to_device(p.device()),
        }
    }

    /// Ballistic extrapolation of privileged rows (see [`Policy::privileged_futures`]).
    fn of_rows(&self, features: &Tensor) -> Tensor {
        let s = features.size();
        let pos = features.narrow(2, 0, 3).unsqueeze(2); // (b, rows, 1, 3)
        let vel = features.narrow(2, 3, 3).unsqueeze(2);
        let n = self.h.size()[2];
        (pos + vel * &self.h + &self.fall).reshape([s[0], s[1], n * 3])
    }
}

impl Policy {
    /// Variables under `p`: `readout_token`, `type_embed.weight`, `image_proj.*` and
    /// `frame_embed.weight` (variants with images), `privileged.mlp.*` (variants with
    /// objects), `action_proj.*`, `blocks.{i}.{norm1,attn.qkv,attn.proj,norm2,mlp.fc1,
    /// mlp.fc2}.*`, `norm.*`, `actor_mean.*`, `critic.*`, `log_std`.
    pub fn new(p: &nn::Path, config: &PolicyConfig) -> Result<Self> {
        config.validate()?;
        let c = config;
        let d = c.d_model;
        let readout_token = p.var(
            "readout_token",
            &[1, 1, d],
            nn::Init::Randn {
                mean: 0.0,
                stdev: 0.02,
            },
        );
        let type_embed = nn::embedding(p / "type_embed", NUM_TOKEN_TYPES, d, Default::default());
        let frames = c.image_frames();
        let (image_proj, frame_embed) = if frames > 0 {
            (
                Some(nn::linear(
                    p / "image_proj",
                    c.image_dim,
                    d,
                    Default::default(),
                )),
                Some(nn::embedding(
                    p / "frame_embed",
                    frames,
                    d,
                    Default::default(),
                )),
            )
        } else {
            (None, None)
        };
        let privileged = if c.uses_objects() {
            Some(PrivilegedEncoder::new(&(p / "privileged"), &c.privileged)?)
        } else {
            None
        };
        let action_proj = nn::linear(p / "action_proj", c.action_dim, d, Default::default());
        let blocks = (0..c.num_layers)
            .map(|i| Block::new(p / "blocks" / i, d, c.num_heads, c.mlp_ratio))
            .collect();
        let norm = layer_norm(p / "norm", d, LN_EPS);
        let actor_mean = nn::linear(p / "actor_mean", d, c.action_dim, Default::default());
        let critic = nn::linear(p / "critic", d, 1, Default::default());
        let log_std = p.var("log_std", &[c.action_dim], nn::Init::Const(c.log_std_init));
        let mut types = vec![TYPE_PROJECTILE; c.privileged.p_max as usize];
        types.push(TYPE_GATE);
        let object_types = Tensor::from_slice(&types).to_device(p.device());
        let futures = (!c.future_horizons_s.is_empty())
            .then(|| FutureTokens::new(p, &c.future_horizons_s, c.privileged.p_max, d));
        Ok(Self {
            config: config.clone(),
            readout_token,
            type_embed,
            image_proj,
            frame_embed,
            privileged,
            action_proj,
            blocks,
            norm,
            actor_mean,
            critic,
            log_std,
            object_types,
            futures,
        })
    }

    /// The future tokens' input this policy makes of privileged rows: each
    /// row's relative position after each horizon `h`, s, its relative
    /// position + relative velocity x h, less the fall of a projectile (the
    /// first `p_max` rows) by `g h^2 / 2`; the drone keeps its velocity
    /// ([`crate::anticipation::ballistic`], as tensors). features
    /// `(batch, p_max + 1, row_features)` (row layout:
    /// [`crate::config::PrivilegedConfig`]) -> `(batch, p_max + 1, 3 x
    /// horizons)`; `None` for a policy without future tokens.
    pub fn privileged_futures(&self, features: &Tensor) -> Option<Tensor> {
        self.futures.as_ref().map(|f| f.of_rows(features))
    }

    pub fn config(&self) -> &PolicyConfig {
        &self.config
    }

    pub fn variant(&self) -> PolicyVariant {
        self.config.variant
    }

    /// The privileged encoder (phase 2 uses it to make the dynamics module's targets);
    /// `None` for `b1`, `b2`.
    pub fn privileged_encoder(&self) -> Option<&PrivilegedEncoder> {
        self.privileged.as_ref()
    }

    /// Checked forward pass; see [`PolicyInput`] for the shapes.
    pub fn forward(&self, input: &PolicyInput<'_>) -> Result<PolicyOutput> {
        let c = &self.config;
        let pa = check::float_input(
            "prev_action",
            input.prev_action,
            &[("batch", Dim::Any), ("action_dim", Dim::Is(c.action_dim))],
        )?;
        let mut batches = vec![("prev_action", pa[0])];
        let frames = c.image_frames();
        match (frames, input.image_tokens) {
            (0, Some(_)) => {
                return Err(ModelError::Input {
                    input: "image_tokens",
                    message: format!("variant `{}` takes no image tokens", c.variant.name()),
                })
            }
            (0, None) => {}
            (_, None) => {
                return Err(ModelError::Input {
                    input: "image_tokens",
                    message: format!(
                        "variant `{}` needs {frames} frame(s) of image tokens",
                        c.variant.name()
                    ),
                })
            }
            (_, Some(t)) => {
                let s = check::float_input(
                    "image_tokens",
                    t,
                    &[
                        ("batch", Dim::Any),
                        ("frames", Dim::Is(frames)),
                        ("tokens", Dim::Any),
                        ("image_dim", Dim::Is(c.image_dim)),
                    ],
                )?;
                batches.push(("image_tokens", s[0]));
            }
        }
        let rows = c.privileged.rows();
        match (c.uses_objects(), input.objects) {
            (false, Some(_)) => {
                return Err(ModelError::Input {
                    input: "objects",
                    message: format!("variant `{}` takes no object tokens", c.variant.name()),
                })
            }
            (false, None) => {}
            (true, None) => {
                return Err(ModelError::Input {
                    input: "objects",
                    message: format!(
                        "variant `{}` needs privileged or predicted object tokens",
                        c.variant.name()
                    ),
                })
            }
            (true, Some(ObjectTokens::Privileged { features, mask })) => {
                let enc = self.privileged.as_ref().ok_or_else(|| ModelError::Input {
                    input: "objects",
                    message: "no privileged encoder".into(),
                })?;
                batches.push(("features", enc.check(features, mask)?));
            }
            (true, Some(ObjectTokens::Predicted { tokens, mask })) => {
                let t = check::float_input(
                    "tokens",
                    tokens,
                    &[
                        ("batch", Dim::Any),
                        ("p_max+1", Dim::Is(rows)),
                        ("d_model", Dim::Is(c.d_model)),
                    ],
                )?;
                let m = check::float_input(
                    "mask",
                    mask,
                    &[("batch", Dim::Any), ("p_max+1", Dim::Is(rows))],
                )?;
                check::binary_mask("mask", mask)?;
                batches.push(("tokens", t[0]));
                batches.push(("mask", m[0]));
            }
        }
        let n_future = c.future_horizons_s.len() as i64;
        match (n_future, input.objects, input.futures) {
            (0, _, Some(_)) => {
                return Err(ModelError::Input {
                    input: "futures",
                    message: "this policy has no future tokens (policy.future_horizons_s is empty)"
                        .into(),
                })
            }
            (_, Some(ObjectTokens::Privileged { .. }), Some(_)) => {
                return Err(ModelError::Input {
                    input: "futures",
                    message: "with privileged rows the policy extrapolates its future tokens \
                              itself; pass none"
                        .into(),
                })
            }
            (n, Some(ObjectTokens::Predicted { .. }), None) if n > 0 => {
                return Err(ModelError::Input {
                    input: "futures",
                    message: format!(
                        "this policy takes future tokens at {:?} s with predicted tokens: \
                         the dynamics module's anticipation heads must give them",
                        c.future_horizons_s
                    ),
                })
            }
            (n, _, Some(f)) => {
                let s = check::float_input(
                    "futures",
                    f,
                    &[
                        ("batch", Dim::Any),
                        ("p_max+1", Dim::Is(rows)),
                        ("3 x horizons", Dim::Is(3 * n)),
                    ],
                )?;
                batches.push(("futures", s[0]));
            }
            _ => {}
        }
        check::same_batch(&batches)?;
        Ok(self.forward_unchecked(input))
    }

    /// [`Self::forward`] without the input checks (inputs must be valid).
    pub fn forward_unchecked(&self, input: &PolicyInput<'_>) -> PolicyOutput {
        self.forward_impl(input, false)
    }

    /// [`Self::forward_unchecked`] with the last block computed for the readout
    /// token only (the heads read nothing else): the same function, to float
    /// rounding, for ~40% less transformer work at 22 tokens, forward and
    /// backward. The trainer's path (rollouts and updates, issue 26); the
    /// nodes fly [`Self::forward`], so a shipped agent's flights stay
    /// bit-identical to those its results were measured on.
    pub fn forward_readout(&self, input: &PolicyInput<'_>) -> PolicyOutput {
        self.forward_impl(input, true)
    }

    fn forward_impl(&self, input: &PolicyInput<'_>, readout_only: bool) -> PolicyOutput {
        let d = self.config.d_model;
        let b = input.prev_action.size()[0];
        let te = &self.type_embed.ws; // (types, d)
        let mut parts = vec![self.readout_token.expand([b, 1, d], false)];
        let mut keep: Vec<Tensor> = Vec::new();
        let opts = (Kind::Bool, input.prev_action.device());
        keep.push(Tensor::ones([b, 1], opts));
        if let (Some(proj), Some(fe), Some(img)) =
            (&self.image_proj, &self.frame_embed, input.image_tokens)
        {
            let s = img.size();
            let (f, n) = (s[1], s[2]);
            // (batch, frames, tokens, d)
            let x = img.apply(proj) + fe.ws.unsqueeze(1);
            let x = x + te.get(TYPE_IMAGE);
            parts.push(x.reshape([b, f * n, d]));
            keep.push(Tensor::ones([b, f * n], opts));
        }
        // The privileged encoder exists exactly for the variants that take objects.
        let objects = match (input.objects, &self.privileged) {
            (Some(ObjectTokens::Privileged { features, mask }), Some(enc)) => {
                Some((enc.forward_unchecked(features), mask))
            }
            (Some(ObjectTokens::Predicted { tokens, mask }), Some(_)) => {
                Some((tokens.shallow_clone(), mask))
            }
            _ => None,
        };
        let masked = objects.is_some();
        if let Some((tokens, mask)) = objects {
            // (batch, p_max + 1, d)
            parts.push(tokens + te.index_select(0, &self.object_types));
            keep.push(mask.gt(0.5));
            if let Some(ft) = &self.futures {
                let fut = match (input.objects, input.futures) {
                    (_, Some(f)) => f.shallow_clone(),
                    (Some(ObjectTokens::Privileged { features, .. }), None) => ft.of_rows(features),
                    _ => unreachable!("checked: predicted tokens come with futures"),
                };
                parts.push(fut.apply(&ft.proj) + &ft.type_embed);
                keep.push(mask.gt(0.5));
            }
        }
        let act = input.prev_action.apply(&self.action_proj) + te.get(TYPE_ACTION);
        parts.push(act.unsqueeze(1));
        keep.push(Tensor::ones([b, 1], opts));
        let mut x = Tensor::cat(&parts, 1); // (batch, tokens, d)
        let mask = masked.then(|| attention_mask(&Tensor::cat(&keep, 1)));
        let last = self.blocks.len().saturating_sub(1);
        for (i, blk) in self.blocks.iter().enumerate() {
            x = if readout_only && i == last {
                blk.forward_first(&x, mask.as_ref())
            } else {
                blk.forward(&x, mask.as_ref())
            };
        }
        let h = x.select(1, 0).apply(&self.norm); // (batch, d)
        let mean = h.apply(&self.actor_mean);
        let log_std = self.log_std.expand_as(&mean);
        let value = h.apply(&self.critic).select(1, 0);
        PolicyOutput {
            mean,
            log_std,
            value,
        }
    }
}
