"""Probe (docs/design.md §14.1): how much of the grid diffusion's answer the vacuum padding decides.

    .venv/bin/python docs/probes/diffusion_padding.py power cumulus            # P at padding 2, 4, 8, 16
    .venv/bin/python docs/probes/diffusion_padding.py power cumulus "[64,64,32]"
    .venv/bin/python docs/probes/diffusion_padding.py power sphere             # the test's sphere
    .venv/bin/python docs/probes/diffusion_padding.py image cumulus            # the view term's rel-L2 against 16

`power`: the re-emitted power P = sum sigma_s phi_d dV of the CPU reference solve (milne, cells of 2 voxels), the
source of the view's diffuse term, and the deposited power beside it (the sun march's step count grows with the
grid, so part of what the padding moves is the deposit). `image`: the view term albedo phi_d / (4 pi) of the
converged fluence at 64x64, 400 samples a ray, against padding 16. Measured at 3284e4e (the solver as of then;
tests/test_diffusion_padding.py holds P within 1e-3 from 4 to 8 to 16 on the sphere). Padding 16 on the full
cumulus takes minutes here."""

from __future__ import annotations

import sys
import time

import numpy as np

from cloudbench.methods import diffusion as dm
from cloudbench.methods import diffusion_tools as dt
from cloudbench.scene import load_scene

PADDINGS = (2, 4, 8, 16)


def scene_of(which: str, resolution: str | None):
    if which == "sphere":  # tests/test_diffusion_padding.py's cloud
        sys.path.insert(0, ".")
        from tests.conftest import make_scene

        n = 16
        x = (np.arange(n) + 0.5) / n - 0.5
        r = np.sqrt(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2)
        density = np.clip((0.4 - r) / 0.1, 0.0, 1.0).astype(np.float32)
        return make_scene(density, extinction=20.0, albedo=0.99, sun=(0.3, -0.2, 0.93))
    overrides = ["camera.resolution=[64,64]"] + ([f"volume.resolution={resolution}"] if resolution else [])
    return load_scene(which, overrides)


def power(scene) -> None:
    for pad in PADDINGS:
        t = time.time()
        grid = dm.solve_grid(scene, 2, pad)
        problem = dm.problems(scene, grid, dm.sun_steps(grid, 0))[0][0]
        solution = dm.solve_reference(problem, "milne")
        p = float((problem.sigma_s * solution.phi).sum() * np.prod(grid.cell))
        deposited = float(problem.source.sum() * np.prod(grid.cell))
        print(f"padding {pad}: grid {grid.dims}, P {p:.6f}, deposited {deposited:.6f}, P / deposited "
              f"{p / deposited:.5f}, converged {solution.converged}, {time.time() - t:.1f} s", flush=True)


def image(scene) -> None:
    defaults = {p.name: p.default for p in dm.DIFFUSION_PARAMS}
    terms = {}
    for pad in PADDINGS:
        grid, phi, flux, _ = dt.solve_scene(scene, {**defaults, "diffusion_padding": pad})
        terms[pad] = dt.view_term(scene, grid, phi, subsamples=1, steps=400, flux_rgb=flux)
    last = terms[PADDINGS[-1]]
    for pad in PADDINGS[:-1]:
        print(f"padding {pad}: view term rel-L2 against {PADDINGS[-1]}: "
              f"{np.linalg.norm(terms[pad] - last) / np.linalg.norm(last):.3g}")


if __name__ == "__main__":
    mode, which = sys.argv[1], sys.argv[2]
    {"power": power, "image": image}[mode](scene_of(which, sys.argv[3] if len(sys.argv) > 3 else None))
