"""The diffusion solve of every multiple_scattering setting (svs at its defaults, one albedo channel): the
red-black sweeps (the GPU's algorithm, methods/diffusion.py solve_sweeps) against the multigrid solve
(methods/multigrid.py), in fine-grid sweep equivalents, at the same residual tolerance, and each one's fluence
against a tightly converged solve (solve_reference). Usage: PYTHONPATH=. .venv/bin/python
docs/probes/multigrid_settings.py [SETTING ...]"""

import sys
import time

import numpy as np

from cloudbench.experiments.multiple_scattering import SETTINGS
from cloudbench.methods import diffusion as dm
from cloudbench.methods import multigrid as mg
from cloudbench.plugins import get_method
from cloudbench.scene import load_scene

params = get_method("svs").resolve_params({"scattering": "diffusion"})
tol, limiter = params["diffusion_tolerance"], params["diffusion_limiter"]
print(f"svs defaults: cell {params['diffusion_cell']}, tolerance {tol:g}, limiter {limiter}, refresh "
      f"{params['diffusion_refresh']}, budget {params['diffusion_max_sweeps']}")
print("setting | grid | sweeps: work, refreshes, phi error | multigrid: work, refreshes, cycles, phi error | ratio")
for setting in sys.argv[1:] or list(SETTINGS):
    scene = load_scene("cumulus", SETTINGS[setting])
    grid = dm.solve_grid(scene, params["diffusion_cell"], params["diffusion_padding"])
    problem = dm.problems(scene, grid, dm.sun_steps(grid, params["diffusion_sun_steps"]))[0][0]
    truth = dm.solve_reference(problem, limiter).phi

    def error(phi, truth=truth):
        return np.linalg.norm(phi - truth) / np.linalg.norm(truth)

    t = time.perf_counter()
    sweeps = dm.solve_sweeps(problem, limiter, 0.0, tol, params["diffusion_max_sweeps"], params["diffusion_refresh"])
    t_sweeps = time.perf_counter() - t
    t = time.perf_counter()
    multi = mg.solve_multigrid(problem, limiter, 0.0, tol, params["diffusion_max_sweeps"])
    t_multi = time.perf_counter() - t
    print(f"{setting} | {'x'.join(map(str, problem.sigma_t.shape))} | {sweeps.sweep_equivalents:.0f}, "
          f"{sweeps.refreshes}, {error(sweeps.phi):.1e} (residual {sweeps.residual:.1e}) | "
          f"{multi.sweep_equivalents:.0f}, {multi.refreshes}, {multi.iterations}, {error(multi.phi):.1e} (residual "
          f"{multi.residual:.1e}{', damped' if multi.damped else ''}) | "
          f"{sweeps.sweep_equivalents / multi.sweep_equivalents:.1f}x"
          f"   [numpy {t_sweeps:.0f} s, {t_multi:.0f} s]", flush=True)
    print("    multigrid work by pass:", ", ".join(f"{k} {v:.0f}" for k, v in sorted(multi.work.items())))
