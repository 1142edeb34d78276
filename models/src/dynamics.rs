//! The dynamics module (phase 2): from the last N (image tokens, previous action)
//! pairs, predict the privileged tokens the policy's privileged MLP would make (the
//! RMA finding: regress the encoded tokens, not the raw privileged numbers).
//!
//! DETR-style encoder-decoder:
//! - memory: per frame f (oldest first), its n image tokens `image_proj(x) +
//!   frame_embed[f] + type_embed[IMAGE]` and one action token `action_proj(a_f) +
//!   frame_embed[f] + type_embed[ACTION]`: `N * (n + 1)` tokens; frames marked invalid by
//!   `history_mask` (an episode younger than N steps) are masked out of attention;
//! - `num_encoder_layers` pre-LN self-attention blocks over the memory, `encoder_norm`;
//! - P_max + 1 learned queries (`query_embed`: P_max projectile queries, then the gate
//!   query) through `num_decoder_layers` decoder blocks (query self-attention,
//!   cross-attention to the memory, MLP), `decoder_norm`;
//! - `token_head` -> the predicted tokens `(batch, p_max + 1, token_dim)`;
//!   `presence_head` on the projectile queries -> presence logits `(batch, p_max)`; the
//!   predicted mask is `logit > 0` for projectiles and 1 for the gate.
//!
//! Loss ([`dynamics_loss`]): gate-token MSE + the mean over projectile queries of
//! `present * token MSE + presence_weight * BCE(logit, present)`, with queries
//! assigned to target slots either in the simulator's canonical order (nearest first)
//! or by the best permutation (`matched`, the default). Why `matched`: the policy is
//! invariant to the order of projectile tokens (one shared type embedding, no slot
//! embedding), so the order carries no information the policy uses, while the
//! nearest-first order swaps two slots whenever two projectiles pass the same distance,
//! a jump in the regression target that a smooth predictor cannot follow (and two
//! projectiles at equal distance can sit on opposite sides of the drone). Matching
//! removes these jumps; with P_max = 3 it is exact by enumerating the 3! = 6
//! assignments, which is cheaper than a Hungarian solver and stays on the tensor
//! device. PyTorch reference: `Dynamics` and `dynamics_loss` in
//! models/parity/gen_parity.py.

use tch::{nn, Kind, Reduction, Tensor};

use crate::check::{self, Dim};
use crate::config::{DynamicsConfig, Ordering};
use crate::error::{ModelError, Result};
use crate::layers::{attention_mask, layer_norm, Block, DecoderBlock, LN_EPS};
use crate::policy::{NUM_TOKEN_TYPES, TYPE_ACTION, TYPE_IMAGE};

/// The prediction: tokens in the policy's object-token layout, and presence.
#[derive(Debug)]
pub struct DynamicsOutput {
    /// `(batch, p_max + 1, token_dim)`: projectile slots, then the gate.
    pub tokens: Tensor,
    /// `(batch, p_max)`: presence logits of the projectile slots.
    pub presence_logits: Tensor,
    /// `(batch, p_max + 1)` float: 1 where a slot is predicted present (gate always 1).
    pub mask: Tensor,
    /// `(batch, p_max + 1, d_model)`: the decoder's query outputs the heads read
    /// (what [`crate::anticipation::Anticipation`] predicts the future from).
    pub queries: Tensor,
}

#[derive(Debug)]
pub struct Dynamics {
    config: DynamicsConfig,
    image_proj: nn::Linear,
    action_proj: nn::Linear,
    frame_embed: nn::Embedding,
    type_embed: nn::Embedding,
    encoder: Vec<Block>,
    encoder_norm: nn::LayerNorm,
    query_embed: nn::Embedding,
    decoder: Vec<DecoderBlock>,
    decoder_norm: nn::LayerNorm,
    token_head: nn::Linear,
    presence_head: nn::Linear,
    /// `(p!, p, p)` one-hot assignments for the matched loss.
    permutations: Option<Tensor>,
}

