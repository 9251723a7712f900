"""Shared test helpers: scenes built in a few lines, and analytic expectations."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from cloudbench import refcache
from cloudbench.methods.geometry import ray_box
from cloudbench.scene import scene_from_dict


@pytest.fixture(autouse=True, scope="session")
def _reference_cache(request, tmp_path_factory):
    """Where the references the tests render are cached: the cache CLOUDBENCH_CACHE names, when it names one
    (CI: one cache for every stage and the tests, so the references the quick runs made are not rendered
    again here), else a folder of the session's own, never the checkout's results/cache.

    Sharing is safe because an entry's key is its content (refcache: the scene, the reference method's code and
    shaders by content, its parameters): an entry another stage made is the image this code would render.
    What a key cannot see is code changed at run time, so a test that plants a fault in a reference's code or
    counts the cache's entries points the cache at a folder of its own (monkeypatch refcache.CACHE_DIR, as the
    `cache` fixtures do); those are the tests that check the cache itself."""
    saved = refcache.CACHE_DIR
    shared = os.environ.get("CLOUDBENCH_CACHE")
    refcache.CACHE_DIR = Path(shared) if shared else _run_folder(request.config, tmp_path_factory) / "reference-cache"
    yield
    refcache.CACHE_DIR = saved


def _run_folder(config, tmp_path_factory) -> Path:
    """A folder of this test run's own: under pytest-xdist (test.sh runs the suite on every core) the workers'
    common parent, so that a reference one worker rendered the other finds (refcache locks an entry while it is
    rendered, and publishes it atomically)."""
    base = tmp_path_factory.getbasetemp()
    return base.parent if hasattr(config, "workerinput") else base  # workerinput: set on xdist workers only


@pytest.fixture(autouse=True, scope="session")
def _grid_cache(request, tmp_path_factory):
    """Generated grids kept on disk (scene.loader): beside the shared reference cache where CLOUDBENCH_CACHE names
    one (their keys are content too), else in this run's folder."""
    from cloudbench.scene import loader

    saved = loader.GRID_CACHE_DIR
    shared = os.environ.get("CLOUDBENCH_CACHE")
    loader.GRID_CACHE_DIR = (Path(shared) if shared else _run_folder(request.config, tmp_path_factory)) / "grids"
    yield
    loader.GRID_CACHE_DIR = saved


@pytest.fixture(autouse=True, scope="session")
def _vdb_cache(tmp_path_factory):
    """OpenVDB conversions the tests make are cached in a folder of their own, not the user's cache."""
    from cloudbench.scene import vdb

    saved = vdb.CACHE_DIR
    vdb.CACHE_DIR = tmp_path_factory.mktemp("vdb-cache")
    yield
    vdb.CACHE_DIR = saved


def cache_entries(folder: Path) -> list[Path]:
    """The published entries of a reference cache folder (not its lock files or an entry being written)."""
    return [p for p in folder.iterdir() if not p.name.startswith(".")]


def make_scene(density=None, *, box_min=(-0.5, -0.5, -0.5), box_max=(0.5, 0.5, 0.5), extinction=2.0, albedo=0.9,
               phase="isotropic", hg_g=None, hg_g2=None, hg_weight=None, mie_effective_radius=None,
               mie_effective_variance=None, sun=(0.3, -0.5, 0.81), irradiance=1.0, position=(0.9, -2.6, 1.1),
               look_at=(0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0), fov=40.0, resolution=(32, 32), name="test"):
    """A scene from keyword arguments; `density` is an [x, y, z] array (default: a constant 2x2x2 grid)."""
    density = np.ones((2, 2, 2), np.float32) if density is None else density
    doc = {
        "description": "built by a test",
        "volume": {"box_min": list(box_min), "box_max": list(box_max)},
        "medium": {"extinction": extinction, "albedo": albedo, "phase": phase},
        "camera": {"position": list(position), "look_at": list(look_at), "up": list(up), "fov": fov,
                   "resolution": list(resolution)},
    }
    for key, value in (("hg_g", hg_g), ("hg_g2", hg_g2), ("hg_weight", hg_weight),
                       ("mie_effective_radius", mie_effective_radius),
                       ("mie_effective_variance", mie_effective_variance)):
        if value is not None:
            doc["medium"][key] = value
    if sun is not None:
        doc["sun"] = {"direction": list(sun), "irradiance": irradiance}
    return scene_from_dict(doc, name=name, density=density)


