"""The vacuum padding of the diffusion grid (`diffusion_padding`, docs/design.md §14.1) is converged at its default:
the grid's outer faces keep Marshak's condition whatever the limiter, so the padding decides how far out that
condition sits, and the light the cloud re-emits must not depend on it."""

from __future__ import annotations

import numpy as np

from cloudbench.methods import diffusion as dm

from .conftest import make_scene


def _sphere():
    n = 16
    x = (np.arange(n) + 0.5) / n - 0.5
    r = np.sqrt(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2)
    density = np.clip((0.4 - r) / 0.1, 0.0, 1.0).astype(np.float32)
    return make_scene(density, extinction=20.0, albedo=0.99, sun=(0.3, -0.2, 0.93))


def re_emitted_power(scene, padding: int, cell: int = 2) -> float:
    """The power the solve re-emits, the integral of sigma_s phi_d over the grid per unit irradiance [W]: the source
    of the view's diffuse term (each sample adds albedo phi_d / (4 pi) over its optical depth), so the image's
    multiple scattering moves with it. The reference solver at the defaults (milne, the sun's steps auto, which
    grow with the grid and so with the padding: that is part of what the padding changes)."""
    grid = dm.solve_grid(scene, cell, padding)
    p = dm.problems(scene, grid, dm.sun_steps(grid, 0))[0][0]
    s = dm.solve_reference(p)
    assert s.converged
    return float((p.sigma_s * s.phi).sum() * np.prod(grid.cell))


def test_re_emitted_power_is_converged_in_the_padding_from_its_default():
    # 4 (the default) -> 8 -> 16 cells of vacuum: each step moves the re-emitted power by under 1e-3 of itself
    # (measured 8e-5 and 6e-5 here; on cumulus as shipped 3.8e-4 and 1.9e-4, with g = 0.8 from setting B's sun
    # 2.9e-4 and 5e-5). Seen failing with the vacuum's D held at its cap (a conductor out to Marshak's faces:
    # 1.0e-2 from 4 to 8)
    power = {pad: re_emitted_power(_sphere(), pad) for pad in (4, 8, 16)}
    assert abs(power[4] - power[8]) < 1e-3 * power[16]
    assert abs(power[8] - power[16]) < 1e-3 * power[16]
