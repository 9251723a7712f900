"""What every GL method shares (slice methods and the ray marcher): the GL plumbing. Context, density
texture, eye target, programs, vertex arrays, targets and draws, timer and samples-passed queries, resource
accounting and refusals. The rest lives in one place each: the light model (single scattering, octaves,
Kniss) in `light_model`, the cost accounting (counts, counting and floor frames) in `gl_cost`, the slice
geometry in `slicing` and `shaders/slice.vert`."""

from __future__ import annotations

import math
import time

import numpy as np

from cloudbench.errors import CloudbenchError
from cloudbench.method import Method, Param, Refusal

from . import diffusion_gl, gl
from .gl import (
    PRECISION,
    acquire_context,
    acquire_volume,
    broadcast_uniforms,
    read_rgba,
    renderer,
    texture_bytes,
)
from .gl_cost import CostAccounting
from .light_model import LightModel

# The per-sample rules of docs/design.md §3 and §9, in the order of the shader's INTEGRATION define, and the
# order in 1 / samples each promises (half-space table of §3: riemann and exact_step are off by O(x),
# exact by O(x^2)).
INTEGRATION = ("riemann", "exact_step", "exact", "analytic")
ORDER = {"riemann": 1, "exact_step": 1, "exact": 2, "analytic": 2}

# Parameters every GL method has, whatever its sampling, by name (a method lists the ones it takes).
GL_PARAMS = {p.name: p for p in (
    Param("attenuation", str, "exp", "per-sample transmittance: exp, or linear 1 - sigma dt (explicit Euler)",
          choices=("exp", "linear")),
    Param("precision", int, 32, "bits per channel of eye and shadow buffers", choices=(8, 16, 32)),
    Param("memory_budget_mb", float, 0.0, "refuse a configuration whose buffers exceed this many MiB; 0 = the "
          f"device's default ({gl.SOFTWARE_BUDGET_MB} on llvmpipe, {gl.HARDWARE_BUDGET_MB} elsewhere)", lo=0.0),
)}

SHADOW_VOLUME_CACHE = {"shadow_volume": ("sun", "volume", "medium")}  # the sun's transmittance on a grid


