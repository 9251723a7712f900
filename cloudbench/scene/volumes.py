"""Density grids on disk: Mitsuba `.vol` (read and write) and NumPy `.npy` (OpenVDB: `vdb.py`).

In memory a density grid is a float32 array indexed ``[x, y, z]`` (the order
of ``volume.resolution``); methods that upload it elsewhere transpose it.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

import numpy as np

from cloudbench import atomic
from cloudbench.errors import SceneError


def cache_folder(name: str, override: str | os.PathLike | None = None) -> Path:
    """A cache of the scene package's (OpenVDB conversions, generated grids): `override` where set (tests), else
    $CLOUDBENCH_CACHE/NAME, else cloudbench/NAME in the user's cache ($XDG_CACHE_HOME or ~/.cache)."""
    if override is not None:
        return Path(override)
    if os.environ.get("CLOUDBENCH_CACHE"):
        return Path(os.environ["CLOUDBENCH_CACHE"]) / name
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "cloudbench" / name


_VOL_HEADER = struct.Struct("<3sBiiiii6f")  # magic, version, encoding, nx, ny, nz, channels, bbox
_VOL_FLOAT32 = 1
MAX_VOXELS = 1024**3  # a dense grid above this (4 GiB of float32) is refused, generated or read


def check_density(density: np.ndarray, where: str) -> np.ndarray:
    """Validate a density grid: 3-D, non-empty, finite, non-negative. Returns float32 [x, y, z]."""
    arr = np.asarray(density)
    if arr.ndim != 3:
        raise SceneError(f"{where}: density must be a 3-D array [x, y, z], got shape {arr.shape}")
    if min(arr.shape) < 1:
        raise SceneError(f"{where}: density grid is empty, shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise SceneError(f"{where}: density must be real numbers, got dtype {arr.dtype}")
    arr = arr.astype(np.float32, copy=False)
    bad = ~np.isfinite(arr)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise SceneError(f"{where}: {int(bad.sum())} non-finite voxels, first at [x, y, z] = {list(idx)} "
                         f"with value {arr[idx]}")
    if (arr < 0).any():
        idx = tuple(int(i) for i in np.argwhere(arr < 0)[0])
        raise SceneError(f"{where}: {int((arr < 0).sum())} negative voxels, first at [x, y, z] = {list(idx)} "
                         f"with value {arr[idx]}")
    return np.ascontiguousarray(arr)


def read_vol(path: str | os.PathLike) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
    """Read a Mitsuba grid volume file. Returns (density [x, y, z], (bbox_min, bbox_max))."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SceneError(f"volume file {str(path)!r}: cannot read ({exc.strerror})") from None
    if len(raw) < _VOL_HEADER.size:
        raise SceneError(f"volume file {str(path)!r}: {len(raw)} bytes is shorter than the "
                         f"{_VOL_HEADER.size}-byte .vol header (empty or truncated)")
    magic, version, encoding, nx, ny, nz, channels, *bbox = _VOL_HEADER.unpack_from(raw)
    if magic != b"VOL":
        raise SceneError(f"volume file {str(path)!r}: magic {magic!r} is not b'VOL' (not a Mitsuba .vol file)")
    if version != 3:
        raise SceneError(f"volume file {str(path)!r}: version {version}, only version 3 is supported")
    if encoding != _VOL_FLOAT32:
        raise SceneError(f"volume file {str(path)!r}: encoding {encoding}, only 1 (float32) is supported")
    if channels != 1:
        raise SceneError(f"volume file {str(path)!r}: {channels} channels, a density grid has 1")
    if min(nx, ny, nz) < 1:
        raise SceneError(f"volume file {str(path)!r}: resolution {[nx, ny, nz]} has an empty axis")
    expected = _VOL_HEADER.size + 4 * nx * ny * nz
    if len(raw) != expected:
        raise SceneError(f"volume file {str(path)!r}: {len(raw)} bytes, but a {nx}x{ny}x{nz} float32 grid "
                         f"needs {expected} (truncated or mismatched)")
    data = np.frombuffer(raw, dtype="<f4", offset=_VOL_HEADER.size).reshape(nz, ny, nx)
    density = check_density(data.transpose(2, 1, 0), f"volume file {str(path)!r}")
    return density, (np.array(bbox[:3], np.float64), np.array(bbox[3:], np.float64))


def write_vol(path: str | os.PathLike, density: np.ndarray, box_min=(0, 0, 0), box_max=(1, 1, 1)) -> None:
    """Write a density grid [x, y, z] as a Mitsuba .vol file (atomically)."""
    density = check_density(density, f"volume for {str(path)!r}")
    nx, ny, nz = density.shape
    header = _VOL_HEADER.pack(b"VOL", 3, _VOL_FLOAT32, nx, ny, nz, 1, *map(float, box_min), *map(float, box_max))
    payload = header + np.ascontiguousarray(density.transpose(2, 1, 0), dtype="<f4").tobytes()
    atomic.write_bytes(path, payload)


def read_npy(path: str | os.PathLike) -> np.ndarray:
    path = Path(path)
    try:
        arr = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise SceneError(f"volume file {str(path)!r}: no such file") from None
    except (ValueError, OSError, EOFError) as exc:
        raise SceneError(f"volume file {str(path)!r}: not a readable .npy array ({exc})") from None
    return check_density(arr, f"volume file {str(path)!r}")
