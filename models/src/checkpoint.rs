//! Checkpoints: `NAME.safetensors` (the variables, named exactly as the PyTorch
//! reference's state_dict keys) and `NAME.json` beside it:
//!
//! ```json
//! {"format": "visdyn-models/checkpoint", "version": 1, "kind": "policy", "config": {...}}
//! ```
//!
//! Loading reads the JSON (kind and config), builds the model from the config, and
//! copies every variable from the file after checking that it exists, has the same
//! shape and a floating dtype (converted to the variable's), and is finite; tensors in
//! the file that the model lacks are an error too. Every failure names the file and the
//! tensor. Both files are written to a temporary name and renamed into place.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use tch::{nn, Device, Kind, Tensor};

use crate::anticipation::{Anticipation, AnticipationConfig, TokenForecast, TokenForecastConfig};
use crate::config::{
    Dinov2Config, DynamicsConfig, PatchEncoderConfig, PolicyConfig, PrivilegedConfig,
};
use crate::dinov2::Dinov2;
use crate::dynamics::Dynamics;
use crate::error::{CheckpointError, Result};
use crate::patch_encoder::PatchEncoder;
use crate::policy::Policy;
use crate::privileged::PrivilegedEncoder;

pub const FORMAT: &str = "visdyn-models/checkpoint";
pub const VERSION: u32 = 1;

/// A model that can live in a checkpoint.
pub trait Model: Sized {
    /// The `kind` in the JSON.
    const KIND: &'static str;
    type Config: Serialize + DeserializeOwned + Clone;
    /// Builds the model's variables under `p`.
    fn build(p: &nn::Path, config: &Self::Config) -> Result<Self>;
    fn model_config(&self) -> &Self::Config;
    /// Validates a config read from a file.
    fn validate(config: &Self::Config) -> Result<(), crate::error::ConfigError>;
    /// Renames the tensors of a file to the variable names (identity by default).
    fn canonical_names(
        tensors: Vec<(String, Tensor)>,
        _path: &Path,
    ) -> Result<Vec<(String, Tensor)>, CheckpointError> {
        Ok(tensors)
    }
    /// Prefixes of file tensors that are ignored (heads of published checkpoints).
    const IGNORED_PREFIXES: &'static [&'static str] = &[];
}

macro_rules! impl_model {
    ($ty:ty, $kind:literal, $config:ty) => {
        impl Model for $ty {
            const KIND: &'static str = $kind;
            type Config = $config;
            fn build(p: &nn::Path, config: &$config) -> Result<Self> {
                <$ty>::new(p, config)
            }
            fn model_config(&self) -> &$config {
                self.config()
            }
            fn validate(config: &$config) -> Result<(), crate::error::ConfigError> {
                config.validate()
            }
        }
    };
}

impl_model!(PatchEncoder, "patch_encoder", PatchEncoderConfig);
impl_model!(PrivilegedEncoder, "privileged", PrivilegedConfig);
impl_model!(Policy, "policy", PolicyConfig);
impl_model!(Dynamics, "dynamics", DynamicsConfig);
impl_model!(Anticipation, "anticipation", AnticipationConfig);
impl_model!(TokenForecast, "token_forecast", TokenForecastConfig);

impl Model for Dinov2 {
    const KIND: &'static str = "dinov2";
    type Config = Dinov2Config;
    fn build(p: &nn::Path, config: &Dinov2Config) -> Result<Self> {
        Dinov2::new(p, config)
    }
    fn model_config(&self) -> &Dinov2Config {
        self.config()
    }
    fn validate(config: &Dinov2Config) -> Result<(), crate::error::ConfigError> {
        config.validate()
    }
    fn canonical_names(
        tensors: Vec<(String, Tensor)>,
        path: &Path,
    ) -> Result<Vec<(String, Tensor)>, CheckpointError> {
        crate::dinov2::canonical_names(tensors, path)
    }
    const IGNORED_PREFIXES: &'static [&'static str] = crate::dinov2::IGNORED_PREFIXES;
}

/// A model with the var store that owns its variables (for training and saving).
#[derive(Debug)]
pub struct Checkpoint<M> {
    pub vs: nn::VarStore,
    pub model: M,
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct Header<C> {
    format: String,
    version: u32,
    kind: String,
    config: C,
}

#[derive(Deserialize)]
struct HeaderPeek {
    format: Option<String>,
    version: Option<u32>,
    kind: Option<String>,
}

/// (`NAME.safetensors`, `NAME.json`) for `NAME`, `NAME.safetensors` or `NAME.json`.
pub fn paths(path: &Path) -> (PathBuf, PathBuf) {
    (
        path.with_extension("safetensors"),
        path.with_extension("json"),
    )
}

impl<M: Model> Checkpoint<M> {
    /// A freshly initialized model (PyTorch-style default initialization).
    pub fn new(config: &M::Config, device: Device) -> Result<Self> {
        let vs = nn::VarStore::new(device);
        let model = M::build(&vs.root(), config)?;
        Ok(Self { vs, model })
    }

