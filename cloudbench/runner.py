"""The one runner every experiment goes through.

An experiment is a list of cells (scene, overrides, method, parameters, repetition, extra label
columns). The runner renders each cell with the shared measuring protocol, compares it with its
reference, and appends one row to a tidy table that is rewritten atomically (Parquet and CSV) after
every cell, so an interrupted run resumes where it stopped: a cell whose key is in the table (from the same
commit) is not run again. References are rendered once and cached on disk under a key made from the scene's content
and the reference's parameters; a failed render is never cached. Cells that share a scene and a GL
method share one context and one uploaded volume.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from cloudbench import provenance
from cloudbench.errors import CloudbenchError

ROOT = provenance.ROOT
CACHE_DIR = Path(os.environ.get("CLOUDBENCH_CACHE", ROOT / "results" / "cache"))
# Bumped when a reference's code changes what it computes, so stale cached images are not reused.
REFERENCE_CODE_VERSION = 1


@dataclass(frozen=True)
class Cell:
    scene: str
    method: str
    params: tuple = ()  # sorted (name, value) pairs
    overrides: tuple = ()  # scene overrides, dotted KEY=VALUE
    labels: tuple = ()  # extra (column, value) pairs for plots: v_dot_l, fov, ...
    repetition: int = 0
    reference: tuple = ("reference", ())  # (method, sorted params) of the reference this cell is scored on

    @staticmethod
    def make(scene, method, params=None, overrides=(), labels=None, repetition=0, reference=("reference", {})):
        ref_method, ref_params = reference
        return Cell(scene, method, tuple(sorted((params or {}).items())), tuple(overrides),
                    tuple(sorted((labels or {}).items())), repetition,
                    (ref_method, tuple(sorted(ref_params.items()))))

    def key(self, scene_hash: str) -> str:
        blob = json.dumps([scene_hash, self.method, self.params, self.repetition, self.reference], default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------- reference cache


@dataclass
class Reference:
    radiance: np.ndarray
    transmittance: np.ndarray
    noise: float  # relative L2 noise floor (Mitsuba: two seeds; quadrature: Richardson error estimate)
    meta: dict = field(default_factory=dict)


def _reference_key(scene, method: str, params: dict) -> str:
    blob = json.dumps([scene.content_hash(), method, sorted(params.items()), REFERENCE_CODE_VERSION], default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def reference_for(scene, method: str = "reference", params: dict | None = None, cache_dir: Path | None = None,
                  use_cache: bool = True) -> Reference:
    """The reference image of a scene, from the cache or rendered (and then cached, atomically)."""
    from methods import get_method, render

    params = dict(params or {})
    cache_dir = Path(cache_dir or CACHE_DIR)
    folder = cache_dir / _reference_key(scene, method, params)
    if use_cache and (folder / "meta.json").exists():
        try:
            with np.load(folder / "images.npz") as data:
                meta = json.loads((folder / "meta.json").read_text())
                return Reference(data["radiance"], data["transmittance"], meta["noise"], meta)
        except (OSError, ValueError, KeyError):
            shutil.rmtree(folder, ignore_errors=True)  # a corrupt entry is re-rendered, not trusted
    cls = get_method(method)
    if method == "mitsuba":
        r = render(cls, scene, {**params, "estimate_noise": True})
        radiance, transmittance, noise = r.radiance, r.transmittance, r.stats["noise_rel_l2"]
    else:
        # deterministic quadrature, second order in its step: render at the step and at half of it, keep
        # the finer image, and estimate its remaining error by Richardson: (coarse - fine) / 3
        coarse = render(cls, scene, params)
        step = coarse.stats["step"]
        r = render(cls, scene, {**params, "step": step / 2, "shadow_step": coarse.stats["shadow_step"] / 2})
        radiance, transmittance = r.radiance, r.transmittance
        from cloudbench.metrics import rel_l2

        noise = rel_l2(coarse.radiance, radiance) / 3.0
    if not (np.isfinite(radiance).all() and np.isfinite(transmittance).all()):
        raise CloudbenchError(f"reference {method} on scene {scene.name!r} is not finite; not cached")
    meta = {"noise": float(noise), "method": method, "params": params, "scene": scene.name,
            "scene_hash": scene.content_hash(), "timings": r.timings, "commit": provenance.commit(),
            "date": provenance.now()}
    if use_cache:
        cache_dir.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=cache_dir))
        try:
            np.savez(tmp / "images.npz", radiance=radiance, transmittance=transmittance)
            (tmp / "meta.json").write_text(json.dumps(meta, indent=1, default=str))
            try:
                os.rename(tmp, folder)  # atomic: a reader sees the whole entry or none
            except OSError:  # another run cached it first
                pass
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    return Reference(radiance, transmittance, float(noise), meta)


# ---------------------------------------------------------------------------- result table


class ResultTable:
    """Rows appended one at a time; the whole table rewritten atomically after each (Parquet is the
    record, CSV a copy for people and diffs)."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.parquet, self.csv = self.folder / "table.parquet", self.folder / "table.csv"
        self.frame = self._load()

    def _load(self) -> pd.DataFrame:
        if self.parquet.exists():
            return pd.read_parquet(self.parquet)
        if self.csv.exists():
            return pd.read_csv(self.csv)
        return pd.DataFrame()

    def keys(self) -> set:
        return set(self.frame["cell_key"]) if "cell_key" in self.frame else set()

    def append(self, row: dict) -> None:
        self.frame = pd.concat([self.frame, pd.DataFrame([row])], ignore_index=True)
        self.write()

    def write(self) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        for path, writer in ((self.parquet, lambda p: self.frame.to_parquet(p, index=False)),
                             (self.csv, lambda p: self.frame.to_csv(p, index=False))):
            tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
            writer(tmp)
            os.replace(tmp, path)


