"""How much float32 rounding the GPU's residual pass adds, on the suite's stratus deck (issue 32's wide layer:
1400 x 1400 x 16 voxels, cells of 2 voxels, 708 x 708 x 17 cells with the padding; HG g = 0.8, svs's diffusion
defaults), in numpy: the deck solved by the numpy multigrid in float64 to the default tolerance, then at that
solution, each as a fraction of |S0| (the stopping test's scale):
- the residual's change when the fluence is rounded to float32 (what storing phi in an rgba32f image costs);
- the float32 evaluation's error, b - A phi summed as diag phi - off (diffusion.comp's form before 5f498d1) and
  as own phi + sum w (phi - phi_n) (its form since), against float64's of the same rounded fluence.
`--voxels N`: the deck N voxels across instead (700: 358 cells). Takes about 10 minutes at 1400 here.
Usage: PYTHONPATH=. .venv/bin/python docs/probes/residual_rounding.py [ALBEDO] [--voxels N]"""

import sys
import time

import numpy as np
import scipy.sparse as sp

from cloudbench.methods import diffusion as dm
from cloudbench.methods import multigrid as mg
from cloudbench.plugins import get_method
from cloudbench.scene import load_scene

argv = sys.argv[1:]
voxels = int(argv[argv.index("--voxels") + 1]) if "--voxels" in argv else 1400
plain = [a for i, a in enumerate(argv) if not a.startswith("--") and (i == 0 or argv[i - 1] != "--voxels")]
albedo = float(plain[0]) if plain else 0.99
scene = load_scene("suite_stratus", [f"volume.resolution=[{voxels},{voxels},16]", f"medium.albedo={albedo}",
                                     "medium.phase=\"hg\"", "medium.hg_g=0.8", "camera.resolution=[32,32]"])
p = get_method("svs").resolve_params({"scattering": "diffusion"})
grid = dm.solve_grid(scene, p["diffusion_cell"], p["diffusion_padding"])
problem = dm.problems(scene, grid, dm.sun_steps(grid, p["diffusion_sun_steps"]))[0][0]
t = time.perf_counter()
s = mg.solve_multigrid(problem, p["diffusion_limiter"], p["diffusion_sigma_floor"], p["diffusion_tolerance"],
                       p["diffusion_max_sweeps"])
print(f"deck {voxels} voxels, albedo {albedo:g}: grid {problem.sigma_t.shape}, float64 multigrid converged "
      f"{s.converged}, residual {s.residual:.3e}, {s.refreshes} refreshes, {s.sweep_equivalents:.0f} sweep "
      f"equivalents ({time.perf_counter() - t:.0f} s)", flush=True)

a, b = dm.operator(problem, s.d), dm.right_hand_side(problem, s.d).ravel()
scale = np.linalg.norm(problem.source)
x = s.phi.ravel()
x32 = x.astype(np.float32)
rounded = x32.astype(np.float64)
exact = b - a @ rounded  # float64's residual of the stored fluence
print(f"rounding phi to float32 moves the residual by {np.linalg.norm(a @ (rounded - x)) / scale:.2e} of |S0|")

f32 = np.float32
diag = a.diagonal()
off = -(a - sp.diags(diag))
cancelling = b.astype(f32) - (diag.astype(f32) * x32 - off.astype(f32) @ x32)
coo = sp.coo_matrix(off)
flows = np.zeros(x.size, f32)
np.add.at(flows, coo.row, (coo.data.astype(f32) * (x32[coo.row] - x32[coo.col])).astype(f32))
own = (diag - np.asarray(off.sum(axis=1)).ravel()).astype(f32)  # sigma_a and the Marshak faces
differences = b.astype(f32) - own * x32 - flows
for name, r in (("diag phi - off", cancelling), ("own phi + sum w (phi - phi_n)", differences)):
    print(f"float32 residual as {name}: {np.linalg.norm(r.astype(np.float64)) / scale:.3e} of |S0|, its error "
          f"{np.linalg.norm(r - exact) / scale:.2e}")
