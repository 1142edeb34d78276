#!/usr/bin/env python3
"""Generate both sides' constants of the EnvPool shared-memory layout.

`train/shm_layout.toml` is the one description of the file the trainer
(`train/src/env_pool.rs`) and its simulator workers
(`bridge_py/visdyn_bridge/sim/shm_worker.py`) share: header fields, the order
of the blocks, the per-env control record's fields, commands and statuses.

Outputs (committed, never edited by hand):

- `train/src/shm_layout.rs`: `MAGIC`, `VERSION`, sizes, `CMD_*`, `STATUS_*`,
  `BLOCKS` and the block indices (`block::*`), the header's and the record's
  field offsets (`hdr::*`, `rec::*`);
- `bridge_py/visdyn_bridge/sim/shm_layout.py`: the same constants
  (`HDR_*`, `REC_*`, `BLOCKS`) plus each field's `struct` format
  (`HEADER_FIELDS`, `RECORD_FIELDS`).

The spec is checked first: known types, natural alignment, no two fields
overlapping, every field inside the header or the record, one header offset
per block, the futex words 4-aligned. A bad spec is an error naming the field.

Usage: `gen_shm_layout.py` writes the files; `gen_shm_layout.py --check`
exits non-zero (naming the stale files) when a committed output differs from
what the spec gives. Only the standard library (and rustfmt) is used.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SPEC = ROOT / "train" / "shm_layout.toml"
RUST_OUT = ROOT / "train" / "src" / "shm_layout.rs"
PY_OUT = ROOT / "bridge_py" / "visdyn_bridge" / "sim" / "shm_layout.py"

#: spec type: (bytes, struct code, Rust type)
TYPES = {
    "u8": (1, "B", "u8"),
    "u32": (4, "I", "u32"),
    "i32": (4, "i", "i32"),
    "u64": (8, "Q", "u64"),
    "i64": (8, "q", "i64"),
    "f32": (4, "f", "f32"),
    "f64": (8, "d", "f64"),
    "bytes": (1, "s", "[u8]"),
}
FUTEX_WORDS = ("seq_cmd", "seq_done")


class SpecError(ValueError):
    pass


def _field(where: str, f: dict, limit: int) -> dict:
    name = f.get("name")
    if not isinstance(name, str) or not name.isidentifier() or name != name.lower():
        raise SpecError(f"{where}: field name {name!r} is not a lower-case identifier")
    where = f"{where}.{name}"
    unknown = set(f) - {"name", "offset", "type", "len", "count", "doc"}
    if unknown:
        raise SpecError(f"{where}: unknown keys {sorted(unknown)}")
    ty = f.get("type")
    if ty not in TYPES:
        raise SpecError(f"{where}: type {ty!r} is not one of {', '.join(TYPES)}")
    off = f.get("offset")
    if not isinstance(off, int) or off < 0:
        raise SpecError(f"{where}: offset {off!r} is not a byte offset")
    size, code, _ = TYPES[ty]
    if ty == "bytes":
        n = f.get("len")
        if not isinstance(n, int) or n < 1 or "count" in f:
            raise SpecError(f"{where}: bytes need a len >= 1 (and no count)")
        fmt, nbytes = f"<{n}s", n
    else:
        if "len" in f:
            raise SpecError(f"{where}: len is for bytes only (arrays take count)")
        n = f.get("count", 1)
        if not isinstance(n, int) or n < 1:
            raise SpecError(f"{where}: count {n!r} must be >= 1")
        fmt, nbytes = (f"<{code}" if n == 1 else f"<{n}{code}"), n * size
        if off % size:
            raise SpecError(f"{where}: offset {off} is not {size}-aligned for {ty}")
    if off + nbytes > limit:
        raise SpecError(f"{where}: bytes {off}..{off + nbytes} pass the end ({limit})")
    doc = f.get("doc", "")
    if not isinstance(doc, str) or "\n" in doc:
        raise SpecError(f"{where}: doc must be one line")
    return {
        "name": name,
        "offset": off,
        "type": ty,
        "fmt": fmt,
        "bytes": nbytes,
        "count": n,
        "doc": doc,
    }


def _fields(where: str, raw: list, limit: int) -> list[dict]:
    if not isinstance(raw, list) or not raw:
        raise SpecError(f"{where}: needs at least one field")
    out = [_field(where, f, limit) for f in raw]
    names = [f["name"] for f in out]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise SpecError(f"{where}: fields named twice: {dup}")
    by_off = sorted(out, key=lambda f: f["offset"])
    for a, b in zip(by_off, by_off[1:], strict=False):
        if a["offset"] + a["bytes"] > b["offset"]:
            raise SpecError(
                f"{where}.{b['name']}: offset {b['offset']} overlaps {a['name']}"
                f" ({a['offset']}..{a['offset'] + a['bytes']})"
            )
    return out


def _table(where: str, t: dict) -> list[tuple[str, int]]:
    if not isinstance(t, dict) or not t:
        raise SpecError(f"{where}: needs name = value entries")
    values = list(t.values())
    if any(not isinstance(v, int) for v in values) or len(set(values)) != len(values):
        raise SpecError(f"{where}: values must be distinct integers")
    return list(t.items())


def load(text: str) -> dict:
    """The spec, checked (a `SpecError` names what is wrong)."""
    try:
        s = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"shm_layout.toml: {e}") from e
    known = {"magic", "version", "header_bytes", "record_bytes", "error_bytes", "align"}
    known |= {"commands", "status", "header", "blocks", "record"}
    unknown = set(s) - known
    if unknown:
        raise SpecError(f"shm_layout.toml: unknown keys {sorted(unknown)}")
    for key in ("version", "header_bytes", "record_bytes", "error_bytes", "align"):
        if not isinstance(s.get(key), int) or s[key] < 1:
            raise SpecError(f"shm_layout.toml: {key} must be an integer >= 1")
    if s["record_bytes"] % s["align"] or s["header_bytes"] % s["align"]:
        raise SpecError("shm_layout.toml: header_bytes and record_bytes must be multiples of align")
    magic = s.get("magic")
    if not isinstance(magic, str):
        raise SpecError("shm_layout.toml: magic must be a string")
    try:
        magic_b = magic.encode("latin-1")
    except UnicodeEncodeError as e:
        raise SpecError("shm_layout.toml: magic must be bytes (code points < 256)") from e
    header = _fields("header", s.get("header"), s["header_bytes"])
    record = _fields("record", s.get("record"), s["record_bytes"])
    blocks = s.get("blocks", {}).get("order")
    if (
        not isinstance(blocks, list)
        or not blocks
        or any(not isinstance(b, str) or not b.isidentifier() for b in blocks)
        or len(set(blocks)) != len(blocks)
    ):
        raise SpecError("blocks.order: a list of distinct identifiers")
    hdr = {f["name"]: f for f in header}
    for need, ty in (("magic", "bytes"), ("version", "u32"), ("record_size", "u32")):
        if need not in hdr or hdr[need]["type"] != ty:
            raise SpecError(f"header.{need}: required, type {ty}")
    if hdr["magic"]["bytes"] != len(magic_b):
        raise SpecError(f"header.magic: len {hdr['magic']['bytes']} but magic is {len(magic_b)}")
    offs = hdr.get("offsets")
    if offs is None or offs["type"] != "u64" or offs["count"] != len(blocks):
        raise SpecError(f"header.offsets: u64 with count = {len(blocks)} (one per block)")
    if "total_size" not in hdr or hdr["total_size"]["type"] != "u64":
        raise SpecError("header.total_size: required, type u64")
    rec = {f["name"]: f for f in record}
    for w in FUTEX_WORDS:
        if w not in rec or rec[w]["type"] != "u32" or rec[w]["count"] != 1:
            raise SpecError(f"record.{w}: required, a u32 (futex word)")
    return {
        "magic": magic_b,
        "version": s["version"],
        "header_bytes": s["header_bytes"],
        "record_bytes": s["record_bytes"],
        "error_bytes": s["error_bytes"],
        "align": s["align"],
        "commands": _table("commands", s.get("commands")),
        "status": _table("status", s.get("status")),
        "header": header,
        "record": record,
        "blocks": blocks,
    }


def _rust_bytes(b: bytes) -> str:
    out = []
    for c in b:
        if c == 0:
            out.append("\\0")
        elif 32 <= c < 127 and chr(c) not in '"\\':
            out.append(chr(c))
        else:
            out.append(f"\\x{c:02x}")
    return 'b"' + "".join(out) + '"'


def _py_bytes(b: bytes) -> str:
    body = "".join(chr(c) if 32 <= c < 127 and chr(c) not in '"\\' else f"\\x{c:02x}" for c in b)
    return 'b"' + body + '"'


def _doc(f: dict) -> str:
    ty = f["type"]
    shape = f"[{f['count']}]" if ty == "bytes" or f["count"] > 1 else ""
    return f"{ty}{shape}: {f['doc']}"


def generate_rust(s: dict) -> str:
    L = [
        "//! The EnvPool shared-memory layout. Generated by train/codegen/gen_shm_layout.py",
        "//! from train/shm_layout.toml: do not edit (`gen_shm_layout.py --check` in `make test`).",
        "",
        "/// The file's first bytes.",
        f"pub const MAGIC: &[u8; {len(s['magic'])}] = {_rust_bytes(s['magic'])};",
        "/// Layout version (the header's `version`).",
        f"pub const VERSION: u32 = {s['version']};",
        "/// The header's size, bytes.",
        f"pub const HEADER_BYTES: usize = {s['header_bytes']};",
        "/// One env's control record, bytes.",
        f"pub const RECORD_BYTES: usize = {s['record_bytes']};",
        "/// One env's error text, bytes.",
        f"pub const ERROR_BYTES: usize = {s['error_bytes']};",
        "/// Every block starts at a multiple of this, bytes.",
        f"pub const ALIGN: usize = {s['align']};",
        "",
    ]
    for name, value in s["commands"]:
        L.append(f"/// Command `{name}` (the record's `cmd`).")
        L.append(f"pub const CMD_{name.upper()}: u32 = {value};")
    for name, value in s["status"]:
        L.append(f"/// Status `{name}` (the record's `status`).")
        L.append(f"pub const STATUS_{name.upper()}: u32 = {value};")
    names = ", ".join(f'"{b}"' for b in s["blocks"])
    L += [
        "",
        "/// The blocks after the header, in file order (the header's `offsets`).",
        f"pub const BLOCKS: [&str; {len(s['blocks'])}] = [{names}];",
        "",
        "/// Index of each block in [`BLOCKS`].",
        "pub mod block {",
    ]
    for i, b in enumerate(s["blocks"]):
        L.append(f"    pub const {b.upper()}: usize = {i};")
    L.append("}")
    for mod, what, fields in (
        ("hdr", "the header (from the file's start)", s["header"]),
        ("rec", "an env's control record (from the record's start)", s["record"]),
    ):
        L += ["", f"/// Byte offsets of the fields of {what}.", f"pub mod {mod} {{"]
        for f in fields:
            L.append(f"    /// {_doc(f)}")
            L.append(f"    pub const {f['name'].upper()}: usize = {f['offset']};")
        L.append("}")
    return "\n".join(L) + "\n"


def generate_python(s: dict) -> str:
    L = [
        '"""The EnvPool shared-memory layout.',
        "",
        "Generated by train/codegen/gen_shm_layout.py from train/shm_layout.toml: do not",
        "edit (``gen_shm_layout.py --check`` in ``make test``).",
        '"""',
        "",
        f"MAGIC = {_py_bytes(s['magic'])}",
        f"VERSION = {s['version']}",
        f"HEADER_BYTES = {s['header_bytes']}",
        f"RECORD_BYTES = {s['record_bytes']}",
        f"ERROR_BYTES = {s['error_bytes']}",
        f"ALIGN = {s['align']}",
        "",
    ]
    for name, value in s["commands"]:
        L.append(f"CMD_{name.upper()} = {value}")
    for name, value in s["status"]:
        L.append(f"STATUS_{name.upper()} = {value}")
    L += ["", "#: The blocks after the header, in file order (the header's ``offsets``)."]
    L.append("BLOCKS = (")
    L += [f'    "{b}",' for b in s["blocks"]]
    L.append(")")
    for prefix, var, what, fields in (
        ("HDR", "HEADER_FIELDS", "the header (from the file's start)", s["header"]),
        ("REC", "RECORD_FIELDS", "an env's control record (from its start)", s["record"]),
    ):
        L += ["", f"# Byte offsets of the fields of {what}.", ""]
        for f in fields:
            L += textwrap.wrap(_doc(f), 96, initial_indent="#: ", subsequent_indent="#: ")
            L.append(f"{prefix}_{f['name'].upper()} = {f['offset']}")
        L += ["", f"#: name: (offset, struct format) of each field of {what}.", f"{var} = {{"]
        for f in fields:
            L.append(f'    "{f["name"]}": ({f["offset"]}, "{f["fmt"]}"),')
        L.append("}")
    return "\n".join(L) + "\n"