def beer_lambert(scene, subsamples: int = 1) -> np.ndarray:
    """Closed-form transmittance exp(-sigma_t * chord) of a homogeneous box, (h, w): at pixel centres, or
    averaged over n x n stratified sub-pixel rays (what a box-filtered path tracer estimates)."""
    dirs = scene.camera.pixel_directions(subsamples)
    t0, t1 = ray_box(scene.camera.position, dirs, scene.box_min, scene.box_max)
    T = np.exp(-scene.medium.extinction * float(scene.density.mean()) * np.maximum(t1 - t0, 0.0))
    return T if subsamples == 1 else T.mean(axis=-1)


def slab_single_scattering(scene, sun_scale: float = 1.0, phase_scale: float = 1.0,
                           subsamples: int = 1) -> np.ndarray:
    """Closed-form single scattering from a homogeneous slab (box spanning z), camera above, sun above:
    L = albedo p E mu0 / (mu0 + b mu) (1 - exp(-tau (1/mu + b/mu0))), per pixel and channel, with the
    sun path's extinction scaled by b = `sun_scale` (1: single scattering) and the phase's lobes' asymmetries
    by `phase_scale`; at pixel centres, or averaged over n x n sub-pixel rays (a box-filtered path tracer's)."""
    d = scene.camera.pixel_directions(subsamples)
    mu, mu0 = -d[..., 2], scene.sun.direction[2]
    tau = scene.medium.extinction * float(scene.density.mean()) * (scene.box_max[2] - scene.box_min[2])
    p = scene.medium.phase_value(d @ scene.sun.direction, phase_scale)
    b = sun_scale
    shape = mu0 / (mu0 + b * mu) * (1.0 - np.exp(-tau * (1.0 / mu + b / mu0))) * p
    if subsamples > 1:
        shape = shape.mean(axis=-1)
    return shape[..., None] * scene.medium.albedo * scene.sun.irradiance


def slab_octaves(scene, n: int, a: float, b: float, c: float) -> np.ndarray:
    """Wrenninge's octaves on the slab in closed form: sum over i < n of a^i times single scattering with
    the sun path's extinction scaled by b^i and every lobe's anisotropy by c^i."""
    return sum(a**i * slab_single_scattering(scene, b**i, c**i) for i in range(n))


def trilinear_numpy(density: np.ndarray, box_min, box_max, points: np.ndarray) -> np.ndarray:
    """Independent implementation of the scene model's filter: cell-centred, trilinear, clamped at the
    faces, zero outside the box. `points` (..., 3) in world units."""
    res = np.asarray(density.shape)
    u = (points - np.asarray(box_min)) / (np.asarray(box_max) - np.asarray(box_min)) * res - 0.5
    inside = np.all((points >= box_min) & (points <= box_max), axis=-1)
    u = np.clip(u, 0, res - 1)
    i0 = np.minimum(np.floor(u).astype(int), res - 1)
    i1 = np.minimum(i0 + 1, res - 1)
    f = u - i0
    out = np.zeros(points.shape[:-1])
    for cx in (0, 1):
        for cy in (0, 1):
            for cz in (0, 1):
                ix = np.where(cx, i1[..., 0], i0[..., 0])
                iy = np.where(cy, i1[..., 1], i0[..., 1])
                iz = np.where(cz, i1[..., 2], i0[..., 2])
                w = (np.where(cx, f[..., 0], 1 - f[..., 0]) * np.where(cy, f[..., 1], 1 - f[..., 1])
                     * np.where(cz, f[..., 2], 1 - f[..., 2]))
                out += w * density[ix, iy, iz]
    return np.where(inside, out, 0.0)


def transmittance_numpy(scene, samples: int = 1000, subsamples: int = 1) -> np.ndarray:
    """View transmittance by a fine midpoint rule over the numpy trilinear filter, (h, w): at pixel centres
    or averaged over n x n sub-pixel rays."""
    dirs = scene.camera.pixel_directions(subsamples)
    t0, t1 = ray_box(scene.camera.position, dirs, scene.box_min, scene.box_max)
    length = np.maximum(t1 - t0, 0.0)
    s = (np.arange(samples) + 0.5) / samples
    t = t0[..., None] + length[..., None] * s  # (h, w, n)
    pts = scene.camera.position + dirs[..., None, :] * t[..., None]
    dens = trilinear_numpy(scene.density, scene.box_min, scene.box_max, pts)
    T = np.exp(-scene.medium.extinction * dens.mean(axis=-1) * length)
    return T if subsamples == 1 else T.mean(axis=-1)
