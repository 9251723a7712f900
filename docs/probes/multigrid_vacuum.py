"""Where the diffusion solve's refreshes go, on cumulus at svs's defaults (setting A-iso, one channel): the lagged
limiter loop with a near-exact linear solve a refresh (4 V(1,1) cycles of methods/multigrid.py), from zero, no
mixing, no nested start, counted in refreshes to the default tolerance: with every cell's D from the limiter, and
with the vacuum cells' D (sigma_t = 0) or the cloud's held at the converged solve's. Also the vacuum's share of
the cells and of the residual's square after 15 of the sweeps' refreshes. Usage: PYTHONPATH=. .venv/bin/python
docs/probes/multigrid_vacuum.py"""

import numpy as np

from cloudbench.methods import diffusion as dm
from cloudbench.methods import multigrid as mg
from cloudbench.plugins import get_method
from cloudbench.scene import load_scene

params = get_method("svs").resolve_params({"scattering": "diffusion"})
tol, limiter = params["diffusion_tolerance"], params["diffusion_limiter"]
scene = load_scene("cumulus")
grid = dm.solve_grid(scene, params["diffusion_cell"], params["diffusion_padding"])
problem = dm.problems(scene, grid, dm.sun_steps(grid, params["diffusion_sun_steps"]))[0][0]
converged = dm.solve_reference(problem, limiter).d
vacuum = problem.sigma_t == 0

partial = dm.solve_sweeps(problem, limiter, 0.0, tol, 15 * params["diffusion_refresh"], params["diffusion_refresh"])
own = dm.diffusion_coefficient(partial.phi, problem.sigma_tr, problem.cell, limiter, 0.0, problem.d_max)
r = dm.right_hand_side(problem, own).ravel() - dm.operator(problem, own) @ partial.phi.ravel()
share = float(np.sum(r[vacuum.ravel()] ** 2) / np.sum(r**2))
print(f"grid {problem.sigma_t.shape}: vacuum {vacuum.mean():.0%} of the cells, {share:.0%} of the residual's "
      f"square after {partial.refreshes} refreshes of the sweeps")


def refreshes(held: np.ndarray | None, cycles: int = 4, most: int = 200) -> int:
    phi = np.zeros_like(problem.sigma_t)
    for refresh in range(1, most + 1):
        d = dm.diffusion_coefficient(phi, problem.sigma_tr, problem.cell, limiter, 0.0, problem.d_max)
        if held is not None:
            d = np.where(held, converged, d)
        if dm.relative_residual(problem, d, phi) < tol:
            return refresh
        a = dm.operator(problem, d)
        b = dm.right_hand_side(problem, d).ravel()
        hierarchy = mg.Hierarchy(a, phi.shape, mg.Work(phi.size), problem.cell)
        x = phi.ravel()
        for _ in range(cycles):
            x = hierarchy.vcycle(x, b, mg.Work(phi.size))
        phi = np.maximum(x, 0.0).reshape(phi.shape)
    return most


print(f"refreshes to {tol:g}, {4} V-cycles a refresh: every D the limiter's {refreshes(None)}; the vacuum's D "
      f"held at the converged one's {refreshes(vacuum)}; the cloud's held {refreshes(~vacuum)}")
