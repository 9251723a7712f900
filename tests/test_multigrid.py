"""The multigrid solve of the diffusion system (methods/multigrid.py, docs/design.md §14.5): its transfers
(prolongation exact on linear fields, restriction and the coarse problems keeping the source's integral), its
V-cycle at a frozen D (a grid-independent rate against a direct solve), the closed forms the CPU reference
solver is held to (tests/test_diffusion.py), its convergence to the reference solve, the work it reports, and a
wide thin layer it converges within the budget, where the red-black sweeps given five times its work do not."""

from __future__ import annotations

import dataclasses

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
    axes = mg.coarsened_axes(shape, (1.0, 1.0, 1.0))
    cshape = mg.coarse_shape(shape, axes)
    assert axes == (True, True, False) and cshape == (6, 5, 3)
    p = mg._kron3([mg._prolongation_1d(n, a) for n, a in zip(shape, axes)])
    fine_x = [(np.arange(n) + 0.5) for n in shape]
    coarse_x = [(np.arange(c) + 0.5) * (2 if n >= 4 else 1) for n, c in zip(shape, cshape)]
    linear = lambda x, y, z: 1.0 + 2.0 * x - 3.0 * y + 0.5 * z  # noqa: E731
    fine = p @ linear(*np.meshgrid(*coarse_x, indexing="ij")).ravel()
    exact = linear(*np.meshgrid(*fine_x, indexing="ij")).ravel()
    inner = np.zeros(shape, bool)
    # a cell with no coarse neighbour on its side takes its parent's value: the first of every axis, and the last
    # of an even one (x: 12 cells); the last of an odd one (y: 9) has its parent and the one before
    inner[1:-1, 1:, :] = True
    assert np.allclose(fine.reshape(shape)[inner], exact.reshape(shape)[inner])
    assert np.allclose(np.asarray(p.sum(axis=1)).ravel(), 1.0)  # rows sum to 1: a constant is kept everywhere


def test_the_coarse_problem_keeps_the_sources_integral():
    """A coarse cell's source is its children's mean: the power emitted, source x cell volume summed, is the same
    on both grids (a restriction that summed the children would give 8 times it; a thin axis is not coarsened)."""
    rng = np.random.default_rng(3)
    shape = (10, 7, 2)
    p = dm.Problem(rng.uniform(0, 5, shape), 0.9, 0.0, rng.uniform(0, 2, shape), np.array([0.1, 0.12, 0.3]))
    c = mg.coarser_problem(p)
    assert c.sigma_t.shape == (5, 4, 2) and np.allclose(c.cell, [0.2, 0.24, 0.3])
    power = lambda q: q.source.sum() * np.prod(q.cell)  # noqa: E731
    assert power(c) == pytest.approx(power(p), rel=1e-12)
    # and cell by cell, in place: a coarse cell is the mean over its volume of the children in it (x: 2I, 2I + 1;
    # y, odd: the last coarse cell holds one child and vacuum; z, 2 cells, is kept)
    for (i, j, k) in ((2, 1, 0), (4, 3, 1), (0, 0, 1)):
        children = p.source[2 * i:2 * i + 2, 2 * j:2 * j + 2, k]
        assert c.source[i, j, k] == pytest.approx(children.sum() / 4.0, rel=1e-12)
    assert (c.sigma_t * np.prod(c.cell)).sum() == pytest.approx((p.sigma_t * np.prod(p.cell)).sum(), rel=1e-12)


def _frozen_rate(problem, d, cycles=10):
    """The V(1,1) cycle's mean reduction of the error against a direct solve, over its last cycles."""
    import scipy.sparse.linalg as sla

    a = dm.operator(problem, d)
    b = dm.right_hand_side(problem, d).ravel()
    exact = sla.spsolve(a.tocsc(), b)
    h = mg.Hierarchy(a, d.shape, mg.Work(d.size), problem.cell)
    x, errors = np.zeros_like(b), []
    for _ in range(cycles):
        x = h.vcycle(x, b, mg.Work(d.size))
        errors.append(np.linalg.norm(x - exact) / np.linalg.norm(exact))
    return (errors[-1] / errors[2]) ** (1.0 / (cycles - 3)), errors[-1]


