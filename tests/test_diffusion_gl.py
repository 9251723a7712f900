"""The GPU diffusion solve and its term in every GL method (docs/design.md §14): the solve agrees with the CPU
sweeps and the reference solver, it meets the closed forms a scene can pose (the deep interior of a sun-lit box,
with the limiter's D; symmetry), each method's image adds exactly the view integral of albedo phi_d / (4 pi),
a solve that runs out of sweeps says so, and what needs no solve gets none. The slab's closed form with Marshak
boundaries is the CPU solver's alone (tests/test_diffusion.py): the GPU solves scenes, whose grid has vacuum
padding on every side and no reflecting axis, so no scene is a 1-D slab with Marshak faces."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cloudbench.errors import ParameterError
from cloudbench.method import render
from cloudbench.methods import diffusion as dm
from cloudbench.methods import diffusion_gl as dg
from cloudbench.methods import diffusion_tools as dt
from cloudbench.plugins import get_method

from .conftest import make_scene
from .test_diffusion import beam_box_interior, beam_box_scene

GL_METHODS = ["svs", "half_angle", "behrens_ratering", "raymarch"]


def _sphere(n=16, **kw):
    x = (np.arange(n) + 0.5) / n - 0.5
    r = np.sqrt(x[:, None, None] ** 2 + x[None, :, None] ** 2 + x[None, None, :] ** 2)
    density = np.clip((0.4 - r) / 0.1, 0.0, 1.0).astype(np.float32)
    args = {"extinction": 20.0, "albedo": 0.95, "sun": (0.3, -0.2, 0.93), "irradiance": 2.0, "resolution": (32, 32)}
    return make_scene(density, **{**args, **kw})


def _defaults(**kw):
    return {**{p.name: p.default for p in dm.DIFFUSION_PARAMS}, **kw}


def _gpu_solve(scene, **params):
    """The method's solved fluence, flux (None when isotropic) and stats, from a set-up alone."""
    m = get_method("svs")(scene, scattering="diffusion", **params)
    try:
        m.setup()
        (solve,) = [c.solve for c in m.components if isinstance(c, dg.Diffusion)]  # the light model's component
        return solve.fluence, solve.flux, dict(solve.stats)
    finally:
        m.close()


@pytest.mark.parametrize("g, albedo", [(0.0, 0.95), (0.8, 0.95), (0.8, 0.8)])
def test_gpu_solve_agrees_with_the_cpu_solvers(g, albedo):
    # the red-black sweeps on the GPU and in numpy (the multigrid solve's own: tests/test_multigrid_gl.py); with g
    # the solve carries the first moment S1 and the flux F the view's P1 term reads; at albedo 0.8 a thin lit
    # cell's D flips at every refresh and both solves damp it (diffusion.stalled)
    scene = _sphere(albedo=albedo, **({"phase": "hg", "hg_g": g} if g else {}))
    phi, flux, stats = _gpu_solve(scene, diffusion_tolerance=1e-4, diffusion_solver="sweeps")
    assert stats["diffusion_converged"]
    grid, cpu_sweeps, cpu_flux, sols = dt.solve_scene(scene, _defaults(diffusion_tolerance=1e-4,
                                                                       diffusion_solver="sweeps"), reference=False)
    assert stats["diffusion_damped"] == sols[0].damped == (albedo == 0.8)
    _, exact, exact_flux, exact_solutions = dt.solve_scene(scene, _defaults())
    assert all(s.converged for s in exact_solutions)
    assert phi.shape == exact.shape
    # the same sweeps in float32 against float64, stopped at the same tolerance (their refreshes may differ by one)
    assert np.linalg.norm(phi - cpu_sweeps) / np.linalg.norm(cpu_sweeps) < 2e-3
    # and against the converged fixed point: a residual of 1e-4 leaves about that much
    assert np.linalg.norm(phi - exact) / np.linalg.norm(exact) < 2e-3
    assert abs(stats["diffusion_sweeps"] - sols[0].iterations) <= 2 * _defaults()["diffusion_refresh"]
    if not g:
        assert flux is None and cpu_flux is None
        return
    assert flux.shape == exact_flux.shape == phi.shape + (3,)
    # the flux is a difference of the fluence: it keeps less of the solve's relative accuracy
    assert np.linalg.norm(flux - exact_flux) / np.linalg.norm(exact_flux) < 1e-2
    # the beam pushes the collided light along l = -sun: the flux's mean has a positive component along it
    assert float((flux[..., 0, :] @ -np.asarray(scene.sun.direction)).sum()) > 0


