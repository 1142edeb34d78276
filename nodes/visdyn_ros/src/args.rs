//! ROS 2 command-line arguments, as `ros2 run` and `ros2 launch` pass them:
//!
//! ```text
//! node [app args] --ros-args -p name:=value --params-file f.yaml
//!                            -r from:=to -r __node:=name -r __ns:=/ns
//!                            --log-level debug [--]  [more app args]
//! ```
//!
//! [`RosArgs::split`] separates the ROS arguments from the application's
//! (which go to clap). Parameter values are YAML scalars or lists, as in
//! `ros2 param set`; a params file is the usual
//! `node_name: {ros__parameters: {...}}` YAML (`/**` matches every node).
//! Command-line `-p` overrides the file.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// A parameter value (the ROS 2 parameter types).
#[derive(Debug, Clone, PartialEq)]
pub enum ParamValue {
    /// `bool`
    Bool(bool),
    /// `integer` (int64)
    Integer(i64),
    /// `double`
    Double(f64),
    /// `string`
    String(String),
    /// `bool[]`, `integer[]`, `double[]`, `string[]` (kept as a list of values)
    Array(Vec<ParamValue>),
}

impl ParamValue {
    /// Parses a YAML scalar or flow list (`1`, `1.5`, `true`, `abc`, `[1, 2]`).
    pub fn parse(text: &str) -> Result<Self, ArgsError> {
        let yaml: serde_yaml::Value =
            serde_yaml::from_str(text).map_err(|e| ArgsError::BadValue {
                value: text.to_string(),
                reason: e.to_string(),
            })?;
        Self::from_yaml(&yaml).ok_or_else(|| ArgsError::BadValue {
            value: text.to_string(),
            reason: "not a bool, integer, double, string or list of them".into(),
        })
    }

    fn from_yaml(v: &serde_yaml::Value) -> Option<Self> {
        use serde_yaml::Value as Y;
        Some(match v {
            Y::Bool(b) => Self::Bool(*b),
            Y::Number(n) if n.is_i64() => Self::Integer(n.as_i64()?),
            Y::Number(n) => Self::Double(n.as_f64()?),
            Y::String(s) => Self::String(s.clone()),
            Y::Null => Self::String(String::new()),
            Y::Sequence(items) => Self::Array(
                items
                    .iter()
                    .map(Self::from_yaml)
                    .collect::<Option<Vec<_>>>()?,
            ),
            _ => return None,
        })
    }

    fn type_name(&self) -> &'static str {
        match self {
            Self::Bool(_) => "bool",
            Self::Integer(_) => "integer",
            Self::Double(_) => "double",
            Self::String(_) => "string",
            Self::Array(_) => "array",
        }
    }
}

/// Converts a parameter into a Rust value.
pub trait FromParam: Sized {
    /// The ROS type name, for messages.
    const EXPECTED: &'static str;
    /// The value, or `None` when it has another type.
    fn from_param(v: &ParamValue) -> Option<Self>;
}

impl FromParam for bool {
    const EXPECTED: &'static str = "bool";
    fn from_param(v: &ParamValue) -> Option<Self> {
        match v {
            ParamValue::Bool(b) => Some(*b),
            _ => None,
        }
    }
}

impl FromParam for i64 {
    const EXPECTED: &'static str = "integer";
    fn from_param(v: &ParamValue) -> Option<Self> {
        match v {
            ParamValue::Integer(i) => Some(*i),
            _ => None,
        }
    }
}

impl FromParam for u64 {
    const EXPECTED: &'static str = "non-negative integer";
    fn from_param(v: &ParamValue) -> Option<Self> {
        match v {
            ParamValue::Integer(i) => u64::try_from(*i).ok(),
            _ => None,
        }
    }
}

impl FromParam for f64 {
    const EXPECTED: &'static str = "double";
    fn from_param(v: &ParamValue) -> Option<Self> {
        match v {
            ParamValue::Double(d) => Some(*d),
            // ROS is strict here; accepting `-p rate:=30` for a double is kinder.
            ParamValue::Integer(i) => Some(*i as f64),
            _ => None,
        }
    }
}

impl FromParam for String {
    const EXPECTED: &'static str = "string";
    fn from_param(v: &ParamValue) -> Option<Self> {
        match v {
            ParamValue::String(s) => Some(s.clone()),
            _ => None,
        }
    }
}

