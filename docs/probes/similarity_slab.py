"""The multiple-scattering candidates of docs/probes/similarity.py (P1 and its delta-Eddington variants) on
DISORT's slab (experiments/disort.py): each value's intensity, the quadrature's exact single scattering plus the
variant's term (the reference diffusion solver and view integral on the CPU, at svs's defaults), as a relative
difference from DISORT's table. Zero-parameter and external: no setting was looked at to make a variant.
Usage: PYTHONPATH=. .venv/bin/python docs/probes/similarity_slab.py"""

import importlib.util
from pathlib import Path

from cloudbench.experiments.disort import TABLE, slab_scene
from cloudbench.method import render
from cloudbench.plugins import get_method

spec = importlib.util.spec_from_file_location("similarity", Path(__file__).with_name("similarity.py"))
similarity = importlib.util.module_from_spec(spec)
spec.loader.exec_module(similarity)

print("tau mu DISORT | " + " | ".join(["single", *similarity.VARIANTS]))
for (tau, mu), expected in TABLE.items():
    scene = slab_scene(tau, mu)
    single = render(get_method("reference"), scene, {}, warmup=0, frames=1).radiance[..., 0].mean()
    cells = [f"{single / expected - 1:+.3f}"]
    for variant in similarity.VARIANTS:
        value = single + similarity.multiple_term(scene, variant)[..., 0].mean()
        cells.append(f"{value / expected - 1:+.3f}")
    print(f"{tau:g} {mu:g} {expected:.5f} | " + " | ".join(cells), flush=True)
