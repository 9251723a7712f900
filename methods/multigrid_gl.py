"""The multigrid solve on the GPU (docs/design.md §14.5): methods/multigrid.py's algorithm, pass for pass, as the
compute passes of `shaders/diffusion.comp` (STENCIL_FINE to MIX), for `diffusion_solver = multigrid`.

The fine level is the solve's own images (medium, fluence, D, residual: methods/diffusion_gl.py), its sweeps the
red-black sweep at omega = 1; every coarser level is images too (a 27-point stencil, x, b, r). Between refreshes of
D nothing leaves the GPU but two readbacks: the residual image (the stopping test's, as the sweeps read it: 16
bytes a cell) and the runs' sums of Anderson's dot products, whose 2 x 2 least-squares problem the CPU solves,
per channel.
The nested problems (the same problem on cells 2 and 4 times as large) have images of their own; their medium
is the finer one's means and their fluence, prolonged, the finer one's start, both moved through the CPU once
per level (set-up work of a few small grids, timed with the solve).

The three channels are solved together. Where they differ (a coloured albedo), the GPU decides the steps'
halving, the damping and whether a nested level's fluence is a usable start once, on the worst channel's
residual, as the sweeps decide theirs, and a singular mixing problem in one channel makes the plain step in all
three; the numpy reference solves each distinct albedo apart. A channel with no source is left out of the
mixing (its steps are 0)."""

from __future__ import annotations

import math

import numpy as np

from . import multigrid as mg

# diffusion.comp's PASS of each multigrid pass
PASSES = {"stencil_fine": 6, "stencil": 7, "restrict_fine": 8, "restrict": 9, "smooth": 10, "residual_level": 11,
          "prolong": 12, "prolong_fine": 13, "coarsest": 14, "save": 15, "mixing_dots": 16, "mix": 17,
          "smooth_small": 18, "zero_level": 19}
# a level of at most this many cells is smoothed in one workgroup, a barrier between colours, instead of a dispatch
# a colour, whose overhead is most of a small level's sweep; a larger level's work is then one core's (llvmpipe
# runs a workgroup on one): cumulus's solve was no faster at 4096 than at 512 (measured, not kept)
SMALL_LEVEL = 512
_GROUP = 4  # diffusion.comp's local size on every axis
_MIXING_TERMS = 5  # diffusion.comp's: dF0.dF0, dF0.dF1, dF1.dF1, dF0.f, dF1.f
MAX_PARTIALS = 65536
_PARTIALS = 8  # the workgroups' sums: diffusion.comp's buffer binding
# Each pass's images (diffusion.comp declares the same, each at its unit): a grid's own (medium, fluence, D,
# residual, the lagged D), level k's and k + 1's, Anderson's steps
UNITS = {"medium": 0, "fluence": 1, "coefficient": 2, "residual": 3, "coefficient_lagged": 7,
         "level_stencil": 4, "level_x": 5, "level_b": 6, "level_r": 7,
         "coarser_stencil": 5, "coarser_b": 6, "coarser_x": 4, "history0": 3, "history1": 4, "history2": 5}
_GRID = ("medium", "fluence", "coefficient", "residual", "coefficient_lagged")
_SMOOTHING = ("level_stencil", "level_x", "level_b")
_HISTORY = ("fluence", "history0", "history1", "history2")
ROLES = {"coefficient": _GRID, "residual": _GRID, "sweep": _GRID, "damp": _GRID,
         "stencil_fine": ("medium", "fluence", "coefficient", "coarser_stencil"),
         "stencil": ("level_stencil", "coarser_stencil"), "restrict_fine": ("residual", "coarser_b"),
         "restrict": ("level_r", "coarser_b"), "smooth": _SMOOTHING, "coarsest": _SMOOTHING,
         "smooth_small": _SMOOTHING, "residual_level": _SMOOTHING + ("level_r",), "zero_level": ("level_x",),
         "prolong": ("level_x", "coarser_x"), "prolong_fine": ("fluence", "coarser_x"), "save": _HISTORY,
         "mixing_dots": _HISTORY, "mix": _HISTORY}
