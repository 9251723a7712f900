"""Multiple scattering by grid diffusion (docs/design.md §14): the solve grid, the flux limiter and the CPU
reference solver (numpy and scipy). The GPU solve (`methods/diffusion_gl.py`, `shaders/diffusion.comp`)
discretises the same equation on the same grid; this module is what it is tested against.

The in-scattered radiance is split into the first order, which every method already computes exactly with the
true phase function, and the rest, re-emitted from phi_d, the fluence [W m^-2] of light scattered at least
once (isotropically; with an anisotropic phase its P1 field, phi_d + 3 g F . w, docs/design.md §14.3):

    L_s(x, w) = sigma_s(x) [ p(w . l) E T_sun(x) + phi_d(x) / (4 pi) ]

    -div(D grad phi_d) + sigma_a phi_d = sigma_s phi0,   phi0 = E T_sun (the uncollided sun)

on a cell-centred grid (a few voxels per cell, cropped to the occupied voxels, padded with vacuum). Fluxes
between cells use the harmonic mean of the two cells' D; the grid's outer faces have Marshak's vacuum
condition, the outward flux phi_face / 2. D comes from a flux limiter, refreshed from the current phi (lagged):

    D = lambda(R) / sigma_tr,   R = |grad phi| / (sigma_tr phi),   sigma_tr = sigma_a + sigma_s (1 - g)

Levermore and Pomraning's lambda(R) = (coth R - 1/R) / R lets the flux reach |F| = phi as R -> infinity (free
streaming). Where light leaves a scattering half-space the exact transport solution (Hopf's, of Milne's
problem) has |F| = phi / sqrt(3) at the surface, and Marshak's half-range (P1) value is phi / 2; the default
limiter, `milne`, is the same curve at sqrt(3) R, lambda(sqrt(3) R), whose flux tends to phi / sqrt(3)
(`marshak`: lambda(2R), flux phi / 2). Classical diffusion (D = 1 / (3 sigma_tr)) is infinite in vacuum and
needs an explicit floor on sigma_tr.
"""

from __future__ import annotations

import dataclasses
import math
import typing

import numpy as np

from cloudbench.errors import ParameterError
from cloudbench.method import Param

LIMITERS = ("milne", "marshak", "levermore_pomraning", "none")
# free-streaming flux over fluence that each limiter allows, |F| -> phi / c as R -> infinity: the exact surface
# value of a conservative half-space (Milne's problem: J(0) = sqrt(3) H, Hopf), Marshak's half-range P1 value,
# and Levermore and Pomraning's free streaming
_FREE_STREAMING_DIVISOR = {"milne": math.sqrt(3.0), "marshak": 2.0, "levermore_pomraning": 1.0}

