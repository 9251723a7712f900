"""What every GL method shares (slice methods and the ray marcher): context, density texture, eye target,
the per-sample rules' parameters, programs and their variants, timer and samples-passed queries, resource
accounting, and the cost that does not depend on the rasteriser (docs/design.md §11).

Cost. Every frame counts its draw calls, compute dispatches and render-target switches as it issues them,
and a samples-passed query around the timed frames gives the fragments shaded. Where the protocol asks
(`render(count=True)`, as the runner does for every row), after the timed frames one untimed *counting
frame* runs the same draws with every program compiled with COUNT_FETCHES: each
invocation counts its 3-D and 2-D texture fetches (and image loads) and adds them, with itself, to a
storage buffer (`cost_counts`, one slot of three per program). So fetches are counted exactly, not derived;
the tests check the counts against a count computed from the geometry in numpy on a tiny scene.

Fill-rate floor (slice methods). With `floor_frames` > 0 the protocol also times the same draws with each
program compiled with FLOOR: a shader that does only the method's fetches and writes through the same
blending. The frame time over that floor says how much of the cost is the method's arithmetic.
"""

from __future__ import annotations

import math
import statistics
import time

import numpy as np

from cloudbench.errors import ParameterError
from cloudbench.method import Method, Param, Refusal

from . import gl
from .gl import (
    PRECISION,
    acquire_context,
    acquire_volume,
    broadcast_uniforms,
    read_rgba,
    renderer,
    set_uniforms,
    texture_bytes,
)

# The per-sample rules of docs/design.md §3 and §9, in the order of the shader's INTEGRATION define, and the
# order in 1 / samples each promises (half-space table of §3: riemann and exact_step are off by O(x),
# exact by O(x^2)).
INTEGRATION = ("riemann", "exact_step", "exact", "analytic")
ORDER = {"riemann": 1, "exact_step": 1, "exact": 2, "analytic": 2}

# Parameters every GL method has, whatever its sampling.
GL_PARAMS = (
    Param("attenuation", str, "exp", "per-sample transmittance: exp, or linear 1 - sigma dt (explicit Euler)",
          choices=("exp", "linear")),
    Param("precision", int, 32, "bits per channel of eye and shadow buffers", choices=(8, 16, 32)),
    Param("memory_budget_mb", float, 0.0, "refuse a configuration whose buffers exceed this many MiB; 0 = the "
          f"device's default ({gl.SOFTWARE_BUDGET_MB} on llvmpipe, {gl.HARDWARE_BUDGET_MB} elsewhere)", lo=0.0),
)

COST_BINDING = 7  # the storage-buffer binding of cost_counts (common.glsl)

# Wrenninge's octave approximation of multiple scattering (docs/design.md §10), for every GL method:
# L = sum_i L_1(sigma_s a^i, sun path extinction sigma_t b^i, anisotropy g c^i); the view keeps sigma_t.
# Each octave's sun transmittance is one channel of the light buffer, volume or march (four at most).
OCTAVE_PARAMS = (
    Param("scattering", str, "single", "single = single scattering (the paper's); octaves = Wrenninge's octave "
          "approximation of multiple scattering", choices=("single", "octaves")),
    Param("octaves", int, 3, "octaves N (scattering = octaves): one light channel each", lo=1, hi=4),
    Param("octave_scattering", float, 0.5, "a: octave i scatters with sigma_s a^i", lo=0.0, hi=1.0),
    Param("octave_extinction", float, 0.5, "b: octave i's sun path has extinction sigma_t b^i (a <= b: no "
          "energy created)", lo=0.0, hi=1.0),
    Param("octave_phase", float, 0.5, "c: octave i's Henyey-Greenstein anisotropy is g c^i", lo=0.0, hi=1.0),
)


# Kniss et al. 2003's indirect term and the sideways spread of light (docs/design.md §10), for the methods
# whose light buffer propagates slice to slice (svs, half_angle): a second light buffer whose channels are
# blurred as they propagate. The blur's variance per axis grows as spread^2 mean free paths^2 (at density 1)
# per unit optical depth crossed: zero in empty space, independent of the slice count.
SPREAD_MAX = 16.0
KNISS_PARAMS = (
    Param("indirect_scattering", float, 1.0, "Kniss: the indirect light scatters albedo x this of what it "
          "extinguishes, isotropically (above 1 it adds light, as the octaves' sum of a^i does)", lo=0.0, hi=4.0),
    Param("indirect_extinction_r", float, 0.25, "Kniss: scale of sigma_t on the indirect light's path, red",
          lo=0.0, hi=1.0),
    Param("indirect_extinction_g", float, 0.25, "Kniss: the same, green", lo=0.0, hi=1.0),
    Param("indirect_extinction_b", float, 0.25, "Kniss: the same, blue", lo=0.0, hi=1.0),
    Param("indirect_spread", float, 1.0, "Kniss: sideways spread of the indirect light (its blur's standard "
          "deviation: spread mean free paths at density 1 x sqrt(optical depth crossed))", lo=0.0, hi=SPREAD_MAX),
)
OCTAVE_SPREAD_PARAM = Param(
    "octave_spread", float, 0.0, "octaves: sideways spread of octave i's light, blurred as it propagates (standard "
    "deviation i x spread mean free paths at density 1 x sqrt(optical depth crossed)); 0 = none, no second buffer",
    lo=0.0, hi=SPREAD_MAX)