_NESTED_IMAGES = _GRID


hierarchy = mg.level_shapes  # the levels' dims, the fine grid first (of the fine grid's dims and cell)
nested_count = mg.nested_levels  # the coarser problems nested iteration solves first


def _groups(dims) -> list[int]:
    return [math.ceil(n / _GROUP) for n in dims]


def mixing_run(dims) -> int:
    """Cells along x one invocation of MIXING_DOTS sums: 8, or more where that keeps the runs to about
    MAX_PARTIALS (80 bytes each read back a refresh; the dispatch's padding to workgroups of 4^3 adds some)."""
    return max(8, math.ceil(math.prod(dims) / MAX_PARTIALS))


def _mixing_groups(dims) -> list[int]:
    return _groups((math.ceil(dims[0] / mixing_run(dims)), dims[1], dims[2]))


def _mixing_invocations(dims) -> int:
    return math.prod(_mixing_groups(dims)) * _GROUP**3


def planned_buffers(dims, cell) -> dict:
    """Every image and buffer the multigrid solve adds to the sweeps' textures: name -> (dims, bytes per element)
    (methods/gl_method.py's plan; one dimension a buffer). Level k's stencil is 3 times its dims on each axis (27
    entries a cell), a history image twice the fine grid's width (x and f)."""
    levels, (nx, ny, nz) = hierarchy(dims, cell), dims
    out = {}
    for k, shape in enumerate(levels[1:], 1):
        out[f"multigrid_{k}_stencil"] = (tuple(3 * n for n in shape), 16)
        for name in ("x", "b", "r"):
            out[f"multigrid_{k}_{name}"] = (shape, 16)
    for i in range(mg.ANDERSON_DEPTH + 1):
        out[f"multigrid_history{i}"] = ((2 * nx, ny, nz), 16)
    out["multigrid_partials"] = ((_MIXING_TERMS * _mixing_invocations(dims),), 16)
    for p in range(1, nested_count(dims, cell) + 1):
        for name in _NESTED_IMAGES:
            out[f"multigrid_nested_{p}_{name}"] = (levels[p], 16)
    return out


class _Grid:
    """One problem's fine-level images, dims and cell: the scene's grid, or a nested coarser one (`level`: its
    index in the fine grid's hierarchy, whose buffers below it it uses)."""

    def __init__(self, dims, cell, textures: dict, level: int):
        self.dims, self.cell, self.textures, self.level = tuple(dims), np.asarray(cell, float), textures, level
        self.cells = math.prod(self.dims)
        self.d_max = float(np.max(self.cell * np.asarray(self.dims)))  # dm.Problem.d_max
        self.source_norm = self.lit = None

    def read(self, name: str) -> np.ndarray:
        nx, ny, nz = self.dims
        raw = np.frombuffer(self.textures[name].read(), np.float32).reshape(nz, ny, nx, 4)
        return raw.transpose(2, 1, 0, 3)

    def write(self, name: str, field: np.ndarray) -> None:
        """An [x, y, z, 4] array into an image (GL stores x fastest)."""
        self.textures[name].write(np.ascontiguousarray(field.transpose(2, 1, 0, 3), np.float32).tobytes())

    def medium_read(self) -> None:
        source = self.read("medium")[..., 1:]
        self.source_norm = np.linalg.norm(source.reshape(-1, 3), axis=0)
        self.lit = self.source_norm > 0