/// Bad ROS arguments.
#[derive(Debug, thiserror::Error)]
pub enum ArgsError {
    /// An option that needs a value came last.
    #[error("--ros-args: {option} needs a value")]
    MissingValue {
        /// The option.
        option: String,
    },
    /// A `-p` or `-r` argument without `:=`.
    #[error("--ros-args: {option} {text:?} is not of the form name:=value")]
    NotAssignment {
        /// The option.
        option: &'static str,
        /// Its argument.
        text: String,
    },
    /// An option visdyn's nodes do not know.
    #[error("--ros-args: unknown option {option:?}")]
    UnknownOption {
        /// The option.
        option: String,
    },
    /// A value that is not valid YAML.
    #[error("parameter value {value:?}: {reason}")]
    BadValue {
        /// The text.
        value: String,
        /// Why.
        reason: String,
    },
    /// A params file that cannot be read or parsed.
    #[error("params file {path}: {reason}")]
    ParamsFile {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// A parameter of the wrong type.
    #[error("parameter {name}: expected {expected}, got {got} ({value:?})")]
    WrongType {
        /// The parameter.
        name: String,
        /// The type the node needs.
        expected: &'static str,
        /// The type given.
        got: &'static str,
        /// The value given.
        value: ParamValue,
    },
    /// Parameters the node does not declare.
    #[error("unknown parameters for node {node}: {names:?} (known: {known:?})")]
    UnknownParameters {
        /// The node.
        node: String,
        /// The unknown names.
        names: Vec<String>,
        /// The names the node declares.
        known: Vec<String>,
    },
}

/// The ROS part of a node's command line.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RosArgs {
    /// Parameters: params files first, then `-p` (later wins).
    pub params: BTreeMap<String, ParamValue>,
    /// Topic remaps `from -> to`, in order.
    pub remaps: Vec<(String, String)>,
    /// `-r __node:=name`.
    pub node_name: Option<String>,
    /// `-r __ns:=/ns`.
    pub namespace: Option<String>,
    /// `--log-level`.
    pub log_level: Option<String>,
    /// Params files, in order (applied when the node name is known).
    pub params_files: Vec<PathBuf>,
    cli_params: BTreeMap<String, ParamValue>,
}

impl RosArgs {
    /// Splits `argv` (without the program name) into the application's
    /// arguments and the ROS arguments.
    pub fn split(
        argv: impl IntoIterator<Item = String>,
    ) -> Result<(Vec<String>, RosArgs), ArgsError> {
        let mut app = Vec::new();
        let mut ros = RosArgs::default();
        let mut it = argv.into_iter();
        let mut in_ros = false;
        while let Some(arg) = it.next() {
            if !in_ros {
                if arg == "--ros-args" {
                    in_ros = true;
                } else {
                    app.push(arg);
                }
                continue;
            }
            let mut value_of = |option: &str| {
                it.next().ok_or_else(|| ArgsError::MissingValue {
                    option: option.to_string(),
                })
            };
            match arg.as_str() {
                "--" => in_ros = false,
                "--ros-args" => {}
                "-p" | "--param" => {
                    let text = value_of(&arg)?;
                    let (name, value) = assignment("-p", &text)?;
                    ros.cli_params
                        .insert(name.to_string(), ParamValue::parse(value)?);
                }
                "-r" | "--remap" => {
                    let text = value_of(&arg)?;
                    let (from, to) = assignment("-r", &text)?;
                    match from {
                        "__node" | "__name" => ros.node_name = Some(to.to_string()),
                        "__ns" => ros.namespace = Some(to.to_string()),
                        _ => ros.remaps.push((from.to_string(), to.to_string())),
                    }
                }
                "--params-file" => ros.params_files.push(PathBuf::from(value_of(&arg)?)),
                "--log-level" => ros.log_level = Some(value_of(&arg)?),
                "-e" | "--enclave" => {
                    value_of(&arg)?; // security enclaves: accepted and ignored
                }
                "--disable-rosout-logs"
                | "--disable-stdout-logs"
                | "--enable-rosout-logs"
                | "--enable-stdout-logs"
                | "--disable-external-lib-logs" => {}
                other => {
                    return Err(ArgsError::UnknownOption {
                        option: other.to_string(),
                    })
                }
            }
        }
        ros.params = ros.cli_params.clone();
        Ok((app, ros))
    }

