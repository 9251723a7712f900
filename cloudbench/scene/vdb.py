"""OpenVDB volumes: `volume.file = "cloud.vdb"` (with `volume.grid`) read into the scene model, and a scene's
density written back as an OpenVDB grid (docs/design.md §13).

OpenVDB's Python module is not importable here: PyPI has no current wheel, and Debian's python3-openvdb is
built against Debian's numpy 1 (beside numpy 2 it fails with `_ARRAY_API not found`). So OpenVDB runs in
the system interpreter that has it (`vdb_tool.py`, run with `-I` so nothing of this environment leaks in),
which hands over a dense `.npy` and the grid's facts; every rule about what a density grid may be is
here. A conversion is a pure function of the file's bytes and the grid name, so it is cached by their
hash (with the conversion code's): a scene loads the second time without starting OpenVDB at all.

Placement is OpenVDB's own: the voxel of index i is centred at `transform(i)` and spans i - 0.5 .. i + 0.5
(the tools' `indexToWorld`, and their cell-centred sampling). The dense grid covers the active voxels'
bounding box [i_min, i_max], so its box is `transform(i_min - 0.5) .. transform(i_max + 0.5)`.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cloudbench import atomic
from cloudbench.errors import EnvironmentError_, SceneError

from .volumes import MAX_VOXELS, cache_folder, check_density

INTERPRETER_ENV = "CLOUDBENCH_OPENVDB_PYTHON"  # a Python that can import openvdb (or pyopenvdb)
DEFAULT_INTERPRETER = "/usr/bin/python3"  # Debian's, where setup.sh installs python3-openvdb
TOOL = Path(__file__).with_name("vdb_tool.py")
TOOL_TIMEOUT_S = 900  # a 1024^3 grid takes minutes; past this the interpreter is hung, not busy
CACHE_DIR: Path | None = None  # tests point this at a temporary folder
# A transform whose linear part has off-diagonal terms above this (relative to its largest term) is rotated
# or sheared: no axis-aligned box holds it. Below it is float noise from a writer's matrix arithmetic.
_AXIS_ALIGNED_TOLERANCE = 1e-9


@dataclass(frozen=True)
class VdbVolume:
    density: np.ndarray  # float32 [x, y, z] over the active bounding box, x increasing with world x
    box_min: np.ndarray  # world box: the outer faces of the bounding box's voxels
    box_max: np.ndarray
    index_min: tuple  # OpenVDB index of the bounding box's first voxel, as in the file
    index_max: tuple
    index_to_world: list  # 4x4, world = M @ [i, j, k, 1]


def cache_dir() -> Path:
    return cache_folder("vdb", CACHE_DIR)


def interpreter() -> str:
    return os.environ.get(INTERPRETER_ENV) or DEFAULT_INTERPRETER


def _needs_openvdb(detail: str) -> EnvironmentError_:
    return EnvironmentError_(
        f"OpenVDB volumes need OpenVDB's Python module in a system interpreter ({detail}): on Debian, "
        f"apt-get install python3-openvdb (setup.sh does), or set {INTERPRETER_ENV} to a Python that can "
        f"import openvdb or pyopenvdb")


def _run_tool(where: str, command: str, *args) -> dict:
    """Run one tool command; its JSON result comes through a file (OpenVDB prints warnings to stdout)."""
    python = interpreter()
    with tempfile.TemporaryDirectory(prefix="cloudbench-vdb-") as scratch:
        result = Path(scratch) / "result.json"
        try:
            done = subprocess.run([python, "-I", str(TOOL), str(result), command, *map(str, args)],
                                  capture_output=True, text=True, timeout=TOOL_TIMEOUT_S)
        except FileNotFoundError:
            raise _needs_openvdb(f"{python} does not exist") from None
        except subprocess.TimeoutExpired:
            raise EnvironmentError_(f"{where}: OpenVDB ({python} {TOOL.name} {command}) did not finish in "
                                    f"{TOOL_TIMEOUT_S} s") from None
        try:
            return json.loads(result.read_text())
        except (OSError, json.JSONDecodeError):
            output = (done.stderr + done.stdout).strip().splitlines()
            last = output[-1] if output else f"exit status {done.returncode}"
            if "ModuleNotFoundError" in done.stderr or "ImportError" in done.stderr:
                raise _needs_openvdb(f"{python}: {last}") from None
            raise EnvironmentError_(f"{where}: OpenVDB ({python} {TOOL.name} {command}) failed with exit status "
                                    f"{done.returncode}: {last}") from None


def _file_hash(path: Path) -> str:
    h = hashlib.sha256()
    try:
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 22), b""):
                h.update(block)
    except OSError as exc:
        raise SceneError(f"volume file {str(path)!r}: cannot read ({exc.strerror})") from None
    return h.hexdigest()


def _code_hash() -> str:
    """The conversion's code, both sides: a fix to either makes new conversions instead of reusing old ones."""
    return hashlib.sha256(TOOL.read_bytes() + Path(__file__).read_bytes()).hexdigest()


