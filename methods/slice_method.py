"""What every slice method shares (docs/design.md §3): parameters, context, density texture, eye target,
the blending of both cases, timer queries and resource accounting. Geometry comes from `slicing`."""

from __future__ import annotations

import numpy as np

from cloudbench.method import Method, Param

from . import gl, slicing
from .gl import PRECISION, acquire_context, acquire_volume, read_rgba, renderer, set_uniforms, texture_bytes

# The per-slice rules of docs/design.md §3, in the order of the shader's INTEGRATION define.
INTEGRATION = ("riemann", "exact_step", "exact", "analytic")
SLICE_PARAMS = (
    Param("slices", int, 200, "number of slices", lo=1, hi=16384),
    Param("integration", str, "exact", "per-slice rule (docs/design.md §3): riemann is the paper's; exact_step "
          "= exact view step, sun at the slice; exact = exact step with the sun half an interval in; analytic = "
          "both exponentials integrated", choices=INTEGRATION),
    Param("attenuation", str, "exp", "per-slice transmittance: exp, or linear 1 - sigma dt (explicit Euler)",
          choices=("exp", "linear")),
    Param("precision", int, 32, "bits per channel of eye and shadow buffers", choices=(8, 16, 32)),
    Param("shadow_resolution", int, 512, "shadow buffer size in texels per side", lo=1, hi=8192),
)


class GLSliceMethod(Method):
    """What every slice method shares: context, volume texture, eye target, uniforms, timer queries."""

    kind = "slice"
    warmup_frames = 2
    timed_frames = 7
    offline = False

    def __init__(self, scene, **params):
        super().__init__(scene, **params)
        self.ctx = None  # set up by setup_gl; None again after close
        self.ctx_shared = self.volume_shared = False
        self.owned: list = []  # GL objects this render made and releases; a shared context and volume are not
        self.gpu_ns: list[int] = []  # timer query results, one per frame

    @classmethod
    def session(cls):
        """Renders inside one session share a context and each scene's uploaded density texture."""
        return gl.sharing()

    def defines(self, **extra) -> dict:
        return {"ATTENUATION": self.p["attenuation"] == "linear", "INTEGRATION": INTEGRATION.index(
            self.p["integration"]), "PHASE": self.scene.medium.phase == "hg", **extra}

    def setup_gl(self):
        s = self.scene
        self.ctx, self.ctx_shared = acquire_context()
        self.volume, self.volume_shared = acquire_volume(self.ctx, s)
        self.memory["density_texture"] = texture_bytes(self.volume)
        dtype, _ = PRECISION[self.p["precision"]]
        cam = s.camera
        self.eye_target = self.own(self.ctx.texture((cam.width, cam.height), 4, dtype=dtype))
        self.eye_fbo = self.own(self.ctx.framebuffer([self.eye_target]))
        self.memory["eye_buffer"] = texture_bytes(self.eye_target)
        self.vbo, self.vaos = None, {}
        self.query, self.query_pending = None, False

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

    def extra_stats(self):
        reused = [name for name, flag in (("context", self.ctx_shared), ("density_texture", self.volume_shared))
                  if flag]
        return {"renderer": renderer(self.ctx), "reused": reused}

    def close(self):
        ctx = self.ctx
        if ctx is None:
            return
        for obj in reversed(self.owned):
            obj.release()
        self.owned = []
        if not self.volume_shared:
            self.volume.release()
        if not self.ctx_shared:
            ctx.release()
        self.ctx = None
