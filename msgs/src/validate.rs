//! Structural and semantic validation errors.

/// A decoded message whose content is not valid for its type.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("invalid {type_name}.{field}: {reason}")]
pub struct ValidationError {
    /// The ROS type name of the message holding the field.
    pub type_name: &'static str,
    /// The field that is wrong.
    pub field: &'static str,
    /// What is wrong with it, for people.
    pub reason: String,
}

impl ValidationError {
    pub(crate) fn new(type_name: &'static str, field: &'static str, reason: String) -> Self {
        Self {
            type_name,
            field,
            reason,
        }
    }
}

/// A bounded sequence or string (`T[<=N]`, `string<=N`) is within its bound.
pub(crate) fn check_max_len(
    type_name: &'static str,
    field: &'static str,
    len: usize,
    max: usize,
) -> Result<(), ValidationError> {
    if len > max {
        return Err(ValidationError::new(
            type_name,
            field,
            format!("length {len} exceeds the bound {max} of the .msg file"),
        ));
    }
    Ok(())
}