def _axis_scales(m: np.ndarray, where: str, info: dict) -> np.ndarray:
    """The per-axis voxel size (signed) of an axis-aligned transform; a rotation or shear is an error."""
    linear = m[:3, :3]
    largest = float(np.abs(linear).max())
    off_diagonal = linear - np.diag(np.diag(linear))
    if largest == 0.0 or np.abs(off_diagonal).max() > _AXIS_ALIGNED_TOLERANCE * largest:
        rows = "; ".join(" ".join(f"{v:.6g}" for v in row) for row in linear)
        raise SceneError(f"{where}: transform ({info['map']}) is rotated or sheared, linear part [{rows}]: the "
                         f"scene model needs index axes along the world axes")
    scales = np.diag(linear).copy()
    if np.any(scales == 0.0):
        raise SceneError(f"{where}: transform ({info['map']}) has a zero voxel size, {scales.tolist()}")
    return scales


def read_vdb(path: str | os.PathLike, grid: str = "density") -> VdbVolume:
    path = Path(path)
    where = f"volume file {str(path)!r}, grid {grid!r}"
    if not path.is_file():
        raise SceneError(f"volume file {str(path)!r}: no such file")
    key = hashlib.sha256(f"{_file_hash(path)}/{grid}/{_code_hash()}".encode()).hexdigest()[:24]
    cached = _cached(key)
    if cached is not None:
        return cached

    info = _run_tool(where, "inspect", path, grid)
    if "error" in info:
        raise SceneError(f"volume file {str(path)!r}: OpenVDB cannot read it ({info['error']})")
    listed = info.get("grids")
    if listed is not None and sum(g["name"] == grid for g in listed) > 1:
        raise SceneError(f"{where}: {sum(g['name'] == grid for g in listed)} grids have this name; which one is "
                         f"meant is ambiguous (rename all but one)")
    if "grid_error" in info:
        raise SceneError(f"{where}: OpenVDB {info['openvdb']}'s Python module cannot read this grid "
                         f"({info['grid_error']}); a density grid holds float values")
    g = info["grid"]
    if g is None:
        have = (", ".join(f"{x['name']!r} ({x['type']})" for x in listed) or "none") if listed is not None else \
            f"not listable here: {info['grids_error']}"
        raise SceneError(f"volume file {str(path)!r}: volume.grid = {grid!r}: no such grid (the file has: {have})")
    if g["type"] != "float":
        raise SceneError(f"{where}: holds {g['type']} values; a density grid holds float")
    if g["class"].lower().replace("_", " ") == "level set":
        raise SceneError(f"{where}: is a level set (a signed distance to a surface), not a density")
    if not g["linear"]:
        raise SceneError(f"{where}: transform {g['map']} is not linear (a frustum or other non-uniform map: the "
                         f"voxel size varies across the grid); the scene model needs a regular grid")
    m = np.array(g["index_to_world"], dtype=np.float64)
    scales = _axis_scales(m, where, g)
    if g["bbox_min"] is not None and g["bbox_max"] is not None:
        _check_size(np.array(g["bbox_max"]) - np.array(g["bbox_min"]) + 1, where)

    with tempfile.TemporaryDirectory(prefix="cloudbench-vdb-") as scratch:
        out = Path(scratch) / "dense.npy"
        facts = _run_tool(where, "read", path, grid, out, MAX_VOXELS)
        if "error" in facts:
            raise SceneError(f"{where}: OpenVDB cannot read the grid ({facts['error']})")
        if facts["background"] != 0.0:
            raise SceneError(f"{where}: background value {facts['background']!r}; a density grid's background "
                             f"(the value of every voxel not stored) must be 0")
        if facts["active_voxels"] == 0:
            raise SceneError(f"{where}: has no active voxels")
        i_min, i_max = np.array(facts["bbox_min"]), np.array(facts["bbox_max"])
        _check_size(i_max - i_min + 1, where)
        dense = np.load(out)
    _check_values(dense, i_min, where)

    # Box of the outer voxel faces, per axis; a negative scale runs index against world, so flip that axis.
    faces = np.stack([m[:3, 3] + scales * (i_min - 0.5), m[:3, 3] + scales * (i_max + 0.5)])
    for axis in np.flatnonzero(scales < 0):
        dense = np.flip(dense, axis=int(axis))
    volume = VdbVolume(check_density(dense, where), faces.min(axis=0), faces.max(axis=0),
                       tuple(int(i) for i in i_min), tuple(int(i) for i in i_max), m.tolist())
    _store(key, volume)
    return volume