def spreading_params() -> tuple:
    """The scattering choices and parameters of a method with a propagating light buffer."""
    choices = (*OCTAVE_PARAMS[0].choices, "kniss")
    scattering = Param("scattering", str, "single", OCTAVE_PARAMS[0].help + "; kniss = Kniss et al. 2003's "
                       "blurred indirect term", choices=choices)
    resolution = Param("spread_resolution", int, 0, "texels per side of the spread buffer, which carries the "
                       "channels that spread (they are blurred: coarser than the shadow buffer); 0 = auto: a "
                       "quarter of the widest channel's spread across the box per texel, 8 to 128 and at most the "
                       "shadow buffer's", lo=0, hi=4096)
    return (scattering, *OCTAVE_PARAMS[1:], OCTAVE_SPREAD_PARAM, *KNISS_PARAMS, resolution)


def octave_label(params: dict) -> str:
    """The series suffix of the multiple-scattering approximation ('' for single scattering)."""
    mode = params.get("scattering", "single")
    if mode == "kniss":
        w, r, g, b, s = (params.get(p.name, p.default) for p in KNISS_PARAMS)
        ext = f"{r:g}" if r == g == b else f"{r:g}/{g:g}/{b:g}"
        return f" + Kniss ({w:g}, {ext}, spread {s:g})"
    if mode != "octaves":
        return ""
    n, a, b, c = (params.get(p.name, p.default) for p in OCTAVE_PARAMS[1:])
    spread = params.get("octave_spread", 0.0)
    return f" + {n} octaves ({a:g}, {b:g}, {c:g})" + (f", spread {spread:g}" if spread else "")


