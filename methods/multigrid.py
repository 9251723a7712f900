"""Geometric multigrid for the flux-limited diffusion system of methods/diffusion.py (docs/design.md §14.5): the
numpy reference of the multigrid solve, level for level and pass for pass.

Three parts, each measured against the red-black sweeps it replaces (docs/probes/multigrid_settings.py):

- **V-cycles at a frozen D.** Cell-centred levels, each axis of at least 4 cells halved where its cells are at
  most ANISOTROPY times the shortest (semi-coarsening: a thinner axis is kept, so a thin deck becomes a 2-D
  problem, and cells longer on one axis are halved on the others first). Prolongation P is trilinear (weights
  3/4 and 1/4 per axis), restriction R is the sum over a coarse cell's children (P0^T), and the coarse operator
  is R A P, a 27-point stencil: the fine operator's cloud-vacuum contrasts (D 150 times larger in vacuum than in
  cloud on the tests' sphere) are carried down exactly: a V(1,1) cycle cuts the error by 0.19 whatever the grid's
  size (tests/test_multigrid.py). Coarse levels rediscretised from averaged D instead made V(1,1) diverge on cumulus,
  and piecewise-constant prolongation converges by only about 0.8 a cycle there (prototypes, not kept).
- **The lagged limiter loop around them,** one V-cycle per refresh of D. On cumulus the sweeps' 780 are its 40
  refreshes, not the linear solve; and the refreshes' slow part is the free-streaming D of the vacuum cells
  (docs/probes/multigrid_vacuum.py: with a near-exact linear solve a refresh the loop takes 39 refreshes, with the
  vacuum's D held at its converged value 7). Two things cut them:
  Anderson mixing of phi over the last `ANDERSON_DEPTH` refreshes, and nested iteration (the same problem on
  coarser cells solved first, its fluence prolonged as the start). Where a step makes the residual grow, the
  steps are halved (C-hg's map oscillates from every start), and the fine level's fluence is projected onto
  phi >= 0 at every update, as the sweeps' is.
- **Work counted in fine-grid sweep equivalents** (`Work`): a pass over a level counts the stencil entries it
  reads against one red-black sweep of the fine grid (7 per fine cell). The sweeps' own count, for comparison,
  is their sweeps plus the two passes of each refresh (D and the residual).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math

import numpy as np

from . import diffusion as dm

ANDERSON_DEPTH = 2  # phi's history the mixing uses: deeper histories took about as many refreshes on cumulus
ANDERSON_REGULARISATION = 1e-10  # of the normal equations, relative to their diagonal: dF's columns grow alike
COARSEST_CELLS = 64  # a level this small is solved by COARSEST_SWEEPS sweeps
ANISOTROPY = math.sqrt(2.0)  # an axis is halved with the shortest while its cells are at most this much longer
COARSEST_SWEEPS = 20
# V(0,1) on the fine level, whose first residual is the stopping test's (no pre-sweep): on cumulus it took about as
# many refreshes as V(1,1), for a sweep and a residual less each; a coarse level's V(1,1)
PRE_SWEEPS, POST_SWEEPS = 1, 1
# The coarse operators are rebuilt every REBUILD_EVERY refreshes, the fine one at every refresh: between, the
# coarse levels of an older D still correct the fine level's smooth error (on cumulus about as many refreshes as
# a rebuild every refresh; never rebuilt, a third more)
REBUILD_EVERY = 3
GROWTH, BETA_MIN = 1.5, 1.0 / 16  # a residual GROWTH times the last halves the steps, down to BETA_MIN
NESTED_CELLS = 16**3  # nested iteration starts on the coarsest problem above this size
NESTED_USABLE = 0.1  # a coarse level's residual above this gives the next level a cold start
NESTED_REFRESHES = 30  # a coarse problem's refreshes are capped: it only supplies the next one's start
# a coarse problem is solved to this multiple of the tolerance: on every setting A-E the fine level took as many
# refreshes or fewer from its start as from one solved to the tolerance itself, for 25-45% fewer nested refreshes
# (multigrid_settings.py's work, A-iso 147 -> 142, D-hg 212 -> 203)
NESTED_TOLERANCE = 10.0


@dataclasses.dataclass
class Work:
    """Fine-grid sweep equivalents, by pass kind (a report's breakdown; `total` is what is compared)."""

    fine_cells: int
    passes: dict = dataclasses.field(default_factory=dict)

    def add(self, kind: str, cells: int, stencil: float = 7.0, count: float = 1.0) -> None:
        self.passes[kind] = self.passes.get(kind, 0.0) + count * cells * stencil / (7.0 * self.fine_cells)

    @property
    def total(self) -> float:
        return float(sum(self.passes.values()))


def _prolongation_1d(n: int, coarsened: bool = True):
    """Cell-centred linear interpolation from ceil(n / 2) cells to n (the identity on an axis not coarsened). A
    fine cell takes 3/4 of its parent and 1/4 of the parent's neighbour on its side; at the grid's faces, all of
    its parent."""
    import scipy.sparse as sp

    if not coarsened:
        return sp.identity(n, format="csr")
    nc = (n + 1) // 2
    rows, cols, vals = [], [], []
    for i in range(n):
        parent = i // 2
        other = parent - 1 if i % 2 == 0 else parent + 1
        if 0 <= other < nc:
            rows += [i, i]
            cols += [parent, other]
            vals += [0.75, 0.25]
        else:
            rows.append(i)
            cols.append(parent)
            vals.append(1.0)
    return sp.csr_matrix((vals, (rows, cols)), shape=(n, nc))


def _aggregation_1d(n: int, coarsened: bool = True):
    """Each coarse cell's children (0/1): its transpose sums them."""
    import scipy.sparse as sp

    if not coarsened:
        return sp.identity(n, format="csr")
    return sp.csr_matrix((np.ones(n), (np.arange(n), np.arange(n) // 2)), shape=(n, (n + 1) // 2))


def _kron3(mats):
    import scipy.sparse as sp

    return sp.kron(sp.kron(mats[0], mats[1]), mats[2]).tocsr()


@functools.lru_cache(maxsize=32)
def _transfers(shape: tuple[int, int, int], axes: tuple[bool, bool, bool]):
    """(P, the children's aggregation) from coarse_shape(shape, axes) to `shape`: a function of the shape and the
    coarsened axes alone, built once for all the refreshes' hierarchies."""
    return (_kron3([_prolongation_1d(n, a) for n, a in zip(shape, axes)]),
            _kron3([_aggregation_1d(n, a) for n, a in zip(shape, axes)]))


def coarsened_axes(shape, cell) -> tuple[bool, bool, bool]:
    """The axes the next level halves (semi-coarsening): of those with at least 4 cells, the ones whose cells are
    at most ANISOTROPY times the shortest of them. The operator couples cells along an axis as D / h^2, so where
    the cells are longer on one axis, a point smoother leaves the error smooth only along the others: a level
    that halved every axis anyway would see an error it cannot represent (the DISORT slab's grid, cells 100 times
    wider than thick, reached a residual of 10.6 in its whole budget so), while halving the short axes first
    makes the cells about cubic within a few levels."""
    can = [n >= 4 for n in shape]
    if not any(can):
        return (False, False, False)
    shortest = min(h for h, c in zip(cell, can) if c)
    return tuple(bool(c and h <= ANISOTROPY * shortest * (1.0 + 1e-9)) for h, c in zip(cell, can))


def coarse_shape(shape, axes) -> tuple[int, int, int]:
    return tuple((n + 1) // 2 if a else n for n, a in zip(shape, axes))


def coarsens(shape) -> bool:
    return any(n >= 4 for n in shape)


def axes_between(finer, coarser) -> tuple[bool, bool, bool]:
    """Which axes a level's coarser neighbour halved (its shape differs there)."""
    return tuple(bool(a != b) for a, b in zip(finer, coarser))


def _coarsened(shape, cell, limit: int) -> list[tuple[int, int, int]]:
    out, cell = [tuple(shape)], np.asarray(cell, np.float64)
    while math.prod(out[-1]) > limit and coarsens(out[-1]):
        axes = coarsened_axes(out[-1], cell)
        out.append(coarse_shape(out[-1], axes))
        cell = cell * np.where(axes, 2.0, 1.0)
    return out


def level_shapes(shape, cell) -> list[tuple[int, int, int]]:
    """A hierarchy's levels, the fine grid (of cells `cell`, world units per axis) first: coarsened down to
    COARSEST_CELLS (or until no axis coarsens), each level's axes by `coarsened_axes`."""
    return _coarsened(shape, cell, COARSEST_CELLS)


def nested_levels(shape, cell) -> int:
    """How many coarser problems nested iteration solves before the fine one: down to NESTED_CELLS (the same
    levels as the hierarchy's, as far as they go)."""
    return len(_coarsened(shape, cell, NESTED_CELLS)) - 1


class Level:
    """One level's operator and its smoother: Gauss-Seidel in colours no two of which are neighbours in the
    stencil (red-black for the fine 7-point operator, 8 colours, (i, j, k) mod 2, for the 27-point ones), so
    every colour's cells update independently, as one GPU dispatch each."""

    def __init__(self, a, shape, colours: int, projected: bool = False):
        self.a, self.shape, self.cells, self.projected = a, tuple(shape), int(np.prod(shape)), projected
        self.diag = a.diagonal()
        # stencil entries a sweep or a residual reads per cell: the full stencil, boundary cells too (a GPU pass
        # reads its 7 or 27 whatever a row holds; nnz / cells would count the boundary's shorter rows as less work)
        self.stencil = 7.0 if colours == 2 else 27.0
        ix, iy, iz = np.indices(self.shape)
        labels = (ix + iy + iz) % 2 if colours == 2 else (ix % 2) * 4 + (iy % 2) * 2 + iz % 2
        self.colours = [labels.ravel() == c for c in range(colours)]

    def smooth(self, x, b, sweeps: int, work: Work):
        for _ in range(sweeps):
            for colour in self.colours:
                update = x + (b - self.a @ x) / self.diag
                x = np.where(colour, np.maximum(update, 0.0) if self.projected else update, x)
        work.add("sweep", self.cells, self.stencil, sweeps)
        return x

    def residual(self, x, b, work: Work, kind: str = "residual"):
        work.add(kind, self.cells, self.stencil)
        return b - self.a @ x


class Hierarchy:
    """The levels of one frozen operator: R A P down to COARSEST_CELLS."""

    def __init__(self, a, shape, work: Work, cell):
        # the fine level's fluence is projected onto phi >= 0 at every update, as the sweeps' (where the first
        # moment makes the right-hand side negative, the projection binds; corrections are not projected)
        self.levels, self.prolong, self.restrict = [Level(a, shape, 2, projected=True)], [], []
        shapes = level_shapes(shape, cell)
        for finer_shape, shape in zip(shapes, shapes[1:]):
            p, aggregation = _transfers(finer_shape, axes_between(finer_shape, shape))
            r = aggregation.T.tocsr()
            finer = self.levels[-1]
            # R A P: each coarse cell reads its 8 children's stencils and writes its 27 entries
            work.add("coarse operator", int(np.prod(shape)), 8.0 * finer.stencil + 27.0)
            self.levels.append(Level((r @ finer.a @ p).tocsr(), shape, 8))
            self.prolong.append(p)
            self.restrict.append(r)

    def vcycle(self, x, b, work: Work, k: int = 0, residual=None):
        """One V-cycle on level k from x: PRE_SWEEPS, the coarse correction, POST_SWEEPS; given `residual` (of x, at
        this operator), the fine level takes it instead of pre-smoothing: V(0, POST_SWEEPS). The coarsest level by
        COARSEST_SWEEPS sweeps from zero."""
        level = self.levels[k]
        if k == len(self.levels) - 1:
            return level.smooth(x, b, COARSEST_SWEEPS, work)
        if residual is None:
            x = level.smooth(x, b, PRE_SWEEPS, work)
            r = level.residual(x, b, work)
        else:
            r = residual  # the caller's, of this x at this operator: the stopping test's
        work.add("transfer", level.cells, 1.0)  # the restriction reads each fine cell once
        coarse = self.levels[k + 1]
        e = self.vcycle(np.zeros(coarse.cells), self.restrict[k] @ r, work, k + 1)
        work.add("transfer", level.cells, 8.0)  # the prolongation: 8 coarse cells a fine one
        x = x + self.prolong[k] @ e
        return level.smooth(np.maximum(x, 0.0) if level.projected else x, b, POST_SWEEPS, work)



def coarser_problem(problem: dm.Problem) -> dm.Problem:
    """The same problem on cells twice as large on every axis that coarsens (`coarsened_axes`): sigma_t and the
    source the means over each coarse cell's volume, so their integrals are kept. Along an odd axis the last coarse
    cell reaches half a cell beyond the grid, into vacuum: it holds half of its one child's."""
    shape = tuple(problem.sigma_t.shape)
    axes = coarsened_axes(shape, problem.cell)
    agg = _transfers(shape, axes)[1]
    factor = np.where(axes, 2.0, 1.0)
    cshape = coarse_shape(shape, axes)

    def mean(f):
        return ((agg.T @ f.ravel()) / np.prod(factor)).reshape(cshape)

    return dataclasses.replace(problem, sigma_t=mean(problem.sigma_t), source=mean(problem.source),
                               cell=problem.cell * factor)


def prolong_fluence(phi: np.ndarray, fine_shape) -> np.ndarray:
    """A coarser problem's fluence on the finer grid (the axes it coarsened: where the shapes differ), at least 0."""
    axes = axes_between(fine_shape, phi.shape)
    return np.maximum(_transfers(tuple(fine_shape), axes)[0] @ phi.ravel(), 0.0).reshape(fine_shape)


def mixing_reads(m: int) -> float:
    """Reads a fine cell of one Anderson step with m earlier steps, as the GPU's passes make them
    (methods/multigrid_gl.py): phi saved before the cycle (1); f = g - phi and the history's m older f for the dot
    products of the m differences (2 + m); the combination, every x and f of the history (2 m + 2)."""
    return 3.0 * m + 5.0


@dataclasses.dataclass
class _Anderson:
    """Anderson mixing (type II) of the fixed-point map phi -> G(phi) over the last `depth` steps: the least-
    squares combination of the recent steps whose residual G(phi) - phi is smallest. The normal equations are
    m x m (m <= depth): on the GPU their entries are dot products, and the solve is the CPU's."""

    depth: int
    xs: list = dataclasses.field(default_factory=list)
    fs: list = dataclasses.field(default_factory=list)

    def reset(self):
        self.xs.clear()
        self.fs.clear()

    def step(self, phi, g, work: Work, cells: int, beta: float = 1.0):
        """The next fluence from this one and its image g under the map: phi + beta f less the history's
        least-squares combination (f = g - phi; beta < 1 relaxes the step, as where the map oscillates)."""
        f = g - phi
        self.xs.append(phi)
        self.fs.append(f)
        if len(self.fs) > self.depth + 1:
            self.xs.pop(0)
            self.fs.pop(0)
        m = len(self.fs) - 1
        work.add("mixing", cells, mixing_reads(m))
        step = np.maximum(phi + beta * f, 0.0)
        if m == 0:
            return step
        df = np.stack([self.fs[i + 1] - self.fs[i] for i in range(m)], 1)
        dx = np.stack([self.xs[i + 1] - self.xs[i] for i in range(m)], 1)
        with np.errstate(all="ignore"):
            gram = df.T @ df
            gram += ANDERSON_REGULARISATION * np.trace(gram) / m * np.eye(m)
            try:
                mixed = phi + beta * f - (dx + beta * df) @ np.linalg.solve(gram, df.T @ f)
            except np.linalg.LinAlgError:
                mixed = None
        if mixed is None or not np.isfinite(mixed).all():  # a singular or overflowing combination: the plain step
            self.reset()
            return step
        return np.maximum(mixed, 0.0)


# The multigrid loop's stall test: its last STALL_REFRESHES refreshes do not improve on the best residual before
# them by STALL_PROGRESS. A window of five, the sweeps', fired on a transient: at albedo 1 the GPU's wide layer of
# tests/test_multigrid_gl.py rose from 0.52 to 5.6 and back below 0.52 in six refreshes, and damped from there it
# took 128 refreshes against 52 undamped. Without the margin a flip whose low value drifts down by a rounding each
# period would never be stalled; a loop that gains less than 2% in ten refreshes needs over a thousand for a factor
# of ten, past any budget (the deck 708 cells wide gains at least 10.6% in every ten, docs/design.md §14.5)
STALL_REFRESHES, STALL_PROGRESS = 10, 0.02


def stalled(residuals: list) -> bool:
    """The multigrid loop's stall test: none of the last STALL_REFRESHES refreshes has a residual below
    (1 - STALL_PROGRESS) times the smallest before them (a fixed point that flips between two states, or stands
    still, makes no new best). Not the sweeps' test (`dm.stalled`), which asks the window maxima to fall by a tenth
    every five refreshes: the tail of the stratus deck 708 cells wide falls by about 2% a refresh, and unevenly
    (Anderson's mixing), so on the GPU that test called it stalled at refresh 41, and the damping it switched on
    threw the loop between 1.7e-3 and 7.4e-3; with this test the loop converges (docs/design.md §14.5). From then
    on the cycles use the geometric mean of the last D and the limiter's, as the sweeps do. With Anderson's mixing
    no setting measured here stalls (the tests force it)."""
    w = STALL_REFRESHES
    return len(residuals) >= 2 * w and min(residuals[-w:]) > (1.0 - STALL_PROGRESS) * min(residuals[:-w])


@dataclasses.dataclass
class _LevelResult:
    phi: np.ndarray
    d: np.ndarray
    refreshes: int
    cycles: int
    residual: float
    damped: bool
    hierarchy: Hierarchy | None


def _lagged(problem: dm.Problem, phi, limiter, sigma_floor, tol, max_refreshes, work: Work, history=None,
            budget: float = math.inf, coarse: Hierarchy | None = None) -> _LevelResult:
    """The lagged limiter loop with one V(0,1) cycle per refresh and Anderson mixing of phi, stopped at the first
    refresh whose residual at the D it refreshed to is below `tol` (the sweeps' test), or at the refresh cap or
    the work budget (checked at each refresh: a solve may pass its budget by one refresh's work). `coarse`: the
    coarse levels of the frame before's solve on this grid, which stand in for the first build (the next is
    REBUILD_EVERY refreshes later, as after any build)."""
    cells = phi.size
    mixing, residuals, d, damped, cycles = _Anderson(ANDERSON_DEPTH), [], None, False, 0
    carried = coarse is not None and coarse.levels[0].shape == tuple(phi.shape)
    if carried:  # a copy: the fine level is this loop's own, the frame before's solution keeps its levels
        coarse = copy.copy(coarse)
        coarse.levels = list(coarse.levels)
    refreshes, residual, own, hierarchy, beta = 0, math.inf, None, coarse if carried else None, 1.0
    built = None  # the levels this loop built last: the only ones it hands on (carried ones would go stale)
    while True:
        own = dm.diffusion_coefficient(phi, problem.sigma_tr, problem.cell, limiter, sigma_floor, problem.d_max)
        work.add("coefficient", cells)
        refreshes += 1
        work.add("residual", cells)
        a, b = dm.operator(problem, own), dm.right_hand_side(problem, own).ravel()
        r = b - a @ phi.ravel()  # the stopping test's, and the cycle's first residual where D is the limiter's
        residual = dm.residual_norm(problem, r) if np.any(problem.source > 0) else 0.0
        residuals.append(residual)
        if history is not None:
            history.append((work.total, residual))
        if residual < tol or refreshes >= max_refreshes or work.total >= budget or not math.isfinite(residual):
            return _LevelResult(phi, own, refreshes, cycles, residual, damped, built)
        if len(residuals) > 1 and residual > GROWTH * residuals[-2] and beta > BETA_MIN:
            # the last step made the residual grow: the map oscillates (C-hg's does, from every start, where the
            # first moment leaves much of the grid near 0 and the limiter's D with it); halve the steps
            beta = max(beta / 2, BETA_MIN)
            mixing.reset()
        if not damped and stalled(residuals):
            damped = True
            mixing.reset()  # the damped map is another map: its history starts afresh
        d = np.sqrt(d) * np.sqrt(own) if damped else own  # (the sweeps take their face weights from D as they go)
        if damped:  # the cycle's D is not the one the stopping test measured at
            a, b = dm.operator(problem, d), dm.right_hand_side(problem, d).ravel()
        if hierarchy is None or ((refreshes - 1) % REBUILD_EVERY == 0 and not (carried and refreshes == 1)):
            hierarchy = built = Hierarchy(a, phi.shape, work, problem.cell)
        else:  # the coarse levels of an older D: only a preconditioner of the fine correction
            hierarchy.levels[0] = Level(a, phi.shape, 2, projected=True)
        if damped:
            r = hierarchy.levels[0].residual(phi.ravel(), b, work)
        x = hierarchy.vcycle(phi.ravel(), b, work, residual=r)
        cycles += 1
        g = np.maximum(x, 0.0)  # the projection onto phi >= 0, as the sweeps'
        phi = mixing.step(phi.ravel(), g, work, cells, beta).reshape(phi.shape)


def solve_multigrid(problem: dm.Problem, limiter: str = "milne", sigma_floor: float = 0.0, tol: float = 1e-4,
                    max_work: float = 4000.0, nested: bool = True, initial: np.ndarray | None = None,
                    history: list | None = None, coarse: Hierarchy | None = None) -> dm.Solution:
    """The lagged fixed point by multigrid: with `nested` (and no `initial`), the problem on coarser cells first,
    each level's fluence prolonged as the next one's start; then the fine level's loop (`_lagged`) to `tol`, within
    `max_work` fine-grid sweep equivalents in all (the sweeps' `max_sweeps` counts sweeps alone, without each
    refresh's two passes: the same budget is a little larger for them). `history` gets
    (work so far, relative residual) at each fine refresh. `coarse`, with `initial`: the frame before's last coarse
    levels (its solution's `levels`), where its grid is this one, for the fine loop's first cycles. The solution's
    `iterations` are the fine level's V-cycles, its `sweep_equivalents` the whole solve's work and its `levels` the
    fine loop's last coarse levels."""
    from threadpoolctl import threadpool_limits

    work = Work(problem.sigma_t.size)
    with threadpool_limits(limits=1, user_api="blas"):
        if initial is not None:
            phi = np.maximum(np.asarray(initial, np.float64), 0.0)
        elif nested:
            chain = [problem]
            for _ in range(nested_levels(problem.sigma_t.shape, problem.cell)):
                chain.append(coarser_problem(chain[-1]))
            phi = np.zeros_like(chain[-1].sigma_t)
            for level in range(len(chain) - 1, 0, -1):  # a coarse level's passes count at its own cells
                coarse = _lagged(chain[level], phi, limiter, sigma_floor, tol * NESTED_TOLERANCE, NESTED_REFRESHES,
                                 work, budget=max_work)
                # a coarse problem whose own fixed point is far from solved is no start (C-hg's coarse levels, a
                # right-hand side negative over much of the grid, are not solved even by the reference)
                start = coarse.phi if coarse.residual < NESTED_USABLE else np.zeros_like(coarse.phi)
                phi = prolong_fluence(start, chain[level - 1].sigma_t.shape)
                work.add("transfer", phi.size, 8.0)
            work.passes = {f"nested {k}": v for k, v in work.passes.items()}
        else:
            phi = np.zeros_like(problem.sigma_t)
        result = _lagged(problem, phi, limiter, sigma_floor, tol, math.inf, work, history, budget=max_work,
                         coarse=coarse if initial is not None else None)
    return dm.Solution(result.phi, result.d, result.refreshes, result.cycles, result.residual,
                       result.residual < tol, result.damped, sweep_equivalents=work.total, work=dict(work.passes),
                       levels=result.hierarchy)
