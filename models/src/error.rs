//! Error types of the crate (thiserror, structured fields).

use std::path::PathBuf;

use tch::{Kind, TchError};

/// A configuration value that is out of range or inconsistent.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid config: `{field}` {message}")]
pub struct ConfigError {
    /// Dotted path of the offending field, e.g. `policy.num_heads`.
    pub field: String,
    pub message: String,
}

impl ConfigError {
    pub(crate) fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            message: message.into(),
        }
    }
}

/// Errors of model construction and forward passes (bad inputs are checked at the
/// public boundary and reported here, never as a libtorch panic).
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("input `{input}`: expected shape {expected}, got {got:?}")]
    Shape {
        input: &'static str,
        expected: String,
        got: Vec<i64>,
    },
    #[error("input `{input}`: expected dtype {expected:?}, got {got:?}{hint}")]
    Dtype {
        input: &'static str,
        expected: Kind,
        got: Kind,
        hint: &'static str,
    },
    #[error("input `{input}` contains NaN or infinite values")]
    NonFinite { input: &'static str },
    #[error("input `{input}`: {message}")]
    Input {
        input: &'static str,
        message: String,
    },
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("libtorch: {0}")]
    Torch(#[from] TchError),
}

/// Errors of reading and writing checkpoints (safetensors + JSON config).
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("cannot {action} {}: {source}", path.display())]
    Io {
        action: &'static str,
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{} is not a valid safetensors file (truncated or corrupt?): {message}", path.display())]
    Corrupt { path: PathBuf, message: String },
    #[error("{}: bad checkpoint config: {message}", path.display())]
    Json { path: PathBuf, message: String },
    #[error(
        "{}: format `{format}` version {version}, expected `{}` version {}",
        path.display(), crate::checkpoint::FORMAT, crate::checkpoint::VERSION
    )]
    Format {
        path: PathBuf,
        format: String,
        version: u32,
    },
    #[error("{}: the checkpoint holds a `{got}` model, expected a `{expected}` model", path.display())]
    WrongKind {
        path: PathBuf,
        expected: &'static str,
        got: String,
    },
    #[error("{}: config: {source}", path.display())]
    Config { path: PathBuf, source: ConfigError },
    #[error(
        "{}: tensor `{name}` is missing (the model expects shape {expected:?}; a checkpoint for \
         another architecture or configuration?)",
        path.display()
    )]
    MissingTensor {
        path: PathBuf,
        name: String,
        expected: Vec<i64>,
    },
    #[error(
        "{}: tensor `{name}` has shape {got:?}, the model expects {expected:?} (a checkpoint for \
         another configuration?)",
        path.display()
    )]
    ShapeMismatch {
        path: PathBuf,
        name: String,
        expected: Vec<i64>,
        got: Vec<i64>,
    },
    #[error("{}: tensor `{name}` has dtype {got}, expected a floating-point type", path.display())]
    Dtype {
        path: PathBuf,
        name: String,
        got: String,
    },
    #[error(
        "{}: {} tensor(s) the model does not have, e.g. {names:?} (a checkpoint for another \
         architecture?)",
        path.display(), names.len()
    )]
    UnexpectedTensors { path: PathBuf, names: Vec<String> },
    #[error("{}: tensor `{name}` contains NaN or infinite values", path.display())]
    NonFinite { path: PathBuf, name: String },
    #[error("{}: tensor `{name}`: {source}", path.display())]
    Torch {
        path: PathBuf,
        name: String,
        source: TchError,
    },
}

pub type Result<T, E = ModelError> = std::result::Result<T, E>;
