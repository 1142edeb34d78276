#!/usr/bin/env python3
"""Golden CDR files for every message type, serialized by Cyclone DDS.

For each case this writes `<pkg>__<Type>__<case>.json` (the value, as
`visdyn_bridge.msgs._convert.to_plain` gives it) and `<...>.cdr` (the bytes
Cyclone DDS puts on the wire for it, encapsulation header included). The
Rust test `msgs/tests/golden.rs` decodes every `.cdr` to the `.json` value
and encodes the value back to the same bytes; `bridge_py/tests/test_golden.py`
decodes them with two outside readers (mcap-ros2-support, rosbags).

Cases, per type: `default` (every field at its default: empty strings and
sequences), `typical` (seeded random values, unicode strings) and `large`
(long sequences and strings); plus a 224x224 rgb8 image and a full
projectile array.

    generate.py            write the files
    generate.py --verify   exit 1 if the committed files differ from what
                           Cyclone DDS gives today (nothing is written)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import random
import struct
import sys
import typing
from pathlib import Path

from cyclonedds.idl import IdlStruct

from visdyn_bridge.msgs import ALL_TYPES
from visdyn_bridge.msgs._convert import to_plain

HERE = Path(__file__).resolve().parent

INT_RANGES = {
    "int8": (-(2**7), 2**7 - 1),
    "uint8": (0, 2**8 - 1),
    "int16": (-(2**15), 2**15 - 1),
    "uint16": (0, 2**16 - 1),
    "int32": (-(2**31), 2**31 - 1),
    "uint32": (0, 2**32 - 1),
    "int64": (-(2**63), 2**63 - 1),
    "uint64": (0, 2**64 - 1),
}
WORDS = ["world", "camera_link", "base_link", "кадр", "ü", "🚁 drone", "门", "", "a b", "tab\tnl\n"]


@dataclasses.dataclass
class Sizes:
    seq: tuple[int, int]
    text: tuple[int, int]


TYPICAL = Sizes(seq=(1, 4), text=(1, 3))
LARGE = Sizes(seq=(50, 120), text=(200, 400))


def f32(x: float) -> float:
    """The float32 nearest to x, so JSON round-trips it exactly."""
    return struct.unpack("<f", struct.pack("<f", x))[0]


class Filler:
    """Seeded random values that are valid for their type (semantically too:
    an image's data length matches its height and step, and so on)."""

    def __init__(self, seed: int, sizes: Sizes):
        self.rng = random.Random(seed)
        self.sizes = sizes
        self.depth = 0  # nesting level: only the outer message gets large sizes

    def seq_len(self) -> int:
        return self.rng.randint(*(self.sizes.seq if self.depth <= 1 else TYPICAL.seq))

    def text(self) -> str:
        n = self.rng.randint(*self.sizes.text)
        return "_".join(self.rng.choice(WORDS) for _ in range(n))

    def scalar(self, idl: str):
        r = self.rng
        if idl in INT_RANGES:
            lo, hi = INT_RANGES[idl]
            return r.choice([lo, hi, 0, r.randint(lo, hi)])
        if idl == "float64":
            return r.choice([0.0, -0.0, 1e-300, -1.5e300, r.uniform(-1e3, 1e3)])
        if idl == "float32":
            return f32(r.choice([0.0, -0.0, 3.4e38, r.uniform(-1e3, 1e3)]))
        raise ValueError(idl)

    def value(self, annotation):
        """A value for a field declared with `annotation`."""
        if annotation is bool:
            return self.rng.random() < 0.5
        if annotation is str:
            return self.text()
        if isinstance(annotation, type) and issubclass(annotation, IdlStruct):
            return self.message(annotation)
        meta = getattr(annotation, "__metadata__", None)
        if not meta:
            raise TypeError(f"unsupported annotation {annotation!r}")
        if isinstance(meta[0], str):  # types.int32 and friends: Annotated[int, "int32"]
            return self.scalar(meta[0])
        kind = type(meta[0]).__name__
        if kind == "bounded_str":  # the bound counts UTF-8 octets, as in IDL
            text = self.text()
            while len(text.encode()) > meta[0].max_length:
                text = text[:-1]
            return text
        if kind in ("sequence", "array"):
            sub = meta[0].subtype
            n = meta[0].length if kind == "array" else self.seq_len()
            if kind == "sequence" and meta[0].max_length:
                n = min(n, meta[0].max_length)
            if getattr(sub, "__metadata__", None) == ("uint8",):
                return bytes(self.rng.randrange(256) for _ in range(n))
            return [self.value(sub) for _ in range(n)]
        raise TypeError(f"unsupported annotation {annotation!r}")

    def message(self, cls):
        hints = typing.get_type_hints(cls, include_extras=True)
        self.depth += 1
        msg = cls(**{f.name: self.value(hints[f.name]) for f in dataclasses.fields(cls)})
        self.depth -= 1
        fix = FIXUPS.get(cls.ROS_TYPE_NAME)
        if fix:
            fix(self, msg)
        return msg


def fix_time(f: Filler, m) -> None:
    m.nanosec %= 1_000_000_000


def fix_image(f: Filler, m) -> None:
    m.height, m.width = f.rng.randint(1, 6), f.rng.randint(1, 6)
    m.encoding = f.rng.choice(["rgb8", "bgr8", "mono8", "rgba8"])
    bpp = {"rgb8": 3, "bgr8": 3, "mono8": 1, "rgba8": 4}[m.encoding]
    m.is_bigendian = 0
    m.step = m.width * bpp + f.rng.randint(0, 3)  # rows may be padded
    m.data = bytes(f.rng.randrange(256) for _ in range(m.height * m.step))


def fix_projectile_array(f: Filler, m) -> None:
    m.max_projectiles = max(m.max_projectiles % 1000, len(m.projectiles))


def fix_dynamics(f: Filler, m) -> None:
    m.token_count = f.rng.randint(1, 5)
    m.token_dim = f.rng.randint(1, 8)
    m.tokens = [f32(f.rng.uniform(-3, 3)) for _ in range(m.token_count * m.token_dim)]
    m.token_presence = [f32(f.rng.random()) for _ in range(m.token_count)]
    m.horizons_s = [f32(h) for h in (0.25, 0.5, 1.0)[: f.rng.randint(0, 3)]]
    n = m.token_count * (1 + len(m.horizons_s)) * 3
    m.predicted_positions = [f32(f.rng.uniform(-20, 20)) for _ in range(n)]


FIXUPS = {
    "builtin_interfaces/msg/Time": fix_time,
    "sensor_msgs/msg/Image": fix_image,
    "visdyn_msgs/msg/ProjectileArray": fix_projectile_array,
    "visdyn_msgs/msg/DynamicsEstimate": fix_dynamics,
}


def special_cases() -> dict[tuple[str, str], IdlStruct]:
    """Hand-made cases: the image sizes and projectile counts the system uses."""
    from visdyn_bridge.msgs import builtin_interfaces, sensor_msgs, std_msgs, visdyn_msgs

    rng = random.Random(224)
    header = std_msgs.Header(
        stamp=builtin_interfaces.Time(sec=12, nanosec=345_678_901), frame_id="camera_link"
    )
    image = sensor_msgs.Image(
        header=header,
        height=224,
        width=224,
        encoding="rgb8",
        is_bigendian=0,
        step=224 * 3,
        data=bytes(rng.randrange(256) for _ in range(224 * 224 * 3)),
    )
    filler = Filler(7, TYPICAL)
    projectiles = [filler.message(visdyn_msgs.Projectile) for _ in range(3)]
    full = visdyn_msgs.ProjectileArray(
        header=std_msgs.Header(frame_id="world"), max_projectiles=3, projectiles=projectiles
    )
    return {
        ("sensor_msgs/msg/Image", "rgb8_224"): image,
        ("visdyn_msgs/msg/ProjectileArray", "full"): full,
    }


def all_cases() -> dict[tuple[str, str], IdlStruct]:
    cases: dict[tuple[str, str], IdlStruct] = {}
    for i, (name, cls) in enumerate(sorted(ALL_TYPES.items())):
        cases[(name, "default")] = cls()
        cases[(name, "typical")] = Filler(1000 + i, TYPICAL).message(cls)
        cases[(name, "large")] = Filler(2000 + i, LARGE).message(cls)
    cases.update(special_cases())
    return cases


def stem(type_name: str, case: str) -> str:
    pkg, _, t = type_name.split("/")
    return f"{pkg}__{t}__{case}"


def render() -> dict[Path, bytes]:
    files: dict[Path, bytes] = {}
    for (type_name, case), msg in all_cases().items():
        s = stem(type_name, case)
        doc = {"type": type_name, "case": case, "value": to_plain(msg)}
        files[HERE / f"{s}.json"] = (
            json.dumps(doc, ensure_ascii=False, indent=None) + "\n"
        ).encode()
        files[HERE / f"{s}.cdr"] = msg.serialize()
    return files


def main() -> int:
    ap = argparse.ArgumentParser(description="golden CDR files from Cyclone DDS")
    ap.add_argument("--verify", action="store_true", help="compare, do not write")
    args = ap.parse_args()
    files = render()
    existing = {p for p in HERE.iterdir() if p.suffix in (".json", ".cdr")}
    if args.verify:
        bad = [p.name for p, b in files.items() if not p.exists() or p.read_bytes() != b]
        extra = sorted(p.name for p in existing - set(files))
        if bad or extra:
            print(
                f"golden: {len(bad)} stale or missing: {bad[:10]}; "
                f"{len(extra)} unexpected: {extra[:10]}",
                file=sys.stderr,
            )
            return 1
        print(f"golden: {len(files)} files verified")
        return 0
    for p in existing - set(files):
        p.unlink()
    for p, b in files.items():
        p.write_bytes(b)
    print(f"golden: wrote {len(files)} files to {HERE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
