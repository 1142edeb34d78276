//! The agent: vision encoder + policy, the frame representation stored in the
//! rollout buffer, and the per-env frame history (B2).
//!
//! Frames are stored as the encoder needs them: raw rgb8 `(h, w, 3)` for the
//! trainable patch encoder (it is trained, so it must see the images in every
//! minibatch), patch tokens `(tokens, dim)` when the encoder is frozen
//! (DINOv2, or the patch encoder under `model.freeze = ["encoder"]`): its
//! features are computed once per frame, never again in the update.

use tch::{Device, Kind, Tensor};
use visdyn_models::{
    images_from_hwc_u8, Checkpoint, Dinov2, ObjectTokens, PatchEncoder, Policy, PolicyConfig,
    PolicyInput, PolicyOutput,
};

use crate::config::TrainConfig;

pub enum Encoder {
    /// Trainable patch encoder (its own var store).
    Patch(Checkpoint<PatchEncoder>),
    /// A frozen ViT through DINOv2's interface: the published weights or the
    /// encoder pretrained here (`train encoder`); saved with the agent.
    Dinov2(Checkpoint<Dinov2>),
    /// B3: no image.
    None,
}

pub struct Agent {
    pub policy: Checkpoint<Policy>,
    pub encoder: Encoder,
    pub frames: i64,
    /// The patch encoder is frozen (`model.freeze`): frames are stored as its
    /// tokens, computed once.
    pub cache_tokens: bool,
}

/// The frames an input holds: `(batch, frames, ...frame rep)`.
impl Agent {
    pub fn new(cfg: &TrainConfig, device: Device) -> anyhow::Result<Self> {
        let pc: PolicyConfig = cfg.policy_config();
        let frames = pc.image_frames();
        let encoder = if frames == 0 {
            Encoder::None
        } else if let Some(w) = &cfg.model.dinov2_weights {
            let (vs, model) = Dinov2::load(w, &cfg.dinov2_config(), device)?;
            Encoder::Dinov2(Checkpoint { vs, model })
        } else {
            Encoder::Patch(Checkpoint::<PatchEncoder>::new(
                &cfg.patch_config(),
                device,
            )?)
        };
        let policy = Checkpoint::<Policy>::new(&pc, device)?;
        // CleanRL's layer_init(std=0.01) for the actor head: a near-zero initial mean,
        // so the first (full-size) Adam steps do not swing the policy.
        tch::no_grad(|| {
            let vars = policy.vs.variables();
            for name in ["actor_mean.weight", "actor_mean.bias"] {
                if let Some(t) = vars.get(name) {
                    let mut t = t.shallow_clone();
                    let _ = t.g_mul_scalar_(0.01);
                }
            }
        });
        let cache_tokens =
            matches!(encoder, Encoder::Patch(_)) && cfg.model.freeze.iter().any(|p| p == "encoder");
        Ok(Self {
            policy,
            encoder,
            frames,
            cache_tokens,
        })
    }

    /// The parameters the optimizer trains: [`Self::named_parameters`] less the
    /// parts `model.freeze` names (`encoder`: `encoder/...`; `privileged`:
    /// `policy/privileged...`), which are set not to require gradients.
    pub fn trained_parameters(&self, freeze: &[String]) -> Vec<(String, Tensor)> {
        let frozen = |name: &str| {
            freeze.iter().any(|part| match part.as_str() {
                "encoder" => name.starts_with("encoder/"),
                "privileged" => name.starts_with("policy/privileged."),
                _ => false,
            })
        };
        let (kept, trained): (Vec<_>, Vec<_>) = self
            .named_parameters()
            .into_iter()
            .partition(|(name, _)| frozen(name));
        for (_, t) in &kept {
            let _ = t.shallow_clone().set_requires_grad(false);
        }
        trained
    }

