"""Small procedural textures and a dependency-free PNG writer.

pybullet loads textures from files only, so textures are written once per
process into a temporary folder (removed at exit), keyed by their content.
"""

from __future__ import annotations

import atexit
import hashlib
import os
import shutil
import struct
import tempfile
import zlib
from pathlib import Path

import numpy as np

_CACHE_DIR: Path | None = None


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an (H, W, 3) uint8 image as an 8-bit RGB PNG."""
    img = np.ascontiguousarray(rgb, dtype=np.uint8)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"write_png: expected (H, W, 3) uint8, got shape {img.shape}")
    h, w, _ = img.shape
    # filter type 0 (None) per row
    raw = np.concatenate([np.zeros((h, 1), np.uint8), img.reshape(h, w * 3)], axis=1)

    def chunk(tag: bytes, data: bytes) -> bytes:
        crc = zlib.crc32(tag + data) & 0xFFFFFFFF
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", crc)

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    data = (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw.tobytes(), 9))
        + chunk(b"IEND", b"")
    )
    path = Path(path)
    path.write_bytes(data)
    return path


#: The folder to write texture files into, owned by whoever sets it (the
#: trainer's EnvPool gives each worker one inside its own folder, removed with
#: it even when the worker is killed); unset, a temp folder removed at exit.
TEXTURE_DIR_ENV = "VISDYN_TEXTURE_DIR"


def _cache_dir() -> Path:
    global _CACHE_DIR
    if _CACHE_DIR is None:
        given = os.environ.get(TEXTURE_DIR_ENV)
        if given:
            _CACHE_DIR = Path(given)
            _CACHE_DIR.mkdir(parents=True, exist_ok=True)
        else:
            _CACHE_DIR = Path(tempfile.mkdtemp(prefix="visdyn_tex_"))
            atexit.register(shutil.rmtree, _CACHE_DIR, True)
    return _CACHE_DIR


def texture_file(rgb: np.ndarray) -> str:
    """A PNG file holding ``rgb`` (written once per process per content)."""
    digest = hashlib.sha1(np.ascontiguousarray(rgb).tobytes()).hexdigest()[:16]
    path = _cache_dir() / f"{digest}.png"
    if not path.exists():
        write_png(path, rgb)
    return str(path)


def _u8(c: np.ndarray) -> np.ndarray:
    return np.clip(np.round(np.asarray(c) * 255.0), 0, 255).astype(np.uint8)


def checker(color_a, color_b, size: int = 64, squares: int = 8) -> np.ndarray:
    idx = np.arange(size) * squares // size
    mask = (idx[:, None] + idx[None, :]) % 2 == 0
    out = np.empty((size, size, 3), np.uint8)
    out[mask] = _u8(color_a)
    out[~mask] = _u8(color_b)
    return out


def noise(color, rng: np.random.Generator, size: int = 64, amplitude: float = 0.25) -> np.ndarray:
    """Blotchy value noise around ``color`` (two octaves, bilinear)."""
    base = np.asarray(color, dtype=np.float64)
    field = np.zeros((size, size))
    for cells, weight in ((4, 0.65), (16, 0.35)):
        grid = rng.uniform(-1.0, 1.0, (cells + 1, cells + 1))
        t = np.linspace(0.0, cells, size, endpoint=False)
        i = t.astype(int)
        f = t - i
        a = grid[i][:, i] * (1 - f)[None, :] + grid[i][:, i + 1] * f[None, :]
        b = grid[i + 1][:, i] * (1 - f)[None, :] + grid[i + 1][:, i + 1] * f[None, :]
        field += weight * (a * (1 - f)[:, None] + b * f[:, None])
    img = base[None, None, :] * (1.0 + amplitude * field[:, :, None])
    return _u8(img)


def stripes(color_a, color_b, size: int = 64, bands: int = 6) -> np.ndarray:
    idx = (np.arange(size) * bands // size) % 2 == 0
    out = np.empty((size, size, 3), np.uint8)
    out[:, idx] = _u8(color_a)
    out[:, ~idx] = _u8(color_b)
    return out


def quad_obj(half_m: float, tiles: float) -> str:
    """A square ground quad (+-half_m, z = 0, normal +z) as a Wavefront OBJ
    file with UVs running 0..tiles (textures repeat). A file, not an
    in-memory mesh: pybullet's EGL renderer crashes on in-memory meshes."""
    key = f"quad_{half_m:.3f}_{tiles:.3f}"
    path = _cache_dir() / f"{key}.obj"
    if not path.exists():
        h, t = half_m, tiles
        path.write_text(
            f"v {-h} {-h} 0\nv {h} {-h} 0\nv {h} {h} 0\nv {-h} {h} 0\n"
            f"vt 0 0\nvt {t} 0\nvt {t} {t}\nvt 0 {t}\n"
            "vn 0 0 1\n"
            "f 1/1/1 2/2/1 3/3/1\nf 1/1/1 3/3/1 4/4/1\n"
        )
    return str(path)
