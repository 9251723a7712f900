"""Why the limiter's lagged loop is slow on cumulus (setting A-iso, svs's defaults, one channel): the loop's map
phi -> A(D(phi))^-1 b(D(phi)), linearised at the converged fluence (dm.solve_reference's), with an exact linear
solve (a sparse LU); its 8 largest eigenvalues (ARPACK, the Jacobian-vector products by finite differences),
with every cell's D refreshed, with only the vacuum cells' (sigma_t = 0) and with only the cloud's; and how much
of the slowest eigenvector lies in vacuum. A mode of eigenvalue lambda decays by |lambda| a refresh.
Usage: PYTHONPATH=. .venv/bin/python docs/probes/multigrid_picard_spectrum.py"""

import numpy as np
import scipy.sparse.linalg as sla

from cloudbench.methods import diffusion as dm
from cloudbench.plugins import get_method
from cloudbench.scene import load_scene

params = get_method("svs").resolve_params({"scattering": "diffusion"})
limiter = params["diffusion_limiter"]
scene = load_scene("cumulus")
grid = dm.solve_grid(scene, params["diffusion_cell"], params["diffusion_padding"])
problem = dm.problems(scene, grid, dm.sun_steps(grid, params["diffusion_sun_steps"]))[0][0]
phi = dm.solve_reference(problem, limiter).phi


def coefficient(f):
    return dm.diffusion_coefficient(f, problem.sigma_tr, problem.cell, limiter, 0.0, problem.d_max)


d0 = coefficient(phi)
lu = sla.splu(dm.operator(problem, d0).tocsc())


def residual(d):
    return dm.right_hand_side(problem, d).ravel() - dm.operator(problem, d) @ phi.ravel()


r0 = residual(d0)
vacuum = problem.sigma_t == 0
for name, refreshed in (("every D", None), ("vacuum's D only", vacuum), ("cloud's D only", ~vacuum)):

    def linearised(v, refreshed=refreshed):
        v = v.reshape(phi.shape)
        step = 1e-6 * np.linalg.norm(phi) / max(np.linalg.norm(v), 1e-300)
        d = coefficient(phi + step * v)
        if refreshed is not None:
            d = np.where(refreshed, d, d0)
        return lu.solve((residual(d) - r0) / step)

    op = sla.LinearOperator((phi.size, phi.size), matvec=linearised, dtype=np.float64)
    values, vectors = sla.eigs(op, k=8, which="LM", ncv=30, tol=1e-4)
    order = np.argsort(-np.abs(values))
    slowest = np.abs(vectors[:, order[0]]) ** 2
    print(f"{name}: |lambda| {np.round(np.abs(values[order]), 3).tolist()}, lambda_1 = {values[order[0]]:.3f}; "
          f"the slowest mode's square {slowest[vacuum.ravel()].sum() / slowest.sum():.0%} in vacuum")
