"""The GPU solve of multiple scattering by grid diffusion (docs/design.md §14) for every GL method: the compute
passes of `shaders/diffusion.comp` (medium, coefficient, sweep, residual, the flux where the phase is
anisotropic, and the damping of a stalled fixed point: `diffusion.stalled`) on the grid
of `methods/diffusion.py` (whose numpy solver is their reference), and the fluence (and flux) textures that
the view shaders' `diffusion_term` reads at each sample.

The solve runs once per sun direction and volume, in set-up, timed apart from the frames (`diffusion_ms`), like
a cached shadow volume, by one of two solvers (`diffusion_solver`): multigrid (methods/multigrid_gl.py) or the
baseline's red-black over-relaxation, the limiter's D refreshed every `diffusion_refresh` sweeps. Either reads
the residual back at each refresh and stops at the tolerance or the work budget; a solve that ends on the budget
says so in the row (`diffusion_converged` false, with its residual), and every row has the work in fine-grid
sweep equivalents (`diffusion_sweep_equivalents`: methods/multigrid.py's unit)."""

from __future__ import annotations

import math

import numpy as np

from . import diffusion as dm
from . import gl

DIFFUSION_UNIT = 7  # texture unit of the fluence in the view passes (units 0-5 are the methods' own)
FLUX_UNITS = (8, 9, 10)  # the flux's x, y, z components (anisotropic phase: the view's P1 term)
TEXTURES = ("diffusion_medium", "diffusion_fluence", "diffusion_coefficient", "diffusion_residual",
            "diffusion_coefficient_lagged")
FLUX_TEXTURES = ("diffusion_flux_x", "diffusion_flux_y", "diffusion_flux_z")
# each texture's image unit in diffusion.comp
_BINDINGS = {"diffusion_medium": 0, "diffusion_fluence": 1, "diffusion_coefficient": 2, "diffusion_residual": 3,
             "diffusion_flux_x": 4, "diffusion_flux_y": 5, "diffusion_flux_z": 6, "diffusion_coefficient_lagged": 7}
_PASSES = ("medium", "coefficient", "sweep", "residual", "flux", "damp")  # diffusion.comp's PASS, by index
_GROUP = 4  # diffusion.comp's local size on every axis


def grid_for(scene, p: dict) -> dm.SolveGrid | None:
    """The solve grid, or None where there is nothing to solve (no sun or an empty volume): the method then
    renders single scattering, which is then exact."""
    if scene.sun is None:
        return None
    return dm.solve_grid(scene, p["diffusion_cell"], p["diffusion_padding"])


def anisotropic(scene) -> bool:
    """Whether the solve carries the first moment S1 and the view its P1 term 3 g F . w (docs/design.md §14.3)."""
    return scene.medium.mean_cosine != 0.0


def texture_names(scene) -> tuple:
    return TEXTURES + (FLUX_TEXTURES if anisotropic(scene) else ())


def planned_textures(scene, grid: dm.SolveGrid | None, solver: str = "sweeps") -> dict:
    if grid is None:
        return {}
    out = {name: (grid.dims, 16) for name in texture_names(scene)}
    if solver == "multigrid":
        from .multigrid_gl import planned_buffers

        out.update(planned_buffers(grid.dims, grid.cell))
    return out


