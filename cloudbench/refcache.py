"""Reference images, rendered once per scene and reference configuration and cached on disk.

The key is made of the scene's content and the reference's method and parameters; an entry is published
whole (a folder renamed into place) or not at all, a corrupt one is rendered again, a failed or non-finite
render is never cached. How a reference is rendered and how its own error is estimated is the reference
method's `reference` hook (the quadrature's step halving, the path tracer's second seed).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np

from cloudbench import atomic, plugins, provenance
from cloudbench.errors import CloudbenchError
from cloudbench.method import ReferenceImage

# Where entries go: CLOUDBENCH_CACHE, else results/cache under the working directory. Tests set CACHE_DIR.
CACHE_DIR: Path | None = None
# Bumped when a reference's code changes what it computes, so stale cached images are not reused.
REFERENCE_CODE_VERSION = 2  # 2: the quadrature's reference is at a quarter of its step


def cache_dir() -> Path:
    if CACHE_DIR is not None:
        return Path(CACHE_DIR)
    return Path(os.environ.get("CLOUDBENCH_CACHE") or Path.cwd() / "results" / "cache")


def _key(scene, method: str, params: dict) -> str:
    blob = json.dumps([scene.content_hash(), method, sorted(params.items()), REFERENCE_CODE_VERSION], default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:20]


def lookup(scene, method: str, params: dict) -> ReferenceImage | None:
    """The cached reference, or None (a corrupt entry is removed, to be rendered again)."""
    folder = cache_dir() / _key(scene, method, dict(params))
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
    meta = {"noise": float(ref.noise), "method": method, "params": params, "scene": scene.name,
            "scene_hash": scene.content_hash(), "timings": ref.timings, "stats": ref.stats,
            "commit": provenance.commit(), "date": provenance.now()}

    def build(tmp: Path):
        np.savez(tmp / "images.npz", radiance=ref.radiance, transmittance=ref.transmittance)
        (tmp / "meta.json").write_text(json.dumps(meta, indent=1, default=str))

    atomic.publish_dir(build, cache_dir() / _key(scene, method, params))  # False: cached first, equally good


def reference_for(scene, method: str = plugins.DEFAULT_REFERENCE, params: dict | None = None, use_cache: bool = True
                  ) -> ReferenceImage:
    """The reference image of a scene, from the cache or rendered (and then cached, atomically)."""
    params = dict(params or {})
    if use_cache:
        cached = lookup(scene, method, params)
        if cached is not None:
            return cached
    ref = plugins.get_method(method).reference(scene, params)
    if use_cache:
        store(scene, method, params, ref)
    elif not (np.isfinite(ref.radiance).all() and np.isfinite(ref.transmittance).all()):
        raise CloudbenchError(f"reference {method} on scene {scene.name!r} is not finite")
    return ref