class GLMethod(Method):
    """Context, volume texture, eye target, programs, queries, accounting and cost for one GL render."""

    warmup_frames = 2
    timed_frames = 7
    offline = False
    refusals = {
        "device_limit": "a texture larger than the device allows (GL_MAX_TEXTURE_SIZE, GL_MAX_3D_TEXTURE_SIZE)",
        "memory_budget": "buffers that together exceed memory_budget_mb",
    }
    has_floor = False  # whether the programs have a FLOOR variant (the slice methods)
    samples_param = ""  # the parameter that sets the samples along a ray (slices, steps)

    def __init__(self, scene, **params):
        super().__init__(scene, **params)
        if self.octaves() and self.p["octave_scattering"] > self.p["octave_extinction"]:
            raise ParameterError(f"method {self.name}: octave_scattering = {self.p['octave_scattering']:g} exceeds "
                                 f"octave_extinction = {self.p['octave_extinction']:g}; a <= b or the octaves "
                                 f"create energy (Wrenninge 2013)")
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

    @staticmethod
    def _zero_counts():
        return {"draw_calls": 0, "dispatches": 0, "target_switches": 0, "copies": 0}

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
    def session(cls):
        """Renders inside one session share a context and each scene's uploaded density texture."""
        return gl.sharing()

    # ------------------------------------------------------------------------ planning and refusing

    def planned_textures(self) -> dict[str, tuple[tuple, int]]:
        """Every texture and buffer the render will make, before it makes any: name -> (dims, bytes per element);
        one dimension is a buffer, which the texture size limits do not bound."""
        cam, bits = self.scene.camera, PRECISION[self.p["precision"]][1]
        return {"density_texture": (self.scene.resolution, 4), "eye_buffer": ((cam.width, cam.height), 4 * bits)}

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

    def allocate(self, name: str, make):
        """Make one GL object, fail naming it and its size if the driver did not, and account its bytes."""
        obj = make()
        gl.check(self.ctx, f"allocating {name} ({gl.describe(obj)}) for method {self.name}")
        self.memory[name] = texture_bytes(obj) if hasattr(obj, "components") else int(obj.size)
        return self.own(obj)

    def own(self, obj):
        self.owned.append(obj)
        return obj

    def timed_build(self, build) -> float:
        """Run a set-up pass a static sun allows to cache (a shadow or light volume); its wall ms."""
        t0 = time.perf_counter()
        build()
        self.ctx.finish()
        return (time.perf_counter() - t0) * 1e3

    def octaves(self) -> int:
        """Octaves rendered: 0 for single scattering (and for a method without the octave parameters)."""
        return self.p["octaves"] if self.p.get("scattering") == "octaves" else 0

    def kniss(self) -> bool:
        return self.p.get("scattering") == "kniss"

    def light_channels(self) -> int:
        """Channels of the sun's transmittance in light buffers and volumes: one per octave (Kniss: the direct
        sun and the indirect RGB), or one."""
        return 4 if self.octaves() or self.kniss() else 1

    def light_extinction(self) -> np.ndarray:
        """Per light channel, the scale of sigma_t on its sun path: b^i for octave i; Kniss: 1, then the
        indirect extinctions; single scattering: 1."""
        if self.octaves():
            return self.p["octave_extinction"] ** np.arange(4.0)
        if self.kniss():
            return np.array([1.0, *(self.p[f"indirect_extinction_{c}"] for c in "rgb")])
        return np.ones(4)

    def spread(self) -> np.ndarray | None:
        """Per light channel, the sideways spread (in mean free paths at density 1 per sqrt(optical depth)),
        or None where no channel spreads (then there is no second light buffer)."""
        if self.octaves() and self.p.get("octave_spread", 0.0) > 0:
            return self.p["octave_spread"] * np.arange(4.0)  # octave i spreads i times as wide; 0 is single's
        if self.kniss() and self.p["indirect_spread"] > 0:
            return self.p["indirect_spread"] * np.array([0.0, 1.0, 1.0, 1.0])
        return None

    def defines(self, **extra) -> dict:
        return {"ATTENUATION": self.p["attenuation"] == "linear", "INTEGRATION": INTEGRATION.index(
            self.p["integration"]), "PHASE": self.scene.medium.phase == "hg", "OCTAVES": self.octaves(),
            "KNISS": int(self.kniss()), **extra}

    def setup_gl(self):
        s = self.scene
        self.ctx, self.ctx_shared = acquire_context()
        gl.check(self.ctx, "left over by an earlier render in this context")
        self.volume, self.volume_shared = acquire_volume(self.ctx, s)
        gl.check(self.ctx, f"uploading density_texture ({gl.describe(self.volume)})")
        self.memory["density_texture"] = texture_bytes(self.volume)
        dtype, _ = PRECISION[self.p["precision"]]
        cam = s.camera
        self.eye_target = self.allocate("eye_buffer", lambda: self.ctx.texture((cam.width, cam.height), 4, dtype=dtype))
        self.eye_fbo = self.own(self.ctx.framebuffer([self.eye_target]))
        self.query, self.query_pending = None, False
        self._bound_target = None

    def set_common_uniforms(self, prog):
        # the scene's values go to every program; a shader that does not read one simply lacks it
        s = self.scene
        broadcast_uniforms(prog, u_box_min=s.box_min, u_box_size=s.box_max - s.box_min,
                     u_extinction=s.medium.extinction, u_albedo=s.medium.albedo, u_hg_g=s.medium.hg_g,
                     u_eye=s.camera.position, u_volume=0)
        if s.sun is not None:
            broadcast_uniforms(prog, u_irradiance=s.sun.irradiance, u_sun=s.sun.direction)
        if self.octaves():
            broadcast_uniforms(prog, u_octave=np.array([self.p["octave_scattering"], self.p["octave_extinction"],
                                                  self.p["octave_phase"]]))
        if self.kniss():
            broadcast_uniforms(prog, u_indirect=float(self.p["indirect_scattering"]))
        broadcast_uniforms(prog, u_light_extinction=self.light_extinction())

    # ------------------------------------------------------------------------ programs and their variants

    def make_program(self, key: str, vertex: str | None, shader: str, defines: dict | None = None):
        """Compile and keep a program under `key` (vertex None: `shader` is a compute shader). Frame code
        asks for it with `prog(key)`, which gives the counting or floor variant in those frames."""
        self._program_specs[key] = (vertex, shader, dict(defines or {}))
        prog = self._compile(vertex, shader, defines or {})
        self.programs[key] = prog
        return prog

    def _compile(self, vertex, shader, defines):
        """The program, from the session's compiled ones where it has it (then the session releases it)."""
        if vertex is None:
            prog = gl.compute_program(self.ctx, shader, defines)
        else:
            prog = gl.program(self.ctx, vertex, shader, defines)
        return prog if gl.is_shared(prog) else self.own(prog)

    def prog(self, key: str):
        if self.variant == "plain":
            return self.programs[key]
        if (key, self.variant) not in self._variants:
            vertex, shader, defines = self._program_specs[key]
            extra = {"count": {"COUNT_FETCHES": 1}, "floor": {"FLOOR": 1},
                     "floor_count": {"FLOOR": 1, "COUNT_FETCHES": 1}}[self.variant]
            self._variants[key, self.variant] = self._compile(vertex, shader, {**defines, **extra})
        variant = self._variants[key, self.variant]
        if key not in self._synced:  # once per counting or floor frame: the set-up uniforms; the frame sets the
            gl.copy_uniforms(self.programs[key], variant)  # rest on this program, and a second call keeps them
            self._synced.add(key)
        if self.variant in ("count", "floor_count"):
            set_uniforms(variant, u_count_slot=list(self.programs).index(key))
        return variant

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

    def after_frames(self, frame_ms: float, floor_frames: int = 0, count: bool = False) -> dict:
        """After the timed frames and the read-back: the counting frame if asked, and the floor frames."""
        self.cost.update(self.counts, fragments=self.samples[-1] if self.samples else None)  # the last timed frame
        if count:
            self.count_frame()
        if floor_frames > 0 and self.has_floor:
            self.floor_ms = self.floor_frame_ms(floor_frames)
            return {"floor_frame_ms": self.floor_ms, "fill_rate_floor_ratio": frame_ms / self.floor_ms}
        return {}

    def count_frame(self, floor: bool = False):
        """One untimed frame with the COUNT_FETCHES programs (of the FLOOR ones with `floor`: the tests check
        that they fetch what the method does); fills `self.cost`."""
        # The counts are a function of the draw sequence, which the scene and the parameters fix: counted once
        # per session (a sweep's repetitions and a resumed cell's twin share them).
        counted = gl.session_cache("counted")
        key = (self.name, self.scene.content_hash(), tuple(sorted(self.p.items())), floor)
        if counted is not None and key in counted:
            self.cost.update(counted[key])
            return
        slots = len(self.programs)
        buf = self.ctx.buffer(np.zeros(slots * gl.COST_SPREAD * gl.COST_WORDS, np.uint32).tobytes())
        try:
            buf.bind_to_storage_buffer(COST_BINDING)
            self.variant, self._synced = ("floor_count" if floor else "count"), set()
            self.counts = self._zero_counts()
            self._bound_target = None
            self.draw_frame()
            self.ctx.finish()
            gl.check(self.ctx, f"in the counting frame of method {self.name}")
            words = np.frombuffer(buf.read(), np.uint32).reshape(slots, gl.COST_SPREAD, 3, 2).astype(np.int64)
            counts = (words[..., 0] + (words[..., 1] << 32)).sum(axis=1)  # (slots, 3): 64-bit counts
        finally:
            self.variant = "plain"
            buf.release()
        compute = [i for i, key in enumerate(self.programs) if self._program_specs[key][0] is None]
        fragment = [i for i in range(slots) if i not in compute]
        cam = self.scene.camera
        fetches = int(counts[:, 1:].sum())
        update = {
            # the samples-passed query is read as 32 bits; the counter is 64
            "fragments_query": self.cost.get("fragments"), "fragments": int(counts[fragment, 0].sum()),
            "fragments_counted": int(counts[fragment, 0].sum()),
            "compute_invocations": int(counts[compute, 0].sum()),  # dispatched, idle lanes of a group included
            "texture_fetches_3d": int(counts[:, 1].sum()), "texture_fetches_2d": int(counts[:, 2].sum()),
            "texture_fetches": fetches, "fetches_per_pixel": fetches / (cam.width * cam.height),
            "fetch_count": "counted",  # by the counting frame's shader counters, not derived from the geometry
            **{f"program_fetches_{name}": int(counts[i, 1:].sum()) for i, name in enumerate(self.programs)},
            **{f"program_invocations_{name}": int(counts[i, 0]) for i, name in enumerate(self.programs)},
        }
        self.cost.update(update)
        self.counts = self._zero_counts()
        if counted is not None:
            counted[key] = update

    def floor_frame_ms(self, frames: int) -> float:
        """Median wall time of `frames` frames (after one warm-up) with the FLOOR programs."""
        self.variant = "floor"
        try:
            times = []
            for i in range(frames + 1):
                self._synced = set()
                t0 = time.perf_counter()
                self.counts = self._zero_counts()
                self._bound_target = None
                self.draw_frame()
                self.ctx.finish()
                if i:
                    times.append((time.perf_counter() - t0) * 1e3)
            gl.check(self.ctx, f"in the floor frames of method {self.name}")
        finally:
            self.variant = "plain"
        return float(statistics.median(times))

    # ------------------------------------------------------------------------ reporting and closing

    def extra_stats(self):
        out = {"renderer": renderer(self.ctx), "reused": [name for name, flag in (
            ("context", self.ctx_shared), ("density_texture", self.volume_shared)) if flag]}
        out.update(self.cost)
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