def test_the_v_cycle_converges_at_a_rate_independent_of_the_grid():
    """The linear part of the solve: a sphere of cloud in vacuum at the limiter's D near its fixed point (over 100
    times larger in the vacuum than in the cloud), a freshly built hierarchy, V(1,1) cycles against a direct
    solve: each cuts the error by about 0.19 at 20^3 and at 28^3 cells (measured 0.188 and 0.186), the same
    within 20%. (The solve itself runs V(0,1) on the fine level with coarse levels up to two refreshes old.)
    Piecewise-constant prolongation (7-point R A P of aggregates) fails it."""
    from .conftest import make_scene

    rates = []
    for n in (16, 24):
        density = np.zeros((n, n, n), np.float32)
        x = (np.arange(n) + 0.5) / n - 0.5
        r = np.sqrt(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2)
        density[:] = np.clip((0.4 - r) / 0.1, 0.0, 1.0)
        scene = make_scene(density, extinction=40.0, albedo=0.99, sun=(0.0, 0.0, 1.0))
        grid = dm.solve_grid(scene, 1, 3)
        problem = dm.problems(scene, grid, dm.sun_steps(grid, 0))[0][0]
        d = mg.solve_multigrid(problem, "milne", tol=1e-4).d  # a limiter's D near its fixed point
        assert d[problem.sigma_t == 0].max() > 100 * d[problem.sigma_t > 0].min()
        rate, error = _frozen_rate(problem, d)
        assert rate < 0.3 and error < 1e-5, (n, rate, error)
        rates.append(rate)
    assert max(rates) < 1.2 * min(rates), rates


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
    assert s.converged
    scale = np.abs(s.phi).max()
    for mirrored in (s.phi[::-1, :, :], s.phi[:, ::-1, :], s.phi.transpose(1, 0, 2)):
        assert np.abs(s.phi - mirrored).max() < 1e-6 * scale


def test_multigrid_converges_to_the_reference_solve_in_less_work_than_the_sweeps():
    """The fluence against the reference solve falls with the tolerance, as the sweeps' does; at each tolerance
    the multigrid solve reports less work than the sweeps by at least 1.5 (fine-grid sweep equivalents; on this
    13^3 grid measured 1.9, 2.0 and 2.3 at 1e-2, 1e-3 and 1e-4; more on larger grids, where the sweeps' count
    grows: docs/probes/multigrid_settings.py)."""
    _, _, p = _cloud_problem(0.99)
    exact = dm.solve_reference(p).phi
    errors = []
    for tol in (1e-2, 1e-3, 1e-4):
        s = mg.solve_multigrid(p, tol=tol)
        sweeps = dm.solve_sweeps(p, tol=tol, max_sweeps=20000)
        assert s.converged and sweeps.converged
        assert s.sweep_equivalents == pytest.approx(sum(s.work.values()))
        assert s.sweep_equivalents < sweeps.sweep_equivalents / 1.5, (tol, s.sweep_equivalents, sweeps.iterations)
        errors.append(np.linalg.norm(s.phi - exact) / np.linalg.norm(exact))
    assert errors[0] > errors[1] > errors[2]
    assert errors[2] < 1e-3


def test_a_warm_solve_takes_the_frame_befores_coarse_levels_for_its_first_build():
    """A warm start on the frame before's grid (a sequence's next frame) takes that solve's last coarse levels for
    its first cycles instead of building them: the same fixed point to the tolerance, as many refreshes here, and
    exactly one build's work less (R A P down the levels, as Hierarchy counts it). Levels of another grid's shape
    are not taken."""
    _, _, before = _cloud_problem(0.99)
    x = (np.arange(before.sigma_t.shape[0]) + 0.5) / before.sigma_t.shape[0]
    after = dataclasses.replace(before, source=before.source * (1.0 + 0.2 * x)[:, None, None])  # the sun moved
    first = mg.solve_multigrid(before, tol=1e-4)
    assert first.converged and first.levels is not None
    plain = mg.solve_multigrid(after, tol=1e-4, initial=first.phi)
    carried = mg.solve_multigrid(after, tol=1e-4, initial=first.phi, coarse=first.levels)
    assert plain.converged and carried.converged and carried.refreshes == plain.refreshes > 1
    build = mg.Work(after.sigma_t.size)
    mg.Hierarchy(dm.operator(after, carried.d), after.sigma_t.shape, build, after.cell)
    assert plain.sweep_equivalents - carried.sweep_equivalents == pytest.approx(build.total, rel=1e-12)
    assert np.linalg.norm(carried.phi - plain.phi) / np.linalg.norm(plain.phi) < 1e-3
    narrower = dataclasses.replace(after, sigma_t=after.sigma_t[:-1], source=after.source[:-1])
    start = first.phi[:-1]
    assert mg.solve_multigrid(narrower, tol=1e-4, initial=start, coarse=first.levels).sweep_equivalents == \
        mg.solve_multigrid(narrower, tol=1e-4, initial=start).sweep_equivalents