@pytest.mark.parametrize("solver", dm.SOLVERS)
def test_gpu_solve_deep_inside_a_lit_box_is_the_limiters_closed_form(solver):
    # the closed form of tests/test_diffusion.py (the beam's exponential, with milne's D at its constant R): float32
    # at the default tolerance meets it as the CPU solver does (measured within 1.6e-3)
    scene = beam_box_scene(irradiance=2.0)
    phi, _, stats = _gpu_solve(scene, diffusion_solver=solver)
    assert stats["diffusion_converged"]
    ratio = beam_box_interior(scene, dm.solve_grid(scene, 2, 4), phi[..., 0], 3.0**0.5)
    assert np.abs(ratio - 1.0).max() < 3e-3


@pytest.mark.parametrize("solver", dm.SOLVERS)
def test_gpu_solve_of_a_symmetric_cloud_is_symmetric(solver):
    # a sphere lit straight from above: its fluence is unchanged by flipping x or y or swapping them (the grid is
    # symmetric about the sphere). Red-black sweeps keep a symmetric iterate symmetric whatever the order within
    # a colour, so only float32 rounding is left (measured 2.3e-7 of the maximum); an axis or stride mixed up in
    # the shader is not symmetric. The multigrid solve's coarse levels are swept in 8 colours, whose order a flip
    # changes on an even axis: its iterates are symmetric only as far as they are converged (measured: 2.2e-7 of
    # the maximum at the tolerance of 1e-5, 1.8e-5 at 1e-3)
    scene = _sphere(n=32, sun=(0.0, 0.0, 1.0))
    phi, _, stats = _gpu_solve(scene, diffusion_solver=solver, diffusion_tolerance=1e-5)
    assert stats["diffusion_converged"] and phi.max() > 0
    for other in (phi[::-1], phi[:, ::-1], phi.transpose(1, 0, 2, 3)):
        assert np.abs(other - phi).max() < 1e-5 * phi.max()


@pytest.mark.parametrize("g", [0.0, 0.8])
@pytest.mark.parametrize("method", GL_METHODS)
def test_each_method_adds_the_view_integral_of_the_diffuse_fluence(method, g):
    # the image with diffusion minus the image without it is the view-ray integral of albedo (phi_d + 3 g F . w)
    # / (4 pi) (dm.view_term, numpy, from the GPU's own fluence and flux); at 400 samples per ray the methods'
    # sampling leaves under 2% (a missing 4 pi would be off by 12x, a missing albedo by 5%)
    scene = _sphere(albedo=0.8, **({"phase": "hg", "hg_g": g} if g else {}))
    phi, flux, _ = _gpu_solve(scene)
    grid = dm.solve_grid(scene, 2, 4)
    cls = get_method(method)
    params = cls.sampling(400)
    with_term = render(cls, scene, {**params, "scattering": "diffusion"}, warmup=0, frames=1)
    without = render(cls, scene, params, warmup=0, frames=1)
    term = with_term.radiance - without.radiance
    expected = dt.view_term(scene, grid, phi, subsamples=1, steps=400, flux_rgb=flux)
    if g:  # the P1 term matters here: leaving it out would be off by more than the tolerance
        isotropic = dt.view_term(scene, grid, phi, subsamples=1, steps=400)
        assert np.linalg.norm(isotropic - expected) / np.linalg.norm(expected) > 0.1
    assert expected.max() > 0.01
    assert np.linalg.norm(term - expected) / np.linalg.norm(expected) < 0.02
    assert np.array_equal(with_term.transmittance, without.transmittance)
    assert with_term.timings["diffusion_ms"] > 0 and with_term.stats["diffusion_converged"]
    assert without.timings["diffusion_ms"] is None


