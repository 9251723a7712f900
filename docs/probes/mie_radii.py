"""How many radii the Mie table's size-distribution quadrature needs (cloudbench/scene/mie.py, RADII): the phase
function of cumulus droplets (r_eff = 10 um, v_eff = 0.1) from 200 to 3200 regular radii, on MIE_NODES angles,
compared at 0.5-degree steps over 20-170 degrees (side and back scattering, where single radii's resonances
alias) with 3200 radii's; and each one's wall time on this machine. Usage: PYTHONPATH=. .venv/bin/python
docs/probes/mie_radii.py"""

import time

import numpy as np

from cloudbench.scene import mie

angles = np.radians(np.arange(20.0, 170.01, 0.5))
tables = {}
for radii in (200, 400, 800, 1600, 3200):
    mie.RADII = radii
    t0 = time.perf_counter()
    values, g = mie._compute(10.0, 0.1, mie.MIE_NODES)
    tables[radii] = (mie.interpolate(values, np.cos(angles)), time.perf_counter() - t0, g)
finest = tables[3200][0]
for radii, (p, seconds, g) in tables.items():
    off = np.abs(p / finest - 1.0)
    print(f"{radii:5d} radii: {seconds:5.1f} s, Mie g {g:.5f}, off 3200 radii's by {off.max():.4f} at most, "
          f"{np.sqrt(np.mean(off**2)):.4f} RMS")
