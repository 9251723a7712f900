"""The grid diffusion solve of multiple scattering (docs/design.md §14), CPU reference solver: the limiter's
two limits, an infinite medium, a slab against the closed form with Marshak boundaries, energy balance, the
free-streaming flux in vacuum, symmetry, and convergence of the sweeps and of the grid."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cloudbench.methods import diffusion as dm

from .conftest import make_scene


def _uniform(n, h, sigma_t, albedo, source, open_axes=(True, True, True), g=0.0):
    shape = n if isinstance(n, tuple) else (n, n, n)
    return dm.Problem(np.full(shape, sigma_t), albedo, g, np.full(shape, source), np.full(3, h), open_axes)


DIVISORS = [("milne", math.sqrt(3.0)), ("marshak", 2.0), ("levermore_pomraning", 1.0)]  # flux -> phi / divisor


@pytest.mark.parametrize("limiter, divisor", DIVISORS)
def test_limiter_is_classical_when_thick_and_bounds_the_flux_when_free(limiter, divisor):
    # R -> 0: lambda -> 1/3 (classical diffusion); R -> infinity: |F| / phi = lambda R -> 1 / divisor
    assert dm.limiter_lambda(1e-6, limiter) == pytest.approx(1.0 / 3.0, rel=1e-9)
    assert dm.limiter_lambda(1e-1, limiter) < 1.0 / 3.0
    assert dm.limiter_lambda(1e6, limiter) * 1e6 == pytest.approx(1.0 / divisor, rel=1e-5)
    # continuous where the series and the closed form meet
    r = 0.5 / divisor
    assert dm.limiter_lambda(r * (1 - 1e-9), limiter) == pytest.approx(dm.limiter_lambda(r * (1 + 1e-9), limiter),
                                                                       rel=1e-7)


def test_infinite_homogeneous_medium_absorbs_what_it_scatters():
    # far from the boundaries nothing leaks: sigma_a phi = S. The centre is 12 diffusion lengths (L = 1 /
    # sqrt(3 sigma_a sigma_tr) = 0.082) from six faces: their leak reaches it as about 6 e^-12 = 4e-5
    p = _uniform(40, 0.05, sigma_t=10.0, albedo=0.5, source=3.0)
    for limiter in ("milne", "marshak", "levermore_pomraning"):
        phi = dm.solve_reference(p, limiter).phi
        assert phi[20, 20, 20] == pytest.approx(3.0 / 5.0, rel=1e-4)


def _slab_closed_form(u, L, sigma_t, albedo, E=1.0):
    """Classical diffusion in a slab lit at normal incidence at depth u = 0: -D phi'' + sigma_a phi =
    sigma_s E exp(-sigma_t u), Marshak's vacuum condition (outward flux phi / 2) at u = 0 and u = L."""
    sigma_s, sigma_a = albedo * sigma_t, (1 - albedo) * sigma_t
    D = 1.0 / (3.0 * (sigma_a + sigma_s))
    k = math.sqrt(sigma_a / D)
    A = sigma_s * E / (sigma_a - D * sigma_t**2)
    # phi = A e^{-st u} + B e^{-k u} + C e^{k u}; u = 0: D phi' = phi / 2; u = L: -D phi' = phi / 2
    m = np.array([[-D * k - 0.5, D * k - 0.5],
                  [(D * k - 0.5) * math.exp(-k * L), (-D * k - 0.5) * math.exp(k * L)]])
    rhs = np.array([(D * sigma_t + 0.5) * A, (0.5 - D * sigma_t) * A * math.exp(-sigma_t * L)])
    B, C = np.linalg.solve(m, rhs)
    return A * np.exp(-sigma_t * u) + B * np.exp(-k * u) + C * np.exp(k * u)


def _slab(n, L=1.0, sigma_t=6.0, albedo=0.9):
    h = L / n
    u = (np.arange(n) + 0.5) * h  # depth of the cell centres from the lit face
    source = albedo * sigma_t * np.exp(-sigma_t * u)
    p = dm.Problem(np.full((1, 1, n), sigma_t), albedo, 0.0, source[None, None, :], np.full(3, h),
                   (False, False, True))
    return u, dm.solve_reference(p, "none", sigma_floor=1e-9).phi[0, 0]