SOLVERS = ("multigrid", "sweeps")
_APPLIES = ("scattering", ("diffusion",))  # where the solve's parameters do anything
DIFFUSION_PARAMS = (
    Param("diffusion_cell", int, 2, "diffusion: voxels per side of a solve cell (2 = half the voxel resolution)",
          lo=1, hi=16, applies=_APPLIES),
    Param("diffusion_padding", int, 4, "diffusion: cells of vacuum around the occupied voxels, where the light "
          "that leaves the cloud streams out", lo=0, hi=32, applies=_APPLIES),
    Param("diffusion_limiter", str, "milne", "diffusion: flux limiter; milne = Levermore-Pomraning's curve "
          "with the free-streaming flux phi / sqrt(3) (the exact value where light leaves a conservative "
          "scattering half-space, Milne's problem), marshak = the same with phi / 2 (Marshak's half-range P1 value), "
          "levermore_pomraning = as published (flux up to phi), none = classical D = 1 / (3 sigma_tr), which "
          "needs diffusion_sigma_floor", choices=LIMITERS, applies=_APPLIES),
    Param("diffusion_sigma_floor", float, 0.0, "diffusion, limiter = none: floor on sigma_tr [per world unit] "
          "so that D stays finite in vacuum (a free parameter: a fit, not a default)", lo=0.0, applies=_APPLIES),
    Param("diffusion_tolerance", float, 1e-3, "diffusion: stop once the residual of the solve is below this "
          "fraction of the source (both 2-norms, at the current D)", lo=1e-9, hi=1.0, applies=_APPLIES),
    Param("diffusion_solver", str, "multigrid", "diffusion: the linear solves inside the limiter's lagged loop; "
          "multigrid = V-cycles over coarser grids with Anderson mixing of the refreshes and nested iteration "
          "(methods/multigrid.py), sweeps = red-black over-relaxation, the baseline", choices=SOLVERS,
          applies=_APPLIES),
    Param("diffusion_warm_start", bool, True, "diffusion, in a sequence: a frame whose sun, density or medium "
          "changed starts its solve from the previous frame's converged fluence (resampled onto its grid), instead "
          "of from zero (multigrid: instead of its nested coarser problems)", applies=_APPLIES),
    Param("diffusion_extrapolate", bool, True, "diffusion, warm starts: where the two frames before both "
          "converged, the start is their linear extrapolation in time, 2 phi_n - phi_(n-1) (clamped at 0), not "
          "phi_n alone (docs/probes/multigrid_warm_start.py measures both)", applies=_APPLIES),
    Param("diffusion_max_sweeps", int, 4000, "diffusion: work budget in fine-grid sweep equivalents (the sweeps' "
          "count is their sweeps); a solve that does not reach the tolerance within it is reported "
          "(diffusion_converged = false, a problem of the render: exit 1), not hidden", lo=1, hi=1_000_000,
          applies=_APPLIES),
    Param("diffusion_refresh", int, 20, "diffusion, solver = sweeps: sweeps between refreshes of the "
          "limiter's D from the current fluence (lagged; the multigrid solve refreshes before every V-cycle); the "
          "residual is checked at each refresh", lo=1, hi=10_000,
          applies=_APPLIES),
    Param("diffusion_sun_steps", int, 0, "diffusion: midpoint steps of the march toward the sun from each voxel "
          "of the source (phi0); 0 = auto: two per solve cell of the march's own path", lo=0, hi=4096,
          applies=_APPLIES),
)


def check_params(method: str, p: dict) -> None:
    if p["diffusion_limiter"] == "none" and p["diffusion_sigma_floor"] <= 0:
        raise ParameterError(f"method {method}: diffusion_limiter = none needs diffusion_sigma_floor > 0 "
                             f"(got {p['diffusion_sigma_floor']:g}): classical diffusion is infinite in vacuum")


# ---------------------------------------------------------------------------- the limiter

def lambda_lp(x):
    """Levermore and Pomraning's lambda at x, (coth x - 1/x) / x; its series below 0.5, where the closed form
    cancels in float32 (the GPU's), to 1e-8 there."""
    x = np.asarray(x, np.float64)
    x2 = x * x
    series = 1.0 / 3.0 + x2 * (-1.0 / 45.0 + x2 * (2.0 / 945.0 + x2 * (-1.0 / 4725.0 + x2 * 2.0 / 93555.0)))
    safe = np.where(x < 0.5, 1.0, x)
    closed = (1.0 / np.tanh(np.minimum(safe, 40.0)) - 1.0 / safe) / safe
    return np.where(x < 0.5, series, closed)


def limiter_lambda(R, limiter: str):
    """lambda(R) of the flux limiter: Levermore-Pomraning's curve at c R, so lambda -> 1/3 as R -> 0 and
    lambda R -> 1 / c (c = sqrt(3) for milne, 2 for marshak: the flux tends to phi / c)."""
    return lambda_lp(_FREE_STREAMING_DIVISOR[limiter] * np.asarray(R, np.float64))


def gradient(phi: np.ndarray, cell: np.ndarray) -> list[np.ndarray]:
    """grad phi at cell centres, per axis: central differences, one-sided at the grid's faces (diffusion.comp's
    phi_gradient)."""
    return [np.gradient(phi, cell[a], axis=a) if phi.shape[a] > 1 else np.zeros_like(phi) for a in range(3)]


def cell_gradient(phi: np.ndarray, cell: np.ndarray) -> np.ndarray:
    """|grad phi| at cell centres."""
    return np.sqrt(sum(g * g for g in gradient(phi, cell)))