# ---------------------------------------------------------------------------- running


def _row(cell: Cell, scene, key: str, result, ref: Reference) -> dict:
    from cloudbench.metrics import compare

    row = {"scene": scene.name, "method": cell.method, "repetition": cell.repetition, "cell_key": key,
           "scene_overrides": json.dumps(list(cell.overrides)), "status": "ok"}
    row.update({f"param_{k}": v for k, v in result.params.items()})
    row.update(dict(cell.labels))
    row.update(compare(scene, result.radiance, result.transmittance, ref.radiance, ref.transmittance))
    t, s = result.timings, result.stats
    row.update({"reference_method": cell.reference[0], "reference_noise": ref.noise,
                "frame_ms": t["frame_ms"], "frame_ms_spread": t["frame_ms_spread"], "setup_ms": t["setup_ms"],
                "frames": t["frames"], "gpu_ms": t.get("gpu_ms"), "shadow_volume_ms": t.get("shadow_volume_ms"),
                "memory_bytes": s["memory_bytes"], "passes": ",".join(s["passes"]),
                "slice_case": s.get("case"), "renderer": s.get("renderer", "")})
    row.update(_provenance())
    return row


def _provenance() -> dict:
    return {"commit": provenance.commit(), "versions": json.dumps(provenance.versions()), "cpu": provenance.cpu(),
            "date": provenance.now()}


def run_cells(cells: list[Cell], out: Path, *, warmup: int | None = None, frames: int | None = None,
              progress: bool = True, image_dir: Path | None = None) -> pd.DataFrame:
    """Run every cell not yet in out/table.parquet; returns the full table."""
    from methods import gl
    from scenes import load_scene

    table = ResultTable(out)
    if "commit" in table.frame and len(table.frame):
        # Resume only what this code rendered: rows from another commit (a committed full run, an older
        # checkout) describe other code, so they are dropped and their cells rendered again.
        stale = table.frame["commit"] != provenance.commit()
        if stale.any():
            print(f"{out.name}: {int(stale.sum())} rows from other commits "
                  f"({', '.join(sorted(set(table.frame.loc[stale, 'commit'])))}) are replaced by this run")
            table.frame = table.frame[~stale].reset_index(drop=True)
    done = table.keys()
    scenes: dict = {}

    def scene_of(cell):
        k = (cell.scene, cell.overrides)
        if k not in scenes:
            scenes[k] = load_scene(cell.scene, list(cell.overrides))
        return scenes[k]

    pending = [(c, scene_of(c)) for c in cells]
    pending = [(c, s, c.key(s.content_hash())) for c, s in pending]
    pending = [(c, s, k) for c, s, k in pending if k not in done]
    # group cells by scene then method, so each group uploads its volume once
    pending.sort(key=lambda item: (item[1].content_hash(), item[0].method))
    bar = _progress(len(pending), enabled=progress, desc=out.name)
    with gl.sharing():
        for cell, scene, key in pending:
            row, result, _ = evaluate(cell, scene, key, warmup=warmup, frames=frames)
            table.append(row)
            if image_dir is not None and result is not None:
                _save_images(Path(image_dir) / key, scene, result)
            bar.update(1)
    bar.close()
    return table.frame


def evaluate(cell: Cell, scene=None, key: str | None = None, *, warmup=None, frames=None):
    """Render one cell and score it against its (cached) reference: (row, result, reference). A method that
    refuses the case (a CloudbenchError before rendering) gives a row whose status says why."""
    from methods import get_method, render
    from scenes import load_scene

    scene = scene if scene is not None else load_scene(cell.scene, list(cell.overrides))
    key = key or cell.key(scene.content_hash())
    cls = get_method(cell.method)
    ref_method, ref_params = cell.reference
    ref = reference_for(scene, ref_method, dict(ref_params))
    if cls.offline:  # experiment timing settings are for the real-time methods
        warmup = frames = None
    try:
        result = render(cls, scene, dict(cell.params), warmup=warmup, frames=frames)
    except CloudbenchError as exc:
        row = {"scene": scene.name, "method": cell.method, "cell_key": key, "repetition": cell.repetition,
               "scene_overrides": json.dumps(list(cell.overrides)), "status": f"refused: {exc}", **{f"param_{k}": v for k, v in cls.resolve_params(dict(cell.params)).items()},
               **dict(cell.labels), **_provenance()}
        return row, None, ref
    return _row(cell, scene, key, result, ref), result, ref


def _save_images(folder: Path, scene, result) -> None:
    from cloudbench import imageio

    with imageio.AtomicDir(folder) as target:
        np.save(target.path("radiance.npy"), result.radiance)
        np.save(target.path("transmittance.npy"), result.transmittance)
        imageio.write_png(target.path("preview.png"), imageio.preview(scene, result.radiance, result.transmittance))


class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


def _progress(total: int, enabled: bool, desc: str):
    if not enabled or total == 0:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="cell", disable=None)  # None: no bar when not on a terminal (CI logs)


def pareto_front(times: np.ndarray, errors: np.ndarray) -> np.ndarray:
    """Mask of points not dominated in (time, error): nothing else is both faster and more accurate."""
    order = np.argsort(times, kind="stable")
    mask = np.zeros(len(times), bool)
    best = math.inf
    for i in order:
        if errors[i] < best:
            mask[i] = True
            best = errors[i]
    return mask


@contextlib.contextmanager
def atomic_text(path: Path):
    """Write a text file (a report) atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "w") as f:
        yield f
    os.replace(tmp, path)