    /// `src`'s weights (an agent of the same config) copied into this one:
    /// the policy, and the patch encoder where it has one (a frozen DINOv2 is
    /// the same in both).
    pub fn copy_weights_from(&self, src: &Agent) {
        fn copy(dst: &tch::nn::VarStore, src: &tch::nn::VarStore) {
            let from = src.variables();
            for (name, mut t) in dst.variables() {
                t.copy_(&from[&name]);
            }
        }
        tch::no_grad(|| {
            copy(&self.policy.vs, &src.policy.vs);
            if let (Encoder::Patch(d), Encoder::Patch(s)) = (&self.encoder, &src.encoder) {
                copy(&d.vs, &s.vs);
            }
        });
    }

    /// Named trainable parameters, sorted by name (`policy/...`, `encoder/...`).
    pub fn named_parameters(&self) -> Vec<(String, Tensor)> {
        let mut out: Vec<(String, Tensor)> = self
            .policy
            .vs
            .variables()
            .into_iter()
            .map(|(k, v)| (format!("policy/{k}"), v))
            .collect();
        if let Encoder::Patch(e) = &self.encoder {
            out.extend(
                e.vs.variables()
                    .into_iter()
                    .map(|(k, v)| (format!("encoder/{k}"), v)),
            );
        }
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    }

    /// rgb8 `(n, h, w, 3)` -> the stored frame: the same bytes (trained patch
    /// encoder) or the frozen encoder's tokens; `None` for B3.
    pub fn frame_rep(&self, images: &Tensor) -> Option<Tensor> {
        match &self.encoder {
            Encoder::None => None,
            Encoder::Patch(e) if self.cache_tokens => Some(tch::no_grad(|| {
                let x = images.permute([0, 3, 1, 2]).to_kind(Kind::Float) / 255.0;
                e.model.forward_unchecked(&x)
            })),
            Encoder::Patch(_) => Some(images.shallow_clone()),
            Encoder::Dinov2(e) => Some(tch::no_grad(|| {
                let x = images_from_hwc_u8(images).expect("rgb8 images");
                e.model.patch_tokens(&x).expect("dinov2 tokens")
            })),
        }
    }

    /// `(batch, frames, ...rep)` -> image tokens `(batch, frames, tokens, dim)`.
    pub fn image_tokens(&self, hist: &Tensor) -> Tensor {
        match &self.encoder {
            Encoder::Patch(e) if !self.cache_tokens => {
                let s = hist.size(); // (b, f, h, w, 3)
                let flat = hist.reshape([s[0] * s[1], s[2], s[3], s[4]]);
                let x = flat.permute([0, 3, 1, 2]).to_kind(Kind::Float) / 255.0;
                let t = e.model.forward_unchecked(&x); // (b*f, tokens, dim)
                let ts = t.size();
                t.reshape([s[0], s[1], ts[1], ts[2]])
            }
            _ => hist.shallow_clone(),
        }
    }

    /// One forward pass (gradients on unless the caller uses `tch::no_grad`).
    pub fn forward(
        &self,
        hist: Option<&Tensor>,
        privileged: &Tensor,
        mask: &Tensor,
        prev_action: &Tensor,
    ) -> PolicyOutput {
        self.forward_with_token_noise(hist, privileged, mask, prev_action, 0.0, None)
    }

    /// A forward pass on predicted object tokens `(batch, rows, d)` and their
    /// presence `(batch, rows)` (a dynamics module's estimate) instead of the
    /// privileged rows.
    pub fn forward_predicted(
        &self,
        hist: Option<&Tensor>,
        tokens: &Tensor,
        presence: &Tensor,
        prev_action: &Tensor,
        futures: Option<&Tensor>,
    ) -> PolicyOutput {
        let img = hist.map(|h| self.image_tokens(h));
        let input = PolicyInput {
            prev_action,
            image_tokens: img.as_ref(),
            objects: Some(ObjectTokens::Predicted {
                tokens,
                mask: presence,
            }),
            futures,
        };
        self.policy.model.forward_readout(&input)
    }

