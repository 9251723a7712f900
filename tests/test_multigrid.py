"""The multigrid solve of the diffusion system (methods/multigrid.py, docs/design.md §14.5): its transfers
(prolongation exact on linear fields, restriction and the coarse problems keeping the source's integral), its
V-cycle at a frozen D (a grid-independent rate against a direct solve), the closed forms the CPU reference
solver is held to (tests/test_diffusion.py), its convergence to the reference solve, the work it reports, and a
wide thin layer that the red-black sweeps cannot converge within the budget."""

from __future__ import annotations

import numpy as np
import pytest

from cloudbench.methods import diffusion as dm
from cloudbench.methods import multigrid as mg

from .test_diffusion import DIVISORS, _beam_box_problem, _cloud_problem, _slab_case, _uniform, beam_box_interior

TIGHT = {"tol": 1e-9, "max_work": 1e5}  # a closed form is checked at a solve converged far below its own error


def test_prolongation_is_exact_on_linear_fields_and_keeps_constants():
    # cell-centred trilinear interpolation: a linear field on the coarse centres gives the same linear field on
    # the fine centres (away from the outermost fine cells, which take their parent's value: a constant there)
    shape = (12, 9, 3)  # odd and thin axes: 9 -> 5 cells, 3 kept as it is
    cshape = mg.coarse_shape(shape)
    assert cshape == (6, 5, 3)
    p = mg._kron3([mg._prolongation_1d(n) for n in shape])
    fine_x = [(np.arange(n) + 0.5) for n in shape]
    coarse_x = [(np.arange(c) + 0.5) * (2 if n >= 4 else 1) for n, c in zip(shape, cshape)]
    linear = lambda x, y, z: 1.0 + 2.0 * x - 3.0 * y + 0.5 * z  # noqa: E731
    fine = p @ linear(*np.meshgrid(*coarse_x, indexing="ij")).ravel()
    exact = linear(*np.meshgrid(*fine_x, indexing="ij")).ravel()
    inner = np.zeros(shape, bool)
    inner[1:-1, 1:-2, :] = True  # the last y cell of an odd axis has no coarse neighbour beyond: a constant there
    assert np.allclose(fine.reshape(shape)[inner], exact.reshape(shape)[inner])
    assert np.allclose(np.asarray(p.sum(axis=1)).ravel(), 1.0)  # rows sum to 1: a constant is kept everywhere


def test_the_coarse_problem_keeps_the_sources_integral():
    """A coarse cell's source is its children's mean: the power emitted, source x cell volume summed, is the same
    on both grids (a restriction that summed the children would give 8 times it; a thin axis is not coarsened)."""
    rng = np.random.default_rng(3)
    shape = (10, 7, 2)
    p = dm.Problem(rng.uniform(0, 5, shape), 0.9, 0.0, rng.uniform(0, 2, shape), np.array([0.1, 0.2, 0.3]))
    c = mg.coarser_problem(p)
    assert c.sigma_t.shape == (5, 4, 2) and np.allclose(c.cell, [0.2, 0.4, 0.3])
    power = lambda q: q.source.sum() * np.prod(q.cell)  # noqa: E731
    assert power(c) == pytest.approx(power(p), rel=1e-12)
    assert (c.sigma_t * np.prod(c.cell)).sum() == pytest.approx((p.sigma_t * np.prod(p.cell)).sum(), rel=1e-12)


def _frozen_rate(problem, d, cycles=10):
    """The V(1,1) cycle's mean reduction of the error against a direct solve, over its last cycles."""
    import scipy.sparse.linalg as sla

    a = dm.operator(problem, d)
    b = dm.right_hand_side(problem, d).ravel()
    exact = sla.spsolve(a.tocsc(), b)
    h = mg.Hierarchy(a, d.shape, mg.Work(d.size))
    x, errors = np.zeros_like(b), []
    for _ in range(cycles):
        x = h.vcycle(x, b, mg.Work(d.size))
        errors.append(np.linalg.norm(x - exact) / np.linalg.norm(exact))
    return (errors[-1] / errors[2]) ** (1.0 / (cycles - 3)), errors[-1]


@pytest.mark.parametrize("n", [16, 24])
def test_the_v_cycle_converges_at_a_rate_independent_of_the_grid(n):
    """A sphere of cloud in vacuum at the limiter's D near its fixed point (up to 150 times larger in the vacuum
    than in the cloud): each V(1,1) cycle cuts the error against a direct solve by about 0.19 at 20^3 and at 28^3
    cells (measured 0.188 and 0.186), where a red-black sweep's factor tends to 1 as the grid grows. Coarse operators
    rediscretised from averaged D instead diverged on cumulus (1.46 a cycle); piecewise-constant prolongation
    (R A P of aggregates, 7-point) converges by 0.8 there."""
    density = np.zeros((n, n, n), np.float32)
    x = (np.arange(n) + 0.5) / n - 0.5
    r = np.sqrt(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2)
    density[:] = np.clip((0.4 - r) / 0.1, 0.0, 1.0)
    from .conftest import make_scene

    scene = make_scene(density, extinction=40.0, albedo=0.99, sun=(0.0, 0.0, 1.0))
    grid = dm.solve_grid(scene, 1, 3)
    problem = dm.problems(scene, grid, dm.sun_steps(grid, 0))[0][0]
    d = mg.solve_multigrid(problem, "milne", tol=1e-4).d  # a limiter's D near its fixed point
    rate, error = _frozen_rate(problem, d)
    assert rate < 0.3 and error < 1e-5, (rate, error)