def test_a_solve_out_of_sweeps_is_reported():
    r = render(get_method("svs"), _sphere(), {"scattering": "diffusion", "diffusion_solver": "sweeps",
                                               "diffusion_max_sweeps": 10, "diffusion_refresh": 5}, warmup=0, frames=1)
    assert r.stats["diffusion_sweeps"] == 10
    assert not r.stats["diffusion_converged"] and np.isfinite(r.stats["diffusion_residual"])


@pytest.mark.parametrize("case", ["empty", "no_sun"])
def test_nothing_to_solve_renders_single_scattering(case):
    kw = {"sun": None} if case == "no_sun" else {}
    density = np.zeros((8, 8, 8), np.float32) if case == "empty" else None
    scene = _sphere(**kw) if density is None else make_scene(density)
    a = render(get_method("svs"), scene, {"scattering": "diffusion"}, warmup=0, frames=1)
    b = render(get_method("svs"), scene, {}, warmup=0, frames=1)
    assert np.array_equal(a.radiance, b.radiance)
    assert "diffusion_fluence" not in a.stats["memory"] and a.timings["diffusion_ms"] is None


def test_classical_diffusion_needs_a_floor():
    with pytest.raises(ParameterError, match="diffusion_sigma_floor"):
        get_method("svs")(_sphere(), scattering="diffusion", diffusion_limiter="none")


@pytest.mark.parametrize("sun_steps", [0, 3])
def test_gpu_source_is_the_cpu_source_march_for_march(sun_steps, monkeypatch):
    # The MEDIUM pass's source (sigma_s E T_sun, the mean over each cell's voxels of a march toward the sun from
    # each) against methods/diffusion.py's, at the automatic march (steps of half a cell along each march's own
    # path, dm.march_steps) and at a fixed count. Cells of 4 voxels make a step 2 voxels long, so the midpoint
    # rule's error on this density, which changes within a voxel, is large: a march of other steps than numpy's
    # moves the source (a GPU march of 2 * max(dims) steps, the rule before, was 8e-2 off somewhere, one step more
    # than numpy's 9e-2), while the same march agrees to float32's rounding.
    n = 16
    z = (np.arange(n) + 0.5) / n
    density = np.broadcast_to((0.2 + np.abs(np.sin(9.0 * z)))[None, None, :], (n, n, n)).astype(np.float32).copy()
    density[:3] = 0.0  # a side that is not the box's: the occupied box is narrower than the grid
    scene = make_scene(density, extinction=12.0, albedo=[0.9, 0.8, 0.7], sun=(0.5, 0.3, 0.81), irradiance=2.0,
                       resolution=(16, 16))
    params = {"diffusion_cell": 4, "diffusion_sun_steps": sun_steps}
    seen = {}
    solve = dg.DiffusionSolve.solve

    def solve_and_read(self):  # read where the solve reads its images (after the method's set-up, a first
        fluence = solve(self)  # render's readback of a texture gave stale bytes here, GL_INVALID_OPERATION)
        seen.update(medium=self._read("diffusion_medium"), grid=self.grid)
        return fluence

    monkeypatch.setattr(dg.DiffusionSolve, "solve", solve_and_read)
    m = get_method("svs")(scene, scattering="diffusion", **params)
    try:
        m.setup()
    finally:
        m.close()
    gpu, grid = seen["medium"], seen["grid"]
    march = dm.sun_steps(grid, sun_steps)
    assert march.steps == sun_steps
    if not sun_steps:  # cubic cells of 4 voxels, 0.25 across: the sun crosses the z planes most often
        sun = np.array([0.5, 0.3, 0.81]) / np.linalg.norm([0.5, 0.3, 0.81])
        assert march.step_length(scene.sun.direction) == pytest.approx(0.5 * 0.25 / sun[2], rel=1e-9)
    deposited = dm.deposited(scene, grid, march)
    albedo = np.asarray(scene.medium.albedo)
    cpu = albedo * scene.medium.extinction * deposited[..., None] * scene.sun.irradiance
    assert np.allclose(gpu[..., 0], scene.medium.extinction * dm.cell_density(scene, grid), rtol=1e-5)
    lit = cpu[..., 0] > 0
    assert lit.sum() > 8
    assert np.max(np.abs(gpu[..., 1:][lit] / cpu[lit] - 1.0)) < 1e-4
    # the rule the march follows: each march's own path in steps of half the path between the planes it crosses
    # most often (a vertical sun over cells 0.5 tall: 0.25; a sun at 60 degrees from the vertical over cells
    # 0.5 wide and 0.1 tall: min(0.5 / sin 60, 0.1 / cos 60) / 2 = 0.1), at least one step
    vertical = dm.SunMarch(0, (0.5, 0.5, 0.5))
    assert list(dm.march_steps(np.array([0.0, 0.1, 1.0, 1.0 + 1e-7]), vertical, (0.0, 0.0, 1.0))) == [1, 1, 4, 4]
    low = (math.sin(math.radians(60.0)), 0.0, math.cos(math.radians(60.0)))
    assert dm.SunMarch(0, (0.5, 0.5, 0.1)).step_length(low) == pytest.approx(0.1)


