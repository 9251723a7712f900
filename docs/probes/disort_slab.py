"""Mitsuba multiple scattering against DISORT's test problem 3 (experiments/disort.py: the table, the slab and its
cameras), every value at SPP samples per pixel (default 32768): each intensity, its standard error (the pixels'
spread) and its difference from the table; `--g G` plants another asymmetry (the table's is 0.75). Usage:
PYTHONPATH=. .venv/bin/python docs/probes/disort_slab.py [SPP] [--g G]"""

import sys

from cloudbench.experiments.disort import TABLE, G, mitsuba_intensity, slab_scene

argv = sys.argv[1:]
g = float(argv[argv.index("--g") + 1]) if "--g" in argv else G
spp = int(next((a for i, a in enumerate(argv) if not a.startswith("--") and (i == 0 or argv[i - 1] != "--g")), 32768))
camera = slab_scene(1.0, 1.0).camera
print(f"Mitsuba multiple, {camera.width}x{camera.height} pixels at {spp} spp, HG g = {g:g}")
print("tau | mu | DISORT | Mitsuba | standard error | difference")
for (tau, mu), expected in TABLE.items():
    value, error = mitsuba_intensity(tau, mu, spp, g)
    print(f"{tau:g} | {mu:g} | {expected:.6f} | {value:.6f} | {error:.6f} | {value / expected - 1:+.2%}", flush=True)
