"""Reference images, rendered once per scene and reference configuration and cached on disk.

The key is made of contents only: the scene's (its resolved description and density), the reference method's
code (`method_code_hash`: its source, the framework code it runs, its shaders, the libraries' versions) and its
resolved parameters. An edit to the method, even to a comment, is a new key, so no image made by other code is
reused, and an entry made by another process (a CI stage, the tests) of the same code is the very image this
one would render. An entry is published whole (a folder renamed into place) or not at all, a corrupt one is
rendered again, a failed or non-finite render is never cached. How a reference is rendered and how its own
error is estimated is the reference method's `reference` hook (the quadrature's step halving, unless its
`error_estimate` is false; the path tracer's second seed).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import sys
from pathlib import Path

import numpy as np

from cloudbench import atomic, plugins, provenance
from cloudbench.errors import CloudbenchError
from cloudbench.method import ReferenceImage

# Where entries go: CLOUDBENCH_CACHE, else results/cache under the working directory. Tests set CACHE_DIR.
CACHE_DIR: Path | None = None
# What shapes an image besides the method's own modules: the scene package, which turns the scene's content
# (what scene.content_hash covers) into the camera rays, phase function and sun a method reads.
SCENE_CODE = ("cloudbench.scene",)


def cache_dir() -> Path:
    if CACHE_DIR is not None:
        return Path(CACHE_DIR)
    return Path(os.environ.get("CLOUDBENCH_CACHE") or Path.cwd() / "results" / "cache")


def method_code_hash(method: str) -> str:
    """The identity of the code that renders with `method`, by content. Its parts, chosen to cover whatever can
    change the image without changing the scene or the parameters:
    - the module of the method class and every module of this package it imports, transitively: the method's
      own code and what it renders through (the measuring protocol in cloudbench.method, methods/geometry,
      the GL helpers), wherever it lives (methods/ or cloudbench/);
    - the scene package (`SCENE_CODE`), also transitively;
    - the shaders: every file of a shader folder (`SHADER_DIR`) that one of those modules loads from, since any
      shader may be spliced into any program (common.glsl is in all of them);
    - the versions of the libraries that compute (Dr.Jit, Mitsuba, numpy, ...; `provenance.versions`).
    Over-inclusive by design: a needless re-render costs time, a stale image misleads."""
    cls = plugins.get_method(method)
    modules = provenance.code_files([cls.__module__, *SCENE_CODE])
    shaders = []
    for name in modules:
        folder = getattr(sys.modules.get(name), "SHADER_DIR", None)
        if folder is not None and Path(folder).is_dir():
            shaders += [(f"{name}:{p.relative_to(folder)}", p) for p in sorted(Path(folder).rglob("*")) if p.is_file()]
    code = provenance.code_hash(modules, transitive=False, files=shaders)
    return hashlib.sha256(json.dumps([code, provenance.versions()], sort_keys=True).encode()).hexdigest()[:20]


def key_params(scene, method: str, params: dict) -> dict:
    """The parameters as they decide `method`'s image of `scene`: resolved (so leaving one at its default and
    naming the default are the same entry), then the method's `Method.key_params(scene, resolved)`,
    which makes what the method decides at render time (a back end "auto" picks on this machine, a frame's seed)."""
    cls = plugins.get_method(method)
    return dict(cls.key_params(scene, cls.resolve_params(dict(params))))


def key(scene, method: str, params: dict) -> str:
    """The cache key of `method`'s reference of `scene` with `params`: contents only (see the module's doc),
    the parameters as `key_params` makes them."""
    resolved = key_params(scene, method, params)
    blob = json.dumps([scene.content_hash(), method, sorted(resolved.items()), method_code_hash(method)], default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def lookup(scene, method: str, params: dict) -> ReferenceImage | None:
    """The cached reference, or None (a corrupt entry is removed, to be rendered again)."""
    folder = cache_dir() / key(scene, method, dict(params))
    if not (folder / "meta.json").exists():
        return None
    try:
        with np.load(folder / "images.npz") as data:
            meta = json.loads((folder / "meta.json").read_text())
            return ReferenceImage(data["radiance"], data["transmittance"], meta["noise"], meta["timings"],
                                  meta["stats"])
    except (OSError, ValueError, KeyError):
        shutil.rmtree(folder, ignore_errors=True)  # a corrupt entry is re-rendered, not trusted
        return None


def store(scene, method: str, params: dict, ref: ReferenceImage) -> None:
    """Publish a rendered reference whole (or not at all); a non-finite one is refused, never cached."""
    params = dict(params)
    if not (np.isfinite(ref.radiance).all() and np.isfinite(ref.transmittance).all()):
        raise CloudbenchError(f"reference {method} on scene {scene.name!r} is not finite; not cached")
    # noise NaN: the method did not estimate it (the quadrature with error_estimate = false); JSON keeps the NaN
    meta = {"noise": float(ref.noise), "method": method, "params": params, "scene": scene.name,
            "scene_hash": scene.content_hash(), "code": method_code_hash(method), "timings": ref.timings,
            "stats": ref.stats, "commit": provenance.commit(), "date": provenance.now()}

    def build(tmp: Path):
        np.savez(tmp / "images.npz", radiance=ref.radiance, transmittance=ref.transmittance)
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1, default=str))

    atomic.publish_dir(build, cache_dir() / key(scene, method, params))  # False: cached first, equally good


def reference_for(scene, method: str = plugins.DEFAULT_REFERENCE, params: dict | None = None, use_cache: bool = True
                  ) -> ReferenceImage:
    """The reference image of a scene, from the cache or rendered (and then cached, atomically)."""
    params = dict(params or {})
    if not use_cache:
        ref = plugins.get_method(method).reference(scene, params)
        if not (np.isfinite(ref.radiance).all() and np.isfinite(ref.transmittance).all()):
            raise CloudbenchError(f"reference {method} on scene {scene.name!r} is not finite")
        return ref
    cached = lookup(scene, method, params)
    if cached is not None:
        return cached
    with _rendering(key(scene, method, params)):  # another process may be rendering this one: wait for it
        cached = lookup(scene, method, params)
        if cached is not None:
            return cached
        ref = plugins.get_method(method).reference(scene, params)
        store(scene, method, params, ref)
        return ref


@contextlib.contextmanager
def _rendering(entry: str):
    """Hold the entry's lock while it is rendered, so that processes sharing the cache through `reference_for`
    (the test suite's workers, runs side by side) render each reference once; whoever waited then finds it
    cached. An advisory flock: released by the kernel if the holder dies, so a killed renderer never blocks (a
    hung one blocks its waiters as long as it hangs). The Dask executor schedules each reference once itself."""
    import fcntl

    locks = cache_dir() / ".locks"
    locks.mkdir(parents=True, exist_ok=True)
    with open(locks / f"{entry}.lock", "w") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        yield