    /// Applies the params files for `node` (its base name or fully
    /// qualified name, or `/**`), then the command line's `-p` on top.
    pub fn resolve_params(&mut self, node_fqn: &str) -> Result<(), ArgsError> {
        let mut params = BTreeMap::new();
        for path in &self.params_files {
            params.extend(read_params_file(path, node_fqn)?);
        }
        params.extend(self.cli_params.clone());
        self.params = params;
        Ok(())
    }

    /// The topic name after remaps (exact-match remaps, as ROS 2 applies them).
    pub fn remap(&self, topic: &str) -> String {
        let relative = topic.trim_start_matches('/');
        for (from, to) in &self.remaps {
            if from == topic || from.trim_start_matches('/') == relative {
                return to.clone();
            }
        }
        topic.to_string()
    }

    /// A parameter, or `default` when it is not given.
    pub fn param<T: FromParam>(&self, name: &str, default: T) -> Result<T, ArgsError> {
        match self.params.get(name) {
            None => Ok(default),
            Some(v) => T::from_param(v).ok_or_else(|| ArgsError::WrongType {
                name: name.to_string(),
                expected: T::EXPECTED,
                got: v.type_name(),
                value: v.clone(),
            }),
        }
    }

    /// Fails when a parameter is given that the node does not declare
    /// (a typo would otherwise be ignored silently). `use_sim_time` is
    /// always known.
    pub fn check_known(&self, node: &str, known: &[&str]) -> Result<(), ArgsError> {
        let names: Vec<String> = self
            .params
            .keys()
            .filter(|k| k.as_str() != "use_sim_time" && !known.contains(&k.as_str()))
            .cloned()
            .collect();
        if names.is_empty() {
            Ok(())
        } else {
            Err(ArgsError::UnknownParameters {
                node: node.to_string(),
                names,
                known: known.iter().map(|s| s.to_string()).collect(),
            })
        }
    }
}

fn assignment<'a>(option: &'static str, text: &'a str) -> Result<(&'a str, &'a str), ArgsError> {
    text.split_once(":=")
        .filter(|(name, _)| !name.is_empty())
        .ok_or_else(|| ArgsError::NotAssignment {
            option,
            text: text.to_string(),
        })
}

/// The `ros__parameters` of a params file that apply to `node_fqn`.
fn read_params_file(
    path: &Path,
    node_fqn: &str,
) -> Result<BTreeMap<String, ParamValue>, ArgsError> {
    let err = |reason: String| ArgsError::ParamsFile {
        path: path.to_path_buf(),
        reason,
    };
    let text = std::fs::read_to_string(path).map_err(|e| err(e.to_string()))?;
    let doc: serde_yaml::Value = serde_yaml::from_str(&text).map_err(|e| err(e.to_string()))?;
    let map = doc
        .as_mapping()
        .ok_or_else(|| err("expected a mapping of node names".into()))?;
    let base = node_fqn.rsplit('/').next().unwrap_or(node_fqn);
    let mut out = BTreeMap::new();
    // Wildcards first, so a node's own section wins.
    let mut sections: Vec<(&str, &serde_yaml::Value)> = map
        .iter()
        .filter_map(|(k, v)| k.as_str().map(|k| (k, v)))
        .filter(|(k, _)| {
            *k == "/**"
                || *k == base
                || *k == node_fqn
                || k.trim_start_matches('/') == node_fqn.trim_start_matches('/')
        })
        .collect();
    sections.sort_by_key(|(k, _)| *k != "/**");
    for (section, body) in sections {
        let Some(params) = body.get("ros__parameters") else {
            return Err(err(format!("section {section:?} has no ros__parameters")));
        };
        flatten(params, "", &mut out).map_err(|reason| err(format!("{section}: {reason}")))?;
    }
    Ok(out)
}