    /// [`Self::forward`] with `imitation.token_noise`: the privileged MLP's object
    /// tokens get [`noisy_object_tokens_with`] before the policy reads them (the
    /// MLP still learns through them). The standard-normal draws come from
    /// `process` when given (one draw per call, per env: noise correlated over a
    /// rollout's steps, `imitation.token_noise_corr`), else one independent
    /// `randn_like`, which is what a `process` with `rho` 0 draws too. `noise` 0 is
    /// exactly [`Self::forward`] and draws nothing from libtorch's generator.
    pub fn forward_with_token_noise(
        &self,
        hist: Option<&Tensor>,
        privileged: &Tensor,
        mask: &Tensor,
        prev_action: &Tensor,
        noise: f64,
        process: Option<&mut NoiseProcess>,
    ) -> PolicyOutput {
        let img = hist.map(|h| self.image_tokens(h));
        let rows = mask.size()[1];
        let features = privileged.reshape([-1, rows, 9]);
        let uses_objects = self.policy.model.config().uses_objects();
        let noisy = match self.policy.model.privileged_encoder() {
            Some(enc) if uses_objects && noise > 0.0 => {
                let tokens = enc.forward_unchecked(&features);
                let z = match process {
                    Some(p) => p.draw(&tokens),
                    None => tokens.randn_like(),
                };
                Some(noisy_object_tokens_with(&tokens, noise, &z))
            }
            _ => None,
        };
        let objects = match &noisy {
            Some(tokens) => ObjectTokens::Predicted { tokens, mask },
            None => ObjectTokens::Privileged {
                features: &features,
                mask,
            },
        };
        // noisy tokens stand in for a module's; their future tokens stay the
        // rows' own extrapolation (what the policy makes of clean rows)
        let futures = noisy
            .as_ref()
            .and_then(|_| self.policy.model.privileged_futures(&features));
        let input = PolicyInput {
            prev_action,
            image_tokens: img.as_ref(),
            objects: uses_objects.then_some(objects),
            futures: futures.as_ref(),
        };
        self.policy.model.forward_readout(&input)
    }
}

/// Object tokens `(batch, rows, d)` plus Gaussian noise of `noise` times each
/// token's own RMS over its `d` features (the scale detached: the MLP cannot
/// outgrow the noise by scaling its tokens up, and its gradient is the clean
/// one). Drawn from libtorch's generator, which the trainer seeds per
/// iteration, so runs and resumes repeat.
pub fn noisy_object_tokens(tokens: &Tensor, noise: f64) -> Tensor {
    noisy_object_tokens_with(tokens, noise, &tokens.randn_like())
}

/// [`noisy_object_tokens`] with the standard-normal draw `z` (`tokens`' shape) given.
pub fn noisy_object_tokens_with(tokens: &Tensor, noise: f64, z: &Tensor) -> Tensor {
    let rms = tokens
        .detach()
        .square()
        .mean_dim([-1i64].as_slice(), true, Kind::Float)
        .sqrt();
    tokens + rms * noise * z
}

/// Standard-normal draws correlated over a rollout's steps, per env: the AR(1)
/// process `z_t = rho z_(t-1) + sqrt(1 - rho^2) e_t` (stationary: every `z_t`
/// is N(0, 1), as an independent draw is, so only the correlation changes;
/// `rho` per env step, 30 Hz: 0.97 decorrelates in about 1 s). An env whose
/// episode ended ([`Self::restart`]) and the first draw start from an
/// independent draw. Draws come from libtorch's generator, one `randn_like` per
/// call, so a seeded iteration repeats; with `rho` 0 it is one independent draw
/// per call.
#[derive(Debug)]
pub struct NoiseProcess {
    pub rho: f64,
    z: Option<Tensor>,
    restart: Vec<bool>,
}

impl NoiseProcess {
    pub fn new(rho: f64) -> Self {
        assert!((0.0..1.0).contains(&rho), "rho in [0, 1), got {rho}");
        Self {
            rho,
            z: None,
            restart: Vec::new(),
        }
    }

