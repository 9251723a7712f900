"""The grid diffusion solve of multiple scattering (docs/design.md §14), CPU reference solver: the limiter's
two limits, an infinite medium, a slab against the closed form with Marshak boundaries (its profile and the
split of the deposited light into reflected, transmitted and absorbed, with the first moment S1 either way),
the deep interior of a box lit by the sun against the limiter's closed form, the free-streaming flux in vacuum,
symmetry, positivity of the unprojected solve, and convergence of the sweeps and of the grid. Every expected
value is a formula of this file, never the operator's own face weights or beam fluxes (a balance computed from
those holds for any boundary coefficient or sign of S1)."""

from __future__ import annotations

import functools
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


def _marshak_slab(L, D, sigma_a, terms):
    """The closed form of classical diffusion in a slab, -D phi'' + sigma_a phi = sum of a e^(m u) over `terms`
    ((a, m), m complex for a periodic source), with Marshak's vacuum condition at u = 0 and u = L (outward flux
    phi / 2; a source whose first moment vanishes at both faces, so the flux there is -D phi' alone). Returns
    phi as a function of u."""

    def particular(u):
        p, dp = np.zeros(np.shape(u), complex), np.zeros(np.shape(u), complex)
        for a, m in terms:
            if m == 0 and sigma_a == 0:  # -D phi'' = a
                p, dp = p - a * u**2 / (2 * D), dp - a * u / D
            else:
                c = a / (sigma_a - D * m**2)
                p, dp = p + c * np.exp(m * u), dp + c * m * np.exp(m * u)
        return p, dp

    def homogeneous(u):  # two solutions of -D phi'' + sigma_a phi = 0 and their derivatives
        if sigma_a == 0:
            return (np.ones_like(u), np.zeros_like(u)), (u, np.ones_like(u))
        k = math.sqrt(sigma_a / D)
        return (np.exp(-k * u), -k * np.exp(-k * u)), (np.exp(k * (u - L)), k * np.exp(k * (u - L)))

    def faces(u, value, slope):  # Marshak at u = 0 (outward -u: D phi' = phi / 2) and u = L (-D phi' = phi / 2)
        return D * slope - value / 2 if u == 0 else -D * slope - value / 2

    m = np.array([[faces(u, *h) for h in homogeneous(np.float64(u))] for u in (0.0, L)], complex)
    rhs = np.array([-faces(u, *particular(np.float64(u))) for u in (0.0, L)])
    b, c = np.linalg.solve(m, rhs)

    def phi(u):
        u = np.asarray(u, np.float64)
        (h1, _), (h2, _) = homogeneous(u)
        return (particular(u)[0] + b * h1 + c * h2).real

    return phi


def _face_fluence(phi, end):
    """phi at the grid's outer face (end 0 or -1), extrapolated from the three nearest cell centres (quadratic:
    the test's own estimate, third order, not the operator's Marshak coefficient)."""
    a = phi if end == 0 else phi[::-1]
    return (15.0 * a[0] - 10.0 * a[1] + 3.0 * a[2]) / 8.0


def _slab_case(source, albedo, g=0.0, sign=1.0, n=100, L=1.0, sigma_t=6.0, solve=None):
    """(u, the solve's phi at the cell centres, the closed form, the cells' source, the closed form's source) of a
    slab of n cells whose only open axis is u (x and y reflect): the sun's first collisions sigma_s e^(-sigma_t u)
    (lit at u = 0, g = 0), or a bump S sin^2(pi u / L) with the first moment S1 = g S0 l, l = `sign` along u (zero
    at both faces, so Marshak's condition holds there unchanged). Classical D (limiter none; no vacuum cells, so
    the floor never binds)."""
    h = L / n
    u = (np.arange(n) + 0.5) * h
    sigma_a, sigma_s = (1 - albedo) * sigma_t, albedo * sigma_t
    D = 1.0 / (3.0 * (sigma_a + sigma_s * (1 - g)))
    if source == "sun":
        s0 = lambda x: sigma_s * np.exp(-sigma_t * x)  # noqa: E731
        terms = [(sigma_s, -sigma_t)]
    else:
        S, w = 5.0, 2 * math.pi / L
        s0 = lambda x: S * np.sin(math.pi * x / L) ** 2  # noqa: E731
        # the balance's source S0 - div(3 D S1) = S0 - 3 D g sign S0', S0' = (S pi / L) sin(w u) = b (e^iwu - e^-iwu)
        b = 3 * D * g * sign * S * math.pi / L / 2j
        terms = [(S / 2, 0), (-S / 4, 1j * w), (-S / 4, -1j * w), (-b, 1j * w), (b, -1j * w)]
    p = dm.Problem(np.full((1, 1, n), sigma_t), albedo, g, s0(u)[None, None, :], np.full(3, h), (False, False, True),
                   beam=np.array([0.0, 0.0, sign]) if g else None)
    solve = solve or (lambda problem: dm.solve_reference(problem, "none", sigma_floor=1e-9))
    phi = solve(p).phi[0, 0]
    return u, phi, _marshak_slab(L, D, sigma_a, terms), s0