def test_slab_matches_the_closed_form_with_marshak_boundaries():
    errors = []
    for n in (50, 100):
        u, phi = _slab(n)
        exact = _slab_closed_form(u, 1.0, 6.0, 0.9)
        errors.append(np.abs(phi - exact).max() / exact.max())
    # a cell-centred scheme with point-sampled source: second order in h
    assert errors[1] < 2e-3
    assert errors[0] / errors[1] > 3.0


def test_closed_form_satisfies_its_equation_and_boundaries():
    # the test's own closed form, checked by finite differences (a wrong closed form would pass anything)
    L, st, al = 1.0, 6.0, 0.9
    D = 1.0 / (3.0 * st)
    u = np.linspace(0.0, L, 20001)
    phi = _slab_closed_form(u, L, st, al)
    du = u[1] - u[0]
    d2 = np.gradient(np.gradient(phi, du), du)
    lhs = -D * d2 + (1 - al) * st * phi
    assert np.allclose(lhs[100:-100], al * st * np.exp(-st * u[100:-100]), rtol=1e-3)
    d1 = np.gradient(phi, du)
    assert D * d1[0] == pytest.approx(phi[0] / 2, rel=1e-3)
    assert -D * d1[-1] == pytest.approx(phi[-1] / 2, rel=1e-3)


def _cloud_problem(albedo, g=0.0):
    density = np.zeros((16, 16, 16), np.float32)
    x = (np.arange(16) + 0.5) / 16 - 0.5
    r = np.sqrt(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2)
    density[:] = np.clip((0.4 - r) / 0.1, 0.0, 1.0)
    scene = make_scene(density, extinction=20.0, albedo=albedo, sun=(0.0, 0.0, 1.0),
                       phase="hg" if g else "isotropic", hg_g=g or None)
    grid = dm.solve_grid(scene, 2, 3)
    probs, _ = dm.problems(scene, grid, dm.sun_steps(grid, 0))
    return scene, grid, probs[0]


@pytest.mark.parametrize("albedo, g", [(1.0, 0.0), (0.8, 0.0), (0.9, 0.8)])
def test_energy_balance(albedo, g):
    # what the uncollided sun scatters either escapes through the grid's faces or is absorbed; with g the
    # first moment S1 moves light forward, conservatively (its divergence integrates to its flux through the faces)
    _, grid, p = _cloud_problem(albedo, g)
    assert bool(p.first_moment_factor()) == bool(g)
    s = dm.solve_reference(p)
    volume = float(np.prod(p.cell))
    incident = float(p.source.sum()) * volume
    absorbed = float((p.sigma_a * s.phi).sum()) * volume
    assert absorbed + dm.outflow(p, s.d, s.phi) == pytest.approx(incident, rel=1e-6)
    if albedo == 1.0:
        assert absorbed == 0.0