def test_infinite_homogeneous_medium_absorbs_what_it_scatters():
    # as tests/test_diffusion.py's, by the multigrid solve: sigma_a phi = S 12 diffusion lengths from the faces
    # (one limiter: the three limiters' D is the multigrid's input, tests/test_diffusion.py holds them apart)
    p = _uniform(40, 0.05, sigma_t=10.0, albedo=0.5, source=3.0)
    s = mg.solve_multigrid(p, "milne", **TIGHT)
    assert s.converged and s.phi[20, 20, 20] == pytest.approx(3.0 / 5.0, rel=1e-4)


def test_slab_matches_the_closed_form_with_marshak_boundaries():
    """A slab of 1 x 1 x n cells (x and y reflect, and stay one cell: only u coarsens), against the closed form:
    second order in h, as the reference solve's."""
    errors = []
    for n in (50, 100):
        u, phi, exact, _ = _slab_case("sun", 0.9, n=n, solve=lambda p: mg.solve_multigrid(p, "none", 1e-9, **TIGHT))
        errors.append(np.abs(phi - exact(u)).max() / exact(u).max())
    assert errors[1] < 2e-3
    assert errors[0] / errors[1] > 3.0


def test_deep_inside_a_lit_box_the_fluence_is_the_limiters_closed_form():
    limiter, divisor = DIVISORS[0]
    scene, grid, p = _beam_box_problem()
    s = mg.solve_multigrid(p, limiter, tol=1e-6, max_work=1e5)
    assert s.converged
    assert np.abs(beam_box_interior(scene, grid, s.phi, divisor) - 1.0).max() < 3e-3


def test_symmetric_cloud_has_a_symmetric_fluence():
    """Anderson's mixing and the coarse levels must not break the symmetry: the 8-colour smoother visits a
    mirrored grid in another order, so the solve is symmetric to its tolerance, not to rounding."""
    _, _, p = _cloud_problem(0.99)
    s = mg.solve_multigrid(p, tol=1e-8, max_work=1e5)
    scale = np.abs(s.phi).max()
    for mirrored in (s.phi[::-1, :, :], s.phi[:, ::-1, :], s.phi.transpose(1, 0, 2)):
        assert np.abs(s.phi - mirrored).max() < 1e-6 * scale


def test_multigrid_converges_to_the_reference_solve_in_less_work_than_the_sweeps():
    """The fluence against the reference solve falls with the tolerance, as the sweeps' does; at each tolerance
    the multigrid solve reports less than half the sweeps' work (fine-grid sweep equivalents; on this 13^3 grid
    measured 1/2.6, 1/2.8 and 1/3.1 at 1e-2, 1e-3 and 1e-4; 1/6.3 to 1/6.8 on cumulus's 55 x 47 x 34 grid,
    docs/probes/multigrid_settings.py)."""
    _, _, p = _cloud_problem(0.99)
    exact = dm.solve_reference(p).phi
    errors = []
    for tol in (1e-2, 1e-3, 1e-4):
        s = mg.solve_multigrid(p, tol=tol)
        sweeps = dm.solve_sweeps(p, tol=tol, max_sweeps=20000)
        assert s.converged and sweeps.converged
        assert s.sweep_equivalents == pytest.approx(sum(s.work.values()))
        assert s.sweep_equivalents < sweeps.sweep_equivalents / 2, (tol, s.sweep_equivalents, sweeps.sweep_equivalents)
        errors.append(np.linalg.norm(s.phi - exact) / np.linalg.norm(exact))
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 1e-3


def test_a_work_budget_that_is_too_small_is_reported():
    _, _, p = _cloud_problem(0.99)
    s = mg.solve_multigrid(p, tol=1e-6, max_work=20)
    assert not s.converged and s.residual > 1e-6 and 20 <= s.sweep_equivalents < 40


def _wide_layer(albedo, n=720):
    """A layer n cells wide along x, 4 across y (reflecting) and 12 deep (10 of cloud, an optical depth of 1 a
    cell, between vacuum cells), lit from above, thinner at one end: the shape whose red-black sweeps need of order
    n^2 sweeps at a fixed omega (the smooth error decays as 1 - O(1 / n^2) a sweep) and over-relax by 1.99 here."""
    profile = np.ones(12)
    profile[[0, -1]] = 0.0
    h = 0.05
    sigma_t = np.broadcast_to(profile[None, None, :] / h, (n, 4, 12)).copy()
    sigma_t[: n // 8] *= 0.2
    depth = np.cumsum(sigma_t[..., ::-1], axis=2)[..., ::-1] * h  # optical depth from the top, the sun's
    return dm.Problem(sigma_t, albedo, 0.0, albedo * sigma_t * np.exp(-depth), np.full(3, h), (True, False, True),
                      beam=np.array([0.0, 0.0, -1.0]))


@pytest.mark.parametrize("albedo", [0.99, 1.0])
def test_a_wide_layer_converges_within_the_default_budget(albedo):
    """720 cells across at albedo 0.99 and 1 (sigma_a = 0: Marshak's open faces keep the operator definite): the
    multigrid solve reaches the default tolerance within the default budget (measured 66 and 73 sweep
    equivalents), finite. The sweeps, in the same budget, take 16 times that at 0.99 (1058) and at albedo 1
    over-relax into a residual of 1e110 after 4000 (1e122 after 726; the GPU's sweeps, which are the same, were
    not finite on a real layer)."""
    p = _wide_layer(albedo)
    s = mg.solve_multigrid(p, tol=1e-3, max_work=4000)
    assert s.converged and np.isfinite(s.phi).all(), (s.residual, s.sweep_equivalents)
    # the sweeps with ten times the multigrid's work: far from the tolerance (measured 9.4e-3), or diverging
    sweeps = dm.solve_sweeps(p, tol=1e-3, max_sweeps=int(10 * s.sweep_equivalents))
    assert not sweeps.converged and not sweeps.residual < (5e-3 if albedo < 1 else 1.0), sweeps.residual