class DiffusionSolve:
    """The solve of one render: its textures, programs and statistics (`method` is a GLMethod after
    `setup_gl`, which owns and accounts every object made here)."""

    def __init__(self, method, grid: dm.SolveGrid, start: tuple | None = None, before: tuple | None = None,
                 levels: bool = False):
        """`start`: (grid, fluence [x, y, z, rgb]) of the frame before (a sequence's: `Diffusion.setup`), the solve's
        start, resampled onto this grid; `before`: the same of the frame before that, where it converged too: the
        start is then the two's linear extrapolation in time, 2 phi_n - phi_(n-1), clamped at 0; `levels`: the frame
        before's multigrid images end holding its fine grid's coarse levels (`MultigridGL.levels_built`)."""
        self.m, self.grid, p = method, grid, method.p
        self.start, self.before = start, before
        self.warm = start is not None
        self.extrapolated = start is not None and before is not None
        self.stats: dict = {}
        self.fluence: np.ndarray | None = None
        self.flux: np.ndarray | None = None
        self.history: list | None = None
        ctx, dims = method.ctx, grid.dims
        zeros = np.zeros(grid.cells * 4, np.float32).tobytes()
        self.textures = {}
        self.p1 = anisotropic(method.scene)
        for name in texture_names(method.scene):
            tex = method.allocate(name, lambda: ctx.texture3d(dims, 4, data=zeros, dtype="f4"), initial=zeros)
            tex.repeat_x = tex.repeat_y = tex.repeat_z = False
            self.textures[name] = tex
        limiter = p["diffusion_limiter"]
        march = dm.sun_steps(grid, p["diffusion_sun_steps"])
        self.programs = {}
        for i, name in enumerate(_PASSES):
            if name == "flux" and not self.p1:
                continue
            # the source's march toward the sun attenuates by exp whatever the method's `attenuation` (the
            # numpy reference's; linear 1 - tau is a per-slice rule of the view, not the medium)
            prog = method._compile(None, "diffusion.comp",
                                   method.defines(PASS=i, ATTENUATION=0, PHI_FLOOR=repr(dm.PHI_FLOOR)))
            method.set_common_uniforms(prog)
            gl.set_uniforms(prog, u_grid_dims=dims, u_voxel_lo=grid.voxel_lo, u_cell_voxels=grid.k,
                            u_grid_lo=grid.lo, u_cell=grid.cell, u_volume=0,
                            u_sun_steps=march.steps,
                            u_sun_step_length=march.step_length(method.scene.sun.direction) if not march.steps else 0.0,
                            u_free_streaming=dm._FREE_STREAMING_DIVISOR.get(limiter, 0.0),
                            u_sigma_floor=p["diffusion_sigma_floor"], u_d_max=float(np.max(grid.size)),
                            u_mean_cosine=method.scene.medium.mean_cosine,
                            u_omega=dm.sor_factor(dims))
            self.programs[name] = prog
        self.multigrid = None
        if p["diffusion_solver"] == "multigrid":
            from .multigrid_gl import MultigridGL

            # the frame before's coarse levels serve this solve's first cycles where it solved on this grid (its
            # R A P is of a D close to this frame's start): a build less a warm frame (docs/design.md §14.5)
            same = start is not None and levels and _same_grid(start[0], grid)
            self.multigrid = MultigridGL(self, carry_levels=same)

    def owned_objects(self) -> dict:
        """Every GL object of the solve by name: its textures, and the multigrid solve's images and buffer."""
        return {**self.textures, **(self.multigrid.images if self.multigrid is not None else {})}

    def all_programs(self) -> list:
        return [*self.programs.values(), *(self.multigrid.programs.values() if self.multigrid is not None else ())]

    def view_uniforms(self) -> dict:
        out = {"u_diffusion": DIFFUSION_UNIT, "u_diffusion_lo": self.grid.lo, "u_diffusion_size": self.grid.size}
        if self.p1:
            out.update(zip(("u_diffusion_flux_x", "u_diffusion_flux_y", "u_diffusion_flux_z"), FLUX_UNITS))
        return out

    def bind(self):
        self.textures["diffusion_fluence"].use(DIFFUSION_UNIT)
        if self.p1:
            for name, unit in zip(FLUX_TEXTURES, FLUX_UNITS):
                self.textures[name].use(unit)

    def _run(self, name: str):
        dims = list(self.grid.dims)
        if name == "sweep":  # one colour: every other cell along x (diffusion.comp)
            dims[0] = math.ceil(dims[0] / 2)
        g = [math.ceil(n / _GROUP) for n in dims]
        self.m.dispatch(self.programs[name], *g)
        self.m.ctx.memory_barrier()

    def _read(self, name: str) -> np.ndarray:
        """A texture as an [x, y, z, 4] float array (GL stores x fastest)."""
        nx, ny, nz = self.grid.dims
        raw = np.frombuffer(self.textures[name].read(), np.float32).reshape(nz, ny, nx, 4)
        return raw.transpose(2, 1, 0, 3)

    def solve(self):
        p = self.m.p
        self.m.volume.use(0)
        for name in texture_names(self.m.scene):
            self.textures[name].bind_to_image(_BINDINGS[name], read=True, write=True)
        self._run("medium")
        if self.start is not None:  # timed with the solve: what a warm start costs besides its cycles
            phi = _resampled(*self.start, self.grid)
            if self.before is not None:
                phi = np.maximum(2.0 * phi - _resampled(*self.before, self.grid), 0.0)
            out = np.zeros(self.grid.dims + (4,), np.float32)
            out[..., :3] = phi
            self.textures["diffusion_fluence"].write(np.ascontiguousarray(out.transpose(2, 1, 0, 3)).tobytes())
        if self.multigrid is not None:
            result = self.multigrid.solve(p["diffusion_tolerance"], p["diffusion_max_sweeps"], initial=self.warm)
            self.history = result["history"]  # (work, residual) at each fine refresh, for tests and reports
            # the fine level's red-black sweeps: one a cycle (a grid too small to coarsen: COARSEST_SWEEPS)
            self._finish(result["residual"], result["refreshes"], result["damped"], sweeps=result["fine_sweeps"],
                         cycles=result["cycles"], sweep_equivalents=result["sweep_equivalents"],
                         builds=result["fine_builds"])
            return self.fluence
        source = self._read("diffusion_medium")[..., 1:]
        source_norm = np.linalg.norm(source.reshape(-1, 3), axis=0)
        lit = source_norm > 0
        sweeps = refreshes = 0
        residual, damped, residuals = 0.0, False, []
        while True:
            self._run("coefficient")
            refreshes += 1
            if not lit.any():
                break
            self._run("residual")  # at the limiter's own D of this phi: the measure of the fixed point
            r = self._read("diffusion_residual")[..., :3].reshape(-1, 3)
            residual = float(np.max(np.linalg.norm(r, axis=0)[lit] / source_norm[lit]))
            residuals.append(residual)
            done = residual < p["diffusion_tolerance"] or sweeps >= p["diffusion_max_sweeps"]
            if done or not math.isfinite(residual):
                break
            damped = damped or dm.stalled(residuals)
            if damped:
                self._run("damp")
            sweep = self.programs["sweep"]
            for _ in range(min(p["diffusion_refresh"], p["diffusion_max_sweeps"] - sweeps)):
                for colour in (0, 1):
                    sweep["u_colour"].value = colour
                    self._run("sweep")
                sweeps += 1
        # methods/multigrid.py's unit: the sweeps and each refresh's D and residual passes (dm.solve_sweeps's count)
        self._finish(residual, refreshes, damped, sweeps=sweeps, cycles=0, sweep_equivalents=sweeps + 2 * refreshes,
                     builds=0)
        return self.fluence

    def _finish(self, residual: float, refreshes: int, damped: bool, **counts):
        p = self.m.p
        self.flux = None
        if self.p1:
            for name in texture_names(self.m.scene):  # the multigrid passes bind other images to these units
                self.textures[name].bind_to_image(_BINDINGS[name], read=True, write=True)
            self._run("flux")
            # [x, y, z, channel, axis], for tests and reports
            self.flux = np.stack([self._read(name)[..., :3] for name in FLUX_TEXTURES], axis=-1)
        self.fluence = fluence = self._read("diffusion_fluence")[..., :3]  # [x, y, z, rgb], for tests and reports
        # GLSL's max(NaN, 0) may give 0: a NaN in a sweep shows in the residual, not in the fluence
        finite = bool(math.isfinite(residual) and np.isfinite(fluence).all()
                      and (self.flux is None or np.isfinite(self.flux).all()))
        self.stats = {"diffusion_grid": "x".join(map(str, self.grid.dims)), "diffusion_solver": p["diffusion_solver"],
                      "diffusion_warm": self.warm, "diffusion_extrapolated": self.extrapolated,
                      "diffusion_levels_carried": self.multigrid is not None and self.multigrid.levels_carried,
                      "diffusion_sweeps": counts["sweeps"], "diffusion_cycles": counts["cycles"],
                      # the fine loop's R A P builds (the nested problems' not counted): a carried frame's one fewer
                      "diffusion_builds": counts["builds"],
                      "diffusion_sweep_equivalents": float(counts["sweep_equivalents"]),
                      "diffusion_refreshes": refreshes, "diffusion_residual": residual, "diffusion_damped": damped,
                      "diffusion_converged": bool(residual < p["diffusion_tolerance"]),
                      "diffusion_min_fluence": float(fluence.min()), "diffusion_max_fluence": float(fluence.max()),
                      "diffusion_finite": finite}
        if self.flux is not None:  # the largest |F| of any cell and channel (the P1 term's bound)
            self.stats["diffusion_max_flux"] = float(np.linalg.norm(self.flux, axis=-1).max())