def _check_size(dims: np.ndarray, where: str) -> None:
    voxels = int(np.prod(dims.astype(np.int64)))
    if voxels > MAX_VOXELS:
        raise SceneError(f"{where}: active bounding box {dims.tolist()} is {voxels} voxels dense, above the limit "
                         f"of {MAX_VOXELS} (1024^3)")


def _check_values(dense: np.ndarray, i_min: np.ndarray, where: str) -> None:
    """NaN, Inf and negative voxels, named by their OpenVDB index (where a user finds them in the file)."""
    for what, bad in (("non-finite", ~np.isfinite(dense)), ("negative", dense < 0)):
        if bad.any():
            first = np.argwhere(bad)[0]
            ijk = (i_min + first).tolist()
            raise SceneError(f"{where}: {int(bad.sum())} {what} voxels, first at OpenVDB index {ijk} with value "
                             f"{dense[tuple(first)]}")


def _cached(key: str) -> VdbVolume | None:
    meta, array = cache_dir() / f"{key}.json", cache_dir() / f"{key}.npy"
    try:
        facts = json.loads(meta.read_text())
        density = np.load(array, allow_pickle=False)
        if density.dtype != np.float32 or list(density.shape) != facts["shape"]:
            return None
        return VdbVolume(density, np.array(facts["box_min"], np.float64), np.array(facts["box_max"], np.float64),
                         tuple(facts["index_min"]), tuple(facts["index_max"]), facts["index_to_world"])
    except (OSError, ValueError, KeyError, TypeError):
        return None  # absent, partial or from another version: converted again


def _store(key: str, v: VdbVolume) -> None:
    """Cache a validated conversion; the metadata goes last, so a half-written entry is never read."""
    try:
        with atomic.atomic_path(cache_dir() / f"{key}.npy") as tmp, open(tmp, "wb") as f:
            np.save(f, v.density)
        atomic.write_bytes(cache_dir() / f"{key}.json", json.dumps({
            "shape": list(v.density.shape), "box_min": v.box_min.tolist(), "box_max": v.box_max.tolist(),
            "index_min": list(v.index_min), "index_max": list(v.index_max),
            "index_to_world": v.index_to_world}).encode())
    except OSError:
        pass  # an unwritable cache costs a conversion next time, nothing else


def index_to_world(shape, box_min, box_max) -> np.ndarray:
    """The OpenVDB transform that puts a dense grid of `shape`, indices from 0, in the box: voxel i centred at
    box_min + (i + 0.5) * voxel size."""
    size = (np.asarray(box_max, np.float64) - np.asarray(box_min, np.float64)) / np.asarray(shape)
    m = np.diag([*size, 1.0])
    m[:3, 3] = np.asarray(box_min, np.float64) + 0.5 * size
    return m


def write_vdb(path: str | os.PathLike, density: np.ndarray, box_min, box_max, grid: str = "density",
              metadata: dict | None = None) -> None:
    """Write a density grid [x, y, z] filling [box_min, box_max] as one OpenVDB float grid (a fog volume, every
    voxel of the box active), atomically."""
    density = check_density(density, f"volume for {str(path)!r}")
    spec = {"name": grid, "index_min": [0, 0, 0], "index_to_world": index_to_world(density.shape, box_min,
                                                                                  box_max).tolist(),
            "metadata": {k: str(v) for k, v in (metadata or {}).items()}}
    with tempfile.TemporaryDirectory(prefix="cloudbench-vdb-") as scratch:
        np.save(Path(scratch) / "dense.npy", density)
        (Path(scratch) / "spec.json").write_text(json.dumps(spec))
        with atomic.atomic_path(path) as tmp:
            done = _run_tool(f"volume file {str(path)!r}", "write", tmp, Path(scratch) / "dense.npy",
                             Path(scratch) / "spec.json")
            if "error" in done:
                raise EnvironmentError_(f"OpenVDB could not write {str(path)!r}: {done['error']}")
