"""Shared fixtures for the integration tests: the Rust binaries and a
domain id of each test's own."""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
_domains = itertools.count()


def rust_bin_dir() -> Path:
    """Where `cargo build` put the binaries (scripts/env.sh sets CARGO_TARGET_DIR)."""
    target = Path(os.environ.get("CARGO_TARGET_DIR", ROOT / "target"))
    return target / os.environ.get("VISDYN_CARGO_PROFILE", "debug")


@pytest.fixture
def rust_bin():
    """Path to a Rust binary of the workspace; fails (not skips) when missing."""

    def find(name: str) -> Path:
        path = rust_bin_dir() / name
        if not path.exists():
            pytest.fail(f"{path} not found: build the workspace first (make test does)")
        return path

    return find


@pytest.fixture
def domain_id() -> int:
    """A DDS domain for this test alone: 100..199, by process and test order,
    so parallel runs and tests do not cross-talk."""
    return 100 + (os.getpid() * 7 + next(_domains)) % 100
