"""Plain-data views of messages: dicts of JSON-able values and back.

`to_plain(msg)` gives nested dicts, lists, numbers and strings, with every
`bytes` value as `{"$base64": "..."}`; `from_plain(cls, data)` builds the
message again, checking that every field is known and present. Golden files
and tests use it; so can tools that log messages as JSON.
"""

from __future__ import annotations

import base64
import dataclasses
import typing
from typing import Any

from cyclonedds.idl import IdlStruct


def to_plain(value: Any) -> Any:
    """A JSON-able view of a message (or of one of its field values)."""
    if isinstance(value, IdlStruct):
        return {f.name: to_plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (bytes, bytearray)):
        return {"$base64": base64.b64encode(bytes(value)).decode("ascii")}
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    return value


def _element_class(annotation: Any) -> type | None:
    """The message class a field (or its sequence/array elements) holds, if any."""
    if isinstance(annotation, type) and issubclass(annotation, IdlStruct):
        return annotation
    subtype = getattr(annotation, "__metadata__", None)
    if subtype:  # cyclonedds.idl.types.sequence[...] / array[...] are Annotated
        inner = getattr(subtype[0], "subtype", None)
        if isinstance(inner, type) and issubclass(inner, IdlStruct):
            return inner
    return None


def from_plain(cls: type, data: dict) -> Any:
    """Builds a message of class `cls` from `to_plain`'s output."""
    if not isinstance(data, dict):
        raise TypeError(f"{cls.__name__}: expected a dict, got {type(data).__name__}")
    hints = typing.get_type_hints(cls, include_extras=True)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = set(data) - set(names)
    missing = set(names) - set(data)
    if unknown or missing:
        raise KeyError(
            f"{cls.__name__}: unknown fields {sorted(unknown)}, missing {sorted(missing)}"
        )
    kwargs = {}
    for name in names:
        raw = data[name]
        sub = _element_class(hints[name])
        if isinstance(raw, dict) and set(raw) == {"$base64"}:
            kwargs[name] = base64.b64decode(raw["$base64"])
        elif sub is not None and isinstance(raw, list):
            kwargs[name] = [from_plain(sub, v) for v in raw]
        elif sub is not None:
            kwargs[name] = from_plain(sub, raw)
        else:
            kwargs[name] = raw
    return cls(**kwargs)