# The limiter's q = |grad phi| / phi divides by phi + PHI_FLOOR x the largest phi of the cell and its neighbours:
# a cell at phi = 0 beside lit ones otherwise gets D about 1e-30 / |grad phi|, so its row of the operator is about
# # 0 (sigma_a = 0 in vacuum and at albedo 1), and its phi whatever a sweep's rounding makes it: on a deck 708 cells
# wide the GPU solve's Anderson sums overflowed float32 on two of its coarse nested grids, and the sweeps
# over-relaxed a wide layer at albedo 1 into a residual of 1e125 (tests/test_multigrid.py). With the floor such
# a cell's D is at least about PHI_FLOOR h / (sqrt(3) c); where phi is not far below its neighbours' D changes by
# about PHI_FLOOR relative. 1e-3 was tried too: the GPU tests' damped sphere at albedo 0.8 then stalled at a
# residual of 1.2e-4 against their 1e-4 (with no floor its sweeps took 700, with 1e-4 660).
PHI_FLOOR = 1e-4


def neighbourhood_max(phi: np.ndarray) -> np.ndarray:
    """The largest phi of each cell and its six face neighbours (clamped at the grid's faces, as the gradient):
    the scale of PHI_FLOOR."""
    out = phi.copy()
    for axis in range(phi.ndim):
        if phi.shape[axis] == 1:
            continue
        padded = np.concatenate([np.take(phi, [0], axis), phi, np.take(phi, [-1], axis)], axis)
        n = phi.shape[axis]
        out = np.maximum(out, np.maximum(np.take(padded, range(0, n), axis), np.take(padded, range(2, n + 2), axis)))
    return out


def diffusion_coefficient(phi, sigma_tr, cell, limiter: str, sigma_floor: float, d_max: float) -> np.ndarray:
    """D per cell [world units]: lambda(R) / sigma_tr of the limiter, with R = q / sigma_tr, q = |grad phi| /
    phi (phi + PHI_FLOOR x its neighbourhood's largest); where sigma_tr = 0 (vacuum) its limit 1 / (c q), the
    free-streaming flux phi / c; capped at d_max,
    which binds where both the medium and the gradient vanish (a flat fluence in vacuum carries no flux
    whatever D is). diffusion.comp's COEFFICIENT pass, in float64."""
    if limiter == "none":
        return np.minimum(1.0 / (3.0 * np.maximum(sigma_tr, sigma_floor)), d_max)
    c = _FREE_STREAMING_DIVISOR[limiter]
    q = cell_gradient(phi, cell) / np.maximum(phi + PHI_FLOOR * neighbourhood_max(phi), 1e-30)
    medium = sigma_tr > 0
    s = np.where(medium, sigma_tr, 1.0)
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        in_medium = lambda_lp(c * q / s) / s
        in_vacuum = np.where(q > 0, 1.0 / (c * np.where(q > 0, q, 1.0)), d_max)
    return np.minimum(np.where(medium, in_medium, in_vacuum), d_max)


# ---------------------------------------------------------------------------- the grid and its medium