# The GPU's residuals on the stratus deck 708 cells wide at albedo 0.99 (docs/probes/multigrid_wide_layer.py
# --progress 1 with this stall test, at 8a3e2be), every refresh of its fine loop; the 64th met the tolerance: its
# tail falls about 2% a refresh, unevenly
DECK_RESIDUALS = [1.4063e-01, 7.2310e-02, 4.8694e-02, 3.9389e-02, 3.6636e-02, 2.1049e-02, 1.7906e-02, 1.4642e-02,
                  1.3893e-02, 1.1614e-02, 8.6040e-03, 8.5401e-03, 6.1299e-03, 6.4100e-03, 5.2854e-03, 5.1249e-03,
                  4.6915e-03, 4.0675e-03, 3.6017e-03, 3.1170e-03, 3.2231e-03, 2.9478e-03, 2.5928e-03, 2.2454e-03,
                  2.4415e-03, 2.2773e-03, 1.9728e-03, 1.8719e-03, 1.9632e-03, 1.8319e-03, 1.7479e-03, 1.6892e-03,
                  1.6664e-03, 1.6459e-03, 1.5387e-03, 1.5588e-03, 1.5540e-03, 1.5052e-03, 1.4314e-03, 1.4899e-03,
                  1.4017e-03, 1.4414e-03, 1.3733e-03, 1.3618e-03, 1.3280e-03, 1.3122e-03, 1.3036e-03, 1.2795e-03,
                  1.2856e-03, 1.2244e-03, 1.2437e-03, 1.1988e-03, 1.2213e-03, 1.1626e-03, 1.1560e-03, 1.1432e-03,
                  1.1337e-03, 1.0731e-03, 1.0716e-03, 1.0938e-03, 1.0131e-03, 1.0639e-03, 1.0195e-03, 9.6934e-04]


def test_the_multigrid_stall_test_reads_a_slow_uneven_tail_as_converging_and_a_flip_as_stalled():
    """mg.stalled: no residual in the last ten refreshes 2% below the best before them. The deck's tail makes a new
    best every few refreshes, so it is never stalled, where the sweeps' window-maxima test (dm.stalled) calls it
    stalled at refresh 41 (where, in the run before, the damping it switched on threw the loop); a loop that flips
    between two residuals, stands, or creeps down by less than the margin, is stalled once it has run two
    windows."""
    assert not any(mg.stalled(DECK_RESIDUALS[:k]) for k in range(1, len(DECK_RESIDUALS) + 1))
    assert [k for k in range(1, 42) if dm.stalled(DECK_RESIDUALS[:k])] == [41]
    flip = [0.11, 0.12] * 10
    assert not mg.stalled(flip[:19]) and mg.stalled(flip)
    creeping = [0.11 * (1 - 1e-9 * k) if k % 2 else 0.12 for k in range(20)]  # a new best every other refresh
    assert mg.stalled(creeping)
    assert mg.stalled([0.5] * 20) and not mg.stalled([0.5] * 19 + [0.48])
    # the window is ten: a run of nine refreshes without progress is not a stall
    assert not mg.stalled([0.5] * 10 + [0.6] * 9 + [0.45]) and mg.stalled([0.5] * 10 + [0.6] * 10)


def test_the_multigrid_loop_damps_on_its_own_stall_test_and_reaches_the_same_fixed_point(monkeypatch):
    """The numpy loop reads mg.stalled, not the sweeps' dm.stalled (the GPU's twin is held to it by
    tests/test_multigrid_gl.py's damped case): the sweeps' test always true changes nothing; its own forced from
    the third refresh damps the loop, which still converges to the undamped solve's fixed point."""
    _, _, p = _cloud_problem(0.95)
    plain = mg.solve_multigrid(p, tol=1e-4)
    assert plain.converged and not plain.damped
    monkeypatch.setattr(dm, "stalled", lambda residuals: True)
    same = mg.solve_multigrid(p, tol=1e-4)
    assert not same.damped and same.refreshes == plain.refreshes and np.array_equal(same.phi, plain.phi)
    monkeypatch.setattr(mg, "stalled", lambda residuals: len(residuals) >= 3)
    damped = mg.solve_multigrid(p, tol=1e-4)
    assert damped.converged and damped.damped and damped.refreshes != plain.refreshes
    # both within about the tolerance of the fixed point (measured 4.0e-5 apart, 22 refreshes undamped, 74 damped)
    assert np.linalg.norm(damped.phi - plain.phi) / np.linalg.norm(plain.phi) < 1e-3


def test_a_work_budget_that_is_too_small_is_reported():
    _, _, p = _cloud_problem(0.99)
    s = mg.solve_multigrid(p, tol=1e-6, max_work=20)
    assert not s.converged and s.residual > 1e-6 and 20 <= s.sweep_equivalents < 40


