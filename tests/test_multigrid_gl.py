"""The GPU multigrid solve (methods/multigrid_gl.py, `diffusion_solver = multigrid`) against its numpy reference
(methods/multigrid.py), pass for pass: the same refreshes, V-cycles and work, and the same fluence to float32's
rounding, including nested iteration, damping and a grid too small to coarsen; the closed forms the sweeps are
held to (tests/test_diffusion_gl.py) by the same tests there, parametrised over the solver; what it allocates is
what it planned, and a solve out of budget says so."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cloudbench.method import render, render_sequence
from cloudbench.methods import diffusion as dm
from cloudbench.methods import diffusion_gl as dg
from cloudbench.methods import gl
from cloudbench.methods import multigrid as mg
from cloudbench.methods import multigrid_gl as mgl
from cloudbench.plugins import get_method

from .conftest import make_scene
from .test_diffusion_gl import _defaults, _gpu_solve, _sphere


def _solve(scene, **params):
    """The GPU solve's fluence, flux, stats and its fine refreshes' (work, residual), from a set-up alone."""
    m = get_method("svs")(scene, scattering="diffusion", **params)
    try:
        m.setup()
        (solve,) = [c.solve for c in m.components if isinstance(c, dg.Diffusion)]
        return solve.fluence, solve.flux, dict(solve.stats), solve.history
    finally:
        m.close()


CASES = {
    # 32^3 voxels: a 22^3 grid, one nested level (11^3) and three coarse levels below it (11, 6, 3)
    "isotropic": ({"n": 32}, {}),
    # the first moment S1 in the right-hand side, and the flux the view reads
    "hg": ({"n": 32, "phase": "hg", "hg_g": 0.8}, {}),
    # damped from the third refresh on (multigrid.stalled forced: with Anderson's mixing no scene here stalls), the D of
    # every cycle the geometric mean of the last one's and the limiter's. Isotropic: with g = 0.8 on this small
    # sphere the first moment makes the right-hand side negative over much of the grid, and where the fluence is
    # held near 0 the limiter's D turns on float32's last bits (the residuals part at the third refresh)
    "damped": ({"n": 16, "albedo": 0.8}, {}),
    # no padding: 4^3 cells, the fine grid its own coarsest level (COARSEST_SWEEPS sweeps a refresh)
    "one level": ({"n": 8}, {"diffusion_padding": 0}),
    # cells 3 times taller than wide: semi-coarsening (x and y halved alone until the cells are about cubic:
    # 22^3, 11 x 11 x 22, 6 x 6 x 22, then every axis), the passes' coarsened axes read from the levels' dims
    "anisotropic": ({"n": 32, "box_min": (-0.5, -0.5, -1.5), "box_max": (0.5, 0.5, 1.5)}, {}),
}


@pytest.mark.parametrize("case", CASES)
def test_gpu_multigrid_is_the_numpy_multigrid(case, monkeypatch):
    scene_kw, params = CASES[case]
    if case == "damped":
        monkeypatch.setattr(mg, "stalled", lambda residuals: len(residuals) >= 3)
    scene = _sphere(**scene_kw)
    p = _defaults(diffusion_tolerance=1e-4, diffusion_solver="multigrid", **params)
    phi, flux, stats, history = _solve(scene, **p)
    grid = dm.solve_grid(scene, p["diffusion_cell"], p["diffusion_padding"])
    (problem,), _ = dm.problems(scene, grid, dm.sun_steps(grid, 0))  # a grey albedo: one problem
    numpy_history: list = []
    expected = mg.solve_multigrid(problem, p["diffusion_limiter"], 0.0, 1e-4, p["diffusion_max_sweeps"],
                                  history=numpy_history)
    assert expected.converged and stats["diffusion_converged"]
    assert stats["diffusion_damped"] == expected.damped == (case == "damped")
    levels = len(mgl.hierarchy(grid.dims, grid.cell))
    assert (levels, mgl.nested_count(grid.dims, grid.cell)) == {"one level": (1, 0), "damped": (3, 0),
                                                                  "anisotropic": (5, 1)}.get(case, (4, 1))
    if case == "anisotropic":
        assert mgl.hierarchy(grid.dims, grid.cell)[:4] == [(22, 22, 22), (11, 11, 22), (6, 6, 22), (3, 3, 11)]
    if case == "damped":
        # the damped map converges slowly and irregularly: float32 and float64 iterates part after about 15
        # refreshes (measured: the residuals the same to 1e-5 up to refresh 15, then 86 refreshes against 106 in
        # all); the first 12 are the same solve, and both end at the same fixed point
        for (w_gpu, r_gpu), (w_cpu, r_cpu) in zip(history[:12], numpy_history[:12]):
            assert w_gpu == pytest.approx(w_cpu, rel=1e-12) and r_gpu == pytest.approx(r_cpu, rel=1e-4)
        exact = expected.phi * scene.sun.irradiance[0]
        assert np.linalg.norm(phi[..., 0] - exact) / np.linalg.norm(exact) < 1e-3
        return
    assert len(history) == len(numpy_history) > 5
    # the same decisions at every refresh (float32 against float64 could flip one only at a threshold's edge)
    assert stats["diffusion_refreshes"] == expected.refreshes
    assert stats["diffusion_cycles"] == expected.iterations
    assert stats["diffusion_sweep_equivalents"] == pytest.approx(expected.sweep_equivalents, rel=1e-12)
    # the same fluence to float32's rounding over the refreshes (measured 2e-6 isotropic): a wrong weight in R A P,
    # a transfer or the mixing changes the iterates by far more than the tolerance's 1e-4
    exact = expected.phi * scene.sun.irradiance[0]
    assert np.linalg.norm(phi[..., 0] - exact) / np.linalg.norm(exact) < 2e-5
    assert np.array_equal(phi[..., 0], phi[..., 2])  # grey light: the channels are the same solve
    if scene.medium.phase == "hg":
        exact_flux = dm.flux(problem, expected.d, expected.phi) * scene.sun.irradiance[0]
        assert np.linalg.norm(flux[..., 0, :] - exact_flux) / np.linalg.norm(exact_flux) < 1e-4


def test_gpu_multigrid_takes_less_work_and_reaches_the_sweeps_fixed_point():
    # the two GPU solvers at the same tolerance: the same fixed point (both within about the tolerance of it), the
    # multigrid solve in less than a quarter of the work (measured 179 against 750 sweep equivalents)
    scene = _sphere(n=32)
    multi, _, ms = _gpu_solve(scene, diffusion_solver="multigrid", diffusion_tolerance=1e-4)
    sweeps, _, ss = _gpu_solve(scene, diffusion_solver="sweeps", diffusion_tolerance=1e-4)
    assert ms["diffusion_converged"] and ss["diffusion_converged"]
    assert np.linalg.norm(multi - sweeps) / np.linalg.norm(sweeps) < 2e-4
    assert ms["diffusion_sweep_equivalents"] < 0.25 * ss["diffusion_sweep_equivalents"]
    assert ss["diffusion_sweep_equivalents"] == ss["diffusion_sweeps"] + 2 * ss["diffusion_refreshes"]


def _wide_layer(albedo):
    """A layer 1440 voxels wide (720 solve cells at the default cell of 2, 729 with the padding), 8 across and 24
    deep, its top lumpy and its first eighth thinner, HG g = 0.8: the shape of issue 32's wide layer at the size a
    test can solve on llvmpipe (tests/test_multigrid.py solves a flat slab of that width in numpy, a problem of
    its own; docs/design.md §14.5 the deck 708 cells across, by a probe)."""
    nx, ny, nz = 1440, 8, 24
    x, z = (np.arange(nx) + 0.5) / nx, (np.arange(nz) + 0.5) / nz
    top = 0.55 + 0.2 * np.sin(14 * np.pi * x) * np.sin(6 * np.pi * x + 1)
    density = np.broadcast_to(((z > 0.25) & (z < top[:, None]))[:, None, :], (nx, ny, nz)).astype(np.float32)
    density[: nx // 8] *= 0.2
    half = 12.0 * np.array([1, ny / nx, nz / nx])
    return make_scene(density, box_min=tuple(-half), box_max=tuple(half), extinction=60.0, albedo=albedo,
                      phase="hg", hg_g=0.8, sun=(0.4, 0.1, 0.91), resolution=(16, 16))


@pytest.mark.parametrize("albedo", [0.99, 1.0])
def test_a_wide_layer_converges_undamped_within_the_default_budget(albedo):
    """At the defaults the GPU solve of the wide layer converges, finite, and is not damped: its loop makes a new
    best residual every few refreshes (mg.stalled). Measured 26 and 52 refreshes, 265 and 500 sweep equivalents of
    the budget's 4000. With the sweeps' stall test in its place (dm.stalled), or this one over five refreshes, the
    loop at albedo 1 is damped at a transient (its residual 0.52, then up to 5.6 and back within six refreshes) and
    takes 107 and 128 refreshes."""
    _, _, stats = _gpu_solve(_wide_layer(albedo), diffusion_solver="multigrid")
    assert stats["diffusion_grid"] == "729x13x15"
    assert stats["diffusion_converged"] and stats["diffusion_finite"], stats["diffusion_residual"]
    assert not stats["diffusion_damped"]
    assert stats["diffusion_sweep_equivalents"] < _defaults()["diffusion_max_sweeps"]


def test_what_the_multigrid_solve_allocates_is_what_it_planned():
    scene = _sphere(n=32)
    r = render(get_method("svs"), scene, {"scattering": "diffusion", "diffusion_solver": "multigrid"}, warmup=0,
               frames=1)
    grid = dm.solve_grid(scene, 2, 4)
    planned = mgl.planned_buffers(grid.dims, grid.cell)
    memory = {k: v for k, v in r.stats["memory"].items() if k.startswith("multigrid_")}
    assert memory == {name: math.prod(shape) * size for name, (shape, size) in planned.items()}
    # the plan itself, by hand: 22^3 cells, levels of 11^3, 6^3, 3^3 (each a stencil 3 times as large per axis, and
    # x, b, r), three Anderson steps twice as wide as the grid, one nested problem of 11^3 (five images), the runs'
    # sums (22 cells across in runs of 8: 3 runs, one workgroup of 4 across; 6 x 6 in y, z: 4 * 24 * 24 runs)
    cells = {"multigrid_1": 11**3, "multigrid_2": 6**3, "multigrid_3": 3**3}
    expected = {f"{k}_stencil": 27 * n * 16 for k, n in cells.items()}
    expected.update({f"{k}_{v}": n * 16 for k, n in cells.items() for v in "xbr"})
    expected.update({f"multigrid_history{i}": 2 * 22**3 * 16 for i in range(3)})
    expected.update({f"multigrid_nested_1_{name}": 11**3 * 16 for name in mgl._GRID})
    expected["multigrid_partials"] = 5 * 4 * 24 * 24 * 16
    assert memory == expected
    # the coarse levels' stencils are the most of it: 27 entries a cell on an eighth of the cells, and less below
    assert sum(memory.values()) < 6 * r.stats["memory"]["diffusion_fluence"] * 27 / 8
    sweeps = render(get_method("svs"), scene, {"scattering": "diffusion", "diffusion_solver": "sweeps"}, warmup=0,
                    frames=1)
    assert not any(k.startswith("multigrid_") for k in sweeps.stats["memory"])


def test_a_multigrid_solve_out_of_budget_is_reported():
    r = render(get_method("svs"), _sphere(n=32), {"scattering": "diffusion", "diffusion_solver": "multigrid",
                                                   "diffusion_max_sweeps": 10}, warmup=0, frames=1)
    st = r.stats
    assert not st["diffusion_converged"] and np.isfinite(st["diffusion_residual"])
    # what ran was the multigrid solve: a V-cycle for each of its fine sweeps (the sweeps' path has no cycles)
    assert st["diffusion_solver"] == "multigrid" and st["diffusion_cycles"] == st["diffusion_sweeps"]
    # the budget is checked at each refresh: the solve stops at the first one past it
    assert 10 <= st["diffusion_sweep_equivalents"] < 40
    (problem,) = [line for line in st["problems"] if "not converged" in line]
    assert "sweep equivalents" in problem and "diffusion_solver multigrid" in problem


@pytest.mark.parametrize("solver", dm.SOLVERS)
def test_a_sequence_frame_starts_its_solve_from_the_frame_befores_fluence(solver):
    # the sun turns 3 degrees a frame over a sphere, whose grid stays: frames 1 to 3 start from the fluence before
    # (no nested problems for the multigrid solve), frames 2 and 3 from the two frames before's extrapolation,
    # each to the same tolerance as its cold solve in a fresh render, for less work (measured at 1e-4: multigrid 97
    # against 179 sweep equivalents from the frame before, 53 and 63 extrapolated; the sweeps 266 against 750, 156
    # extrapolated)
    suns = [(math.sin(a), 0.0, math.cos(a)) for a in np.radians([20.0, 23.0, 26.0, 29.0])]
    scenes = [_sphere(n=32, sun=sun) for sun in suns]
    params = {"scattering": "diffusion", "diffusion_solver": solver, "diffusion_tolerance": 1e-4}
    with gl.sharing():
        sequence = render_sequence(get_method("svs"), scenes, params, warmup=0, frames=1)
        fresh = [None] + [render(get_method("svs"), scene, params, warmup=0, frames=1) for scene in scenes[1:]]
        cold = render_sequence(get_method("svs"), scenes[:2], {**params, "diffusion_warm_start": False}, warmup=0,
                               frames=1)
        # the extrapolation is the warm start's, whatever the solver: measured against the frame before alone once
        plain = render_sequence(get_method("svs"), scenes, {**params, "diffusion_extrapolate": False}, warmup=0,
                                frames=1) if solver == "multigrid" else None
    assert [r.stats["diffusion_warm"] for r in sequence] == [False, True, True, True]
    assert [r.stats["diffusion_extrapolated"] for r in sequence] == [False, False, True, True]
    # the grid stays: each warm multigrid frame's first cycles take the frame before's coarse levels, its first
    # build skipped (a fine build at refresh 1, 1 + REBUILD_EVERY, ... before the last refresh's test)
    carried = [r.stats["diffusion_levels_carried"] for r in sequence]
    assert carried == ([False, True, True, True] if solver == "multigrid" else [False] * 4)
    for r, took in zip(sequence, carried):
        refreshes = r.stats["diffusion_refreshes"]
        builds = sum((k - 1) % mg.REBUILD_EVERY == 0 and not (took and k == 1) for k in range(1, refreshes))
        assert r.stats["diffusion_builds"] == (builds if solver == "multigrid" else 0), (r.stats, builds)
    assert not any(r.stats["diffusion_warm"] for r in cold)
    assert plain is None or not any(r.stats["diffusion_extrapolated"] for r in plain)
    work = [r.stats["diffusion_sweep_equivalents"] for r in sequence]
    for i in (1, 2, 3):
        assert sequence[i].stats["diffusion_converged"]
        assert work[i] < (0.65 if i == 1 else 0.4) * fresh[i].stats["diffusion_sweep_equivalents"]
        if i > 1 and plain is not None:  # the extrapolated start against the frame before's alone
            assert work[i] < 0.75 * plain[i].stats["diffusion_sweep_equivalents"]
        # the same fixed point to about the tolerance: the two images' solves each within 1e-4 of it
        a, b = sequence[i].radiance, fresh[i].radiance
        assert np.linalg.norm(a - b) / np.linalg.norm(b) < 1e-4
        if i < len(cold):
            assert np.array_equal(cold[i].radiance, fresh[i].radiance)  # off: every frame its fresh render


def test_carried_coarse_levels_are_the_frame_befores_own(monkeypatch):
    # Level 1's R A P image at the start of each carried frame's solve is, bit for bit, what the frame before's
    # solve left there, and a frame hands its levels on only where its own fine loop built them: a warm frame that
    # converged on carried levels alone hands on none (levels carried along a chain go stale: 0.62 of the cold
    # work along the sun sweep against 0.34, docs/probes/multigrid_warm_levels.py). Small and large sun steps give
    # frames of both kinds.
    seen = []
    solve = mgl.MultigridGL.solve

    def recorded(self, tol, max_work, initial=False):
        image = self.images["multigrid_1_stencil"]
        start = np.frombuffer(image.read(), np.float32).copy()
        out = solve(self, tol, max_work, initial)
        seen.append((start, np.frombuffer(image.read(), np.float32).copy(), self.levels_carried))
        return out

    monkeypatch.setattr(mgl.MultigridGL, "solve", recorded)
    suns = [(math.sin(a), 0.0, math.cos(a)) for a in np.radians(ANGLES)]
    with gl.sharing():
        sequence = render_sequence(get_method("svs"), [_sphere(n=32, sun=sun) for sun in suns],
                                   {"scattering": "diffusion"}, warmup=0, frames=1)
    builds = [r.stats["diffusion_builds"] for r in sequence]
    carried = [r.stats["diffusion_levels_carried"] for r in sequence]
    assert all(r.stats["diffusion_converged"] for r in sequence)
    assert carried == [False] + [b > 0 for b in builds[:-1]]
    assert set(carried[1:]) == {True, False}  # both kinds
    assert [took for _, _, took in seen] == carried
    for i in range(1, len(seen)):
        if carried[i]:
            assert np.array_equal(seen[i][0], seen[i - 1][1]) and np.any(seen[i][0] != 0.0)


ANGLES = [20.0, 23.0, 23.2, 23.4, 26.0, 29.0]


def test_a_frame_after_a_held_one_starts_from_it_alone():
    # frame 2 repeats frame 1 and keeps its solve; frame 3 moves on: its start is frame 1's fluence alone, not
    # frame 1 extrapolated along frames 0 -> 1 (the held frame broke the steady motion an extrapolation assumes)
    suns = [(math.sin(a), 0.0, math.cos(a)) for a in np.radians([20.0, 23.0, 23.0, 26.0])]
    scenes = [_sphere(n=16, sun=sun) for sun in suns]
    with gl.sharing():
        sequence = render_sequence(get_method("svs"), scenes, {"scattering": "diffusion"}, warmup=0, frames=1)
    assert [r.stats["diffusion_warm"] for r in sequence] == [False, True, True, True]
    assert sequence[2].timings["diffusion_ms"] is None  # held: no solve
    assert [r.stats["diffusion_extrapolated"] for r in sequence] == [False, False, False, False]
    assert all(r.stats["diffusion_converged"] for r in sequence)
    # the held frame's levels are frame 1's solve's: frame 3 takes them where that solve built its own
    carried = [r.stats["diffusion_levels_carried"] for r in sequence]
    assert carried[3] == (sequence[1].stats["diffusion_builds"] > 0) and carried[1]


def test_a_frame_on_another_grid_starts_from_the_frame_befores_fluence_resampled():
    # a growing sphere (radius 0.3, 0.34, 0.38): its occupied box, and the solve grid with it, grows every frame
    # (19^3, 20^3, 21^3 cells from other corners), and the fluence of the frame before is resampled onto the new
    # cells (measured: 140 against 196 sweep equivalents cold, 0.71; 137 against 202, 0.68)
    x = (np.arange(32) + 0.5) / 32 - 0.5
    r = np.sqrt(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2)
    scenes = [make_scene(np.clip((radius - r) / 0.1, 0.0, 1.0).astype(np.float32), extinction=20.0, albedo=0.95,
                         sun=(0.3, -0.2, 0.93), irradiance=2.0, resolution=(32, 32)) for radius in (0.3, 0.34, 0.38)]
    params = {"scattering": "diffusion", "diffusion_tolerance": 1e-4}
    with gl.sharing():
        sequence = render_sequence(get_method("svs"), scenes, params, warmup=0, frames=1)
        fresh = [render(get_method("svs"), scene, params, warmup=0, frames=1) for scene in scenes]
    grids = [dm.solve_grid(scene, 2, 4) for scene in scenes]
    assert not np.array_equal(grids[0].lo, grids[1].lo) and not np.array_equal(grids[1].lo, grids[2].lo)
    assert [r.stats["diffusion_warm"] for r in sequence] == [False, True, True]
    assert not any(r.stats["diffusion_levels_carried"] for r in sequence)  # the frame before's are another grid's
    for i in (1, 2):
        assert sequence[i].stats["diffusion_converged"]
        assert sequence[i].stats["diffusion_sweep_equivalents"] < 0.8 * fresh[i].stats["diffusion_sweep_equivalents"]
        a, b = sequence[i].radiance, fresh[i].radiance
        assert np.linalg.norm(a - b) / np.linalg.norm(b) < 1e-4