    /// Reads `NAME.json` and `NAME.safetensors` (see the module docs).
    pub fn load(path: &Path, device: Device) -> Result<Self> {
        let (weights, json) = paths(path);
        let config = read_config::<M>(&json)?;
        let vs = nn::VarStore::new(device);
        let model = M::build(&vs.root(), &config)?;
        let tensors = M::canonical_names(read_tensors(&weights)?, &weights)?;
        copy_into(&vs, tensors, &weights, M::IGNORED_PREFIXES)?;
        Ok(Self { vs, model })
    }

    /// A copy of the weights in a var store of its own, on `device` (a
    /// snapshot that flies while the original trains on). The fresh model's
    /// initialization draws from libtorch's generator before the copy
    /// overwrites it.
    pub fn snapshot(&self, device: Device) -> Result<Self> {
        let mut copy = Self::new(self.model.model_config(), device)?;
        copy.vs.copy(&self.vs)?;
        Ok(copy)
    }

    /// Writes `NAME.safetensors` and `NAME.json`.
    pub fn save(&self, path: &Path) -> Result<()> {
        let (weights, json) = paths(path);
        write_tensors(&self.vs, &weights)?;
        let header = Header {
            format: FORMAT.to_string(),
            version: VERSION,
            kind: M::KIND.to_string(),
            config: self.model.model_config().clone(),
        };
        let text = serde_json::to_string_pretty(&header).map_err(|e| CheckpointError::Json {
            path: json.clone(),
            message: e.to_string(),
        })?;
        write_atomic(&json, format!("{text}\n").as_bytes())?;
        Ok(())
    }
}

/// The `kind` a checkpoint's JSON names (`patch_encoder`, `dinov2`, `policy`, ...),
/// after checking its format and version: for loaders that accept several kinds.
pub fn kind_of(path: &Path) -> Result<String, CheckpointError> {
    let (_, json) = paths(path);
    let text = std::fs::read_to_string(&json).map_err(|source| CheckpointError::Io {
        action: "read checkpoint config",
        path: json.clone(),
        source,
    })?;
    let peek: HeaderPeek = serde_json::from_str(&text).map_err(|e| CheckpointError::Json {
        path: json.clone(),
        message: e.to_string(),
    })?;
    let (format, version) = (peek.format.unwrap_or_default(), peek.version.unwrap_or(0));
    if format != FORMAT || version != VERSION {
        return Err(CheckpointError::Format {
            path: json,
            format,
            version,
        });
    }
    Ok(peek.kind.unwrap_or_default())
}

/// Reads and checks the JSON beside a checkpoint.
pub fn read_config<M: Model>(json: &Path) -> Result<M::Config, CheckpointError> {
    let text = std::fs::read_to_string(json).map_err(|source| CheckpointError::Io {
        action: "read checkpoint config",
        path: json.to_path_buf(),
        source,
    })?;
    let bad = |e: serde_json::Error| CheckpointError::Json {
        path: json.to_path_buf(),
        message: e.to_string(),
    };
    let peek: HeaderPeek = serde_json::from_str(&text).map_err(bad)?;
    let (format, version) = (peek.format.unwrap_or_default(), peek.version.unwrap_or(0));
    if format != FORMAT || version != VERSION {
        return Err(CheckpointError::Format {
            path: json.to_path_buf(),
            format,
            version,
        });
    }
    let kind = peek.kind.unwrap_or_default();
    if kind != M::KIND {
        return Err(CheckpointError::WrongKind {
            path: json.to_path_buf(),
            expected: M::KIND,
            got: kind,
        });
    }
    let header: Header<M::Config> = serde_json::from_str(&text).map_err(bad)?;
    M::validate(&header.config).map_err(|source| CheckpointError::Config {
        path: json.to_path_buf(),
        source,
    })?;
    Ok(header.config)
}

/// All tensors of a safetensors file, in file order.
pub fn read_tensors(path: &Path) -> Result<Vec<(String, Tensor)>, CheckpointError> {
    let bytes = std::fs::read(path).map_err(|source| CheckpointError::Io {
        action: "read weights",
        path: path.to_path_buf(),
        source,
    })?;
    let st =
        safetensors::SafeTensors::deserialize(&bytes).map_err(|e| CheckpointError::Corrupt {
            path: path.to_path_buf(),
            message: format!("{e:?}"),
        })?;
    let mut out = Vec::new();
    for (name, view) in st.tensors() {
        let kind = match Kind::try_from(view.dtype()) {
            Ok(k) => k,
            Err(_) => {
                return Err(CheckpointError::Dtype {
                    path: path.to_path_buf(),
                    name,
                    got: format!("{:?}", view.dtype()),
                })
            }
        };
        let shape: Vec<i64> = view.shape().iter().map(|&s| s as i64).collect();
        let t = Tensor::f_from_data_size(view.data(), &shape, kind).map_err(|source| {
            CheckpointError::Torch {
                path: path.to_path_buf(),
                name: name.clone(),
                source,
            }
        })?;
        out.push((name, t));
    }
    Ok(out)
}

fn is_float(kind: Kind) -> bool {
    matches!(
        kind,
        Kind::Float | Kind::Double | Kind::Half | Kind::BFloat16
    )
}

/// Copies `tensors` into the variables of `vs` after the checks of the module docs.
pub fn copy_into(
    vs: &nn::VarStore,
    tensors: Vec<(String, Tensor)>,
    path: &Path,
    ignored_prefixes: &[&str],
) -> Result<(), CheckpointError> {
    let p = || path.to_path_buf();
    let vars = vs.variables();
    let mut file: HashMap<String, Tensor> = tensors.into_iter().collect();
    let mut unexpected: Vec<String> = file
        .keys()
        .filter(|k| {
            !vars.contains_key(*k) && !ignored_prefixes.iter().any(|pre| k.starts_with(pre))
        })
        .cloned()
        .collect();
    unexpected.sort();
    let mut names: Vec<&String> = vars.keys().collect();
    names.sort();
    let mut checked = Vec::with_capacity(names.len());
    for name in names {
        let var = &vars[name];
        let Some(src) = file.remove(name) else {
            return Err(CheckpointError::MissingTensor {
                path: p(),
                name: name.clone(),
                expected: var.size(),
            });
        };
        if src.size() != var.size() {
            return Err(CheckpointError::ShapeMismatch {
                path: p(),
                name: name.clone(),
                expected: var.size(),
                got: src.size(),
            });
        }
        if !is_float(src.kind()) {
            return Err(CheckpointError::Dtype {
                path: p(),
                name: name.clone(),
                got: format!("{:?}", src.kind()),
            });
        }
        let torch = |source| CheckpointError::Torch {
            path: p(),
            name: name.clone(),
            source,
        };
        let src = src
            .f_to_kind(var.kind())
            .map_err(torch)?
            .f_to_device(var.device())
            .map_err(torch)?;
        let finite = src
            .f_isfinite()
            .and_then(|t| t.f_all())
            .and_then(|t| t.f_int64_value(&[]))
            .map_err(torch)?;
        if finite == 0 {
            return Err(CheckpointError::NonFinite {
                path: p(),
                name: name.clone(),
            });
        }
        checked.push((name, src));
    }
    if !unexpected.is_empty() {
        unexpected.truncate(8);
        return Err(CheckpointError::UnexpectedTensors {
            path: p(),
            names: unexpected,
        });
    }
    tch::no_grad(|| {
        for (name, src) in checked {
            let mut var = vars[name].shallow_clone();
            var.f_copy_(&src).map_err(|source| CheckpointError::Torch {
                path: p(),
                name: name.clone(),
                source,
            })?;
        }
        Ok(())
    })
}

fn write_tensors(vs: &nn::VarStore, path: &Path) -> Result<(), CheckpointError> {
    let mut named: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .map(|(k, v)| (k, v.detach().contiguous()))
        .collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    let tmp = tmp_path(path);
    Tensor::write_safetensors(&named, &tmp).map_err(|e| CheckpointError::Io {
        action: "write weights",
        path: tmp.clone(),
        source: std::io::Error::other(e.to_string()),
    })?;
    std::fs::rename(&tmp, path).map_err(|source| CheckpointError::Io {
        action: "rename weights into place",
        path: path.to_path_buf(),
        source,
    })
}

fn tmp_path(path: &Path) -> PathBuf {
    let mut name = path
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(".tmp");
    path.with_file_name(name)
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let tmp = tmp_path(path);
    std::fs::write(&tmp, bytes).map_err(|source| CheckpointError::Io {
        action: "write",
        path: tmp.clone(),
        source,
    })?;
    std::fs::rename(&tmp, path).map_err(|source| CheckpointError::Io {
        action: "rename into place",
        path: path.to_path_buf(),
        source,
    })
}
