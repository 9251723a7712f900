# Probe behind docs/design.md §9's accuracy of quadratic sun intervals (light_spacing): at 200 view steps, the
# rel-L2 error against the quadrature reference with equal and with quadratic intervals at 8, 20 and 32 sun
# samples, and their ratio, on cumulus (96x96) and the OpenVDB cumulus (40x40); errors only, no timing.
# (run from the repository root: CLOUDBENCH_CACHE=... PYTHONPATH=. .venv/bin/python
#  docs/probes/raymarch_quadratic_sun.py)
from cloudbench.method import render
from cloudbench.metrics import rel_l2
from cloudbench.plugins import get_method
from cloudbench.refcache import reference_for
from cloudbench.scene import load_scene

RAYMARCH = get_method("raymarch")
print(f"{'scene':12s} {'samples':>7s} {'equal':>9s} {'quadratic':>9s} {'ratio':>6s}")
for name, size in (("cumulus", 96), ("cumulus_vdb", 40)):
    scene = load_scene(name, [f"camera.resolution=[{size},{size}]"])
    ref = reference_for(scene, "reference", {"error_estimate": False})
    for n in (8, 20, 32):
        e = {spacing: rel_l2(render(RAYMARCH, scene, {"steps": 200, "light_steps": n, "light_spacing": spacing},
                                    warmup=0, frames=1).radiance, ref.radiance) for spacing in ("equal", "quadratic")}
        print(f"{name:12s} {n:7d} {e['equal']:9.5f} {e['quadratic']:9.5f} {e['quadratic'] / e['equal']:6.3f}")
