"""What every slice method shares (docs/design.md §3): parameters, context, density texture, eye target,
the blending of both cases, timer queries and resource accounting. Geometry comes from `slicing`."""

from __future__ import annotations

import math

import numpy as np

from cloudbench.method import Method, Param, Refusal

from . import gl, slicing
from .geometry import ray_box
from .gl import PRECISION, acquire_context, acquire_volume, read_rgba, renderer, set_uniforms, texture_bytes

# The per-slice rules of docs/design.md §3, in the order of the shader's INTEGRATION define, and the order in
# 1 / slices each promises (half-space table of §3.6: riemann and exact_step are off by O(x), exact by O(x^2)).
INTEGRATION = ("riemann", "exact_step", "exact", "analytic")
ORDER = {"riemann": 1, "exact_step": 1, "exact": 2, "analytic": 2}
SLICE_PARAMS = (
    Param("slices", int, 200, "number of slices", lo=1, hi=16384),
    Param("integration", str, "exact", "per-slice rule (docs/design.md §3): riemann is the paper's; exact_step "
          "= exact view step, sun at the slice; exact = exact step with the sun half an interval in; analytic = "
          "both exponentials integrated", choices=INTEGRATION),
    Param("attenuation", str, "exp", "per-slice transmittance: exp, or linear 1 - sigma dt (explicit Euler)",
          choices=("exp", "linear")),
    Param("precision", int, 32, "bits per channel of eye and shadow buffers", choices=(8, 16, 32)),
    Param("shadow_resolution", int, 0, "shadow buffer texels per side; 0 = auto: the smallest power of two >= "
          "2.5 x slices (at most 4096 and GL_MAX_TEXTURE_SIZE), where the buffer's own error stays under about 2% "
          "of the slicing error (docs/design.md §3.7)", lo=0, hi=8192),
    Param("memory_budget_mb", float, 0.0, "refuse a configuration whose buffers exceed this many MiB; 0 = the "
          f"device's default ({gl.SOFTWARE_BUDGET_MB} on llvmpipe, {gl.HARDWARE_BUDGET_MB} elsewhere)", lo=0.0),
)


# Measured on cumulus (svs and half_angle, 64x64 and 256x256 alike): with R texels per side against 4096,
# the error at N slices is 1-2% higher at R = 2.56 N (N = 200, 400, 800) and 15-19% higher at R = 1.28 N.
# The slicing error falls as N^-2 and the buffer's as about R^-2.3, so R must grow with N.
AUTO_SHADOW_TEXELS_PER_SLICE = 2.5
# The light pass draws R^2 texels per slice: past 4096 (1024 slices: 11.6 s a frame on llvmpipe) the rule
# would ask 16384^2 at 4096 slices, hours a frame. Above 1638 slices the buffer's floor shows again.
AUTO_SHADOW_MAX = 4096


def auto_shadow_resolution(slices: int, max_texture_size: int) -> int:
    wanted = 1 << math.ceil(math.log2(AUTO_SHADOW_TEXELS_PER_SLICE * slices))
    return min(wanted, AUTO_SHADOW_MAX, max_texture_size)