/// Nested mappings become dotted names (`a: {b: 1}` is `a.b`), as in ROS 2.
fn flatten(
    v: &serde_yaml::Value,
    prefix: &str,
    out: &mut BTreeMap<String, ParamValue>,
) -> Result<(), String> {
    let map = v.as_mapping().ok_or("ros__parameters must be a mapping")?;
    for (k, v) in map {
        let key = k.as_str().ok_or("parameter names must be strings")?;
        let name = if prefix.is_empty() {
            key.to_string()
        } else {
            format!("{prefix}.{key}")
        };
        if v.is_mapping() {
            flatten(v, &name, out)?;
        } else {
            let value = ParamValue::from_yaml(v).ok_or(format!("{name}: unsupported value"))?;
            out.insert(name, value);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn split(args: &str) -> (Vec<String>, RosArgs) {
        RosArgs::split(args.split_whitespace().map(String::from)).unwrap()
    }

    #[test]
    fn ros_args_are_separated_from_application_args() {
        let (app, ros) =
            split("--verbose --ros-args -p rate_hz:=30 -r /cmd_vel:=/drone/cmd_vel -- --more");
        assert_eq!(app, ["--verbose", "--more"]);
        assert_eq!(ros.params["rate_hz"], ParamValue::Integer(30));
        assert_eq!(ros.remap("/cmd_vel"), "/drone/cmd_vel");
        assert_eq!(ros.remap("cmd_vel"), "/drone/cmd_vel");
        assert_eq!(ros.remap("/odom"), "/odom");
    }

    #[test]
    fn parameter_values_are_typed_like_yaml() {
        let (_, ros) = split("--ros-args -p a:=true -p b:=1.5 -p c:=abc -p d:=[1,2] -p e:=-3");
        assert!(ros.param("a", false).unwrap());
        assert_eq!(ros.param("b", 0.0).unwrap(), 1.5);
        assert_eq!(ros.param("c", String::new()).unwrap(), "abc");
        assert_eq!(
            ros.params["d"],
            ParamValue::Array(vec![ParamValue::Integer(1), ParamValue::Integer(2)])
        );
        assert_eq!(ros.param("e", 0i64).unwrap(), -3);
        assert_eq!(ros.param("missing", 7.0).unwrap(), 7.0);
    }

    #[test]
    fn a_parameter_of_the_wrong_type_is_an_error_naming_it() {
        let (_, ros) = split("--ros-args -p max_speed_mps:=fast");
        let err = ros.param("max_speed_mps", 1.0).unwrap_err().to_string();
        assert!(
            err.contains("max_speed_mps") && err.contains("double"),
            "{err}"
        );
    }

    #[test]
    fn node_name_and_namespace_remaps_are_recognized() {
        let (_, ros) = split("--ros-args -r __node:=safety -r __ns:=/drone1");
        assert_eq!(ros.node_name.as_deref(), Some("safety"));
        assert_eq!(ros.namespace.as_deref(), Some("/drone1"));
        assert!(ros.remaps.is_empty());
    }

    #[test]
    fn malformed_ros_args_are_errors() {
        for bad in [
            "--ros-args -p rate",
            "--ros-args -p",
            "--ros-args --bogus",
            "--ros-args -r :=x",
        ] {
            assert!(
                RosArgs::split(bad.split_whitespace().map(String::from)).is_err(),
                "{bad}"
            );
        }
    }

    #[test]
    fn params_files_apply_wildcards_then_the_node_then_the_command_line() {
        let dir = std::env::temp_dir().join(format!("visdyn_args_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("params.yaml");
        std::fs::write(
            &file,
            "/**:\n  ros__parameters:\n    use_sim_time: true\n    rate_hz: 10\n\
             cmd_vel_node:\n  ros__parameters:\n    rate_hz: 30\n    limits: {max_speed_mps: 2.5}\n\
             other_node:\n  ros__parameters:\n    rate_hz: 99\n",
        )
        .unwrap();
        let (_, mut ros) = split(&format!(
            "--ros-args --params-file {} -p limits.max_speed_mps:=2.0",
            file.display()
        ));
        ros.resolve_params("/visdyn/cmd_vel_node").unwrap();
        assert!(ros.param("use_sim_time", false).unwrap());
        assert_eq!(ros.param("rate_hz", 0i64).unwrap(), 30);
        assert_eq!(ros.param("limits.max_speed_mps", 0.0).unwrap(), 2.0);
        assert!(ros
            .check_known("cmd_vel_node", &["rate_hz", "limits.max_speed_mps"])
            .is_ok());
        let err = ros
            .check_known("cmd_vel_node", &["rate_hz"])
            .unwrap_err()
            .to_string();
        assert!(err.contains("limits.max_speed_mps"), "{err}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn an_unreadable_params_file_is_an_error_naming_it() {
        let (_, mut ros) = split("--ros-args --params-file /nonexistent/params.yaml");
        let err = ros.resolve_params("/n").unwrap_err().to_string();
        assert!(err.contains("/nonexistent/params.yaml"), "{err}");
    }
}