def test_slab_matches_the_closed_form_with_marshak_boundaries():
    errors = []
    for n in (50, 100):
        u, phi, exact, _ = _slab_case("sun", 0.9, n=n)
        errors.append(np.abs(phi - exact(u)).max() / exact(u).max())
    # a cell-centred scheme with point-sampled source: second order in h
    assert errors[1] < 2e-3
    assert errors[0] / errors[1] > 3.0


@pytest.mark.parametrize("source, albedo, g, sign", [("sun", 1.0, 0.0, 1.0), ("sun", 0.8, 0.0, 1.0),
                                                     ("bump", 0.9, 0.8, 1.0), ("bump", 0.9, 0.8, -1.0),
                                                     ("bump", 1.0, 0.8, 1.0)])
def test_slab_splits_the_deposited_light_as_the_closed_form(source, albedo, g, sign):
    # reflected (out of u = 0), transmitted (out of u = L) and absorbed power, each against the closed form's:
    # phi(0) / 2, phi(L) / 2 and the integral of sigma_a phi (Marshak's outward flux; S1 is zero at the faces).
    # The solve's side is read from its fluence alone (face values extrapolated from the cells), so a wrong
    # boundary coefficient or a flipped S1 moves it off the closed form; each error is a fraction of the deposited
    # total, second order in h (measured at most 6e-4 at 100 cells, 2.8e-3 at 50)
    u, phi, exact, s0 = _slab_case(source, albedo, g, sign)
    L, h = 1.0, u[1] - u[0]
    x = np.linspace(0.0, L, 200_001)
    deposited = np.trapezoid(s0(x), x)
    sigma_a = (1 - albedo) * 6.0
    closed = {"reflected": exact(0.0) / 2, "transmitted": exact(L) / 2, "absorbed": np.trapezoid(sigma_a * exact(x), x)}
    solved = {"reflected": _face_fluence(phi, 0) / 2, "transmitted": _face_fluence(phi, -1) / 2,
              "absorbed": float((sigma_a * phi).sum() * h)}
    # the closed form conserves what it deposits (div S1 integrates to zero: S1 vanishes at both faces)
    assert sum(closed.values()) == pytest.approx(deposited, rel=1e-8)
    for part in closed:
        assert abs(solved[part] - closed[part]) < 1.5e-3 * deposited, part
    if g:  # the beam pushes the collided light its way: most of what escapes leaves by the face it travels to
        far, near = ("transmitted", "reflected") if sign > 0 else ("reflected", "transmitted")
        assert closed[far] > 3 * closed[near]


@pytest.mark.parametrize("source, albedo, g, sign", [("sun", 0.9, 0.0, 1.0), ("sun", 1.0, 0.0, 1.0),
                                                     ("bump", 0.9, 0.8, 1.0)])
def test_closed_form_satisfies_its_equation_and_boundaries(source, albedo, g, sign):
    # the test's own closed form, checked by finite differences (a wrong closed form would pass anything)
    L, st = 1.0, 6.0
    sigma_a, sigma_s = (1 - albedo) * st, albedo * st
    D = 1.0 / (3.0 * (sigma_a + sigma_s * (1 - g)))
    _, _, exact, s0 = _slab_case(source, albedo, g, sign, n=8)
    u = np.linspace(0.0, L, 20001)
    du = u[1] - u[0]
    phi = exact(u)
    d1 = np.gradient(phi, du)
    lhs = -D * np.gradient(d1, du) + sigma_a * phi
    rhs = s0(u) - 3 * D * g * sign * np.gradient(s0(u), du)
    assert np.allclose(lhs[100:-100], rhs[100:-100], rtol=1e-3, atol=1e-6 * np.abs(rhs).max())
    assert D * d1[0] == pytest.approx(phi[0] / 2, rel=1e-3)
    assert -D * d1[-1] == pytest.approx(phi[-1] / 2, rel=1e-3)


def _lambda_lp(x):
    """Levermore and Pomraning's lambda, (coth x - 1/x) / x, from its definition (x well above the series' 0.5)."""
    return (1.0 / math.tanh(x) - 1.0 / x) / x