def _same_grid(a: dm.SolveGrid, b: dm.SolveGrid) -> bool:
    return (a.voxel_lo, a.dims, a.k) == (b.voxel_lo, b.dims, b.k) and np.array_equal(a.lo, b.lo) \
        and np.array_equal(a.cell, b.cell)


def _resampled(grid: dm.SolveGrid, phi: np.ndarray, onto: dm.SolveGrid) -> np.ndarray:
    """A fluence [x, y, z, rgb] on `grid` at the cell centres of `onto`, trilinear (clamped to the edge cells: what
    lies beyond the old grid is vacuum padding), at least 0. On the same grid, the fluence itself (as trilinear
    interpolation at the centres would give it), without the interpolation's cost."""
    from .diffusion_tools import fluence_at

    if _same_grid(grid, onto):
        return np.maximum(np.asarray(phi, np.float64), 0.0)
    axes = [onto.lo[a] + (np.arange(n) + 0.5) * onto.cell[a] for a, n in enumerate(onto.dims)]
    centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    return np.maximum(fluence_at(grid, np.asarray(phi, np.float64), centres), 0.0)


# The fluence is a function of the sun, the density and the medium: a frame that changes none keeps the solve.
CACHES = {"diffusion": ("sun", "volume", "medium")}
# What a result row holds of the solve under its own names (the rest of its stats are stat_NAME columns)
COLUMNS = ("diffusion_sweeps", "diffusion_sweep_equivalents", "diffusion_cycles", "diffusion_refreshes",
           "diffusion_warm", "diffusion_residual", "diffusion_converged", "diffusion_damped", "diffusion_bytes",
           "diffusion_ms")