def _wide_layer(albedo, n=720):
    """A layer n cells wide along x, 4 across y (reflecting) and 12 deep (10 of cloud, an optical depth of 1 a
    cell, between vacuum cells), lit from above, thinner at one end: wide enough that the sweeps' over-relaxation,
    2 / (1 + sin(pi / n)) = 1.99, is what converges them (of order n sweeps) and, at albedo 1, what throws them."""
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
    multigrid solve reaches the default tolerance within the default budget, finite. The sweeps given five times
    its work stop far from the tolerance (measured: multigrid 92 and 100 sweep equivalents; the sweeps 1058 to
    converge at 0.99, 11.5 times the multigrid's). At albedo 1 the sweeps over-relaxed into a residual of 1e125
    after 1062 before the limiter's phi floor (dm.PHI_FLOOR: a cell at phi = 0 beside lit ones had D about 1e-30,
    a row of about 0); with it they stop at 0.096."""
    p = _wide_layer(albedo)
    s = mg.solve_multigrid(p, tol=1e-3, max_work=4000)
    assert s.converged and np.isfinite(s.phi).all(), (s.residual, s.sweep_equivalents)
    # the sweeps with five times the multigrid's work: far from the tolerance, or diverging
    sweeps = dm.solve_sweeps(p, tol=1e-3, max_sweeps=int(5 * s.sweep_equivalents))
    assert 5e-3 <= sweeps.residual < 1.0, sweeps.residual


def test_the_reports_convergence_histories_count_work_alike_for_both_solvers():
    """`diffusion_tools.convergence_history` (the multiple_scattering report's plot and work table): per refresh,
    the work so far and the residual; the sweeps' first point is their first refresh's two passes (D, residual)
    before any sweep, each later one 20 sweeps and two passes on; both end below the tolerance, and the work to it
    is the solve's own count."""
    from cloudbench.methods.diffusion_tools import convergence_history
    from cloudbench.plugins import get_method

    scene, grid, problem = _cloud_problem(0.99)
    p = {**get_method("svs").resolve_params({"scattering": "diffusion", "diffusion_cell": 2}),
         "diffusion_padding": 3, "diffusion_sun_steps": 0}
    sweeps, multi = (np.array(convergence_history(scene, p, solver)) for solver in ("sweeps", "multigrid"))
    assert sweeps[0, 0] == 2 and np.all(np.diff(sweeps[:, 0]) == p["diffusion_refresh"] + 2)
    assert np.all(np.diff(multi[:, 0]) > 0)
    tol = p["diffusion_tolerance"]
    assert sweeps[-1, 1] < tol <= sweeps[-2, 1] and multi[-1, 1] < tol <= multi[-2, 1]
    solved = mg.solve_multigrid(problem, p["diffusion_limiter"], 0.0, tol, p["diffusion_max_sweeps"])
    assert multi[-1, 0] == pytest.approx(solved.sweep_equivalents)
    assert dm.solve_sweeps(problem, tol=tol).sweep_equivalents == sweeps[-1, 0]


def test_semi_coarsening_keeps_the_v_cycle_fast_on_cells_three_times_taller():
    """Cells of 1 x 1 x 3 (a deck's voxels are often taller or flatter than wide): the operator couples them along
    z 9 times more weakly, so a point smoother leaves the error rough along z; halving only x and y until the cells
    are about cubic (coarsened_axes) keeps V(1,1) at the rate of cubic cells (measured 0.158, against 0.175 on
    cubic cells). Halving every axis anyway gives 0.70 (measured, mg.ANISOTROPY planted at infinity)."""
    from .conftest import make_scene

    n, nz = 32, 12
    x, z = (np.arange(n) + 0.5) / n - 0.5, (np.arange(nz) + 0.5) / nz - 0.5
    r = np.sqrt(x[:, None, None] ** 2 + x[None, :, None] ** 2 + z[None, None, :] ** 2)
    density = np.clip((0.4 - r) / 0.1, 0.0, 1.0).astype(np.float32)
    half_height = 0.5 * nz * 3.0 / n
    scene = make_scene(density, box_min=(-0.5, -0.5, -half_height), box_max=(0.5, 0.5, half_height),
                       extinction=40.0, albedo=0.99, sun=(0.0, 0.0, 1.0))
    grid = dm.solve_grid(scene, 1, 3)
    assert np.allclose(grid.cell / grid.cell[0], [1.0, 1.0, 3.0])
    problem = dm.problems(scene, grid, dm.sun_steps(grid, 0))[0][0]
    d = mg.solve_multigrid(problem, "milne", tol=1e-4).d
    rate, _ = _frozen_rate(problem, d, cycles=12)
    assert rate < 0.3, rate
    assert mg.level_shapes(grid.dims, grid.cell)[:3] == [(34, 34, 18), (17, 17, 18), (9, 9, 18)]