@dataclasses.dataclass(frozen=True)
class SolveGrid:
    """The cells the solve runs on: blocks of k^3 voxels from voxel index `voxel_lo` (negative, or past the
    volume, in the vacuum padding)."""

    voxel_lo: tuple[int, int, int]
    dims: tuple[int, int, int]
    k: int
    lo: np.ndarray  # world position of the grid's low corner
    cell: np.ndarray  # world size of a cell per axis

    @property
    def size(self) -> np.ndarray:
        return self.cell * np.asarray(self.dims)

    @property
    def cells(self) -> int:
        return math.prod(self.dims)

    def centres(self) -> np.ndarray:
        """World positions of the cell centres, shape dims + (3,)."""
        axes = [self.lo[a] + (np.arange(self.dims[a]) + 0.5) * self.cell[a] for a in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def solve_grid(scene, k: int, padding: int) -> SolveGrid | None:
    """The grid over the scene's non-zero voxels (None for an empty volume): k voxels per cell, `padding`
    cells of vacuum around them."""
    occupied = scene.density > 0
    if not occupied.any():
        return None
    lo_idx, hi_idx = [], []
    for axis in range(3):
        along = np.flatnonzero(occupied.any(axis=tuple(a for a in range(3) if a != axis)))
        lo_idx.append(int(along[0]))
        hi_idx.append(int(along[-1]))
    # trilinear filtering reaches one voxel past the last non-zero one
    lo = [i - 1 - padding * k for i in lo_idx]
    dims = [-(-(hi - l0 + 2 + padding * k) // k) for hi, l0 in zip(hi_idx, lo)]
    voxel = scene.voxel_size
    return SolveGrid(tuple(lo), tuple(int(n) for n in dims), k, scene.box_min + np.asarray(lo) * voxel, voxel * k)


def cell_mean(scene, grid: SolveGrid, voxels: np.ndarray) -> np.ndarray:
    """Mean of a per-voxel field over each cell's voxels (voxels outside the volume are vacuum: 0)."""
    k, res = grid.k, np.asarray(scene.resolution)
    padded = np.zeros(tuple(n * k for n in grid.dims), np.float64)
    src = [slice(max(l0, 0), min(l0 + n * k, r)) for l0, n, r in zip(grid.voxel_lo, grid.dims, res)]
    dst = [slice(s.start - l0, s.stop - l0) for s, l0 in zip(src, grid.voxel_lo)]
    padded[tuple(dst)] = voxels[tuple(src)]
    nx, ny, nz = grid.dims
    return padded.reshape(nx, k, ny, k, nz, k).mean(axis=(1, 3, 5))


def cell_density(scene, grid: SolveGrid) -> np.ndarray:
    """Mean voxel density of each cell."""
    return cell_mean(scene, grid, scene.density)


def deposited(scene, grid: SolveGrid, steps: SunMarch | int) -> np.ndarray:
    """Per cell, the mean over its voxels of density x the sun's transmittance at the voxel's centre: where the
    uncollided sun scatters, voxel by voxel (a cell of about one optical depth does not see one transmittance:
    at the cell centre alone the lit face's source is off, and B-iso's cut 4.7x rather than 5.2x, measured)."""
    occupied = np.argwhere(scene.density > 0)
    centres = scene.box_min + (occupied + 0.5) * scene.voxel_size
    field = np.zeros(scene.resolution, np.float64)
    field[tuple(occupied.T)] = scene.density[tuple(occupied.T)] * sun_transmittance(scene, centres, steps)
    return cell_mean(scene, grid, field)


def density_at(scene, points: np.ndarray) -> np.ndarray:
    """The scene model's density at world points: trilinear between voxel centres, clamped to the edge
    voxels (the GL texture's LINEAR + CLAMP_TO_EDGE), zero outside the box."""
    from scipy.ndimage import map_coordinates

    rel = (points - scene.box_min) / (scene.box_max - scene.box_min)
    idx = rel * np.asarray(scene.resolution) - 0.5
    flat = idx.reshape(-1, 3).T
    values = map_coordinates(scene.density.astype(np.float64), flat, order=1, mode="nearest")
    inside = np.all((rel >= 0) & (rel <= 1), axis=-1).reshape(-1)
    return np.where(inside, values, 0.0).reshape(points.shape[:-1])


class SunMarch(typing.NamedTuple):
    """The march toward the sun: `steps` midpoint steps each, or (steps 0) as many as the march's path needs for
    two steps per solve cell (of size `cell`, world units per axis) that the march crosses (`step_length`)."""

    steps: int
    cell: tuple = ()

    def step_length(self, sun) -> float:
        """Half the path between two of the grid's planes the sun's ray crosses, on the axis it crosses them most
        often: min over axes of h_a / |l_a|, halved [world units] (two steps per cell crossed, in any direction:
        half the shortest side alone would take about 2 x 100 steps a cell for a low sun over cells 100 times
        wider than thick)."""
        l = np.abs(np.asarray(sun, np.float64))
        h = np.asarray(self.cell, np.float64)
        crossing = h[l > 0] / l[l > 0]
        return 0.5 * float(np.min(crossing))


def sun_steps(grid: SolveGrid, requested: int) -> SunMarch:
    """As asked, or two steps per solve cell each march crosses (`SunMarch.step_length`: steps as fine as the
    grid resolves). A march's path is only as long as the way out of the occupied box: a fixed count of two per
    cell across the grid's longest side took 1416 steps per voxel on a deck 708 cells wide, most of a 1000 s
    solve, to cross its 12 cells of depth."""
    return SunMarch(requested) if requested else SunMarch(0, tuple(float(h) for h in grid.cell))


def march_steps(path: np.ndarray, march: SunMarch | int, sun=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Steps per march over `path` toward `sun` (common.glsl's: the same rounding, ceil(path / length) less a
    thousandth of a step, so a path a whole number of steps long is not a step longer on one side of float32's
    rounding)."""
    march = march if isinstance(march, SunMarch) else SunMarch(int(march))
    if march.steps:
        return np.full(path.shape, march.steps)
    return np.maximum(np.ceil(path / march.step_length(sun) - 1e-3), 1).astype(np.int64)


def sun_transmittance(scene, points: np.ndarray, march: SunMarch | int) -> np.ndarray:
    """The uncollided sun's transmittance at world points: midpoint samples from the point to where the sun's ray
    leaves the occupied box, as many as `march` gives (common.glsl's sun_march without its early stop)."""
    from .geometry import ray_box

    occupied = scene.occupied_box
    flat = points.reshape(-1, 3)
    if occupied is None:
        return np.ones(points.shape[:-1])
    sun = scene.sun.direction
    _, t_exit = ray_box(flat, np.broadcast_to(sun, flat.shape), *occupied)
    path = np.maximum(t_exit, 0.0)
    steps = march_steps(path, march, sun)
    ds = path / steps
    depth = np.zeros(len(flat))
    for j in range(int(steps.max(initial=0))):
        live = np.flatnonzero(j < steps)
        depth[live] += density_at(scene, flat[live] + ((j + 0.5) * ds[live])[:, None] * sun) * ds[live]
    return np.exp(-scene.medium.extinction * depth).reshape(points.shape[:-1])


@dataclasses.dataclass
class Problem:
    """One channel's diffusion problem on a grid of cells (per-cell arrays, world units)."""

    sigma_t: np.ndarray
    albedo: float
    g: float  # the phase function's mean cosine
    source: np.ndarray  # sigma_s phi0 [W m^-3]
    cell: np.ndarray  # world size of a cell per axis
    open_axes: tuple[bool, bool, bool] = (True, True, True)  # False: that axis's outer faces reflect (1-D tests)
    beam: np.ndarray | None = None  # l, the direction the sun's light travels (-sun.direction), for S1

    def first_moment_factor(self) -> float:
        """g where the first-collision source has a first moment S1 = g S0 l (anisotropic phase and a beam)."""
        return self.g if self.beam is not None else 0.0

    @property
    def sigma_s(self):
        return self.albedo * self.sigma_t

    @property
    def sigma_a(self):
        return (1.0 - self.albedo) * self.sigma_t

    @property
    def sigma_tr(self):
        return self.sigma_a + self.sigma_s * (1.0 - self.g)

    @property
    def d_max(self) -> float:
        return float(np.max(self.cell * np.asarray(self.sigma_t.shape)))  # the grid's longest side


def problems(scene, grid: SolveGrid, steps: SunMarch | int) -> tuple[list[Problem], np.ndarray]:
    """Per distinct albedo channel, the problem with E = 1 (phi_d is linear in E), and which problem each RGB
    channel uses; the source sigma_s phi0 from a march toward the sun from every non-empty voxel (`deposited`)."""
    sigma_t = scene.medium.extinction * cell_density(scene, grid)
    source = scene.medium.extinction * deposited(scene, grid, steps)  # sigma_t T_sun, per unit E
    g = scene.medium.mean_cosine
    albedos, channel = np.unique(np.asarray(scene.medium.albedo, np.float64), return_inverse=True)
    beam = -np.asarray(scene.sun.direction, np.float64)
    out = [Problem(sigma_t, float(a), g, a * source, grid.cell, beam=beam) for a in albedos]
    return out, channel


# ---------------------------------------------------------------------------- the discrete operator

def _face_weights(problem: Problem, d: np.ndarray):
    """Per axis, the interior faces' D_face / h^2 (harmonic means), and per cell the outer faces' Marshak
    coefficient 2 D / (h (4 D + h)) (flux phi_face / 2 through a face half a cell from the centre)."""
    interior, boundary = [], np.zeros_like(d)
    for axis in range(3):
        h = problem.cell[axis]
        lo = np.take(d, range(0, d.shape[axis] - 1), axis=axis)
        hi = np.take(d, range(1, d.shape[axis]), axis=axis)
        interior.append(2.0 * lo * hi / np.maximum(lo + hi, 1e-300) / h**2)
        if problem.open_axes[axis]:
            coeff = 2.0 * d / (h * (4.0 * d + h))
            first = [slice(None)] * 3
            first[axis] = 0
            boundary[tuple(first)] += coeff[tuple(first)]
            first[axis] = -1
            boundary[tuple(first)] += coeff[tuple(first)]
    return interior, boundary


def operator(problem: Problem, d: np.ndarray):
    """The sparse matrix A of A phi = source (symmetric positive definite)."""
    import scipy.sparse as sp

    shape, n = d.shape, d.size
    index = np.arange(n).reshape(shape)
    interior, boundary = _face_weights(problem, d)
    diag = problem.sigma_a + boundary
    rows, cols, vals = [], [], []
    for axis in range(3):
        w = interior[axis]
        a = np.take(index, range(0, shape[axis] - 1), axis=axis).ravel()
        b = np.take(index, range(1, shape[axis]), axis=axis).ravel()
        rows += [a, b]
        cols += [b, a]
        vals += [-w.ravel(), -w.ravel()]
        pad = [(0, 0)] * 3
        pad[axis] = (0, 1)
        diag = diag + np.pad(w, pad)
        pad[axis] = (1, 0)
        diag = diag + np.pad(w, pad)
    rows.append(index.ravel())
    cols.append(index.ravel())
    vals.append(diag.ravel())
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))


def _beam_face_fluxes(problem: Problem, d: np.ndarray):
    """Per axis, 3 D_face S1_face . n through every face normal to it, the faces outside the grid included
    (shape dims + 1 along the axis; S1 = g S0 l, its face value the mean of the two cells', vacuum beyond the
    grid; D_face the harmonic mean, the cell's own at the grid's faces)."""
    g = problem.first_moment_factor()
    out = []
    for axis in range(3):
        pad = [(0, 0)] * 3
        pad[axis] = (1, 1)
        dp, sp = np.pad(d, pad, mode="edge"), np.pad(problem.source, pad)
        lo = tuple(slice(0, -1) if i == axis else slice(None) for i in range(3))
        hi = tuple(slice(1, None) if i == axis else slice(None) for i in range(3))
        d_face = 2.0 * dp[lo] * dp[hi] / np.maximum(dp[lo] + dp[hi], 1e-300)
        face = 3.0 * d_face * g * 0.5 * (sp[lo] + sp[hi]) * (problem.beam[axis] if g else 0.0)
        if not problem.open_axes[axis]:  # a reflecting face passes no flux
            ends = [slice(None)] * 3
            ends[axis] = [0, -1]
            face[tuple(ends)] = 0.0
        out.append(face)
    return out


def right_hand_side(problem: Problem, d: np.ndarray) -> np.ndarray:
    """S0 - div(3 D S1): the first-collision source and, where the phase function is anisotropic, the
    divergence of its first moment (the collided light that the beam pushes forward, docs/design.md §14.3)."""
    if not problem.first_moment_factor():
        return problem.source
    div = np.zeros_like(problem.source)
    for axis, flux in enumerate(_beam_face_fluxes(problem, d)):
        n = flux.shape[axis]
        div += (np.take(flux, range(1, n), axis=axis) - np.take(flux, range(0, n - 1), axis=axis)) / problem.cell[axis]
    return problem.source - div


def relative_residual(problem: Problem, d: np.ndarray, phi: np.ndarray) -> float:
    """|b - A phi| / |S0| (2-norms, b the right-hand side at D): the GPU's stopping measure."""
    return residual_norm(problem, right_hand_side(problem, d).ravel() - operator(problem, d) @ phi.ravel())


def residual_norm(problem: Problem, r: np.ndarray) -> float:
    """|r| / |S0| (2-norms) of a residual vector: `relative_residual`'s measure, for a solver that has r."""
    return float(np.linalg.norm(r) / max(np.linalg.norm(problem.source), 1e-300))


@dataclasses.dataclass
class Solution:
    phi: np.ndarray  # fluence of light scattered at least once, per unit E
    d: np.ndarray  # the D it was solved with (the last refresh)
    refreshes: int
    iterations: int  # CG iterations (reference) or sweeps (sweeps)
    residual: float  # relative, at the final D
    converged: bool
    damped: bool = False  # whether the sweeps' D was damped (`stalled`)
    # the work in fine-grid sweep equivalents (methods/multigrid.py's unit): the sweeps' count is their sweeps
    # and each refresh's two passes (D from phi, the residual); and its breakdown by pass kind
    sweep_equivalents: float = math.nan
    work: dict | None = None
    levels: object = None  # the multigrid solve's last coarse levels (multigrid.Hierarchy), for a warm start


def solve_reference(problem: Problem, limiter: str = "milne", sigma_floor: float = 0.0, tol: float = 1e-10,
                    change_tol: float = 1e-6, max_refreshes: int = 100) -> Solution:
    """The lagged fixed point solved to convergence: D from phi, then A(D) phi = source by preconditioned CG,
    until phi changes by less than `change_tol` (relative 2-norm) between refreshes. BLAS on one thread: CG's
    vector operations are too small to share, and threaded OpenBLAS made this solve 35x slower on 2 cores."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        return _solve_reference(problem, limiter, sigma_floor, tol, change_tol, max_refreshes)


def _solve_reference(problem, limiter, sigma_floor, tol, change_tol, max_refreshes) -> Solution:
    import scipy.sparse.linalg as sla
    from scipy.sparse.linalg import cg

    phi = np.zeros_like(problem.sigma_t)
    iterations, converged = 0, False
    if not np.any(problem.source > 0):
        d = diffusion_coefficient(phi, problem.sigma_tr, problem.cell, limiter, sigma_floor, problem.d_max)
        return Solution(phi, d, 0, 0, 0.0, True)
    change, refreshes, changes, d, damped = 1.0, 0, [], None, False

    def count(_):
        nonlocal iterations
        iterations += 1

    while refreshes < max_refreshes:
        refreshes += 1
        own = diffusion_coefficient(phi, problem.sigma_tr, problem.cell, limiter, sigma_floor, problem.d_max)
        damped = damped or stalled(changes)  # as the sweeps damp (`stalled`), on the change between refreshes
        d = np.sqrt(d) * np.sqrt(own) if damped else own  # as diffusion.comp's DAMP (no underflow of D D)
        a = operator(problem, d)
        inverse_diagonal = 1.0 / a.diagonal()
        pre = sla.LinearOperator(a.shape, matvec=lambda v, m=inverse_diagonal: m * v)  # Jacobi
        # inexact Picard: each linear solve only as tight as the fixed point is close (1e-2 of the last change,
        # at least `tol`)
        rtol = tol if limiter == "none" else max(tol, min(1e-3, 1e-2 * change))
        # atol: an exactly solved system (r = 0) stops instead of dividing 0 by 0
        b = right_hand_side(problem, d).ravel()
        x, info = cg(a, b, x0=phi.ravel(), rtol=rtol, atol=1e-14 * float(np.linalg.norm(b)), maxiter=10_000, M=pre,
                     callback=count)
        if not np.isfinite(x).all():
            raise FloatingPointError(f"diffusion reference solve: CG gave a non-finite fluence at refresh {refreshes}")
        new = np.maximum(x.reshape(phi.shape), 0.0)
        change = np.linalg.norm(new - phi) / max(np.linalg.norm(new), 1e-300)
        changes.append(change)
        phi = new
        if info == 0 and (limiter == "none" or change < change_tol):
            converged = True
            break
    return Solution(phi, d, refreshes, iterations, relative_residual(problem, d, phi), converged, damped)


# The stall test: the largest residual of the last STALL_REFRESHES refreshes is above STALL_FACTOR x the largest
# of the STALL_REFRESHES before (window maxima: a fixed point that flips has residuals alternating high and low).
# Cumulus's solves fall by about 0.5 over 5 refreshes to the end (measured, settings A-E); the sphere that flips,
# by 0.96.
STALL_REFRESHES, STALL_FACTOR = 5, 0.9


def stalled(residuals: list) -> bool:
    """Whether the lagged fixed point has stopped converging, from the residuals at each refresh so far. From
    then on the sweeps use the geometric mean of the D they used and the limiter's new one, which has the same
    fixed point: where a thin lit cell's D flips between two values at every refresh (measured: a 16^3 sphere
    with g = 0.8, whose residual stayed at 0.11 for 4000 sweeps), the mean settles it (580 sweeps there, at a
    tolerance of 1e-3). It is not the rule from the start: on cumulus it costs 60% more sweeps (1240 against
    780), where nothing flips. The GPU decides once for its three channels (on the worst one's residual), the
    numpy solvers per distinct albedo: the same wherever the albedo is grey. The window counts refreshes, so with
    a `diffusion_refresh` far below its default it spans fewer sweeps and may fire early: damping then costs
    sweeps, never accuracy (the fixed point and the stopping test are the same)."""
    w = STALL_REFRESHES
    return len(residuals) >= 2 * w and max(residuals[-w:]) > STALL_FACTOR * max(residuals[-2 * w:-w])


def sor_factor(dims) -> float:
    """Over-relaxation of the red-black sweeps: the optimum for Poisson's equation on the grid's longest side,
    2 / (1 + sin(pi / n)) (absorption only makes the true optimum smaller, and any factor below 2 converges)."""
    return 2.0 / (1.0 + math.sin(math.pi / max(max(dims), 2)))


def solve_sweeps(problem: Problem, limiter: str = "milne", sigma_floor: float = 0.0, tol: float = 1e-4,
                 max_sweeps: int = 4000, refresh: int = 20, omega: float | None = None,
                 history: list | None = None, initial: np.ndarray | None = None) -> Solution:
    """The GPU's algorithm on the CPU: red-black successive over-relaxation projected onto phi >= 0 (the
    solution is non-negative, an overshoot is not), D refreshed from phi every
    `refresh` sweeps, stopped at the first refresh whose residual (at the D it refreshed to) is below `tol`.
    `history` gets (sweeps, relative residual) at each refresh."""
    omega = sor_factor(problem.sigma_t.shape) if omega is None else omega
    phi = np.zeros_like(problem.sigma_t) if initial is None else np.maximum(np.asarray(initial, np.float64), 0.0)
    ix, iy, iz = np.indices(phi.shape)
    colours = [(ix + iy + iz) % 2 == c for c in (0, 1)]
    sweeps, refreshes, residual = 0, 0, math.inf
    d, damped, residuals = None, False, []
    while True:
        own = diffusion_coefficient(phi, problem.sigma_tr, problem.cell, limiter, sigma_floor, problem.d_max)
        refreshes += 1
        residual = relative_residual(problem, own, phi) if np.any(problem.source > 0) else 0.0
        residuals.append(residual)
        if history is not None:
            history.append((sweeps, residual))
        if residual < tol or sweeps >= max_sweeps or not math.isfinite(residual):
            d = own
            break
        damped = damped or stalled(residuals)
        d = np.sqrt(d) * np.sqrt(own) if damped else own  # as diffusion.comp's DAMP (no underflow of D D)
        interior, boundary = _face_weights(problem, d)
        rhs = right_hand_side(problem, d)
        diag = problem.sigma_a + boundary
        for axis in range(3):
            pad = [(0, 0)] * 3
            pad[axis] = (0, 1)
            diag = diag + np.pad(interior[axis], pad)
            pad[axis] = (1, 0)
            diag = diag + np.pad(interior[axis], pad)
        for _ in range(min(refresh, max_sweeps - sweeps)):
            for colour in colours:
                off = np.zeros_like(phi)
                for axis in range(3):
                    w = interior[axis]
                    lo = [slice(None)] * 3
                    hi = [slice(None)] * 3
                    lo[axis], hi[axis] = slice(0, -1), slice(1, None)
                    off[tuple(lo)] += w * phi[tuple(hi)]
                    off[tuple(hi)] += w * phi[tuple(lo)]
                update = (rhs + off) / diag
                phi = np.where(colour, np.maximum((1.0 - omega) * phi + omega * update, 0.0), phi)  # projected
            sweeps += 1
    return Solution(phi, d, refreshes, sweeps, residual, residual < tol, damped,
                    sweep_equivalents=float(sweeps + 2 * refreshes),
                    work={"sweep": float(sweeps), "coefficient": float(refreshes), "residual": float(refreshes)})


# The test tooling and report helpers that lived here (diffusion_tools): still importable by their old names
_MOVED = ("flux", "outflow", "fluence_at", "view_term", "solve_scene")


def __getattr__(name):
    if name in _MOVED:
        from . import diffusion_tools

        return getattr(diffusion_tools, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