class Diffusion:
    """scattering = diffusion's part of a GL render, called by `GLMethod` through the light model's component
    hooks (planned textures, defines, uniforms, set-up, frame binding, caches, stats, timings, row columns and
    problems): the solve runs once in set-up (a static sun and volume), timed as diffusion_ms (docs/design.md
    §14). Without a sun or medium there is nothing to solve: single scattering is exact. Every GL render has
    one, `active` where scattering = diffusion, so that its row columns and defines are the same in every row."""

    caches = CACHES

    def __init__(self, method, active: bool):
        self.m, self.active = method, active
        self.solve: DiffusionSolve | None = None
        self.held = False  # this frame kept the frame before's solve (nothing it depends on changed)
        self.ms: float | None = None

    def grid(self):
        return grid_for(self.m.scene, self.m.p) if self.active else None

    def planned_textures(self) -> dict:
        grid = self.grid()  # None where inactive: a GL method without the light model's parameters has no solver
        return {} if grid is None else planned_textures(self.m.scene, grid, self.m.p["diffusion_solver"])

    def defines(self) -> dict:
        return {"DIFFUSION": self.solve is not None, "DIFFUSION_P1": self.solve is not None and self.solve.p1}

    def uniforms(self) -> dict:
        return self.solve.view_uniforms() if self.solve is not None else {}

    def built(self, name: str) -> bool:
        return name == "diffusion" and self.solve is not None

    def keep(self, valid) -> dict:
        """What an update hands the next set-up: the solve, where nothing it depends on changed; else, from a
        converged solve, its grid, for a warm start from its fluence (`setup`)."""
        if self.solve is None:
            return {}
        if "diffusion" in valid:
            return {"diffusion": self.solve}
        st = self.solve.stats
        converged = st["diffusion_converged"] and st["diffusion_finite"]
        if not converged:
            return {}
        # a frame that held the solve broke the steady motion an extrapolation assumes: the next starts from it alone
        before = self.solve.start if self.m.p["diffusion_extrapolate"] and not self.held else None
        levels = self.solve.multigrid is not None and self.solve.multigrid.levels_built
        return {"diffusion_start": (self.solve.grid, self.solve.fluence), "diffusion_before": before,
                "diffusion_levels": levels}

    def unchanged(self) -> None:
        """A frame whose scene did not change: it solves nothing, and reports no solve time."""
        self.ms, self.held = None, True

    def setup(self) -> None:
        from cloudbench.errors import CloudbenchError

        m = self.m
        grid = self.grid()
        if grid is None:
            return
        kept = m.carried.get("kept", {}).get("diffusion")
        if kept is not None:  # an update that left the sun, density and medium as they were: the same fluence
            self.solve, self.held = kept, True
            kept.m = m
            for name, tex in kept.owned_objects().items():
                m.adopt(name, tex)
            m.adopt_programs(kept.all_programs())
            return
        # a sequence frame whose sun, density or medium changed: from the last frame's fluence where that solve
        # converged, resampled onto this frame's grid (an evolving cloud's occupied box, and the grid with it, moves)
        self.held = False
        start = m.carried.get("kept", {}).get("diffusion_start") if m.p["diffusion_warm_start"] else None
        before = m.carried.get("kept", {}).get("diffusion_before") if start is not None else None
        levels = start is not None and m.carried.get("kept", {}).get("diffusion_levels", False)
        solve = DiffusionSolve(m, grid, start, before, levels)
        self.ms = m.timed_build(solve.solve)
        self.solve = solve  # after the solve's own programs compiled: they do not read the fluence
        st = solve.stats
        if not st["diffusion_finite"]:  # the sweeps project onto phi >= 0: a negative fluence cannot come out
            raise CloudbenchError(f"method {m.name}: the diffusion solve is not finite (residual "
                                  f"{st['diffusion_residual']:g}, fluence in [{st['diffusion_min_fluence']:g}, "
                                  f"{st['diffusion_max_fluence']:g}], or its flux)")

    def bind(self) -> None:
        if self.solve is not None:
            self.solve.bind()

    def stats(self) -> dict:
        if self.solve is None:
            return {}
        return {**self.solve.stats, "diffusion_bytes": sum(self.m.memory.get(n, 0) for n in self.solve.owned_objects())}

    def timings(self) -> dict:
        return {"diffusion_ms": self.ms}

    def columns(self) -> tuple:
        return COLUMNS

    def problems(self) -> list[str]:
        """A solve that stopped on its sweep budget, not at its tolerance, is not the multiple scattering the image
        claims (its fluence is short of the fixed point by the residual)."""
        st = self.solve.stats if self.solve is not None else {}
        if not st or st["diffusion_converged"]:
            return []
        p = self.m.p
        damped = ", damped" if st["diffusion_damped"] else ""
        if st["diffusion_solver"] == "multigrid":
            spent = (f"{st['diffusion_sweep_equivalents']:.0f} sweep equivalents ({st['diffusion_cycles']} V-cycles "
                     f"on the fine grid)")
        else:
            spent = f"{st['diffusion_sweeps']} sweeps"
        return [f"diffusion solve not converged: residual {st['diffusion_residual']:.3g} after {spent}{damped} "
                f"(diffusion_solver {p['diffusion_solver']}, diffusion_tolerance {p['diffusion_tolerance']:g}, "
                f"diffusion_max_sweeps {p['diffusion_max_sweeps']})"]
