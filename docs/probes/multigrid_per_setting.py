"""The GPU diffusion solve on every multiple_scattering setting A-E (docs/design.md §14.5, issue 32's closing
figures), svs at its defaults at the experiment's camera as shipped (512x512), in one run, no Mitsuba: per
setting the multigrid solve's work in fine-grid sweep equivalents, refreshes and diffusion_ms (the second of two
renders: its programs compiled), the sweeps' work and diffusion_ms, svs's single-scattering frame_ms (warm-up 1,
5 frames) and diffusion_ms in those frames; then a sun sweep on the setting (its sun turned about z by 3 degrees
a frame, four frames): each warm frame's work and diffusion_ms against the same frame's cold solve in a fresh
render (frame 1 from the frame before, frames 2 and 3 extrapolated). Usage: PYTHONPATH=. .venv/bin/python
docs/probes/multigrid_per_setting.py [SETTING ...]"""

import math
import sys

import numpy as np

from cloudbench.experiments.multiple_scattering import SCENE, SETTINGS
from cloudbench.method import render, render_sequence
from cloudbench.methods import gl
from cloudbench.plugins import get_method
from cloudbench.scene import load_scene

svs = get_method("svs")
print("setting | multigrid: work, refreshes, diffusion_ms | sweeps: work, diffusion_ms | sweeps / multigrid: work, "
      "time | single frame_ms | multigrid in single frames | warm / cold work (frames 1, 2, 3) | warm / cold time")
with gl.sharing():
    for setting in sys.argv[1:] or list(SETTINGS):
        scene = load_scene(SCENE, SETTINGS[setting])
        multi = [render(svs, scene, {"scattering": "diffusion"}, warmup=0, frames=1) for _ in range(2)][-1]
        sweeps = render(svs, scene, {"scattering": "diffusion", "diffusion_solver": "sweeps"}, warmup=0, frames=1)
        single = [render(svs, scene, {}, warmup=1, frames=5) for _ in range(2)][-1].timings["frame_ms"]
        sun = np.asarray(scene.sun.direction, float)
        frames = []
        for i in range(4):
            a = math.radians(3.0 * i)
            d = (sun[0] * math.cos(a) - sun[1] * math.sin(a), sun[0] * math.sin(a) + sun[1] * math.cos(a), sun[2])
            frames.append(load_scene(SCENE, SETTINGS[setting] + [f"sun.direction=[{d[0]:.6f},{d[1]:.6f},{d[2]:.6f}]"]))
        sequence = render_sequence(svs, frames, {"scattering": "diffusion"}, warmup=0, frames=1)
        fresh = [render(svs, f, {"scattering": "diffusion"}, warmup=0, frames=1) for f in frames[1:]]
        assert all(r.stats["diffusion_converged"] for r in [multi, sweeps, *sequence, *fresh])
        assert [r.stats["diffusion_extrapolated"] for r in sequence] == [False, False, True, True]
        work = [w.stats["diffusion_sweep_equivalents"] / c.stats["diffusion_sweep_equivalents"]
                for w, c in zip(sequence[1:], fresh)]
        time = [w.timings["diffusion_ms"] / c.timings["diffusion_ms"] for w, c in zip(sequence[1:], fresh)]
        m, s = multi.stats, sweeps.stats
        mt, st = multi.timings["diffusion_ms"], sweeps.timings["diffusion_ms"]
        print(f"{setting} | {m['diffusion_sweep_equivalents']:.0f}, {m['diffusion_refreshes']}, {mt:.0f} | "
              f"{s['diffusion_sweep_equivalents']:.0f}, {st:.0f} | "
              f"{s['diffusion_sweep_equivalents'] / m['diffusion_sweep_equivalents']:.1f}x, {st / mt:.1f}x | "
              f"{single:.0f} | {mt / single:.1f} | {', '.join(f'{r:.2f}' for r in work)} | "
              f"{', '.join(f'{r:.2f}' for r in time)}", flush=True)