impl Dynamics {
    /// Variables under `p`: `image_proj.*`, `action_proj.*`, `frame_embed.weight`,
    /// `type_embed.weight`, `encoder.{i}.*` (as the policy's blocks), `encoder_norm.*`,
    /// `query_embed.weight`, `decoder.{i}.{norm1,self_attn.qkv,self_attn.proj,norm2,
    /// cross_attn.q,cross_attn.kv,cross_attn.proj,norm3,mlp.fc1,mlp.fc2}.*`,
    /// `decoder_norm.*`, `token_head.*`, `presence_head.*`.
    pub fn new(p: &nn::Path, config: &DynamicsConfig) -> Result<Self> {
        config.validate()?;
        let c = config;
        let d = c.d_model;
        let block = |q: nn::Path| Block::new(q, d, c.num_heads, c.mlp_ratio);
        let permutations = (c.ordering == Ordering::Matched)
            .then(|| permutation_matrices(c.p_max).to_device(p.device()));
        Ok(Self {
            config: config.clone(),
            image_proj: nn::linear(p / "image_proj", c.image_dim, d, Default::default()),
            action_proj: nn::linear(p / "action_proj", c.action_dim, d, Default::default()),
            frame_embed: nn::embedding(p / "frame_embed", c.history_frames, d, Default::default()),
            type_embed: nn::embedding(p / "type_embed", NUM_TOKEN_TYPES, d, Default::default()),
            encoder: (0..c.num_encoder_layers)
                .map(|i| block(p / "encoder" / i))
                .collect(),
            encoder_norm: layer_norm(p / "encoder_norm", d, LN_EPS),
            query_embed: nn::embedding(p / "query_embed", c.p_max + 1, d, Default::default()),
            decoder: (0..c.num_decoder_layers)
                .map(|i| DecoderBlock::new(p / "decoder" / i, d, c.num_heads, c.mlp_ratio))
                .collect(),
            decoder_norm: layer_norm(p / "decoder_norm", d, LN_EPS),
            token_head: nn::linear(p / "token_head", d, c.token_dim, Default::default()),
            presence_head: nn::linear(p / "presence_head", d, 1, Default::default()),
            permutations,
        })
    }

    pub fn config(&self) -> &DynamicsConfig {
        &self.config
    }

    /// image_tokens `(batch, history_frames, tokens, image_dim)` and actions
    /// `(batch, history_frames, action_dim)`, oldest first, pair f = (image f, the
    /// previous action observed with it); history_mask `(batch, history_frames)`,
    /// 1 = valid frame, `None` = all valid (at least one frame per sample must be valid).
    pub fn forward(
        &self,
        image_tokens: &Tensor,
        actions: &Tensor,
        history_mask: Option<&Tensor>,
    ) -> Result<DynamicsOutput> {
        let c = &self.config;
        let n = c.history_frames;
        let it = check::float_input(
            "image_tokens",
            image_tokens,
            &[
                ("batch", Dim::Any),
                ("history_frames", Dim::Is(n)),
                ("tokens", Dim::Any),
                ("image_dim", Dim::Is(c.image_dim)),
            ],
        )?;
        let a = check::float_input(
            "actions",
            actions,
            &[
                ("batch", Dim::Any),
                ("history_frames", Dim::Is(n)),
                ("action_dim", Dim::Is(c.action_dim)),
            ],
        )?;
        let mut batches = vec![("image_tokens", it[0]), ("actions", a[0])];
        if let Some(m) = history_mask {
            let s = check::float_input(
                "history_mask",
                m,
                &[("batch", Dim::Any), ("history_frames", Dim::Is(n))],
            )?;
            check::binary_mask("history_mask", m)?;
            let empty = m
                .f_sum_dim_intlist(1, false, Kind::Float)?
                .f_eq(0.0)?
                .f_any()?
                .f_int64_value(&[])?;
            if empty != 0 {
                return Err(ModelError::Input {
                    input: "history_mask",
                    message: "every sample needs at least one valid frame".into(),
                });
            }
            batches.push(("history_mask", s[0]));
        }
        check::same_batch(&batches)?;
        Ok(self.forward_unchecked(image_tokens, actions, history_mask))
    }

    /// [`Self::forward`] without the input checks.
    pub fn forward_unchecked(
        &self,
        image_tokens: &Tensor,
        actions: &Tensor,
        history_mask: Option<&Tensor>,
    ) -> DynamicsOutput {
        let s = image_tokens.size();
        let (b, f, n) = (s[0], s[1], s[2]);
        let d = self.config.d_model;
        let te = &self.type_embed.ws;
        let fe = self.frame_embed.ws.unsqueeze(1); // (frames, 1, d)
        let img = image_tokens.apply(&self.image_proj) + &fe + te.get(TYPE_IMAGE); // (b, f, n, d)
        let act = actions.apply(&self.action_proj).unsqueeze(2) + &fe + te.get(TYPE_ACTION); // (b, f, 1, d)
        let mut memory = Tensor::cat(&[img, act], 2).reshape([b, f * (n + 1), d]);
        let mask = history_mask.map(|m| {
            attention_mask(
                &m.gt(0.5)
                    .unsqueeze(2)
                    .expand([b, f, n + 1], false)
                    .reshape([b, -1]),
            )
        });
        for blk in &self.encoder {
            memory = blk.forward(&memory, mask.as_ref());
        }
        let memory = memory.apply(&self.encoder_norm);
        let mut x = self.query_embed.ws.unsqueeze(0).expand([b, -1, -1], false);
        for blk in &self.decoder {
            x = blk.forward(&x, &memory, mask.as_ref());
        }
        let x = x.apply(&self.decoder_norm); // (b, p_max + 1, d)
        let p = self.config.p_max;
        let tokens = x.apply(&self.token_head);
        let queries = x.shallow_clone();
        let presence_logits = x.narrow(1, 0, p).apply(&self.presence_head).select(2, 0); // (b, p)
        let mask = Tensor::cat(
            &[
                presence_logits.gt(0.0).to_kind(Kind::Float),
                Tensor::ones([b, 1], (Kind::Float, x.device())),
            ],
            1,
        );
        DynamicsOutput {
            tokens,
            presence_logits,
            mask,
            queries,
        }
    }