    /// Envs whose episode ended this step (`ended[i]`) start their next draw afresh.
    pub fn restart(&mut self, ended: &[bool]) {
        if self.restart.len() < ended.len() {
            self.restart.resize(ended.len(), false);
        }
        for (r, &e) in self.restart.iter_mut().zip(ended) {
            *r |= e;
        }
    }

    /// The next draw, `like`'s shape `(n, ...)`.
    pub fn draw(&mut self, like: &Tensor) -> Tensor {
        let e = like.randn_like();
        let z = match self.z.take() {
            Some(prev) if self.rho > 0.0 && prev.size() == like.size() => {
                let cont = prev * self.rho + &e * (1.0 - self.rho * self.rho).sqrt();
                let n = like.size()[0] as usize;
                let flags: Vec<bool> = (0..n)
                    .map(|i| self.restart.get(i).copied().unwrap_or(false))
                    .collect();
                if flags.iter().any(|&f| f) {
                    let mut shape = vec![1i64; like.dim()];
                    shape[0] = n as i64;
                    let fresh = Tensor::from_slice(&flags)
                        .to_device(like.device())
                        .view(shape.as_slice());
                    e.where_self(&fresh, &cont)
                } else {
                    cont
                }
            }
            _ => e,
        };
        self.restart.iter_mut().for_each(|r| *r = false);
        self.z = Some(z.shallow_clone());
        z
    }
}

/// Per-env history of the last `frames` frame reps, oldest first; an episode's
/// first frame fills the whole history.
pub struct FrameHistory {
    pub frames: i64,
    /// `(n, frames, ...rep)`
    pub hist: Option<Tensor>,
}

impl FrameHistory {
    pub fn new(frames: i64) -> Self {
        Self { frames, hist: None }
    }

    /// Starts every env's history at `rep` `(n, ...)`.
    pub fn reset_all(&mut self, rep: Option<&Tensor>) {
        self.hist = rep.map(|r| {
            let mut shape = r.size();
            shape.insert(1, self.frames);
            r.unsqueeze(1).expand(&shape, false).contiguous()
        });
    }

    /// The history with `rep` appended (not stored).
    pub fn peek_push(&self, rep: Option<&Tensor>) -> Option<Tensor> {
        match (&self.hist, rep) {
            (Some(h), Some(r)) => {
                let n = self.frames;
                Some(Tensor::cat(&[h.narrow(1, 1, n - 1), r.unsqueeze(1)], 1))
            }
            _ => None,
        }
    }

    /// Appends `rep`; envs with `fresh[i]` (a new episode) restart at it.
    pub fn push(&mut self, rep: Option<&Tensor>, fresh: &[bool]) {
        let Some(pushed) = self.peek_push(rep) else {
            return;
        };
        let r = rep.unwrap();
        if fresh.iter().any(|&f| f) {
            let mut shape = r.size();
            shape.insert(1, self.frames);
            let filled = r.unsqueeze(1).expand(&shape, false);
            let m: Vec<bool> = fresh.to_vec();
            let mut mshape = vec![1i64; shape.len()];
            mshape[0] = m.len() as i64;
            let mask = Tensor::from_slice(&m).reshape(&mshape);
            self.hist = Some(filled.where_self(&mask, &pushed).contiguous());
        } else {
            self.hist = Some(pushed);
        }
    }

    /// Env i's history restarted from a sequence of reps (restore after a replay).
    pub fn set_row(&mut self, i: i64, reps: &[Tensor]) {
        let Some(h) = &self.hist else { return };
        let first = &reps[0];
        let mut row: Vec<Tensor> = (0..self.frames).map(|_| first.shallow_clone()).collect();
        for r in &reps[1..] {
            row.rotate_left(1);
            *row.last_mut().unwrap() = r.shallow_clone();
        }
        let row = Tensor::cat(&row, 0); // (frames, ...)
        h.get(i).copy_(&row);
    }
}