def test_gpu_limiter_floors_phi_as_numpy_does(monkeypatch):
    # The COEFFICIENT pass's D against dm.diffusion_coefficient of the GPU's own fluence, in float64: the same
    # limiter, the same floor (dm.PHI_FLOOR x the neighbourhood's largest phi). A dense, absorbing sphere puts
    # cells of its shadowed core far below their neighbours, where the floor sets D (measured: without it in the
    # shader, D there is up to 58 times numpy's); elsewhere the two agree to float32's rounding.
    seen = {}
    solve = dg.DiffusionSolve.solve

    def solve_and_read(self):
        fluence = solve(self)
        seen.update(phi=self._read("diffusion_fluence")[..., 0], d=self._read("diffusion_coefficient")[..., 0],
                    medium=self._read("diffusion_medium")[..., 0], grid=self.grid)
        return fluence

    monkeypatch.setattr(dg.DiffusionSolve, "solve", solve_and_read)
    scene = _sphere(extinction=400.0, albedo=0.5)
    m = get_method("svs")(scene, scattering="diffusion", diffusion_solver="sweeps")
    try:
        m.setup()
    finally:
        m.close()
    phi = seen["phi"].astype(np.float64)
    sigma_tr = seen["medium"].astype(np.float64)  # sigma_a + sigma_s (1 - g) with g = 0: sigma_t
    grid = seen["grid"]
    d = dm.diffusion_coefficient(phi, sigma_tr, grid.cell, "milne", 0.0, float(np.max(grid.size)))
    dark = phi < 1e-2 * dm.neighbourhood_max(phi)
    assert dark.sum() > 4  # cells where the floor is most of the divisor
    assert np.max(np.abs(seen["d"] / d - 1.0)) < 1e-3