    /// The training loss of `output` against the privileged encoder's tokens
    /// `(batch, p_max + 1, token_dim)` and the privileged mask `(batch, p_max + 1)`;
    /// a scalar.
    pub fn loss(
        &self,
        output: &DynamicsOutput,
        target_tokens: &Tensor,
        target_mask: &Tensor,
    ) -> Result<Tensor> {
        let c = &self.config;
        let rows = c.p_max + 1;
        let b = output.tokens.size()[0];
        check::float_input(
            "target_tokens",
            target_tokens,
            &[
                ("batch", Dim::Is(b)),
                ("p_max+1", Dim::Is(rows)),
                ("token_dim", Dim::Is(c.token_dim)),
            ],
        )?;
        check::float_input(
            "target_mask",
            target_mask,
            &[("batch", Dim::Is(b)), ("p_max+1", Dim::Is(rows))],
        )?;
        check::binary_mask("target_mask", target_mask)?;
        Ok(dynamics_loss(
            c,
            self.permutations.as_ref(),
            output,
            target_tokens,
            target_mask,
        ))
    }
}

/// Every assignment of `p` queries to `p` slots (`perm[i]`: query i's slot),
/// in lexicographic order.
pub fn permutations(p: usize) -> Vec<Vec<usize>> {
    let mut perms: Vec<Vec<usize>> = vec![Vec::new()];
    for _ in 0..p {
        let mut next_perms = Vec::new();
        for perm in &perms {
            for j in (0..p).filter(|j| !perm.contains(j)) {
                let mut next = perm.clone();
                next.push(j);
                next_perms.push(next);
            }
        }
        perms = next_perms;
    }
    perms
}

/// `(p!, p, p)` float one-hot: `[k, i, j] = 1` when assignment k sends query i to slot j
/// (assignments in lexicographic order, [`permutations`]).
pub fn permutation_matrices(p: i64) -> Tensor {
    let perms = permutations(p as usize);
    let p = p as usize;
    let mut data = vec![0f32; perms.len() * p * p];
    for (k, perm) in perms.iter().enumerate() {
        for (i, &j) in perm.iter().enumerate() {
            data[(k * p + i) * p + j] = 1.0;
        }
    }
    Tensor::from_slice(&data).view([perms.len() as i64, p as i64, p as i64])
}

/// The loss (see the module docs); `permutations` from [`permutation_matrices`] for
/// [`Ordering::Matched`] (built on the fly when `None`).
pub fn dynamics_loss(
    config: &DynamicsConfig,
    permutations: Option<&Tensor>,
    output: &DynamicsOutput,
    target_tokens: &Tensor,
    target_mask: &Tensor,
) -> Tensor {
    let p = config.p_max;
    let tokens = &output.tokens;
    let b = tokens.size()[0];
    let gate = (tokens.select(1, p) - target_tokens.select(1, p))
        .square()
        .mean_dim(-1, false, Kind::Float); // (b,)
    let pred = tokens.narrow(1, 0, p);
    let tgt = target_tokens.narrow(1, 0, p);
    let present = target_mask.narrow(1, 0, p); // (b, p)
    let mse = (pred.unsqueeze(2) - tgt.unsqueeze(1))
        .square()
        .mean_dim(-1, false, Kind::Float); // (b, i, j)
    let lg = output.presence_logits.unsqueeze(2).expand([b, p, p], false);
    let pr = present.unsqueeze(1).expand([b, p, p], false);
    let bce = lg.binary_cross_entropy_with_logits::<Tensor>(&pr, None, None, Reduction::None);
    let cost = &pr * mse + bce * config.presence_weight; // (b, query i, slot j)
    let per_sample = match config.ordering {
        Ordering::Canonical => cost
            .diagonal(0, 1, 2)
            .sum_dim_intlist(-1, false, Kind::Float),
        Ordering::Matched => {
            let built;
            let perms = match permutations {
                Some(t) => t,
                None => {
                    built = permutation_matrices(p).to_device(cost.device());
                    &built
                }
            };
            (cost.unsqueeze(1) * perms.unsqueeze(0))
                .sum_dim_intlist([2i64, 3].as_slice(), false, Kind::Float)
                .min_dim(1, false)
                .0
        }
    };
    (gate + per_sample / p as f64).mean(Kind::Float)
}