BEAM_BOX = {"n": 48, "extinction": 12.0, "albedo": 0.1}


def beam_box_scene(irradiance=1.0):
    """A homogeneous box (48^3 voxels, sigma_t 12, albedo 0.1: 12 optical depths a side) lit from straight above."""
    b = BEAM_BOX
    return make_scene(np.ones((b["n"],) * 3, np.float32), extinction=b["extinction"], albedo=b["albedo"],
                      sun=(0.0, 0.0, 1.0), irradiance=irradiance)


def beam_box_interior(scene, grid, phi, divisor):
    """(phi / its closed form) on the box's central column, at the cells 7.5 to 9 optical depths below the lit
    face. There the fluence is the beam's exponential alone, phi = a e^(-sigma_t u): its gradient ratio is the
    same in every cell, so R and the limiter's D are one constant, and the three-point balance of the exponential
    gives a = S_c / (sigma_a - D (2 cosh(sigma_t h) - 2) / h^2) with D = lambda_LP(c R) / sigma_t, R = sinh(sigma_t
    h) / (h sigma_t) (the central difference's), S_c = E sigma_s cosh(sigma_t h / 4) (each cell's mean over its
    two voxel centres in depth). The lit face's term falls as e^(-(k - sigma_t) u), k = sqrt(sigma_a / D) = 1.8
    sigma_t, and light that the vacuum carries around to the bottom reaches 2.5 optical depths up: each leaves
    about 1e-3 there (measured, both solvers); the divisor moves it by 2% (milne against marshak)."""
    b = BEAM_BOX
    st, h = b["extinction"], float(grid.cell[2])
    sigma_a, sigma_s = (1 - b["albedo"]) * st, b["albedo"] * st
    cx, cy = grid.dims[0] // 2, grid.dims[1] // 2
    u = float(scene.box_max[2]) - grid.centres()[cx, cy, :, 2]  # depth below the lit face
    d = _lambda_lp(divisor * math.sinh(st * h) / (h * st)) / st
    a = scene.sun.irradiance[0] * sigma_s * math.cosh(st * h / 4) / (sigma_a - d * (2 * math.cosh(st * h) - 2) / h**2)
    deep = (u * st >= 7.5) & (u * st <= 9.0)
    assert deep.sum() >= 3
    return phi[cx, cy, deep] / (a * np.exp(-st * u[deep]))


@functools.cache
def _beam_box_problem():
    scene = beam_box_scene()
    grid = dm.solve_grid(scene, 2, 4)
    return scene, grid, dm.problems(scene, grid, dm.sun_steps(grid, 0))[0][0]


@pytest.mark.parametrize("limiter, divisor", DIVISORS[:2])
def test_deep_inside_a_lit_box_the_fluence_is_the_limiters_closed_form(limiter, divisor):
    scene, grid, p = _beam_box_problem()
    # (the GPU's solve: tests/test_diffusion_gl.py; the sweeps' mirror agrees with this solver elsewhere)
    s = dm.solve_reference(p, limiter)
    assert s.converged
    assert np.abs(beam_box_interior(scene, grid, s.phi, divisor) - 1.0).max() < 3e-3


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


def _cell_flux(phi, d, h):
    """|F| at cell centres from the fluxes through the faces, -D_face (phi_hi - phi_lo) / h with D_face the
    harmonic mean, averaged over each cell's two faces per axis (NaN in the outermost layer, which has one)."""
    components = []
    for axis in range(3):
        lo, hi = (np.take(d, range(a, d.shape[axis] - 1 + a), axis=axis) for a in (0, 1))
        face = -2 * lo * hi / (lo + hi) * np.diff(phi, axis=axis) / h
        pad = [(0, 0)] * 3
        pad[axis] = (1, 1)
        face = np.pad(face, pad, constant_values=np.nan)
        n = face.shape[axis]
        components.append(0.5 * (np.take(face, range(0, n - 1), axis=axis) + np.take(face, range(1, n), axis=axis)))
    return np.sqrt(sum(c * c for c in components))