class GLSliceMethod(Method):
    """What every slice method shares: context, volume texture, eye target, uniforms, timer queries."""

    kind = "slice"
    warmup_frames = 2
    timed_frames = 7
    offline = False
    refusals = {
        "device_limit": "a texture larger than the device allows (GL_MAX_TEXTURE_SIZE, GL_MAX_3D_TEXTURE_SIZE)",
        "memory_budget": "buffers that together exceed memory_budget_mb",
    }

    def __init__(self, scene, **params):
        super().__init__(scene, **params)
        self.ctx = None  # set up by setup_gl; None again after close
        self.ctx_shared = self.volume_shared = False
        self.owned: list = []  # GL objects this render made and releases; a shared context and volume are not
        self.gpu_ns: list[int] = []  # timer query results, one per frame
        self.ordered: slicing.OrderedAxes | None = None  # the last frame's slicing and its order check
        self._visible_dirs: np.ndarray | None = None

    @classmethod
    def session(cls):
        """Renders inside one session share a context and each scene's uploaded density texture."""
        return gl.sharing()

    @classmethod
    def label(cls, params: dict) -> str:
        """A shadow resolution other than the method's default is its own series."""
        default = cls.param("shadow_resolution").default
        res = params.get("shadow_resolution", default)
        return cls.name if res == default else f"{cls.name} (shadow {int(res)})"

    def shadow_resolution(self) -> int:
        """The shadow buffer's texels per side: the parameter, or the rule above where it is 0."""
        res = self.p["shadow_resolution"]
        return res or auto_shadow_resolution(self.p["slices"], gl.device_limits()["max_texture_size"])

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

    def allocate(self, name: str, make):
        """Make one GL object, fail naming it and its size if the driver did not, and account its bytes."""
        obj = make()
        gl.check(self.ctx, f"allocating {name} ({gl.describe(obj)}) for method {self.name}")
        self.memory[name] = texture_bytes(obj) if hasattr(obj, "components") else int(obj.size)
        return self.own(obj)

    def defines(self, **extra) -> dict:
        return {"ATTENUATION": self.p["attenuation"] == "linear", "INTEGRATION": INTEGRATION.index(
            self.p["integration"]), "PHASE": self.scene.medium.phase == "hg", **extra}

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
        self.vbo, self.vaos = None, {}
        self.query, self.query_pending = None, False

    def frame_axes(self, sun, ratio: float) -> slicing.SliceAxes:
        """The frame's slice orientation, bent toward the eye axis where `ratio` would composite some pixel
        that sees the box out of order (docs/design.md §3); the check is redone only when view or sun move."""
        cam = self.scene.camera
        key = (tuple(cam.view_vector), None if sun is None else tuple(sun), ratio)
        if self.ordered is None or self._ordered_key != key:
            if self._visible_dirs is None:
                dirs = cam.pixel_directions()
                t0, t1 = ray_box(cam.position, dirs, self.scene.box_min, self.scene.box_max)
                self._visible_dirs = dirs[t1 > t0]
            self.ordered = slicing.ordered_slice_axes(cam.view_vector, sun, ratio, self._visible_dirs)
            self._ordered_key = key
        return self.ordered.axes

    def extra_stats(self):
        out = {"renderer": renderer(self.ctx), "reused": [name for name, flag in (
            ("context", self.ctx_shared), ("density_texture", self.volume_shared)) if flag]}
        if self.ordered is not None:
            axes = self.ordered.axes
            out.update(case=axes.case, ratio_used=self.ordered.ratio_used,
                       order_violation_fraction=self.ordered.violation_fraction,
                       theta_e_deg=math.degrees(axes.theta_e), theta_s_deg=math.degrees(axes.theta_s))
        if self.scene.sun is not None:
            out["shadow_resolution"] = self.shadow_resolution()
        out["order"] = ORDER[self.p["integration"]] if self.p["attenuation"] == "exp" else 1
        return out

    def own(self, obj):
        self.owned.append(obj)
        return obj

    def set_common_uniforms(self, prog):
        s = self.scene
        set_uniforms(prog, u_box_min=s.box_min, u_box_size=s.box_max - s.box_min,
                     u_extinction=s.medium.extinction, u_albedo=s.medium.albedo, u_hg_g=s.medium.hg_g,
                     u_eye=s.camera.position, u_volume=0)
        if s.sun is not None:
            set_uniforms(prog, u_irradiance=s.sun.irradiance, u_sun=s.sun.direction)

    def upload_slices(self, stack: slicing.SliceStack, *progs):
        """One vertex buffer for every slice polygon of the frame (slice i is a range of it), and a vertex
        array per program over it, made again only when the buffer has to grow."""
        data = stack.vertices.tobytes()
        if self.vbo is None or self.vbo.size < len(data):
            for obj in [self.vbo, *self.vaos.values()] if self.vbo is not None else []:
                self.owned.remove(obj)
                obj.release()
            self.vbo = self.own(self.ctx.buffer(reserve=max(len(data), 12)))
            self.vaos = {id(p): self.own(self.ctx.vertex_array(p, [(self.vbo, "3f", "in_position")])) for p in progs}
            self.memory["slice_vertices"] = self.vbo.size
        self.vbo.write(data)
        return [self.vaos[id(p)] for p in progs]

    def clear_eye(self, back_to_front: bool):
        import moderngl

        self.eye_fbo.use()
        self.eye_fbo.clear(0.0, 0.0, 0.0, 1.0)  # radiance 0, view transmittance 1
        self.ctx.enable(moderngl.BLEND)
        self.ctx.blend_func = self.eye_blend(back_to_front)

    @staticmethod
    def eye_blend(back_to_front: bool):
        """The fragment writes (C, a). Back to front: S = C + a S, T = a T. Front to back: S = S + a* C,
        a* = a a* (alpha holds the accumulated view transmittance)."""
        import moderngl

        if back_to_front:
            return (moderngl.ONE, moderngl.SRC_ALPHA, moderngl.ZERO, moderngl.SRC_ALPHA)
        return (moderngl.DST_ALPHA, moderngl.ONE, moderngl.ZERO, moderngl.SRC_ALPHA)

    def timed(self, fn):
        """Run a frame's GL work inside a GPU timer query (one query object, reused every frame)."""
        if self.query is None:
            self.query = self.ctx.query(time=True)
        with self.query:
            fn()
        self.query_pending = True

    def finish(self):
        self.ctx.finish()
        gl.check(self.ctx, f"after set-up or a frame of method {self.name}")
        if self.query_pending:
            self.gpu_ns.append(self.query.elapsed)
            self.query_pending = False

    def read(self):
        cam = self.scene.camera
        rgba = read_rgba(self.eye_fbo, cam.width, cam.height)
        return rgba[..., :3], rgba[..., 3]

    def extra_timings(self):
        timed = self.gpu_ns[-self.measured_frames:] if self.measured_frames else self.gpu_ns
        return {"gpu_ms": float(np.median(timed)) / 1e6 if timed else None}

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
