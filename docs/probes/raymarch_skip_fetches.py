# Probe behind docs/design.md §9's figures for this part
# (run from the repository root: PYTHONPATH=. .venv/bin/python docs/probes/raymarch_skip_fetches.py)
import sys

import numpy as np

from cloudbench import plugins
from cloudbench.method import render
from cloudbench.scene import load_scene

cls = plugins.get_method("raymarch")
for name in sys.argv[1].split(","):
    scene = load_scene(name, ["camera.resolution=[64,64]"])
    for label, base in (("view", dict(shadow="volume", cache_shadow_volume=True)), ("march", {})):
        row = [f"{name:14s} {label:5s}"]
        ref = render(cls, scene, {**base, "skip": "none"}, warmup=0, frames=1, count=True)
        row.append(f"none {ref.stats['fetches_per_pixel']:.0f}")
        for cell in (1, 2, 4, 8):
            r = render(cls, scene, {**base, "skip": "occupancy", "skip_cell": cell}, warmup=0, frames=1, count=True)
            assert np.array_equal(r.radiance, ref.radiance)
            ratio = r.stats["fetches_per_pixel"] / ref.stats["fetches_per_pixel"]
            row.append(f"c{cell} {ratio:.2f} ({r.stats['occupancy_empty_fraction']:.2f})")
        print("  ".join(row), flush=True)