@pytest.mark.parametrize("limiter, divisor", DIVISORS)
def test_free_streaming_flux_in_vacuum(limiter, divisor):
    # Around a sphere lit from above, in the vacuum padding, light streams away at the limiter's free-streaming
    # flux, |F| = phi / divisor (milne: phi / sqrt(3), docs/design.md §14.1). |F| here is the fluxes through the
    # faces averaged to each cell centre, over vacuum cells whose neighbours are all vacuum (not the outermost
    # layer, where Marshak's condition holds, nor where D is capped). That average of a flux that turns from cell
    # to cell, with D varying as 1 / |grad phi|, comes out a little low: measured median 0.970 of phi / divisor
    # (milne), 0.963 (marshak), 0.956 (levermore_pomraning). The window is 6% below and none above (the
    # limiter's bound); the next limiter's value is 13% off or more (marshak's phi / 2 is 0.87 of milne's). A slab
    # would not do: in 1-D vacuum the flux is constant, so the fluence is flat and the far face sets it.
    from scipy.ndimage import binary_erosion

    _, grid, p = _cloud_problem(0.99)
    s = dm.solve_reference(p, limiter)
    ratio = _cell_flux(s.phi, s.d, grid.cell[0]) / s.phi * divisor
    far = binary_erosion(p.sigma_t == 0, np.ones((3, 3, 3)), border_value=0) & (s.d < p.d_max)
    assert far.sum() > 500 and np.isfinite(ratio[far]).all()
    assert 0.94 < float(np.median(ratio[far])) <= 1.0


def test_symmetric_cloud_has_a_symmetric_fluence():
    _, _, p = _cloud_problem(0.99)
    phi = dm.solve_reference(p).phi
    assert np.allclose(phi, phi[::-1, :, :], rtol=1e-7, atol=1e-12 * phi.max())
    assert np.allclose(phi, phi[:, ::-1, :], rtol=1e-7, atol=1e-12 * phi.max())
    assert np.allclose(phi, phi.transpose(1, 0, 2), rtol=1e-7, atol=1e-12 * phi.max())


def test_the_unprojected_solve_is_non_negative():
    # the operator is an M-matrix (docs/design.md §14.1), so A phi = S >= 0 has phi >= 0 without the projection
    # the solvers apply (np.maximum in solve_reference, the sweeps' clamp): solved directly at the converged D,
    # unclamped, it is non-negative and the reference's fluence, whose clamp therefore never bound
    import scipy.sparse.linalg as sla

    _, _, p = _cloud_problem(0.99)
    s = dm.solve_reference(p)
    a = dm.operator(p, s.d)
    assert abs(a - a.T).max() == 0.0  # symmetric
    x = sla.spsolve(a.tocsc(), p.source.ravel()).reshape(p.source.shape)
    assert x.min() >= 0.0
    assert np.linalg.norm(x - s.phi) / np.linalg.norm(x) < 1e-6


def test_sweeps_converge_to_the_reference_solve():
    _, _, p = _cloud_problem(0.99)
    exact = dm.solve_reference(p).phi
    errors = []
    for tol in (1e-2, 1e-3, 1e-4):
        s = dm.solve_sweeps(p, tol=tol, max_sweeps=20000)
        assert s.converged  # (converged is residual < tol: asserting both would say it twice)
        errors.append(np.linalg.norm(s.phi - exact) / np.linalg.norm(exact))
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 1e-3


def test_a_sweep_budget_that_is_too_small_is_reported():
    _, _, p = _cloud_problem(0.99)
    s = dm.solve_sweeps(p, tol=1e-6, max_sweeps=10, refresh=5)
    assert not s.converged and s.iterations == 10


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
    vacuum padding above and below: phi / 2 at the grid's top and bottom faces, its face values extrapolated from
    the cells (no S1 in the vacuum there, so Marshak's outward flux is all that leaves)."""
    n, pad, h, sigma = 40, 10, 1.0 / 40, 6.0
    sigma_t = np.zeros(n + 2 * pad)
    sigma_t[pad:pad + n] = sigma
    depth = np.clip((n + pad - np.arange(n + 2 * pad) - 0.5) * h, 0.0, None)  # below the slab's top face
    source = np.where(sigma_t > 0, 0.99 * sigma * np.exp(-sigma * depth), 0.0)
    p = dm.Problem(sigma_t[None, None, :], 0.99, 0.8, source[None, None, :], np.full(3, h), (False, False, True),
                   beam=beam)
    s = dm.solve_reference(p)
    assert s.converged
    phi = s.phi[0, 0]
    return _face_fluence(phi, -1) / 2, _face_fluence(phi, 0) / 2


def test_the_first_moment_pushes_the_collided_light_forward():
    # with g = 0.8 the first-collision source keeps the beam's direction (S1 = g S0 l): against the same solve
    # without S1 less light comes back out of the lit face and more leaves the far one (a flipped beam direction
    # or sign would swap them; the slab's closed form with S1 is test_slab_splits_the_deposited_light_...)
    r1, t1 = _slab_exits(np.array([0.0, 0.0, -1.0]))
    r0, t0 = _slab_exits(None)
    assert t1 > 1.2 * t0 and r1 < 0.9 * r0
