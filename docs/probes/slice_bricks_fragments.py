# Probe behind docs/design.md §3.9's figures (issue 33, item 5): fragments shaded with slices clipped to the
# occupied bricks against the occupied box, per pass and in all, with the image difference; untimed counting
# frames (program_invocations_* of every program), so the figures do not depend on the rasteriser or the load.
# (run from the repository root: PYTHONPATH=. .venv/bin/python docs/probes/slice_bricks_fragments.py [PIXELS])
import sys

import numpy as np

from cloudbench import plugins
from cloudbench.method import render
from cloudbench.scene import load_scene

PIXELS = int(sys.argv[1]) if len(sys.argv) > 1 else 128
SCENES = {"cumulus": (4, 8, 16), "cumulus_vdb": (4, 8, 16), "suite_stratus": (2, 4)}
METHODS = [("svs", {}), ("half_angle", {}), ("behrens_ratering", {}),
           ("svs", {"scattering": "octaves", "octave_spread": 0.5})]


def passes(stats: dict) -> dict:
    return {k.removeprefix("program_invocations_"): v for k, v in stats.items()
            if k.startswith("program_invocations_") and v}


print(f"{PIXELS}x{PIXELS}, 200 slices; per pass: fragments with bricks / with the box")
for name, cells in SCENES.items():
    scene = load_scene(name, [f"camera.resolution=[{PIXELS},{PIXELS}]"])
    for method, params in METHODS:
        cls = plugins.get_method(method)
        box = render(cls, scene, params, warmup=0, frames=1, count=True)
        base = passes(box.stats)
        for cell in cells:
            r = render(cls, scene, {**params, "clip": "bricks", "clip_cell": cell}, warmup=0, frames=1, count=True)
            got = passes(r.stats)
            rel = np.linalg.norm(r.radiance - box.radiance) / max(np.linalg.norm(box.radiance), 1e-30)
            ratio = " ".join(f"{k} {got.get(k, 0) / v:.2f}" for k, v in base.items())
            print(f"{name:13s} {method:16s} {'+spread' if params else '':7s} cell {cell:2d}  empty "
                  f"{r.stats['clip_empty_fraction']:.2f}  all {sum(got.values()) / sum(base.values()):.2f}  {ratio}  "
                  f"instances {r.stats['brick_instances']}  rel_l2 {rel:.1e}", flush=True)
