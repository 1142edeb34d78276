"""The seed registry (``seeds.toml`` at the repository root): which seeds
train, validate and test. ``block("test")`` is the README table's block."""

from __future__ import annotations

import functools
import tomllib
from dataclasses import dataclass
from pathlib import Path

REGISTRY = Path(__file__).resolve().parents[2] / "seeds.toml"


@dataclass(frozen=True)
class Block:
    name: str
    first: int
    count: int
    use: str

    @property
    def seeds(self) -> range:
        return range(self.first, self.first + self.count)

    def holds(self, first: int, count: int = 1) -> bool:
        return self.first <= first and first + count <= self.first + self.count


@functools.cache
def blocks() -> dict[str, Block]:
    """Every block of the registry, checked: names unique, no two overlap."""
    try:
        data = tomllib.loads(REGISTRY.read_text())
    except OSError as e:
        raise RuntimeError(f"seed registry {REGISTRY} unreadable: {e}") from e
    out: dict[str, Block] = {}
    for b in data.get("block", []):
        blk = Block(str(b["name"]), int(b["first"]), int(b["count"]), str(b["use"]).strip())
        if blk.name in out or blk.count < 1 or blk.first < 0:
            raise RuntimeError(f"seed registry {REGISTRY}: block {blk.name!r} repeated or empty")
        for other in out.values():
            if blk.first < other.first + other.count and other.first < blk.first + blk.count:
                raise RuntimeError(
                    f"seed registry {REGISTRY}: blocks {other.name!r} and {blk.name!r} overlap"
                )
        out[blk.name] = blk
    return out


def block(name: str) -> Block:
    try:
        return blocks()[name]
    except KeyError:
        raise RuntimeError(f"seed registry {REGISTRY} has no block {name!r}") from None


def block_of(first: int, count: int = 1) -> Block | None:
    """The block that holds seeds first .. first + count - 1, if one does."""
    return next((b for b in blocks().values() if b.holds(first, count)), None)
