# Probe behind docs/design.md §9's figures for this part
# (run from the repository root: PYTHONPATH=. .venv/bin/python docs/probes/raymarch_placement.py)
import time

from cloudbench import plugins
from cloudbench.method import render
from cloudbench.metrics import rel_l2
from cloudbench.refcache import reference_for
from cloudbench.scene import load_scene

rm = plugins.get_method("raymarch")
for name in ("cumulus", "cumulus_vdb", "suite_stratus"):
    scene = load_scene(name, ["camera.resolution=[32,32]"])
    ref = reference_for(scene, "reference", {"error_estimate": False})
    for steps, light in ((64, 32), (800, 128)):
        out = []
        for placement in ("chord", "occupied"):
            t = time.time()
            r = render(rm, scene, {"steps": steps, "light_steps": light, "placement": placement}, warmup=0, frames=1)
            out.append(f"{placement} {rel_l2(r.radiance, ref.radiance):.2e} ({time.time()-t:.1f}s)")
        print(name, steps, light, *out, flush=True)
