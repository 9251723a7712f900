"""What the Mie table holds (cloudbench/scene/mie.py): for cumulus droplets (r_eff = 10 um, v_eff = 0.1) the
peak's value, the table's mean cosine against Mie theory's, and the integral of Mie theory's phase function
interpolated linearly onto 2^16 + 1 and onto 2^18 + 1 regular cosines (before the table's normalisation); for
larger droplets at v_eff = 0.1, Mie theory's phase function's integral on the table (mie.RESOLVED_INTEGRAL
refuses beyond 1 + 2e-3), how far the table's mean cosine is from Mie theory's (mie.RESOLVED_G: 1e-3) and its
peak. Usage: PYTHONPATH=. .venv/bin/python docs/probes/mie_table.py"""

import numpy as np

from cloudbench.scene import mie

nodes, phase, g = mie.at_nodes(10.0, 0.1)
for size in (2**16 + 1, mie.TABLE_SIZE):
    integral, _ = mie.moments(np.interp(mie.cosines(size), nodes, phase))
    print(f"10 um on {size} cosines: integral {integral:.5f} before normalising")
t = mie.table(10.0, 0.1)
print(f"10 um: peak {t.values[-1]:.0f} /sr, table g {t.mean_cosine:.5f}, Mie g {t.mie_mean_cosine:.5f}")
for radius in (12.5, 15.0, 17.5, 20.0):
    t = mie.table(radius, 0.1)
    print(f"{radius:g} um: peak {t.values[-1]:.0f} /sr, raw integral {t.raw_integral:.5f}, table g - Mie g = "
          f"{t.mean_cosine - t.mie_mean_cosine:.2e}")
