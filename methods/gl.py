"""Headless OpenGL through moderngl: context, shader sources, float targets and their byte sizes."""

from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np

from cloudbench.errors import EnvironmentError_

from . import slicing
from .base import Method, Param

SHADER_DIR = Path(__file__).resolve().parent / "shaders"
MESA_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri"

# precision parameter (bits per channel) -> moderngl dtype and bytes per channel
PRECISION = {8: ("f1", 1), 16: ("f2", 2), 32: ("f4", 4)}


def create_context():
    """A standalone OpenGL 4.3+ core context over EGL: Mesa llvmpipe on a CPU, the driver on a GPU."""
    try:
        import moderngl
    except ImportError as exc:
        raise EnvironmentError_(f"no GL: moderngl is not importable ({exc})") from None
    try:
        ctx = moderngl.create_standalone_context(backend="egl", require=430)
    except Exception as exc:  # moderngl/glcontext raise bare Exceptions with the EGL error
        raise EnvironmentError_(f"no GL context over EGL ({str(exc).splitlines()[0] if str(exc) else exc!r}); "
                                f"on Debian install {MESA_PACKAGES}") from None
    return ctx


def renderer(ctx) -> str:
    info = ctx.info
    return f"{info.get('GL_RENDERER', '?')} | {info.get('GL_VERSION', '?')}"


def program(ctx, vertex: str, fragment: str, defines: dict | None = None):
    """Compile shaders from methods/shaders/, with `common.glsl` and #defines spliced in after #version."""
    common = (SHADER_DIR / "common.glsl").read_text()
    header = "#version 430 core\n" + "".join(f"#define {k} {int(v)}\n" for k, v in (defines or {}).items())

    def source(name: str, with_common: bool) -> str:
        return header + (common if with_common else "") + (SHADER_DIR / name).read_text()

    return ctx.program(vertex_shader=source(vertex, False), fragment_shader=source(fragment, True))


def texture_bytes(tex) -> int:
    """Bytes a texture occupies: texels times components times bytes per component."""
    dims = tex.size if len(tex.size) == 3 else (*tex.size, 1)
    itemsize = {"f1": 1, "f2": 2, "f4": 4, "u1": 1, "u2": 2, "u4": 4, "i1": 1, "i2": 2, "i4": 4}[tex.dtype]
    return int(np.prod(dims)) * tex.components * itemsize


def read_rgba(fbo, width: int, height: int) -> np.ndarray:
    """(height, width, 4) float32 with row 0 at the top (GL's row 0 is the bottom)."""
    raw = fbo.read(components=4, dtype="f4")
    return np.frombuffer(raw, dtype=np.float32).reshape(height, width, 4)[::-1].copy()


def set_uniforms(prog, **values) -> None:
    """Set uniforms by name; ones the compiler removed for this variant (#defines) are skipped. 4x4
    numpy matrices are row-major here and uploaded transposed (GLSL is column-major)."""
    for name, value in values.items():
        if name not in prog:
            continue
        if isinstance(value, np.ndarray) and value.shape == (4, 4):
            prog[name].write(value.T.astype("f4").tobytes())
        elif isinstance(value, np.ndarray):
            prog[name].value = tuple(float(x) for x in value)
        else:
            prog[name].value = value


# ---------------------------------------------------------------------------- sharing across renders

_shared: dict | None = None


@contextlib.contextmanager
def sharing():
    """Within this block, GL methods share one context and one uploaded density texture per scene, so a
    sweep over slice counts uploads its volume once. Outside it every render owns its resources."""
    global _shared
    if _shared is not None:  # nested: the outer block owns the resources
        yield
        return
    _shared = {"ctx": None, "volumes": {}}
    try:
        yield
    finally:
        for tex in _shared["volumes"].values():
            tex.release()
        if _shared["ctx"] is not None:
            _shared["ctx"].release()
        _shared = None


def acquire_context():
    """(context, shared?)"""
    if _shared is None:
        return create_context(), False
    if _shared["ctx"] is None:
        _shared["ctx"] = create_context()
    return _shared["ctx"], True


def acquire_volume(ctx, scene):
    """The scene's density as a 3-D float texture, LINEAR + CLAMP_TO_EDGE (the scene model). (tex, shared?)"""
    key = scene.content_hash()
    if _shared is not None and key in _shared["volumes"]:
        return _shared["volumes"][key], True
    zyx = np.ascontiguousarray(scene.density.transpose(2, 1, 0), dtype=np.float32)
    tex = ctx.texture3d(scene.resolution, 1, zyx.tobytes(), dtype="f4")
    tex.repeat_x = tex.repeat_y = tex.repeat_z = False
    if _shared is not None:
        _shared["volumes"][key] = tex
        return tex, True
    return tex, False


# ---------------------------------------------------------------------------- the slice methods' base

INTEGRATION = ("riemann", "exact_step", "exact", "analytic")
SLICE_PARAMS = (
    Param("slices", int, 200, "number of slices", lo=1, hi=16384),
    Param("integration", str, "exact", "per-slice rule (DESIGN 3): riemann is the paper's; exact = exact step "
          "with the sun half an interval in; analytic = both exponentials integrated", choices=INTEGRATION),
    Param("attenuation", str, "exp", "per-slice transmittance: exp, or linear 1 - sigma dt (explicit Euler)",
          choices=("exp", "linear")),
    Param("precision", int, 32, "bits per channel of eye and shadow buffers", choices=(8, 16, 32)),
    Param("shadow_resolution", int, 512, "shadow buffer size in texels per side", lo=1, hi=8192),
)


class GLSliceMethod(Method):
    """What every slice method shares: context, volume texture, eye target, uniforms, timer queries."""

    warmup_frames = 2
    timed_frames = 7
    offline = False

    def defines(self, **extra) -> dict:
        return {"ATTENUATION": self.p["attenuation"] == "linear", "INTEGRATION": INTEGRATION.index(
            self.p["integration"]), "PHASE": self.scene.medium.phase == "hg", **extra}

    def setup_gl(self):
        s = self.scene
        self.owned = []  # GL objects this render made and releases; a shared context and volume are not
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
        self.gpu_ns: list[int] = []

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
        timed = self.gpu_ns[-getattr(self, "measured_frames", len(self.gpu_ns)):]
        return {"gpu_ms": float(np.median(timed)) / 1e6 if timed else None}

    def extra_stats(self):
        reused = [name for name, flag in (("context", self.ctx_shared), ("density_texture", self.volume_shared))
                  if flag]
        return {"renderer": renderer(self.ctx), "reused": reused}

    def close(self):
        ctx = getattr(self, "ctx", None)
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