def _deck(n=128, depth=4, extinction=50.0, albedo=1.0, g=0.0):
    """A deck n voxels across and `depth` of 8 voxels thick, in a box 8 / n as tall as it is wide, cells of 2
    voxels: D / h^2 phi is large against the deck's sources."""
    density = np.zeros((n, n, 8), np.float32)
    density[:, :, (8 - depth) // 2:(8 + depth) // 2] = 1.0
    phase = {"phase": "hg", "hg_g": g} if g else {}
    return make_scene(density, box_min=(-0.5, -0.5, -4.0 / n), box_max=(0.5, 0.5, 4.0 / n), extinction=extinction,
                      albedo=albedo, sun=(0.3, -0.2, 0.93), **phase)


# the sweeps read the same pass: one case of theirs (the absorbing one took them 5.7 s on llvmpipe, the test budget's)
@pytest.mark.parametrize("solver, albedo, g", [("multigrid", 1.0, 0.0), ("multigrid", 0.9, 0.8), ("sweeps", 1.0, 0.0)])
def test_gpu_residual_is_b_minus_a_phi_of_its_own_images(solver, albedo, g, monkeypatch):
    # The RESIDUAL pass's r, the stopping test's and the V-cycle's, against b - A phi in float64 of the GPU's own
    # medium, D and fluence, on a wide deck (73 x 73 x 11 cells): conservative and isotropic, and absorbing with the
    # first moment S1 in b. The pass sums A phi as own phi + sum w (phi - phi_n) (diffusion.comp's row): measured,
    # 1.9e-7 and 3.0e-7 of |S0| from float64's; as diag phi - off, the form before, 1.2e-5 at albedo 1, where
    # float32's rounding of diag phi alone is 1.1e-5 (7.9e-5 on the other). The bound of 1e-6 holds the first and
    # fails the second; without sigma_a in `own`, the absorbing case fails too. Every channel is checked.
    # On the suite's stratus deck 708 cells across the second form's error was 6.9e-4 of |S0| at the converged
    # fluence, against the tolerance of 1e-3 (docs/design.md §14.5).
    seen = {}
    solve = dg.DiffusionSolve.solve

    def solve_and_read(self):
        fluence = solve(self)
        seen.update({name: self._read(f"diffusion_{name}").astype(np.float64)
                     for name in ("fluence", "coefficient", "medium", "residual")}, grid=self.grid)
        return fluence

    monkeypatch.setattr(dg.DiffusionSolve, "solve", solve_and_read)
    scene = _deck(albedo=albedo, g=g)
    m = get_method("svs")(scene, scattering="diffusion", diffusion_solver=solver)
    try:
        m.setup()
    finally:
        m.close()
    grid, medium = seen["grid"], seen["medium"]
    for c in range(3):
        problem = dm.Problem(medium[..., 0], albedo, g, medium[..., 1 + c], grid.cell,
                             beam=-np.asarray(scene.sun.direction))
        d, phi = seen["coefficient"][..., c], seen["fluence"][..., c]
        a = dm.operator(problem, d)
        exact = dm.right_hand_side(problem, d) - (a @ phi.ravel()).reshape(phi.shape)
        scale = np.linalg.norm(problem.source)
        assert 2.0**-24 * np.linalg.norm(a.diagonal() * phi.ravel()) / scale > 1e-5  # what the old form's sum rounds
        assert np.linalg.norm(exact) / scale > 1e-4  # a residual to compare (the solve stops below 1e-3)
        assert np.linalg.norm(seen["residual"][..., c] - exact) / scale < 1e-6


def test_diffusion_reads_the_phase_function_through_its_mean_cosine():
    # sigma_tr and the first moment S1 = g S0 l see only the phase's mean cosine: two HG lobes solve exactly as
    # one lobe of their mean cosine (0.7 x 0.85 + 0.3 x -0.3 = 0.505), and the view's P1 term reads the same g
    two = _sphere(phase="two_hg", hg_g=0.85, hg_g2=-0.3, hg_weight=0.7)
    one = _sphere(phase="hg", hg_g=0.7 * 0.85 + 0.3 * -0.3)
    phi_two, flux_two, _ = _gpu_solve(two)
    phi_one, flux_one, _ = _gpu_solve(one)
    assert np.array_equal(phi_two, phi_one) and np.array_equal(flux_two, flux_one)
    _, cpu_phi, cpu_flux, _ = dt.solve_scene(two, _defaults(), reference=False)
    assert np.linalg.norm(phi_two - cpu_phi) / np.linalg.norm(cpu_phi) < 2e-3