class GLMethod(CostAccounting, Method):
    """Context, volume texture, eye target, programs, queries, accounting and cost for one GL render."""

    warmup_frames = 2
    timed_frames = 7
    offline = False
    refusals = {
        "device_limit": "a texture larger than the device allows (GL_MAX_TEXTURE_SIZE, GL_MAX_3D_TEXTURE_SIZE)",
        "memory_budget": "buffers that together exceed memory_budget_mb",
    }
    # the diffusion solve's fluence (scattering = diffusion) is a function of the sun, the density and the medium;
    # so is a cached shadow or light volume (`SHADOW_VOLUME_CACHE`, the methods with cache_shadow_volume)
    caches = {"diffusion": ("sun", "volume", "medium")}
    has_floor = False  # whether the programs have a FLOOR variant (the slice methods)
    samples_param = ""  # the parameter that sets the samples along a ray (slices, steps)

    def __init__(self, scene, **params):
        super().__init__(scene, **params)
        self.light_model = LightModel(self.name, self.p)
        self.ctx = None  # set up by setup_gl; None again after close
        self.ctx_shared = self.volume_shared = False
        self.owned: list = []  # GL objects this render made and releases; a shared context and volume are not
        self.gpu_ns: list[int] = []  # timer query results, one per frame
        self.cpu_ns: list[int] = []  # per frame: the time to issue its commands, before the finish
        self.samples: list[int] = []  # samples-passed query results, one per frame
        self.programs: dict[str, object] = {}  # key -> the plain program
        self._program_specs: dict[str, tuple] = {}
        self._variants: dict[tuple[str, str], object] = {}  # (key, "count" | "floor" | "floor_count") -> program
        self.variant = "plain"
        self._synced: set[str] = set()  # programs whose variant got the plain one's uniforms in this frame
        self.vaos: dict[int, object] = {}  # id(program) -> its vertex array over the current buffer
        self.counts = self._zero_counts()
        self.cost: dict = {}  # what the counting frame measured (stats)
        self.floor_ms: float | None = None
        self.diffusion: diffusion_gl.DiffusionSolve | None = None  # set up by setup_gl where scattering = diffusion
        self.diffusion_ms: float | None = None
        self.resources: dict[str, object] = {}  # name -> the texture or buffer `allocate` made under it
        self.compiled: dict[tuple, object] = {}  # (vertex, shader, defines) -> a program this render owns
        # `update`'s hand-over to the next set-up: what it keeps (context, density texture, resources whose size
        # the new frame's plan keeps, valid caches); empty for a first set-up
        self.carried: dict = {}
        self.changed: frozenset = frozenset()  # what the last update changed (stats: the frame's row)
        self.upload_ms: float | None = None  # the last update's density upload
        self.updated = False  # a frame of a sequence after its first: its stats say what changed

    @classmethod
    def sampling(cls, n: int) -> dict:
        """The parameters that give `n` samples along a ray (experiments sweep every method by this)."""
        return {cls.samples_param: n}

    @classmethod
    def refined(cls, params: dict, factor: int) -> dict:
        """`params` with every discretisation along a ray `factor` times finer (a convergence check's
        second point)."""
        base = cls.resolve_params(params)
        return {**params, **cls.sampling(factor * base[cls.samples_param])}

    @classmethod
    def diffusion_history(cls, scene, params: dict) -> list[tuple[int, float]]:
        """(sweeps, relative residual) at each refresh of this method's diffusion solve (scattering = diffusion),
        from its CPU mirror (methods/diffusion.py: the same sweeps in float64), for reports' convergence plots;
        [] where there is nothing to solve."""
        from . import diffusion

        p = cls.resolve_params(params)
        grid = diffusion_gl.grid_for(scene, p)
        if grid is None:
            return []
        problem = diffusion.problems(scene, grid, diffusion.sun_steps(grid, p["diffusion_sun_steps"]))[0][0]
        history: list = []
        diffusion.solve_sweeps(problem, p["diffusion_limiter"], p["diffusion_sigma_floor"], p["diffusion_tolerance"],
                               p["diffusion_max_sweeps"], p["diffusion_refresh"], history=history)
        return history

    @classmethod
    def session(cls):
        """Renders inside one session share a context and each scene's uploaded density texture."""
        return gl.sharing()

    # ------------------------------------------------------------------------ planning and refusing

    def planned_textures(self) -> dict[str, tuple[tuple, int]]:
        """Every texture and buffer the render will make, before it makes any: name -> (dims, bytes per element);
        one dimension is a buffer, which the texture size limits do not bound."""
        cam, bits = self.scene.camera, PRECISION[self.p["precision"]][1]
        out = {"density_texture": (self.scene.resolution, 4), "eye_buffer": ((cam.width, cam.height), 4 * bits)}
        if self.light_model.diffusion():
            out.update(diffusion_gl.planned_textures(self.scene, diffusion_gl.grid_for(self.scene, self.p)))
        return out

    def refuse(self) -> Refusal | None:
        limits = gl.device_limits()
        planned = self.planned_textures()
        for name, (dims, _) in planned.items():
            key = "max_3d_texture_size" if len(dims) == 3 else "max_texture_size"
            if len(dims) > 1 and max(dims) > limits[key]:
                return Refusal("device_limit", f"{name} of {'x'.join(map(str, dims))} texels exceeds the device's "
                               f"GL_{key.upper()} = {limits[key]} ({limits['renderer']})")
        budget = self.p["memory_budget_mb"] or limits["budget_mb"]
        total = sum(math.prod(dims) * size for dims, size in planned.values()) / 2**20
        if total > budget:
            biggest = max(planned, key=lambda n: math.prod(planned[n][0]) * planned[n][1])
            return Refusal("memory_budget", f"buffers of {total:.0f} MiB (largest: {biggest}, "
                           f"{'x'.join(map(str, planned[biggest][0]))} texels) exceed memory_budget_mb = {budget:g}")
        return None

    # ------------------------------------------------------------------------ resources

    def allocate(self, name: str, make, initial: bytes | None = None):
        """Make one GL object, fail naming it and its size if the driver did not, and account its bytes. After
        an update, the object of the frame before where the new plan gives it the same size (its contents are
        then those of that frame: `initial`, where given, is written over them, as `make` writes it)."""
        obj = self.carried.get("resources", {}).pop(name, None)
        if obj is not None and initial is not None:
            obj.write(initial)
        if obj is None:
            obj = make()
            gl.check(self.ctx, f"allocating {name} ({gl.describe(obj)}) for method {self.name}")
        self.memory[name] = texture_bytes(obj) if hasattr(obj, "components") else int(obj.size)
        self.resources[name] = obj
        return self.own(obj)

    def cache_valid(self, name: str) -> bool:
        """Whether an update kept cache `name` of the frame before (what it depends on did not change)."""
        return name in self.carried.get("valid", ())

    # ------------------------------------------------------------------------ sequences

    def cache_built(self, name: str) -> bool:
        """Whether cache `name` holds a result to keep (a method with caches of its own extends this)."""
        if name == "shadow_volume":  # BR's shadow volume, the ray marcher's light volume (`volume_built`)
            return bool(getattr(self, "volume_built", False))
        return name == "diffusion" and self.diffusion is not None

    def update(self, scene):
        """The next frame's scene (docs/design.md §16), as a renderer whose scene moved: the context, the programs
        and every buffer whose size the new frame keeps stay; a changed density is uploaded (into the same
        texture where its resolution stays, timed as upload_ms); a cache stays only where nothing it depends on
        (`caches`) changed; everything the scene determines (the light frame, slice plans, uniforms) is derived
        again by the same set-up code as the first frame's."""
        from cloudbench.scene.model import changes

        changed = changes(self.scene, scene)
        if not changed:  # nothing to upload or rebuild; this frame reports only what it does itself
            self.scene, self.changed, self.upload_ms, self.updated = scene, changed, None, True
            self.diffusion_ms = None
            if hasattr(self, "shadow_volume_builds"):
                self.shadow_volume_builds, self.shadow_volume_ms = 0, None
            return
        valid = {name for name, deps in self.caches.items() if not set(deps) & changed and self.cache_built(name)}
        before = self.planned_textures()
        kept_diffusion = self.diffusion if "diffusion" in valid else None
        ctx, ctx_shared = self.ctx, self.ctx_shared
        self.scene = scene
        after = self.planned_textures()
        keep = {name: obj for name, obj in self.resources.items()
                if name in after and before.get(name) == after[name] and name != "density_texture"}
        volume, volume_shared = self.volume, self.volume_shared
        upload_ms = None
        if "volume" in changed:
            t0 = time.perf_counter()
            volume, volume_shared = gl.upload_volume(ctx, scene, None if volume_shared else volume)
            ctx.finish()
            upload_ms = (time.perf_counter() - t0) * 1e3
        # release what the next set-up makes again (framebuffers, vertex arrays, resized buffers); never the
        # context or a density texture, which are handed over (or, a replaced owned volume, released above)
        ctx.detect_framebuffer(0).use()
        programs = dict(self.compiled)  # outside a session this render owns its programs: kept, not compiled again
        kept = {id(obj) for obj in [*keep.values(), *programs.values()]}
        for obj in reversed(self.owned):
            if id(obj) not in kept:
                obj.release()
        measured = (self.gpu_ns, self.cpu_ns, self.samples)
        query = self.query  # the frames' timer and samples query: one object for the whole sequence
        self.owned, self.ctx = [], None  # __init__ would make them anew; close() must not release them twice
        type(self).__init__(self, scene, **self.given)
        self.gpu_ns, self.cpu_ns, self.samples = measured
        self.in_sequence = True
        self.carried = {"ctx": (ctx, ctx_shared), "volume": (volume, volume_shared), "resources": keep,
                        "valid": valid, "diffusion": kept_diffusion, "programs": programs, "query": query}
        try:
            self.setup()
        finally:  # kept for a resource or a program this set-up did not make again
            for obj in [*self.carried.get("resources", {}).values(), *self.carried.get("programs", {}).values()]:
                obj.release()
            self.carried = {"valid": valid}
        self.changed, self.upload_ms, self.updated = changed, upload_ms, True

    def own(self, obj):
        self.owned.append(obj)
        return obj

    def timed_build(self, build) -> float:
        """Run a set-up pass a static sun allows to cache (a shadow or light volume); its wall ms."""
        t0 = time.perf_counter()
        build()
        self.ctx.finish()
        return (time.perf_counter() - t0) * 1e3

    def defines(self, **extra) -> dict:
        return {"ATTENUATION": self.p["attenuation"] == "linear", "INTEGRATION": INTEGRATION.index(
            self.p["integration"]), "PHASE": self.scene.medium.phase == "hg", **self.light_model.defines(),
            "DIFFUSION": self.diffusion is not None,
            "DIFFUSION_P1": self.diffusion is not None and self.diffusion.p1, **extra}

    def setup_gl(self):
        s = self.scene
        if "ctx" in self.carried:  # an update: this render's context and its (uploaded) density texture
            self.ctx, self.ctx_shared = self.carried["ctx"]
            self.volume, self.volume_shared = self.carried["volume"]
        else:
            self.ctx, self.ctx_shared = acquire_context()
            gl.check(self.ctx, "left over by an earlier render in this context")
            # a sequence's frames write their densities into one texture of the render's own (`in_sequence`, set
            # by render_sequence), so every frame's upload is the same write; a static render shares the session's
            self.volume, self.volume_shared = (gl.upload_volume(self.ctx, s) if self.in_sequence
                                               else acquire_volume(self.ctx, s))
        gl.check(self.ctx, f"uploading density_texture ({gl.describe(self.volume)})")
        self.memory["density_texture"] = texture_bytes(self.volume)
        dtype, _ = PRECISION[self.p["precision"]]
        cam = s.camera
        self.eye_target = self.allocate("eye_buffer", lambda: self.ctx.texture((cam.width, cam.height), 4, dtype=dtype))
        self.eye_fbo = self.own(self.ctx.framebuffer([self.eye_target]))
        self.query, self.query_pending = self.carried.get("query"), False
        self._bound_target = None
        self.setup_diffusion()

    def setup_diffusion(self):
        """scattering = diffusion: solve for the fluence once (a static sun and volume), timed as diffusion_ms
        (docs/design.md §14). Without a sun or medium there is nothing to solve: single scattering is exact."""
        if not self.light_model.diffusion():
            return
        grid = diffusion_gl.grid_for(self.scene, self.p)
        if grid is None:
            return
        kept = self.carried.get("diffusion")
        if kept is not None:  # an update that left the sun, density and medium as they were: the same fluence
            self.diffusion = kept
            kept.m = self
            for name, tex in kept.textures.items():
                self.resources[name] = tex
                self.memory[name] = texture_bytes(tex)
                self.carried["resources"].pop(name, None)
                self.own(tex)
            for spec, prog in list(self.carried["programs"].items()):  # its passes' programs, if this render owns them
                if any(prog is mine for mine in kept.programs.values()):
                    self.compiled[spec] = self.own(self.carried["programs"].pop(spec))
            return
        self.diffusion = diffusion_gl.DiffusionSolve(self, grid)
        self.diffusion_ms = self.timed_build(self.diffusion.solve)
        st = self.diffusion.stats
        if not st["diffusion_finite"]:  # the sweeps project onto phi >= 0: a negative fluence cannot come out
            raise CloudbenchError(f"method {self.name}: the diffusion solve is not finite (residual "
                                  f"{st['diffusion_residual']:g}, fluence in [{st['diffusion_min_fluence']:g}, "
                                  f"{st['diffusion_max_fluence']:g}], or its flux)")
    def set_common_uniforms(self, prog):
        # the scene's values go to every program; a shader that does not read one simply lacks it
        s = self.scene
        occupied = s.occupied_box or (s.box_min, s.box_max)  # an empty grid: never marched through
        broadcast_uniforms(prog, u_box_min=s.box_min, u_box_size=s.box_max - s.box_min,
                           u_occupied_lo=occupied[0], u_occupied_hi=occupied[1],
                     u_extinction=s.medium.extinction, u_albedo=s.medium.albedo, u_hg_g=s.medium.hg_g,
                     u_eye=s.camera.position, u_volume=0)
        if s.sun is not None:
            broadcast_uniforms(prog, u_irradiance=s.sun.irradiance, u_sun=s.sun.direction)
        broadcast_uniforms(prog, **self.light_model.uniforms())
        if self.diffusion is not None:
            broadcast_uniforms(prog, **self.diffusion.view_uniforms())

    # ------------------------------------------------------------------------ programs and their variants

    def make_program(self, key: str, vertex: str | None, shader: str, defines: dict | None = None):
        """Compile and keep a program under `key` (vertex None: `shader` is a compute shader). Frame code
        asks for it with `prog(key)`, which gives the counting or floor variant in those frames."""
        self._program_specs[key] = (vertex, shader, dict(defines or {}))
        prog = self._compile(vertex, shader, defines or {})
        self.programs[key] = prog
        return prog

    def _compile(self, vertex, shader, defines):
        """The program, from the session's compiled ones where it has it (then the session releases it), or, after
        an update outside a session, the one this render compiled for the frame before."""
        spec = (vertex, shader, repr(sorted(defines.items())))
        prog = self.carried.get("programs", {}).pop(spec, None)
        if prog is None:
            prog = gl.compute_program(self.ctx, shader, defines) if vertex is None else \
                gl.program(self.ctx, vertex, shader, defines)
        if gl.is_shared(prog):
            return prog
        self.compiled[spec] = prog
        return self.own(prog)

    def vertex_array(self, prog, buffer=None):
        """The program's vertex array over `buffer` (the slice index buffer, "2f" (slice, vertex) pairs:
        shaders/slice.vert), or with no attributes (a full-screen triangle made from gl_VertexID); made once per
        program."""
        if id(prog) not in self.vaos:
            content = [(buffer, "2f", "in_slice")] if buffer is not None else []
            self.vaos[id(prog)] = self.own(self.ctx.vertex_array(prog, content))
        return self.vaos[id(prog)]

    # ------------------------------------------------------------------------ issuing work (counted)

    def use_target(self, fbo):
        if fbo is not self._bound_target:
            self.counts["target_switches"] += 1
            self._bound_target = fbo
        fbo.use()

    def draw(self, vao, vertices: int, first: int = 0, fan: bool = False):
        import moderngl

        self.counts["draw_calls"] += 1
        vao.render(moderngl.TRIANGLE_FAN if fan else moderngl.TRIANGLES, vertices=vertices, first=first)

    def dispatch(self, prog, x: int, y: int = 1, z: int = 1):
        self.counts["dispatches"] += 1
        prog.run(x, y, z)

    # ------------------------------------------------------------------------ frames

    def frame(self):
        """One frame inside a timer and samples-passed query (one query object, reused every frame)."""
        if self.query is None:
            self.query = self.ctx.query(time=True, samples=True)
        self.counts = self._zero_counts()
        self._bound_target = None
        t0 = time.perf_counter_ns()
        with self.query:
            if self.diffusion is not None:
                self.diffusion.bind()
            self.draw_frame()
        self.cpu_ns.append(time.perf_counter_ns() - t0)
        self.query_pending = True

    def draw_frame(self):
        """The frame's GL work: every draw through `draw`, `dispatch` and `use_target`, programs by `prog`."""
        raise NotImplementedError

    def finish(self):
        self.ctx.finish()
        gl.check(self.ctx, f"after set-up or a frame of method {self.name}")
        if self.query_pending:
            self.gpu_ns.append(self.query.elapsed)
            self.samples.append(self.query.samples)
            self.query_pending = False

    def read(self):
        cam = self.scene.camera
        rgba = read_rgba(self.eye_fbo, cam.width, cam.height)
        return rgba[..., :3], rgba[..., 3]

    # ------------------------------------------------------------------------ reporting and closing

    def extra_stats(self):
        out = {"renderer": renderer(self.ctx), "reused": [name for name, flag in (
            ("context", self.ctx_shared), ("density_texture", self.volume_shared)) if flag]}
        out.update(self.cost)
        if self.updated:
            out["changed"] = ",".join(sorted(self.changed))
        if self.diffusion is not None:
            out.update(self.diffusion.stats, diffusion_bytes=sum(self.memory.get(n, 0) for n in
                                                                  diffusion_gl.texture_names(self.scene)))
        return out

    def extra_timings(self):
        """cpu_ms: the median time to issue a timed frame's commands (Python and driver, before the finish);
        gpu_ms: the median timer query, only where the driver's queries measure device time (gl.timer_measures_
        device: not llvmpipe, whose queries answer before its rasteriser has run); `gpu_timer` says which."""
        last = (lambda xs: xs[-self.measured_frames:]) if self.measured_frames else (lambda xs: xs)
        cpu = last(self.cpu_ns)
        out = {"cpu_ms": float(np.median(cpu)) / 1e6 if cpu else None, "gpu_ms": None}
        valid, out["gpu_timer"] = gl.timer_measures_device(self.ctx)
        timed = [ns for ns in last(self.gpu_ns) if 0 < ns < 2**32 - 1]
        if valid and timed:
            out["gpu_ms"] = float(np.median(timed)) / 1e6
        out["diffusion_ms"] = self.diffusion_ms
        if self.updated:
            out["upload_ms"] = self.upload_ms
        return out

    def close(self):
        ctx = self.ctx
        if ctx is None:
            return
        # Unbind this render's framebuffer before deleting it: moderngl restores the last bound framebuffer
        # after making a new one, and binding a deleted name is GL_INVALID_OPERATION in a shared context.
        ctx.detect_framebuffer(0).use()
        for obj in reversed(self.owned):
            obj.release()
        self.owned = []
        if not self.volume_shared:
            self.volume.release()
        if not self.ctx_shared:
            ctx.release()
        self.ctx = None