@pytest.mark.parametrize("limiter, divisor", DIVISORS)
def test_free_streaming_flux_in_vacuum(limiter, divisor):
    # Beside a sphere lit from above, in the vacuum padding, light streams away: the outward flux through a
    # face over the mean fluence of its two cells approaches the limiter's free-streaming value 1 / divisor
    # from below (the flux is not purely radial there: measured 0.8 of it with marshak, 0.66-0.8 with
    # levermore_pomraning). A slab
    # would not do: in 1-D vacuum the flux is constant, so the fluence is flat and the far face sets it.
    _, grid, p = _cloud_problem(0.99)
    s = dm.solve_reference(p, limiter)
    _, cy, cz = (n // 2 for n in grid.dims)
    phi, d, h = s.phi[:, cy, cz], s.d[:, cy, cz], grid.cell[0]
    assert p.sigma_t[:3, cy, cz].max() == 0  # cells 0-2 are vacuum
    for i in (0, 1):
        d_face = 2 * d[i] * d[i + 1] / (d[i] + d[i + 1])
        outward = d_face * (phi[i + 1] - phi[i]) / h  # toward -x, away from the sphere
        ratio = outward / (0.5 * (phi[i] + phi[i + 1]))
        assert 0.6 / divisor < ratio <= 1.0 / divisor


def test_symmetric_cloud_has_a_symmetric_fluence():
    _, _, p = _cloud_problem(0.99)
    phi = dm.solve_reference(p).phi
    assert np.allclose(phi, phi[::-1, :, :], rtol=1e-7, atol=1e-12 * phi.max())
    assert np.allclose(phi, phi[:, ::-1, :], rtol=1e-7, atol=1e-12 * phi.max())
    assert np.allclose(phi, phi.transpose(1, 0, 2), rtol=1e-7, atol=1e-12 * phi.max())
    assert phi.min() >= 0 and np.isfinite(phi).all()


def test_sweeps_converge_to_the_reference_solve():
    _, _, p = _cloud_problem(0.99)
    exact = dm.solve_reference(p).phi
    errors = []
    for tol in (1e-2, 1e-3, 1e-4):
        s = dm.solve_sweeps(p, tol=tol, max_sweeps=20000)
        assert s.converged and s.residual < tol
        errors.append(np.linalg.norm(s.phi - exact) / np.linalg.norm(exact))
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 1e-3


def test_a_sweep_budget_that_is_too_small_is_reported():
    _, _, p = _cloud_problem(0.99)
    s = dm.solve_sweeps(p, tol=1e-6, max_sweeps=10, refresh=5)
    assert not s.converged and s.residual > 1e-6 and s.iterations == 10


def _flipping_sphere():
    # a 16^3 sphere lit from above with g = 0.8 and albedo 0.8: one thin lit cell's D flips between two values at
    # every refresh of the lagged limiter (measured: the undamped sweeps' residual stays at 0.11 for 4000 sweeps)
    density = np.zeros((16, 16, 16), np.float32)
    x = (np.arange(16) + 0.5) / 16 - 0.5
    r = np.sqrt(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2)
    density[:] = np.clip((0.4 - r) / 0.1, 0.0, 1.0)
    scene = make_scene(density, extinction=20.0, albedo=0.8, sun=(0.3, -0.2, 0.93), phase="hg", hg_g=0.8)
    grid = dm.solve_grid(scene, 2, 4)
    return dm.problems(scene, grid, dm.sun_steps(grid, 0))[0][0]


def test_a_stalled_fixed_point_is_damped_to_the_same_solution(monkeypatch):
    p = _flipping_sphere()
    damped = dm.solve_sweeps(p, tol=1e-4)
    assert damped.converged and damped.damped and damped.iterations < 2000
    exact = dm.solve_reference(p)  # the reference damps the same way, on its change between refreshes
    assert exact.converged and exact.damped
    assert np.linalg.norm(damped.phi - exact.phi) / np.linalg.norm(exact.phi) < 2e-3
    # the damping is what converges it: with the stall test off the same sweeps run out of budget
    monkeypatch.setattr(dm, "STALL_FACTOR", math.inf)
    undamped = dm.solve_sweeps(p, tol=1e-4, max_sweeps=2000)
    assert not undamped.damped and not undamped.converged and undamped.residual > 1e-2


def test_finer_grids_converge():
    # the light a sphere scatters a second time and more, at cells of 4, 2 and 1 voxels: the differences shrink
    totals = []
    for k in (4, 2, 1):
        density = np.zeros((24, 24, 24), np.float32)
        x = (np.arange(24) + 0.5) / 24 - 0.5
        r = np.sqrt(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2)
        density[:] = np.clip((0.4 - r) / 0.1, 0.0, 1.0)
        scene = make_scene(density, extinction=20.0, albedo=0.99, sun=(0.0, 0.0, 1.0))
        grid = dm.solve_grid(scene, k, 8 // k)
        probs, _ = dm.problems(scene, grid, dm.sun_steps(grid, 0))
        s = dm.solve_reference(probs[0])
        totals.append(float((probs[0].sigma_s * s.phi).sum() * np.prod(grid.cell)))
    # the source is the same voxel deposition at every cell size; what converges is the operator's medium, whose
    # soft edge (2.4 voxels wide) is unresolved at 4 voxels a cell: the differences shrink, not yet at second
    # order (measured 0.132 then 0.094, of a total of 2.97; with the marshak limiter 0.106 then 0.080 of 3.19)
    assert abs(totals[2] - totals[1]) < 0.85 * abs(totals[1] - totals[0])
    assert abs(totals[2] - totals[1]) < 0.04 * totals[2]


def test_solve_grid_covers_the_occupied_voxels_with_padding():
    density = np.zeros((20, 10, 8), np.float32)
    density[5:9, 2:7, 3] = 1.0
    scene = make_scene(density, box_min=(-1, -0.5, -0.4), box_max=(1, 0.5, 0.4))
    grid = dm.solve_grid(scene, 2, 3)
    for axis, (first, last) in enumerate([(5, 8), (2, 6), (3, 3)]):
        lo = grid.voxel_lo[axis]
        hi = lo + grid.dims[axis] * 2  # one past the last voxel
        # one voxel of trilinear reach, then three cells of two voxels
        assert first - lo >= 1 + 6 and hi - 1 - last >= 1 + 6
        assert first - lo < 1 + 6 + 2 and hi - 1 - last < 1 + 6 + 2
    cells = dm.cell_density(scene, grid)
    assert cells.sum() * 8 == pytest.approx(float(density.sum()))
    assert np.allclose(grid.lo, scene.box_min + np.asarray(grid.voxel_lo) * scene.voxel_size)
    assert dm.solve_grid(make_scene(np.zeros((4, 4, 4), np.float32)), 2, 3) is None


def test_sun_transmittance_of_a_homogeneous_box():
    scene = make_scene(np.ones((8, 8, 8), np.float32), extinction=3.0, sun=(0.0, 0.0, 1.0))
    points = np.array([[0.0, 0.0, z] for z in (-0.4, 0.0, 0.3)])
    t = dm.sun_transmittance(scene, points, 16)
    assert np.allclose(t, np.exp(-3.0 * (0.5 - points[:, 2])), rtol=1e-6)


def _slab_exits(beam):
    """(reflected, transmitted) power per unit area of a slab lit from above (+z) at normal incidence, g = 0.8,
    vacuum padding above and below: Marshak outflow plus the first moment's flux through the grid's top and bottom
    faces."""
    n, pad, h, sigma = 40, 10, 1.0 / 40, 6.0
    sigma_t = np.zeros(n + 2 * pad)
    sigma_t[pad:pad + n] = sigma
    depth = np.clip((n + pad - np.arange(n + 2 * pad) - 0.5) * h, 0.0, None)  # below the slab's top face
    source = np.where(sigma_t > 0, 0.99 * sigma * np.exp(-sigma * depth), 0.0)
    p = dm.Problem(sigma_t[None, None, :], 0.99, 0.8, source[None, None, :], np.full(3, h), (False, False, True),
                   beam=beam)
    s = dm.solve_reference(p)
    assert s.converged
    d, phi = s.d[0, 0], s.phi[0, 0]
    marshak = lambda i: 2.0 * d[i] / (h * (4.0 * d[i] + h)) * phi[i] * h  # noqa: E731
    beam_flux = dm._beam_face_fluxes(p, s.d)[2][0, 0] if beam is not None else np.zeros(len(phi) + 1)
    reflected, transmitted = marshak(-1) + beam_flux[-1], marshak(0) - beam_flux[0]
    # the two exits are all that leaves: with what is absorbed, what the beam deposited
    absorbed = float((p.sigma_a * s.phi).sum() * h)
    assert reflected + transmitted + absorbed == pytest.approx(float(source.sum() * h), rel=1e-6)
    return reflected, transmitted


def test_the_first_moment_pushes_the_collided_light_forward():
    # with g = 0.8 the first-collision source keeps the beam's direction (S1 = g S0 l): against the same solve
    # without S1 less light comes back out of the lit face and more leaves the far one, the total conserved
    # (a flipped beam direction or sign would swap them)
    r1, t1 = _slab_exits(np.array([0.0, 0.0, -1.0]))
    r0, t0 = _slab_exits(None)
    assert t1 > 1.2 * t0 and r1 < 0.9 * r0
