//! The privileged encoder: one MLP shared by every row of the privileged observation
//! (P_max projectile rows, nearest first, then the target gate), each row -> a token.
//!
//! The simulator's row layout is documented on [`PrivilegedConfig`]; absent projectile
//! rows are zeros with mask 0: their tokens are computed but masked out of the policy's
//! attention. PyTorch reference: `PrivilegedEncoder` in models/parity/gen_parity.py.

use tch::{nn, Tensor};

use crate::check::{self, Dim};
use crate::config::PrivilegedConfig;
use crate::error::Result;
use crate::layers::Mlp;

#[derive(Debug)]
pub struct PrivilegedEncoder {
    config: PrivilegedConfig,
    mlp: Mlp,
}

impl PrivilegedEncoder {
    /// Variables under `p`: `mlp.fc1.{weight,bias}`, `mlp.fc2.{weight,bias}`.
    pub fn new(p: &nn::Path, config: &PrivilegedConfig) -> Result<Self> {
        config.validate()?;
        let mlp = Mlp::new(
            p / "mlp",
            config.row_features,
            config.hidden,
            config.token_dim,
        );
        Ok(Self {
            config: config.clone(),
            mlp,
        })
    }

    pub fn config(&self) -> &PrivilegedConfig {
        &self.config
    }

    /// features `(batch, p_max + 1, row_features)`, mask `(batch, p_max + 1)` (1 = present)
    /// -> tokens `(batch, p_max + 1, token_dim)`. The mask is only checked here; the policy
    /// applies it.
    pub fn forward(&self, features: &Tensor, mask: &Tensor) -> Result<Tensor> {
        self.check(features, mask)?;
        Ok(self.forward_unchecked(features))
    }

    pub(crate) fn check(&self, features: &Tensor, mask: &Tensor) -> Result<i64> {
        let c = &self.config;
        let f = check::float_input(
            "features",
            features,
            &[
                ("batch", Dim::Any),
                ("p_max+1", Dim::Is(c.rows())),
                ("row_features", Dim::Is(c.row_features)),
            ],
        )?;
        let m = check::float_input(
            "mask",
            mask,
            &[("batch", Dim::Any), ("p_max+1", Dim::Is(c.rows()))],
        )?;
        check::binary_mask("mask", mask)?;
        check::same_batch(&[("features", f[0]), ("mask", m[0])])
    }

    /// [`Self::forward`] without the checks.
    pub fn forward_unchecked(&self, features: &Tensor) -> Tensor {
        self.mlp.forward(features)
    }
}
