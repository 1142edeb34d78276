#!/usr/bin/env python3
"""Generate the Rust and Python message types from the `.msg` files.

The `.msg` files are the single source of truth for every message visdyn
puts on the wire:

- `msgs/visdyn_msgs/msg/*.msg`: the project's own ROS 2 interface package;
- `msgs/interfaces/<pkg>/msg/*.msg`: the standard ROS 2 types the system uses
  (builtin_interfaces, std_msgs, geometry_msgs, sensor_msgs, nav_msgs,
  rosgraph_msgs, rmw_dds_common), kept here so that a machine without a ROS 2
  install can build, test and write bag schemas.

`msgs/topics.toml` is the single table of topic names, types and QoS, and of
the velocity commands' limits (`[limits]`: `visdyn_msgs::limits`,
`visdyn_bridge.topics.SPEED_CAP_MPS`).

Outputs (committed, never edited by hand):

- `msgs/src/generated.rs`: one plain struct per message (serde, CDR via
  `cdr-encoding`), its ROS type name, its `ros2msg` schema text as rosbag2
  writes it, its field table, structural validation, and the topic table;
- `bridge_py/visdyn_bridge/msgs/<pkg>.py`: Cyclone DDS `IdlStruct`s
  (XCDR1, `@final`) with the DDS type names ROS 2 uses;
- `bridge_py/visdyn_bridge/topics.py`: the topic table.

Usage: `gen_msgs.py` writes the files; `gen_msgs.py --check` exits non-zero
(and names the stale files) when any committed output differs from what the
`.msg` files give. Only the standard library is used.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MSG_ROOTS = [ROOT / "msgs" / "interfaces", ROOT / "msgs"]
TOPICS_FILE = ROOT / "msgs" / "topics.toml"
RUST_OUT = ROOT / "msgs" / "src" / "generated.rs"
PY_MSG_DIR = ROOT / "bridge_py" / "visdyn_bridge" / "msgs"
PY_TOPICS_OUT = ROOT / "bridge_py" / "visdyn_bridge" / "topics.py"

# Types whose meaning needs more than structure (hand-written checks in
# `msgs/src/semantics.rs`; the generated `validate` calls them).
SEMANTIC_CHECKS = {
    "builtin_interfaces/msg/Time": "check_time",
    "sensor_msgs/msg/Image": "check_image",
    "sensor_msgs/msg/CameraInfo": "check_camera_info",
    "visdyn_msgs/msg/ProjectileArray": "check_projectile_array",
    "visdyn_msgs/msg/DynamicsEstimate": "check_dynamics_estimate",
}

PRIMITIVES = {
    # ros type: (rust type, python cyclone annotation, rust default, python default)
    "bool": ("bool", "bool", "false", "False"),
    "byte": ("u8", "types.uint8", "0", "0"),
    "char": ("u8", "types.uint8", "0", "0"),
    "int8": ("i8", "types.int8", "0", "0"),
    "uint8": ("u8", "types.uint8", "0", "0"),
    "int16": ("i16", "types.int16", "0", "0"),
    "uint16": ("u16", "types.uint16", "0", "0"),
    "int32": ("i32", "types.int32", "0", "0"),
    "uint32": ("u32", "types.uint32", "0", "0"),
    "int64": ("i64", "types.int64", "0", "0"),
    "uint64": ("u64", "types.uint64", "0", "0"),
    "float32": ("f32", "types.float32", "0.0", "0.0"),
    "float64": ("f64", "types.float64", "0.0", "0.0"),
    "string": ("String", "str", "String::new()", '""'),
}
FLOATS = {"float32", "float64"}
INTS = {k for k in PRIMITIVES if k not in FLOATS | {"bool", "string"}}

TYPE_RE = re.compile(
    r"^(?P<base>[A-Za-z][A-Za-z0-9_]*(?:/[A-Za-z][A-Za-z0-9_]*)?)"
    r"(?:<=(?P<strbound>\d+))?"
    r"(?:\[(?P<arr>(?:<=)?\d*)\])?$"
)
NAME_RE = re.compile(r"^[a-z][a-z0-9_]*$")
CONST_RE = re.compile(r"^[A-Z][A-Z0-9_]*$")


class MsgError(Exception):
    """A .msg file that cannot be turned into types; names file and line."""


@dataclass
class FieldType:
    base: str  # primitive name or fully qualified "pkg/msg/Type"
    string_bound: int | None = None
    array: str | None = None  # None: scalar; "seq"; "fixed"; "bounded"
    array_len: int | None = None

    @property
    def is_primitive(self) -> bool:
        return self.base in PRIMITIVES

    def ros_text(self) -> str:
        if self.is_primitive:
            base = self.base
        else:
            base = self.base.replace("/msg/", "/")
        if self.string_bound is not None:
            base += f"<={self.string_bound}"
        if self.array == "seq":
            base += "[]"
        elif self.array == "fixed":
            base += f"[{self.array_len}]"
        elif self.array == "bounded":
            base += f"[<={self.array_len}]"
        return base


@dataclass
class Field:
    name: str
    type: FieldType
    default: str | None
    doc: list[str]


@dataclass
class Constant:
    name: str
    type: FieldType
    value: str
    doc: list[str]


@dataclass
class Message:
    package: str
    name: str
    path: Path
    text: str
    fields: list[Field] = field(default_factory=list)
    constants: list[Constant] = field(default_factory=list)

    @property
    def full_name(self) -> str:
        return f"{self.package}/msg/{self.name}"


def parse_type(text: str, package: str, where: str) -> FieldType:
    m = TYPE_RE.match(text)
    if not m:
        raise MsgError(f"{where}: cannot parse type {text!r}")
    base = m.group("base")
    if "/" in base:
        pkg, name = base.split("/")
        base = f"{pkg}/msg/{name}"
    elif base not in PRIMITIVES:
        # ROS convention: a bare `Header` is std_msgs/Header.
        base = "std_msgs/msg/Header" if base == "Header" else f"{package}/msg/{base}"
    strbound = m.group("strbound")
    if strbound is not None and base != "string":
        raise MsgError(f"{where}: only strings take a <=N bound, not {text!r}")
    ft = FieldType(base=base, string_bound=int(strbound) if strbound else None)
    arr = m.group("arr")
    if arr is not None:
        if arr == "":
            ft.array = "seq"
        elif arr.startswith("<="):
            ft.array, ft.array_len = "bounded", int(arr[2:])
        else:
            ft.array, ft.array_len = "fixed", int(arr)
    return ft


def parse_msg(package: str, path: Path) -> Message:
    text = path.read_text(encoding="utf-8")
    msg = Message(package=package, name=path.stem, path=path, text=text)
    doc: list[str] = []
    seen: set[str] = set()
    for lineno, raw in enumerate(text.splitlines(), 1):
        where = f"{path.relative_to(ROOT)}:{lineno}"
        stripped = raw.strip()
        if not stripped:
            doc = []
            continue
        if stripped.startswith("#"):
            doc.append(stripped.lstrip("#").strip())
            continue
        body, _, comment = raw.partition("#")
        trailing = [comment.strip()] if comment.strip() else []
        parts = body.split(None, 1)
        if len(parts) != 2:
            raise MsgError(f"{where}: expected 'type name', got {raw!r}")
        type_text, rest = parts
        ft = parse_type(type_text, package, where)
        if "=" in rest:
            cname, _, value = rest.partition("=")
            cname, value = cname.strip(), value.strip()
            if not CONST_RE.match(cname):
                raise MsgError(f"{where}: constant names are UPPER_CASE: {cname!r}")
            if not ft.is_primitive or ft.array:
                raise MsgError(f"{where}: constants must be scalar primitives")
            msg.constants.append(Constant(cname, ft, value, doc + trailing))
        else:
            fparts = rest.split(None, 1)
            fname = fparts[0]
            default = fparts[1].strip() if len(fparts) > 1 else None
            if not NAME_RE.match(fname):
                raise MsgError(f"{where}: field names are snake_case: {fname!r}")
            if fname in seen:
                raise MsgError(f"{where}: duplicate field {fname!r}")
            if default is not None and (not ft.is_primitive or ft.array):
                raise MsgError(f"{where}: defaults only for scalar primitives")
            seen.add(fname)
            msg.fields.append(Field(fname, ft, default, doc + trailing))
        doc = []
    return msg


def load_messages() -> dict[str, Message]:
    msgs: dict[str, Message] = {}
    for root in MSG_ROOTS:
        for path in sorted(root.glob("*/msg/*.msg")):
            package = path.parent.parent.name
            m = parse_msg(package, path)
            msgs[m.full_name] = m
    for m in msgs.values():
        for f in m.fields:
            if not f.type.is_primitive and f.type.base not in msgs:
                raise MsgError(f"{m.path.relative_to(ROOT)}: unknown type {f.type.base}")
    return msgs


def dependencies(msg: Message, msgs: dict[str, Message]) -> list[str]:
    """Every type `msg` uses, depth first, each once (rosbag2's order)."""
    out: list[str] = []

    def visit(m: Message) -> None:
        for f in m.fields:
            if f.type.is_primitive or f.type.base in out:
                continue
            out.append(f.type.base)
            visit(msgs[f.type.base])

    visit(msg)
    return out


def schema_text(msg: Message, msgs: dict[str, Message]) -> str:
    """The `ros2msg` schema: the type's .msg text, then each dependency's
    after an 80 '=' delimiter line and a `MSG: pkg/msg/Type` line."""
    parts = [msg.text if msg.text.endswith("\n") else msg.text + "\n"]
    for dep in dependencies(msg, msgs):
        t = msgs[dep].text
        parts.append("=" * 80 + "\n" + f"MSG: {dep}\n" + (t if t.endswith("\n") else t + "\n"))
    return "".join(parts)


# ---------------------------------------------------------------- Rust


def rust_lit(ros_type: str, value: str) -> str:
    if ros_type in FLOATS:
        v = float(value)
        s = repr(v)
        return s if ("." in s or "e" in s or "inf" in s or "nan" in s) else s + ".0"
    if ros_type == "bool":
        return "true" if value.lower() in ("true", "1") else "false"
    if ros_type == "string":
        v = value.strip()
        if len(v) >= 2 and v[0] == v[-1] and v[0] in "'\"":
            v = v[1:-1]
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    return str(int(value, 0))


def rust_type_path(base: str) -> str:
    pkg, _, name = base.split("/")
    return f"crate::{pkg}::{name}"


def rust_field_type(ft: FieldType) -> str:
    elem = PRIMITIVES[ft.base][0] if ft.is_primitive else rust_type_path(ft.base)
    if ft.array in ("seq", "bounded"):
        return f"Vec<{elem}>"
    if ft.array == "fixed":
        return f"[{elem}; {ft.array_len}]"
    return elem


def rust_default(f: Field) -> str:
    ft = f.type
    if ft.array in ("seq", "bounded"):
        return "Vec::new()"
    elem = (
        rust_lit(ft.base, f.default)
        if f.default is not None
        else (PRIMITIVES[ft.base][2] if ft.is_primitive else "Default::default()")
    )
    if ft.array == "fixed":
        if ft.is_primitive and ft.base != "string":
            return f"[{elem}; {ft.array_len}]"
        return "std::array::from_fn(|_| Default::default())"
    if ft.base == "string" and f.default is not None:
        return f"{elem}.to_string()"
    return elem


def rust_doc(lines: list[str], indent: str) -> str:
    return "".join(f"{indent}///{(' ' + ln) if ln else ''}\n" for ln in lines)


def rust_message(m: Message, msgs: dict[str, Message]) -> str:
    rel = m.path.relative_to(ROOT)
    out = [
        f"/// `{m.full_name}`, generated from `{rel}`.\n",
        "#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]\n",
        f"pub struct {m.name} {{\n",
    ]
    for f in m.fields:
        out.append(rust_doc(f.doc, "    "))
        out.append(f"    /// `.msg`: `{f.type.ros_text()} {f.name}`\n")
        if f.type.base in ("uint8", "byte") and f.type.array in ("seq", "bounded"):
            out.append('    #[serde(with = "serde_bytes")]\n')
        elif f.type.array == "fixed" and f.type.array_len > 32:
            out.append('    #[serde(with = "serde_big_array::BigArray")]\n')
        out.append(f"    pub {f.name}: {rust_field_type(f.type)},\n")
    out.append("}\n\n")

    if m.constants:
        out.append(f"impl {m.name} {{\n")
        for c in m.constants:
            out.append(rust_doc(c.doc, "    "))
            rt = "&str" if c.type.base == "string" else PRIMITIVES[c.type.base][0]
            out.append(f"    pub const {c.name}: {rt} = {rust_lit(c.type.base, c.value)};\n")
        out.append("}\n\n")

    out.append(f"impl Default for {m.name} {{\n    fn default() -> Self {{\n        Self {{\n")
    for f in m.fields:
        out.append(f"            {f.name}: {rust_default(f)},\n")
    out.append("        }\n    }\n}\n\n")

    schema = schema_text(m, msgs)
    out.append(f"impl crate::RosMessage for {m.name} {{\n")
    out.append(f'    const TYPE_NAME: &\'static str = "{m.full_name}";\n')
    out.append(f"    const MSG_TEXT: &'static str = {rust_str(m.text)};\n")
    out.append(f"    const SCHEMA: &'static str = {rust_str(schema)};\n")
    out.append("    const FIELDS: &'static [crate::FieldInfo] = &[\n")
    for f in m.fields:
        out.append(
            f'        crate::FieldInfo {{ name: "{f.name}", ros_type: "{f.type.ros_text()}" }},\n'
        )
    out.append("    ];\n\n")
    out.append("    fn validate(&self) -> Result<(), crate::ValidationError> {\n")
    for f in m.fields:
        ft = f.type
        if ft.array == "bounded":
            out.append(
                f'        crate::validate::check_max_len(Self::TYPE_NAME, "{f.name}", '
                f"self.{f.name}.len(), {ft.array_len})?;\n"
            )
        if ft.string_bound is not None:
            target = f"self.{f.name}"
            if ft.array:
                out.append(f"        for s in &{target} {{\n")
                out.append(
                    f'            crate::validate::check_max_len(Self::TYPE_NAME, "{f.name}", '
                    f"s.len(), {ft.string_bound})?;\n        }}\n"
                )
            else:
                out.append(
                    f'        crate::validate::check_max_len(Self::TYPE_NAME, "{f.name}", '
                    f"{target}.len(), {ft.string_bound})?;\n"
                )
        if not ft.is_primitive:
            if ft.array:
                out.append(f"        for item in &self.{f.name} {{\n")
                out.append("            crate::RosMessage::validate(item)?;\n        }\n")
            else:
                out.append(f"        crate::RosMessage::validate(&self.{f.name})?;\n")
    if m.full_name in SEMANTIC_CHECKS:
        out.append(f"        crate::semantics::{SEMANTIC_CHECKS[m.full_name]}(self)?;\n")
    out.append("        Ok(())\n    }\n}\n\n")
    return "".join(out)


def rust_str(s: str) -> str:
    """A one-line Rust string literal (so that indenting the code never
    changes the text)."""
    esc = s.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\t", "\\t")
    return f'"{esc}"'


def rustfmt(code: str) -> str:
    """Format generated Rust as `cargo fmt` would, so `cargo fmt --check` passes."""
    try:
        res = subprocess.run(
            ["rustfmt", "--edition", "2021", "--emit", "stdout"],
            input=code,
            capture_output=True,
            text=True,
            check=False,
        )
    except FileNotFoundError as e:
        raise MsgError("rustfmt not found: install the Rust toolchain's rustfmt") from e
    if res.returncode != 0:
        raise MsgError(f"rustfmt rejected the generated code:\n{res.stderr}")
    return res.stdout


def load_topics(msgs: dict[str, Message]) -> list[dict]:
    data = tomllib.loads(TOPICS_FILE.read_text(encoding="utf-8"))
    topics = data["topic"]
    qos_names = set(data["qos"].keys())
    for t in topics:
        if t["type"] not in msgs:
            raise MsgError(f"topics.toml: topic {t['name']} has unknown type {t['type']}")
        if t["qos"] not in qos_names:
            raise MsgError(f"topics.toml: topic {t['name']} has unknown qos {t['qos']}")
    return topics, data["qos"]


LIMITS = {"speed_cap_mps": "Speed cap of the velocity commands, m/s (each component and the norm)."}


def load_limits() -> dict[str, float]:
    data = tomllib.loads(TOPICS_FILE.read_text(encoding="utf-8"))
    limits = data.get("limits", {})
    if set(limits) != set(LIMITS):
        raise MsgError(
            f"topics.toml: [limits] must set exactly {sorted(LIMITS)}, not {sorted(limits)}"
        )
    for k, v in limits.items():
        if isinstance(v, bool) or not isinstance(v, int | float) or not 0 < v < 1e6:
            raise MsgError(f"topics.toml: limits.{k} must be a positive number, not {v!r}")
    return {k: float(v) for k, v in limits.items()}


def generate_rust_limits(limits: dict[str, float]) -> str:
    out = ["\n/// Limits of the velocity commands (from `msgs/topics.toml` `[limits]`).\n"]
    out.append("pub mod limits {\n")
    for k, v in limits.items():
        out.append(f"    /// {LIMITS[k]}\n    pub const {k.upper()}: f64 = {v!r};\n")
    out.append("}\n")
    return "".join(out)


def generate_rust(msgs: dict[str, Message], topics: list[dict], qos: dict) -> str:
    out = [
        "// @generated by msgs/codegen/gen_msgs.py from the .msg files and msgs/topics.toml.\n",
        "// Do not edit: change the .msg files and run `make gen-msgs`.\n",
        "// Default is written out for every type: .msg files may give field defaults.\n",
        "#![allow(clippy::derivable_impls)]\n\n",
    ]
    by_pkg: dict[str, list[Message]] = {}
    for m in msgs.values():
        by_pkg.setdefault(m.package, []).append(m)
    for pkg in sorted(by_pkg):
        out.append(f"/// Types of the ROS 2 package `{pkg}`.\npub mod {pkg} {{\n")
        body = "".join(rust_message(m, msgs) for m in sorted(by_pkg[pkg], key=lambda m: m.name))
        out.append("".join(("    " + ln) if ln.strip() else ln for ln in body.splitlines(True)))
        out.append("}\n\n")

    names = sorted(msgs)
    out.append("/// Every message type visdyn knows, by ROS type name.\n")
    out.append("pub const ALL_TYPES: &[&str] = &[\n")
    out += [f'    "{n}",\n' for n in names]
    out.append("];\n\n")
    out.append("/// The `ros2msg` schema text of a type, by ROS type name.\n")
    out.append("pub fn schema_of(type_name: &str) -> Option<&'static str> {\n")
    out.append("    use crate::RosMessage;\n    match type_name {\n")
    for n in names:
        out.append(f'        "{n}" => Some({rust_type_path(n)}::SCHEMA),\n')
    out.append("        _ => None,\n    }\n}\n\n")
    out.append(
        "/// Calls `$f::<T>($args)` with `T` the Rust type of the ROS type name `$name`;\n"
        "/// evaluates to `None` for a name visdyn does not know.\n"
        "#[macro_export]\nmacro_rules! dispatch_message_type {\n"
        "    ($name:expr, $f:ident $(, $arg:expr)* $(,)?) => {\n        match $name {\n"
    )
    for n in names:
        pkg, _, t = n.split("/")
        out.append(f'            "{n}" => Some($f::<$crate::{pkg}::{t}>($($arg),*)),\n')
    out.append("            _ => None,\n        }\n    };\n}\n\n")

    out.append("/// The QoS profiles the system uses (from `msgs/topics.toml`).\n")
    out.append("#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]\npub enum QosProfileKind {\n")
    for name, q in qos.items():
        out.append(f"    /// {q['reliability']}, {q['durability']}, keep last {q['depth']}.\n")
        out.append(f"    {camel(name)},\n")
    out.append("}\n\nimpl QosProfileKind {\n")
    out.append("    /// Reliable delivery (otherwise best effort).\n")
    out.append("    pub const fn is_reliable(self) -> bool {\n        match self {\n")
    for name, q in qos.items():
        out.append(
            f"            Self::{camel(name)} => {str(q['reliability'] == 'reliable').lower()},\n"
        )
    out.append("        }\n    }\n\n")
    out.append("    /// Transient-local durability (late joiners get the last samples).\n")
    out.append("    pub const fn is_transient_local(self) -> bool {\n        match self {\n")
    for name, q in qos.items():
        latched = str(q["durability"] == "transient_local").lower()
        out.append(f"            Self::{camel(name)} => {latched},\n")
    out.append("        }\n    }\n\n")
    out.append("    /// History depth (keep last N).\n")
    out.append("    pub const fn depth(self) -> usize {\n        match self {\n")
    for name, q in qos.items():
        out.append(f"            Self::{camel(name)} => {q['depth']},\n")
    out.append("        }\n    }\n}\n\n")
    out.append("/// The system's topics: names, types and QoS profiles, in one place.\n")
    out.append("pub mod topics {\n    use crate::{topic::TopicSpec, QosProfileKind};\n\n")
    for t in topics:
        const = t["key"].upper()
        out.append(rust_doc([t["doc"]], "    "))
        out.append(
            f"    pub const {const}: TopicSpec = TopicSpec {{\n"
            f'        name: "{t["name"]}",\n'
            f'        type_name: "{t["type"]}",\n'
            f"        qos: QosProfileKind::{camel(t['qos'])},\n    }};\n"
        )
    out.append("\n    /// Every topic of the system.\n    pub const ALL: &[TopicSpec] = &[\n")
    out += [f"        {t['key'].upper()},\n" for t in topics]
    out.append("    ];\n}\n")
    return "".join(out)


def camel(s: str) -> str:
    return "".join(p.capitalize() for p in s.split("_"))


# ---------------------------------------------------------------- Python


def py_annotation(ft: FieldType, pkg: str) -> str:
    if ft.is_primitive:
        elem = PRIMITIVES[ft.base][1]
        if ft.string_bound is not None:
            elem = f"types.bounded_str[{ft.string_bound}]"
    else:
        tpkg, _, name = ft.base.split("/")
        elem = name if tpkg == pkg else f"{tpkg}.{name}"
    if ft.array == "seq":
        return f"types.sequence[{elem}]"
    if ft.array == "bounded":
        return f"types.sequence[{elem}, {ft.array_len}]"
    if ft.array == "fixed":
        return f"types.array[{elem}, {ft.array_len}]"
    return elem


def is_raw_bytes(ft: FieldType) -> bool:
    return ft.base in ("uint8", "byte", "char") and ft.array in ("seq", "bounded", "fixed")


def py_lit(ros_type: str, value: str) -> str:
    if ros_type in FLOATS:
        return repr(float(value))
    if ros_type == "bool":
        return "True" if value.lower() in ("true", "1") else "False"
    if ros_type == "string":
        v = value.strip()
        if len(v) >= 2 and v[0] == v[-1] and v[0] in "'\"":
            v = v[1:-1]
        return repr(v)
    return str(int(value, 0))


def py_default(f: Field, pkg: str) -> str:
    ft = f.type
    if is_raw_bytes(ft):
        if ft.array == "fixed":
            return f"field(default_factory=lambda: bytes({ft.array_len}))"
        return "field(default_factory=bytes)"
    if ft.array in ("seq", "bounded"):
        return "field(default_factory=list)"
    if ft.is_primitive:
        elem = py_lit(ft.base, f.default) if f.default is not None else PRIMITIVES[ft.base][3]
    else:
        tpkg, _, name = ft.base.split("/")
        elem = name if tpkg == pkg else f"{tpkg}.{name}"
        if ft.array == "fixed":
            return f"field(default_factory=lambda: [{elem}() for _ in range({ft.array_len})])"
        return f"field(default_factory={elem})"
    if ft.array == "fixed":
        return f"field(default_factory=lambda: [{elem}] * {ft.array_len})"
    return elem


def generate_python_pkg(pkg: str, members: list[Message], msgs: dict[str, Message]) -> str:
    # Order classes so that a class is defined after those it uses.
    ordered: list[Message] = []

    def place(m: Message) -> None:
        if m in ordered:
            return
        for f in m.fields:
            if not f.type.is_primitive and f.type.base.startswith(pkg + "/"):
                place(msgs[f.type.base])
        ordered.append(m)

    for m in sorted(members, key=lambda m: m.name):
        place(m)
    deps = sorted(
        {
            f.type.base.split("/")[0]
            for m in members
            for f in m.fields
            if not f.type.is_primitive and not f.type.base.startswith(pkg + "/")
        }
    )
    out = [
        f'"""Cyclone DDS types of the ROS 2 package `{pkg}`.\n\n'
        "@generated by msgs/codegen/gen_msgs.py from the .msg files: do not edit.\n"
        '"""\n\n',
        "from dataclasses import dataclass, field\n\n",
        "from cyclonedds.idl import IdlStruct, types\n\n",
    ]
    for d in deps:
        out.append(f"from visdyn_bridge.msgs import {d}\n")
    out.append("from visdyn_bridge.msgs._raw import use_raw_bytes\n\n")
    names = []
    for m in ordered:
        names.append(m.name)
        out.append(
            f'\n@dataclass\nclass {m.name}(IdlStruct, typename="{pkg}::msg::dds_::{m.name}_"):\n'
        )
        out.append(f'    """`{m.full_name}`, generated from `{m.path.relative_to(ROOT)}`."""\n\n')
        for f in m.fields:
            out.append(f"    {f.name}: {py_annotation(f.type, pkg)} = {py_default(f, pkg)}\n")
        # Class attributes are set after the class: Cyclone encodes every annotation.
        out.append(f'\n\n{m.name}.ROS_TYPE_NAME = "{m.full_name}"\n')
        for c in m.constants:
            out.append(f"{m.name}.{c.name} = {py_lit(c.type.base, c.value)}\n")
        # Cyclone maps uint8[N] to bytes by itself; uint8[] needs the raw machine.
        raw = [f.name for f in m.fields if is_raw_bytes(f.type) and f.type.array != "fixed"]
        if raw:
            for name in raw:
                ft = next(f.type for f in m.fields if f.name == name)
                arg = f", bound={ft.array_len}" if ft.array == "bounded" else ""
                out.append(f'use_raw_bytes({m.name}, "{name}"{arg})\n')
        out.append("\n")
    out.append("\n__all__ = [" + ", ".join(f'"{n}"' for n in sorted(names)) + "]\n")
    return "".join(out)


def generate_python_init(msgs: dict[str, Message]) -> str:
    pkgs = sorted({m.package for m in msgs.values()})
    out = [
        '"""Message types for Cyclone DDS, one module per ROS 2 package.\n\n'
        "@generated by msgs/codegen/gen_msgs.py from the .msg files: do not edit.\n"
        '"""\n\n',
    ]
    for p in pkgs:
        out.append(f"from visdyn_bridge.msgs import {p}\n")
    out.append("\n#: Every message class, by ROS type name (`pkg/msg/Type`).\nALL_TYPES = {\n")
    for n in sorted(msgs):
        pkg, _, t = n.split("/")
        out.append(f'    "{n}": {pkg}.{t},\n')
    out.append(
        "}\n\n#: The `ros2msg` schema text of each type, as rosbag2 writes it.\nSCHEMAS = {\n"
    )
    for n in sorted(msgs):
        out.append(f"    {n!r}: {schema_text(msgs[n], msgs)!r},\n")
    out.append(
        '}\n\n__all__ = ["ALL_TYPES", "SCHEMAS", ' + ", ".join(f'"{p}"' for p in pkgs) + "]\n"
    )
    return "".join(out)


def generate_python_topics(topics: list[dict], qos: dict) -> str:
    out = [
        '"""The system\'s topics: names, types and QoS profiles, in one place.\n\n'
        "@generated by msgs/codegen/gen_msgs.py from msgs/topics.toml: do not edit.\n"
        '"""\n\n',
        "from dataclasses import dataclass\n\n\n",
        "@dataclass(frozen=True)\nclass QosSpec:\n",
        '    """A QoS profile: reliability, durability and history depth."""\n\n',
        "    reliable: bool\n    transient_local: bool\n    depth: int\n\n\n",
        "@dataclass(frozen=True)\nclass TopicSpec:\n",
        '    """A ROS 2 topic: name, message type (`pkg/msg/Type`) and QoS."""\n\n',
        "    name: str\n    type_name: str\n    qos: QosSpec\n\n",
        "    @property\n    def dds_name(self) -> str:\n",
        '        """The DDS topic name (ROS topic `/a/b` is DDS topic `rt/a/b`)."""\n',
        '        return "rt" + self.name\n\n\n',
    ]
    for name, q in qos.items():
        out.append(
            f"{name.upper()} = QosSpec(reliable={q['reliability'] == 'reliable'}, "
            f"transient_local={q['durability'] == 'transient_local'}, depth={q['depth']})\n"
        )
    out.append("\n")
    for t in topics:
        out.append(f"#: {t['doc']}\n")
        out.append(
            f"{t['key'].upper()} = TopicSpec({t['name']!r}, {t['type']!r}, {t['qos'].upper()})\n"
        )
    out.append("\n#: Every topic of the system.\nALL = [\n")
    out += [f"    {t['key'].upper()},\n" for t in topics]
    out.append("]\n")
    for k, v in load_limits().items():
        out.append(f"\n#: {LIMITS[k]} (``[limits]``)\n{k.upper()} = {v!r}\n")
    return "".join(out)


def outputs() -> dict[Path, str]:
    msgs = load_messages()
    topics, qos = load_topics(msgs)
    rust = generate_rust(msgs, topics, qos) + generate_rust_limits(load_limits())
    files = {RUST_OUT: rustfmt(rust)}
    by_pkg: dict[str, list[Message]] = {}
    for m in msgs.values():
        by_pkg.setdefault(m.package, []).append(m)
    for pkg, members in by_pkg.items():
        files[PY_MSG_DIR / f"{pkg}.py"] = generate_python_pkg(pkg, members, msgs)
    files[PY_MSG_DIR / "__init__.py"] = generate_python_init(msgs)
    files[PY_TOPICS_OUT] = generate_python_topics(topics, qos)
    return files


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="verify the committed outputs")
    args = ap.parse_args()
    try:
        files = outputs()
    except MsgError as e:
        print(f"gen_msgs: {e}", file=sys.stderr)
        return 2
    stale = []
    for path, text in files.items():
        current = path.read_text(encoding="utf-8") if path.exists() else None
        if current == text:
            continue
        if args.check:
            stale.append(str(path.relative_to(ROOT)))
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text, encoding="utf-8")
            print(f"wrote {path.relative_to(ROOT)}")
    if stale:
        print(
            "gen_msgs: stale generated files (run `make gen-msgs`): " + ", ".join(stale),
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
