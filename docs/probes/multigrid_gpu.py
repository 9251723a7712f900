"""The two GPU solvers of the diffusion system in one run (docs/design.md §14.5), svs at its defaults on cumulus
as shipped (its own camera), each render twice, the second one's kept (its programs compiled): the work in
fine-grid sweep equivalents, the refreshes, diffusion_ms, and diffusion_ms in frames: of the render's own frame_ms
and of svs's single-scattering frame_ms in the same run (issue 32 asks at most 3 of the latter); then the sun
sweep's warm starts, the sun 3 degrees a frame (four frames): frame 1 from the frame before's fluence, frames 2
and 3 from the two frames before's extrapolation, each against the same frame cold in a fresh render. Usage:
PYTHONPATH=. .venv/bin/python docs/probes/multigrid_gpu.py"""

import math

import numpy as np

from cloudbench.method import render, render_sequence
from cloudbench.methods import gl
from cloudbench.plugins import get_method
from cloudbench.scene import load_scene

svs = get_method("svs")
scene = load_scene("cumulus")
print(f"cumulus at {scene.camera.width}x{scene.camera.height}, svs defaults, scattering = diffusion")
with gl.sharing():
    rows = {}
    for solver in ("multigrid", "sweeps", "multigrid", "sweeps"):  # the first of each compiles its programs
        r = render(svs, scene, {"scattering": "diffusion", "diffusion_solver": solver}, warmup=0, frames=3)
        rows[solver] = r
    single = [render(svs, scene, {}, warmup=1, frames=5) for _ in range(2)][-1].timings["frame_ms"]
    print(f"single scattering: frame_ms {single:.0f}")
    for solver, r in rows.items():
        st, tm = r.stats, r.timings
        print(f"{solver}: {st['diffusion_sweep_equivalents']:.0f} sweep equivalents, {st['diffusion_refreshes']} "
              f"refreshes, residual {st['diffusion_residual']:.2e}, diffusion_ms {tm['diffusion_ms']:.0f}, frame_ms "
              f"{tm['frame_ms']:.0f} ({tm['diffusion_ms'] / tm['frame_ms']:.1f} of its frames, "
              f"{tm['diffusion_ms'] / single:.1f} single-scattering frames)")
    m, s = rows["multigrid"], rows["sweeps"]
    diff = np.linalg.norm(m.radiance - s.radiance) / np.linalg.norm(s.radiance)
    work = s.stats["diffusion_sweep_equivalents"] / m.stats["diffusion_sweep_equivalents"]
    time = s.timings["diffusion_ms"] / m.timings["diffusion_ms"]
    print(f"sweeps over multigrid: work {work:.2f}x, time {time:.2f}x; images {diff:.2e} apart (rel-L2)")

    suns = [(math.sin(a) * 0.8, -0.3, math.cos(a)) for a in np.radians([30.0, 33.0, 36.0, 39.0])]
    frames = [load_scene("cumulus", [f"sun.direction=[{x:.6f},{y:.6f},{z:.6f}]"]) for x, y, z in suns]
    for solver in ("multigrid", "sweeps"):
        params = {"scattering": "diffusion", "diffusion_solver": solver}
        sequence = render_sequence(svs, frames, params, warmup=0, frames=1)
        fresh = [render(svs, f, params, warmup=0, frames=1) for f in frames]
        for i in (1, 2, 3):
            w, c = sequence[i], fresh[i]
            ww, wc = w.stats["diffusion_sweep_equivalents"], c.stats["diffusion_sweep_equivalents"]
            tw, tc = w.timings["diffusion_ms"], c.timings["diffusion_ms"]
            print(f"sun sweep, {solver}, frame {i} (warm {w.stats['diffusion_warm']}, extrapolated "
                  f"{w.stats['diffusion_extrapolated']}): {ww:.0f} against {wc:.0f} "
                  f"sweep equivalents cold ({ww / wc:.2f}), diffusion_ms {tw:.0f} against {tc:.0f} ({tw / tc:.2f})")