class MultigridGL:
    """The images, programs and loop of one render's multigrid solve (`solve`: a DiffusionSolve, whose textures
    are the fine level)."""

    def __init__(self, solve, carry_levels: bool = False):
        """`carry_levels`: a warm start on the frame before's grid, whose coarse levels (its last R A P) this solve's
        first cycles take where an update kept their images (`levels_carried`), instead of a build."""
        self.s, m = solve, solve.m
        ctx, dims = m.ctx, solve.grid.dims
        self.levels = hierarchy(dims, solve.grid.cell)
        self.images = {}
        planned = planned_buffers(dims, solve.grid.cell)
        stencils = [f"multigrid_{k}_stencil" for k in range(1, len(self.levels))]
        kept = m.carried.get("resources", {})
        self.levels_carried = bool(carry_levels and stencils and all(name in kept for name in stencils))
        for name, (shape, size) in planned.items():
            n = math.prod(shape) * size
            if len(shape) == 1:
                self.images[name] = m.allocate(name, lambda n=n: ctx.buffer(reserve=n))
                continue
            zeros = np.zeros(n // 4, np.float32).tobytes()
            initial = None if self.levels_carried and name in stencils else zeros  # None: the frame before's
            tex = m.allocate(name, lambda s=shape, z=zeros: ctx.texture3d(s, 4, data=z, dtype="f4"), initial=initial)
            tex.repeat_x = tex.repeat_y = tex.repeat_z = False
            self.images[name] = tex
        self.programs = {}
        for name, index in PASSES.items():
            prog = m._compile(None, "diffusion.comp", m.defines(PASS=index, ATTENUATION=0,
                                                                COARSEST_SWEEPS=mg.COARSEST_SWEEPS))
            m.set_common_uniforms(prog)
            self.programs[name] = prog
        fine = {name: solve.textures[f"diffusion_{name}"] for name in _NESTED_IMAGES}
        self.fine = _Grid(dims, solve.grid.cell, fine, 0)
        self.fine_sweeps = self.fine_builds = 0

    @property
    def levels_built(self) -> bool:
        """Whether the level images end as coarse levels this solve's fine loop built, the only ones it hands on: a
        fine loop that converged before building leaves the nested problems' there, or (carried) levels of an
        older frame, which along a chain of such frames would go stale (docs/probes/multigrid_warm_levels.py)."""
        return self.fine_builds > 0

    # ------------------------------------------------------------------------ passes

    def _run(self, name: str, dims, groups=None, grid: _Grid | None = None, level: int | None = None,
             steps: list | None = None, **uniforms):
        """One dispatch of a solve pass (diffusion_gl's programs for the fine level's, this solve's for the rest)
        over `dims` cells (or `groups`), its images bound first: a grid's own, level k's and k + 1's (`level`; a
        grid's passes take its coarser level), Anderson's `steps`."""
        from . import gl

        for role in ROLES[name]:
            if role in _GRID:
                tex = grid.textures[role]
            elif role.startswith("level_"):
                tex = self.images[f"multigrid_{level}_{role[6:]}"]
            elif role.startswith("coarser_"):
                tex = self.images[f"multigrid_{level + 1}_{role[8:]}"]
            else:
                i = int(role[-1])
                if i >= len(steps):
                    continue
                tex = self.images[steps[i]]
            tex.bind_to_image(UNITS[role], read=True, write=True)
        prog = self.programs.get(name) or self.s.programs[name]
        gl.set_uniforms(prog, **uniforms)
        self.s.m.dispatch(prog, *(groups or _groups(dims)))
        self.s.m.ctx.memory_barrier()

    def _fine(self, name: str, grid: _Grid, **extra):
        """A pass over a grid's cells, with its images and uniforms."""
        level = grid.level
        coarser = self.levels[level + 1] if level + 1 < len(self.levels) else grid.dims
        self._run(name, grid.dims, grid=grid, level=level, u_grid_dims=grid.dims, u_cell=grid.cell,
                  u_d_max=grid.d_max, u_level_dims=grid.dims, u_coarser_dims=coarser,
                  u_history_width=self.fine.dims[0], **extra)

    def _level(self, name: str, k: int, dims=None, groups=None, **extra):
        """A pass over level k's cells (or `dims`: level k + 1's for a restriction or R A P)."""
        coarser = self.levels[k + 1] if k + 1 < len(self.levels) else self.levels[k]
        self._run(name, dims or self.levels[k], groups, level=k, u_level_dims=self.levels[k], u_coarser_dims=coarser,
                  **extra)

    def _residual(self, grid: _Grid) -> float:
        """The stopping test's measure, as the sweeps': the worst lit channel's |r| / |S0|."""
        r = grid.read("residual")[..., :3].reshape(-1, 3)
        lit = grid.lit
        return float(np.max(np.linalg.norm(r, axis=0)[lit] / grid.source_norm[lit]))

    def _build(self, grid: _Grid, work: mg.Work):
        """R A P down the hierarchy from the fine level's current D (multigrid.Hierarchy)."""
        top = grid.level
        for k in range(top, len(self.levels) - 1):
            cells = math.prod(self.levels[k + 1])
            if k == top:
                self._run("stencil_fine", self.levels[k + 1], grid=grid, level=k, u_grid_dims=grid.dims,
                          u_cell=grid.cell, u_level_dims=grid.dims, u_coarser_dims=self.levels[k + 1])
                work.add("coarse operator", cells, 8.0 * 7.0 + 27.0)
            else:
                self._level("stencil", k, dims=self.levels[k + 1])
                work.add("coarse operator", cells, 8.0 * 27.0 + 27.0)

    def _vcycle(self, k: int, work: mg.Work):
        """multigrid.Hierarchy.vcycle on level k >= 1, from x = 0."""
        cells = math.prod(self.levels[k])
        if k == len(self.levels) - 1:
            self._level("coarsest", k, groups=(1, 1, 1))
            work.add("sweep", cells, 27.0, mg.COARSEST_SWEEPS)
            return
        self._smooth(k, mg.PRE_SWEEPS, work, from_zero=True)
        self._level("residual_level", k)
        work.add("residual", cells, 27.0)
        self._level("restrict", k, dims=self.levels[k + 1])
        work.add("transfer", cells, 1.0)
        self._vcycle(k + 1, work)
        self._level("prolong", k)
        work.add("transfer", cells, 8.0)
        self._smooth(k, mg.POST_SWEEPS, work)

    def _smooth(self, k: int, sweeps: int, work: mg.Work, from_zero: bool = False):
        work.add("sweep", math.prod(self.levels[k]), 27.0, sweeps)
        if math.prod(self.levels[k]) <= SMALL_LEVEL:
            self._level("smooth_small", k, groups=(1, 1, 1), u_sweeps=sweeps, u_from_zero=int(from_zero))
            return
        if from_zero:
            self._level("zero_level", k)
        half = [math.ceil(n / 2) for n in self.levels[k]]
        for _ in range(sweeps):
            for colour in range(8):
                self._level("smooth", k, dims=half, u_colour=colour)

    def _fine_sweep(self, grid: _Grid, work: mg.Work):
        """The fine level's red-black Gauss-Seidel sweep, projected (diffusion.comp's SWEEP at omega = 1)."""
        half = list(grid.dims)
        half[0] = math.ceil(half[0] / 2)
        for colour in (0, 1):
            self._run("sweep", None, groups=_groups(half), grid=grid, u_grid_dims=grid.dims, u_cell=grid.cell,
                      u_colour=colour, u_omega=1.0)
        work.add("sweep", grid.cells, 7.0)
        if grid.level == 0:
            self.fine_sweeps += 1

    # ------------------------------------------------------------------------ the limiter's loop

    def _lagged(self, grid: _Grid, tol: float, max_refreshes: float, work: mg.Work, budget: float,
                history: list | None = None, carried: bool = False) -> dict:
        """multigrid._lagged on the GPU: the same tests, in the same order, on the worst channel's residual
        (`carried`: the level images hold the frame before's coarse levels, which stand in for the first build)."""
        cells = grid.cells
        steps: list = []  # Anderson's history: the steps' images, oldest first
        pool = [f"multigrid_history{i}" for i in range(mg.ANDERSON_DEPTH + 1)]
        residuals, damped, cycles, refreshes, residual, beta = [], False, 0, 0, math.inf, 1.0
        while True:
            self._fine("coefficient", grid)
            work.add("coefficient", cells)
            refreshes += 1
            if not grid.lit.any():
                residual = 0.0
                break
            self._fine("residual", grid)
            work.add("residual", cells)
            residual = self._residual(grid)
            residuals.append(residual)
            if history is not None:
                history.append((work.total, residual))
            if residual < tol or refreshes >= max_refreshes or work.total >= budget or not math.isfinite(residual):
                break
            if len(residuals) > 1 and residual > mg.GROWTH * residuals[-2] and beta > mg.BETA_MIN:
                beta = max(beta / 2, mg.BETA_MIN)
                steps.clear()
            if not damped and mg.stalled(residuals):
                damped = True
                steps.clear()
            if damped:
                self._fine("damp", grid)
                self._fine("residual", grid)
                work.add("residual", cells)
            scheduled = (refreshes - 1) % mg.REBUILD_EVERY == 0 and not (carried and refreshes == 1)
            if scheduled and grid.level + 1 < len(self.levels):
                self._build(grid, work)
                if grid.level == 0:
                    self.fine_builds += 1
            # Anderson's newest step: the fluence before the cycle (the oldest step's image reused once full)
            if len(steps) == mg.ANDERSON_DEPTH + 1:
                steps.pop(0)
            steps.append(next(n for n in pool if n not in steps))
            self._fine("save", grid, steps=steps, u_m=len(steps) - 1)
            if grid.level + 1 == len(self.levels):  # a grid too small to coarsen is its own coarsest level
                for _ in range(mg.COARSEST_SWEEPS):
                    self._fine_sweep(grid, work)
            else:  # the cycle: V(0, 1) from the stopping test's residual
                self._fine("restrict_fine", grid)
                work.add("transfer", cells, 1.0)
                self._vcycle(grid.level + 1, work)
                self._fine("prolong_fine", grid)
                work.add("transfer", cells, 8.0)
                for _ in range(mg.POST_SWEEPS):
                    self._fine_sweep(grid, work)
            cycles += 1
            self._mix(grid, steps, beta, work)
        return {"refreshes": refreshes, "cycles": cycles, "residual": residual, "damped": damped}

    def _mix(self, grid: _Grid, steps: list, beta: float, work: mg.Work):
        """multigrid._Anderson.step: f = g - phi into the newest step's image, the dot products reduced by
        workgroup and summed here in float64, the m x m least-squares problem per channel, the mixed fluence."""
        m = len(steps) - 1
        self.images["multigrid_partials"].bind_to_storage_buffer(_PARTIALS)
        # the fine grid's run length for every grid: a nested grid's sums fit the fine grid's buffer
        run = mixing_run(self.fine.dims)
        groups = _groups((math.ceil(grid.dims[0] / run), grid.dims[1], grid.dims[2]))
        self._run("mixing_dots", None, groups=groups, grid=grid, steps=steps, u_level_dims=grid.dims,
                  u_history_width=self.fine.dims[0], u_m=m, u_run=run)
        gammas = [np.zeros(3), np.zeros(3)]
        if m:
            n = math.prod(groups) * _GROUP**3
            raw = np.frombuffer(self.images["multigrid_partials"].read(size=n * _MIXING_TERMS * 16), np.float32)
            terms = raw.reshape(n, _MIXING_TERMS, 4)[..., :3].astype(np.float64).sum(axis=0)  # [term, channel]
            for c in np.flatnonzero(grid.lit):  # a channel with no source has nothing to mix: gamma 0
                t = terms[:, c]
                gram = np.array([[t[0]]]) if m == 1 else np.array([[t[0], t[1]], [t[1], t[2]]])
                rhs = t[3:3 + m]
                gram = gram + mg.ANDERSON_REGULARISATION * np.trace(gram) / m * np.eye(m)
                try:
                    with np.errstate(all="ignore"):
                        gamma = np.linalg.solve(gram, rhs)
                except np.linalg.LinAlgError:
                    gamma = np.full(m, np.nan)
                if not np.isfinite(gamma).all():  # a singular combination: the plain step, the history afresh
                    gammas = None
                    break
                for i in range(m):
                    gammas[i][c] = gamma[i]
        work.add("mixing", grid.cells, mg.mixing_reads(m))
        if gammas is None:  # this step alone, as step 0: phi + beta f
            self._fine("mix", grid, steps=steps[-1:], u_m=0, u_beta=beta, u_gamma0=np.zeros(3), u_gamma1=np.zeros(3))
            steps.clear()
            return
        self._fine("mix", grid, steps=steps, u_m=m, u_beta=beta, u_gamma0=gammas[0], u_gamma1=gammas[1])

    # ------------------------------------------------------------------------ the solve

    def _nested_grid(self, p: int) -> _Grid:
        cell = np.asarray(self.fine.cell, float).copy()
        for finer, coarser in zip(self.levels[:p], self.levels[1:p + 1]):
            cell *= np.where(mg.axes_between(finer, coarser), 2.0, 1.0)
        textures = {name: self.images[f"multigrid_nested_{p}_{name}"] for name in _NESTED_IMAGES}
        return _Grid(self.levels[p], cell, textures, p)

    def solve(self, tol: float, max_work: float, initial: bool = False) -> dict:
        """The whole solve from the fine grid's medium (already computed): with no `initial` fluence (the image's
        contents taken as the start), the nested problems first (multigrid.solve_multigrid)."""
        work = mg.Work(self.fine.cells)
        # the fine loop's R A P builds: only a solve that built its levels hands them on (`levels_built`)
        self.fine_sweeps = self.fine_builds = 0
        self.fine.medium_read()
        if not initial:
            medium = self.fine.read("medium")
            chain = [self.fine]
            for p in range(1, nested_count(self.fine.dims, self.fine.cell) + 1):
                grid = self._nested_grid(p)
                medium = _restrict_mean(medium, chain[-1].dims, grid.dims)
                grid.write("medium", medium)
                grid.write("fluence", np.zeros(grid.dims + (4,)))
                grid.write("coefficient", np.zeros(grid.dims + (4,)))
                grid.medium_read()
                chain.append(grid)
            for p in range(len(chain) - 1, 0, -1):
                coarse = self._lagged(chain[p], tol * mg.NESTED_TOLERANCE, mg.NESTED_REFRESHES, work, max_work)
                finer = chain[p - 1]
                start = chain[p].read("fluence")
                if not coarse["residual"] < mg.NESTED_USABLE:
                    start = np.zeros_like(start)
                phi = np.zeros(finer.dims + (4,))
                for c in range(3):
                    phi[..., c] = mg.prolong_fluence(start[..., c].astype(np.float64), finer.dims)
                finer.write("fluence", phi)
                work.add("transfer", finer.cells, 8.0)
            work.passes = {f"nested {k}": v for k, v in work.passes.items()}
        history: list = []
        result = self._lagged(self.fine, tol, math.inf, work, max_work, history,
                              carried=initial and self.levels_carried)
        for role in _GRID:  # the flux pass reads the fine grid's images at these units
            self.fine.textures[role].bind_to_image(UNITS[role], read=True, write=True)
        result.update(sweep_equivalents=work.total, work=dict(work.passes), fine_sweeps=self.fine_sweeps,
                      fine_builds=self.fine_builds,
                      history=history)
        return result


def _restrict_mean(medium: np.ndarray, dims, coarse) -> np.ndarray:
    """multigrid.coarser_problem's means of sigma_t and the source, for an [x, y, z, 4] medium on `dims`, onto the
    coarser grid `coarse`."""
    axes = mg.axes_between(dims, coarse)
    agg = mg._transfers(tuple(dims), axes)[1]
    factor = math.prod(2.0 if a else 1.0 for a in axes)
    cshape = tuple(coarse)
    out = np.zeros(cshape + (4,))
    for c in range(4):
        out[..., c] = ((agg.T @ medium[..., c].astype(np.float64).ravel()) / factor).reshape(cshape)
    return out
