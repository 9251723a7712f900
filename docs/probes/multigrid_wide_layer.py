"""The GPU multigrid solve on a layer about 700 solve cells across (issue 32): the stratus deck of the suite at
1400 x 1400 x 16 voxels (cells of 2 voxels: 708 x 708 x 16 with the padding), HG g = 0.8, at albedo 0.99 and 1,
svs at its defaults (the multigrid solve, its default budget of 4000 sweep equivalents; a memory budget of 4 GiB,
as its images take 2.6), at a small image (the solve is what is measured). Prints each solve's convergence, work,
refreshes and diffusion_ms. `--voxels N`: the deck N voxels across instead (700: 358 cells across);
`--progress 1`: every residual the GPU's stopping test reads, as it reads it (the fine grid's and the nested ones').
Usage: PYTHONPATH=. .venv/bin/python docs/probes/multigrid_wide_layer.py [ALBEDO ...] [--voxels N] [--solver sweeps]
[--progress 1]"""

import sys
import time

from cloudbench.method import render
from cloudbench.plugins import get_method
from cloudbench.scene import load_scene

argv = sys.argv[1:]
options = {argv[i]: argv[i + 1] for i in range(len(argv) - 1) if argv[i].startswith("--")}
albedos = [float(a) for i, a in enumerate(argv)
           if not a.startswith("--") and (i == 0 or not argv[i - 1].startswith("--"))]
solver, voxels = options.get("--solver", "multigrid"), int(options.get("--voxels", 1400))
if options.get("--progress"):
    from cloudbench.methods import multigrid_gl as mgl

    read, started = mgl.MultigridGL._residual, time.perf_counter()

    def printed(self, grid):
        residual = read(self, grid)
        print(f"  {time.perf_counter() - started:7.0f} s, grid {'x'.join(map(str, grid.dims))}: residual "
              f"{residual:.4e}", flush=True)
        return residual

    mgl.MultigridGL._residual = printed
for albedo in albedos or [0.99, 1.0]:
    scene = load_scene("suite_stratus", [f"volume.resolution=[{voxels},{voxels},16]", f"medium.albedo={albedo}",
                                         "medium.phase=\"hg\"", "medium.hg_g=0.8", "camera.resolution=[32,32]"])
    t = time.perf_counter()
    params = {"scattering": "diffusion", "diffusion_solver": solver, "memory_budget_mb": 4096}
    r = render(get_method("svs"), scene, params, warmup=0, frames=1)
    st = r.stats
    print(f"albedo {albedo:g}, {solver}: grid {st['diffusion_grid']}, converged {st['diffusion_converged']}, residual "
          f"{st['diffusion_residual']:.2e}, {st['diffusion_sweep_equivalents']:.0f} sweep equivalents, "
          f"{st['diffusion_refreshes']} refreshes, {st['diffusion_cycles']} V-cycles, diffusion_ms "
          f"{r.timings['diffusion_ms']:.0f}, frame_ms {r.timings['frame_ms']:.0f} (the render "
          f"{time.perf_counter() - t:.0f} s)", flush=True)
