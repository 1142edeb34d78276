//! Checks of tensors at the public boundary: shape, dtype, finiteness, ranges.

use tch::{Kind, Tensor};

use crate::error::{ModelError, Result};

/// One expected dimension: an exact size or any size.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Dim {
    Is(i64),
    Any,
}

fn describe(dims: &[(&str, Dim)]) -> String {
    let parts: Vec<String> = dims
        .iter()
        .map(|(name, d)| match d {
            Dim::Is(n) => format!("{name}={n}"),
            Dim::Any => name.to_string(),
        })
        .collect();
    format!("({})", parts.join(", "))
}

/// `t` has `dims.len()` dimensions matching `dims`, dtype float32 and only finite
/// values; returns its sizes.
pub(crate) fn float_input(
    input: &'static str,
    t: &Tensor,
    dims: &[(&str, Dim)],
) -> Result<Vec<i64>> {
    let got = t.size();
    let ok = got.len() == dims.len()
        && got.iter().zip(dims).all(|(g, (_, d))| match d {
            Dim::Is(n) => g == n,
            Dim::Any => *g > 0,
        });
    if !ok {
        return Err(ModelError::Shape {
            input,
            expected: describe(dims),
            got,
        });
    }
    if t.kind() != Kind::Float {
        let hint = if t.kind() == Kind::Uint8 {
            " (images are float32 in [0, 1]: convert rgb8 with visdyn_models::images_from_rgb8 \
             or images_from_hwc_u8)"
        } else {
            ""
        };
        return Err(ModelError::Dtype {
            input,
            expected: Kind::Float,
            got: t.kind(),
            hint,
        });
    }
    let (min, max) = min_max(t)?;
    if !(min.is_finite() && max.is_finite()) {
        return Err(ModelError::NonFinite { input });
    }
    Ok(got)
}

/// (min, max) of `t` in one pass; NaN propagates into both.
pub(crate) fn min_max(t: &Tensor) -> Result<(f64, f64)> {
    let (min, max) = t.f_aminmax(None, false)?;
    Ok((min.f_double_value(&[])?, max.f_double_value(&[])?))
}

/// Values of `t` lie in `[lo, hi]`.
pub(crate) fn in_range(
    input: &'static str,
    t: &Tensor,
    lo: f64,
    hi: f64,
    hint: &str,
) -> Result<()> {
    let (min, max) = min_max(t)?;
    if min < lo || max > hi {
        return Err(ModelError::Input {
            input,
            message: format!("values must lie in [{lo}, {hi}], got [{min}, {max}]{hint}"),
        });
    }
    Ok(())
}

/// A presence mask: values are exactly 0 or 1.
pub(crate) fn binary_mask(input: &'static str, t: &Tensor) -> Result<()> {
    let ok = t
        .f_eq(0.0)?
        .f_logical_or(&t.f_eq(1.0)?)?
        .f_all()?
        .f_int64_value(&[])?
        != 0;
    if !ok {
        return Err(ModelError::Input {
            input,
            message: "values must be 0 (absent) or 1 (present)".into(),
        });
    }
    Ok(())
}

/// The batch sizes of several inputs agree.
pub(crate) fn same_batch(inputs: &[(&'static str, i64)]) -> Result<i64> {
    let (first, b) = inputs[0];
    for &(name, other) in &inputs[1..] {
        if other != b {
            return Err(ModelError::Input {
                input: name,
                message: format!("batch size {other} differs from `{first}` ({b})"),
            });
        }
    }
    Ok(b)
}
