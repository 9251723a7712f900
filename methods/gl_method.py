"""What every GL method shares (slice methods and the ray marcher): the GL plumbing. Context, density
texture, eye target, programs, vertex arrays, targets and draws, timer and samples-passed queries, resource
accounting and refusals. The rest lives in one place each: the light model (single scattering, octaves,
Kniss, and the components it adds to a render: `LightModel.components`) in `light_model`, the cost accounting
(counts, counting and floor frames) in `gl_cost`, the slice geometry in `slicing` and `shaders/slice.vert`.

A component is a part of the render with textures, set-up passes and caches of its own (a solve the view
shaders read). GLMethod calls each through the same hooks and names none: `planned_textures`, `defines`,
`uniforms`, `setup` (at the end of `setup_gl`), `bind` (every frame), `caches` and `built` / `keep` /
`unchanged` (sequences), `stats`, `timings`, `columns` and `problems` (the result)."""

from __future__ import annotations

import math
import time

import numpy as np

from cloudbench.method import Method, Param, Refusal, Search
from cloudbench.scene.model import PHASES

from . import gl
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
from .light_model import CACHES as LIGHT_CACHES
from .light_model import LightModel

# The per-sample rules of docs/design.md §3 and §9, in the order of the shader's INTEGRATION define, and the
# order in 1 / samples each promises (half-space table of §3: riemann and exact_step are off by O(x),
# exact by O(x^2)).
INTEGRATION = ("riemann", "exact_step", "exact", "analytic")
ORDER = {"riemann": 1, "exact_step": 1, "exact": 2, "analytic": 2}

# A tabulated phase function (Mie) as a 2-D texture of one float a texel, in rows of this many (a 1-D texture's
# width is bounded by GL_MAX_TEXTURE_SIZE, 16384 on llvmpipe, and the table has 2^18 + 1 entries)
PHASE_TABLE_WIDTH = 4096
PHASE_UNIT = 11  # its texture unit (0-10 are the methods' and the diffusion's)

# Parameters every GL method has, whatever its sampling, by name (a method lists the ones it takes).
GL_PARAMS = {p.name: p for p in (
    Param("attenuation", str, "exp", "per-sample transmittance: exp, or linear 1 - sigma dt (explicit Euler)",
          choices=("exp", "linear")),
    # searched at 16 and 32 bits: 8 is unsigned normalised, clamped to [0, 1] in steps of 1/255 (docs/design.md
    # §3.7), a stability variant expected to misbehave, not a setting that reaches an error target
    Param("precision", int, 32, "bits per channel of eye and shadow buffers", choices=(8, 16, 32),
          search=Search(choices=(16, 32))),
    Param("memory_budget_mb", float, 0.0, "refuse a configuration whose buffers exceed this many MiB; 0 = the "
          f"device's default ({gl.SOFTWARE_BUDGET_MB} on llvmpipe, {gl.HARDWARE_BUDGET_MB} elsewhere)", lo=0.0),
)}