def rustfmt(code: str) -> str:
    """Format generated Rust as `cargo fmt` would (the message generator's
    formatter, ``msgs/codegen/gen_msgs.py``), its errors as SpecError."""
    sys.path.insert(0, str(ROOT / "msgs" / "codegen"))
    try:
        import gen_msgs
    finally:
        sys.path.pop(0)
    try:
        return gen_msgs.rustfmt(code)
    except gen_msgs.MsgError as e:
        raise SpecError(str(e)) from e


def outputs(spec_text: str | None = None) -> dict[Path, str]:
    s = load(SPEC.read_text(encoding="utf-8") if spec_text is None else spec_text)
    return {RUST_OUT: rustfmt(generate_rust(s)), PY_OUT: generate_python(s)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="verify the committed outputs")
    args = ap.parse_args(argv)
    try:
        files = outputs()
    except SpecError as e:
        print(f"gen_shm_layout: {e}", file=sys.stderr)
        return 2
    stale = []
    for path, text in files.items():
        current = path.read_text(encoding="utf-8") if path.exists() else None
        if current == text:
            continue
        if args.check:
            stale.append(str(path.relative_to(ROOT)))
        else:
            path.write_text(text, encoding="utf-8")
            print(f"wrote {path.relative_to(ROOT)}")
    if stale:
        print(
            "gen_shm_layout: stale generated files (run train/codegen/gen_shm_layout.py): "
            + ", ".join(stale),
            file=sys.stderr,
        )
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