class GLMethod(CostAccounting, Method):
    """Context, volume texture, eye target, programs, queries, accounting and cost for one GL render."""

    warmup_frames = 2
    timed_frames = 7
    offline = False
    refusals = {
        "device_limit": "a texture larger than the device allows (GL_MAX_TEXTURE_SIZE, GL_MAX_3D_TEXTURE_SIZE)",
        "memory_budget": "buffers that together exceed memory_budget_mb",
    }
    # the light model's components' caches (a method with caches of its own adds them)
    caches = dict(LIGHT_CACHES)
    light_model_type = LightModel  # what the sun's light carries, and the render's components (and their tools)
    has_floor = False  # whether the programs have a FLOOR variant (the slice methods)
    samples_param = ""  # the parameter that sets the samples along a ray (slices, steps)

    def __init__(self, scene, **params):
        super().__init__(scene, **params)
        self.light_model = self.light_model_type(self.name, self.p)
        self.components = self.light_model.components(self)  # parts of the render with their own set-up
        self.ctx = None  # set up by setup_gl; None again after close
        self.ctx_shared = self.volume_shared = False
        self.phase_table = None  # a tabulated phase function's texture (Mie), made by setup_gl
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
    def transport(cls, params: dict) -> str:
        """Multiple where the light model adds orders beyond the first (octaves past the first, diffusion, Kniss's
        indirect term where it scatters), single otherwise: what the image is to be scored against."""
        mode = params.get("scattering", "single")
        adds = {"single": False, "octaves": params.get("octaves", 1) > 1, "diffusion": True,
                "kniss": params.get("indirect_scattering", 1.0) > 0}
        return "multiple" if adds.get(mode, True) else "single"

    @classmethod
    def refined(cls, params: dict, factor: int) -> dict:
        """`params` with every discretisation along a ray `factor` times finer (a convergence check's
        second point)."""
        base = cls.resolve_params(params)
        return {**params, **cls.sampling(factor * base[cls.samples_param])}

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
        if self.scene.medium.phase == "mie":
            out["phase_table"] = (self._phase_table_dims(), 4)
        for component in self.components:
            out.update(component.planned_textures())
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

    def adopt(self, name: str, obj) -> None:
        """A GL object a kept cache hands this set-up (an update's): accounted and owned as if made here."""
        self.resources[name] = obj
        self.memory[name] = texture_bytes(obj) if hasattr(obj, "components") else int(obj.size)
        self.carried.get("resources", {}).pop(name, None)
        self.own(obj)

    def adopt_programs(self, programs) -> None:
        """A kept cache's programs, where this render owns them (outside a session), owned again."""
        mine = [id(p) for p in programs]
        for spec, prog in list(self.carried.get("programs", {}).items()):
            if id(prog) in mine:
                self.compiled[spec] = self.own(self.carried["programs"].pop(spec))

    # ------------------------------------------------------------------------ sequences

    def cache_built(self, name: str) -> bool:
        """Whether cache `name` holds a result to keep (a method with caches of its own extends this)."""
        return any(component.built(name) for component in self.components)

    def unchanged(self) -> None:
        """An update to a frame whose scene is the same: nothing is rebuilt, so nothing reports a build (a method
        with caches of its own extends this)."""
        for component in self.components:
            component.unchanged()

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
            self.unchanged()
            return
        valid = {name for name, deps in self.caches.items() if not set(deps) & changed and self.cache_built(name)}
        before = self.planned_textures()
        kept_caches = {name: obj for component in self.components for name, obj in component.keep(valid).items()}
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
                        "changed": changed, "valid": valid, "kept": kept_caches, "programs": programs, "query": query}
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

    def _phase_table_dims(self) -> tuple[int, int]:
        from cloudbench.scene.mie import TABLE_SIZE

        return PHASE_TABLE_WIDTH, -(-TABLE_SIZE // PHASE_TABLE_WIDTH)

    def defines(self, **extra) -> dict:
        table = {}
        if self.scene.medium.phase == "mie":
            from cloudbench.scene.mie import TABLE_SIZE

            table = {"PHASE_TABLE_SIZE": TABLE_SIZE, "PHASE_TABLE_WIDTH": PHASE_TABLE_WIDTH}
        return {"ATTENUATION": self.p["attenuation"] == "linear", "INTEGRATION": INTEGRATION.index(
            self.p["integration"]), "PHASE": PHASES.index(self.scene.medium.phase), **table,
            **self.light_model.defines(),
            **{k: v for component in self.components for k, v in component.defines().items()}, **extra}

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
        self.phase_table = None
        if s.medium.phase == "mie":
            dims = self._phase_table_dims()
            values = np.zeros(math.prod(dims), np.float32)
            values[:s.medium.mie_table.values.size] = s.medium.mie_table.values
            # a sequence's frame keeps the texture of the frame before, written again only where the medium (its
            # droplets) changed: 1 MiB inside the update's time otherwise
            kept = "phase_table" in self.carried.get("resources", {})
            again = not kept or "medium" in self.carried.get("changed", ())
            self.phase_table = self.allocate("phase_table", lambda: self.ctx.texture(dims, 1, values.tobytes(),
                                                                                     dtype="f4"),
                                             initial=values.tobytes() if again else None)
        self.query, self.query_pending = self.carried.get("query"), False
        self._bound_target = None
        for component in self.components:  # last: their passes use the context, volume and common uniforms
            component.setup()

    def set_common_uniforms(self, prog):
        # the scene's values go to every program; a shader that does not read one simply lacks it
        s = self.scene
        occupied = s.occupied_box or (s.box_min, s.box_max)  # an empty grid: never marched through
        broadcast_uniforms(prog, u_box_min=s.box_min, u_box_size=s.box_max - s.box_min,
                           u_occupied_lo=occupied[0], u_occupied_hi=occupied[1],
                     u_extinction=s.medium.extinction, u_albedo=s.medium.albedo, u_hg_g=s.medium.hg_g,
                           u_hg_g2=s.medium.hg_g2, u_hg_weight=s.medium.hg_weight, u_mean_cosine=s.medium.mean_cosine,
                     u_eye=s.camera.position, u_volume=0, u_phase_table=PHASE_UNIT)
        if s.sun is not None:
            broadcast_uniforms(prog, u_irradiance=s.sun.irradiance, u_sun=s.sun.direction)
        broadcast_uniforms(prog, **self.light_model.uniforms())
        for component in self.components:
            broadcast_uniforms(prog, **component.uniforms())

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

    def draw(self, vao, vertices: int, first: int = 0, fan: bool = False, instances: int = 1):
        import moderngl

        self.counts["draw_calls"] += 1
        vao.render(moderngl.TRIANGLE_FAN if fan else moderngl.TRIANGLES, vertices=vertices, first=first,
                   instances=instances)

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
            if self.phase_table is not None:
                self.phase_table.use(PHASE_UNIT)
            for component in self.components:
                component.bind()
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
        for component in self.components:
            out.update(component.stats())
        return out

    def columns(self):
        return tuple(name for component in self.components for name in component.columns())

    def problems(self):
        return [line for component in self.components for line in component.problems()]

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
        for component in self.components:
            out.update(component.timings())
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
