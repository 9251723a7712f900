"""Headless OpenGL through moderngl, for every GL method: context, shader sources, float targets and their byte
sizes, error checks, and the resources that renders in one session share."""

from __future__ import annotations

import contextlib
import functools
import os
import re
import time
from importlib import resources
from pathlib import Path

import numpy as np

from cloudbench.errors import EnvironmentError_

SHADER_DIR = Path(str(resources.files(__package__).joinpath("shaders")))  # package data
MESA_PACKAGES = "libegl1 libegl-mesa0 libgl1-mesa-dri"
EGL_DEVICE_VARIABLE = "CLOUDBENCH_EGL_DEVICE"  # EGL device index; unset: the first device EGL offers

# precision parameter (bits per channel) -> moderngl dtype and bytes per channel
PRECISION = {8: ("f1", 1), 16: ("f2", 2), 32: ("f4", 4)}


def create_context():
    """A standalone OpenGL 4.3+ core context over EGL: Mesa llvmpipe on a CPU, the driver on a GPU."""
    try:
        import moderngl
    except ImportError as exc:
        raise EnvironmentError_(f"no GL: moderngl is not importable ({exc})") from None
    kwargs = {}
    if os.environ.get(EGL_DEVICE_VARIABLE):  # which EGL device (GPU) on a machine with several
        try:
            kwargs["device_index"] = int(os.environ[EGL_DEVICE_VARIABLE])
        except ValueError:
            raise EnvironmentError_(f"{EGL_DEVICE_VARIABLE} = {os.environ[EGL_DEVICE_VARIABLE]!r}: not a device "
                                    f"index (0, 1, ...)") from None
    try:
        ctx = moderngl.create_standalone_context(backend="egl", require=430, **kwargs)
    except Exception as exc:  # moderngl/glcontext raise bare Exceptions with the EGL error
        raise EnvironmentError_(f"no GL context over EGL ({str(exc).splitlines()[0] if str(exc) else exc!r}); "
                                f"on Debian install {MESA_PACKAGES}") from None
    return ctx


# What a method may allocate when `memory_budget_mb` is 0. Core GL cannot ask a device for its memory, so
# the default is a stated assumption; anything the driver still rejects is caught by `check` (GL_OUT_OF_MEMORY).
SOFTWARE_BUDGET_MB = 1536  # llvmpipe: one texture of 2 GiB or more fails with GL_OUT_OF_MEMORY (measured)
HARDWARE_BUDGET_MB = 8192
# llvmpipe ends every loop of a shader invocation once all its loops together have run this many iterations
# (gallivm's LP_MAX_TGSI_LOOP_ITERATIONS, shared between the loops of a shader), silently: a ray march of
# 1600 steps x 256 light steps came out with 34 of 4096 pixels wrong (measured). GL cannot report it.
LLVMPIPE_LOOP_ITERATIONS = 65535


@functools.lru_cache(maxsize=1)
def device_limits() -> dict:
    """The device's texture size limits and default memory budget, from the session's context or a
    temporary one (one device per process)."""
    ctx, shared = acquire_context()
    try:
        info = ctx.info
        software = "llvmpipe" in str(info.get("GL_RENDERER", "")).lower()
        return {"max_texture_size": int(info["GL_MAX_TEXTURE_SIZE"]),
                "max_3d_texture_size": int(info["GL_MAX_3D_TEXTURE_SIZE"]),
                "budget_mb": SOFTWARE_BUDGET_MB if software else HARDWARE_BUDGET_MB,
                "loop_iterations": LLVMPIPE_LOOP_ITERATIONS if software else None,
                "renderer": renderer(ctx)}
    finally:
        if not shared:
            ctx.release()


# The timer calibration: a fill whose cost the driver cannot hide, grown until its wall time is at least this
# (long enough that submission and the finish's latency are a small part of it), and the share of that wall
# time a timer query that measures the device must report. llvmpipe answers before its deferred rasterisation
# runs (fig4 had BR at 24.7 ms "gpu" against 473 ms wall), or 2^32 - 1 ns, no time.
TIMER_CALIBRATION_MS = 20.0
TIMER_MIN_SHARE = 0.8
_CALIBRATION_FRAG = """#version 430 core
uniform int u_iterations;
out vec4 colour;
void main() {
    float x = gl_FragCoord.x * 1e-3;
    for (int i = 0; i < u_iterations; ++i) x = fract(x * 1.37 + 0.11);
    colour = vec4(x);
}
"""


def _timer_calibration(ctx) -> tuple[bool, str]:
    import moderngl

    prog = ctx.program(vertex_shader=_header({}) + (SHADER_DIR / "fullscreen.vert").read_text(),
                       fragment_shader=_CALIBRATION_FRAG)
    vao = ctx.vertex_array(prog, [])
    # many tiles, as a frame has: llvmpipe's query covers one rasteriser thread's share of a multi-tile draw
    # (measured: raymarch 33.8 ms against 65.7 ms wall at 128x128, two threads), all of a one-tile draw's
    target = ctx.texture((512, 512), 4, dtype="f4")
    fbo = ctx.framebuffer([target])
    query = ctx.query(time=True)
    try:
        fbo.use()
        iterations, wall_ms, elapsed_ms = 1, 0.0, 0.0
        # llvmpipe caps one invocation's loop iterations at LLVMPIPE_LOOP_ITERATIONS: grow the draw count past it
        draws = 1
        while wall_ms < TIMER_CALIBRATION_MS and draws <= 1 << 16:
            ctx.finish()
            prog["u_iterations"].value = iterations
            t0 = time.perf_counter()
            with query:
                for _ in range(draws):
                    vao.render(moderngl.TRIANGLES, vertices=3)
            ctx.finish()
            wall_ms = (time.perf_counter() - t0) * 1e3
            elapsed_ms = query.elapsed / 1e6
            if iterations < 4096:
                iterations *= 4
            else:
                draws *= 2
        return timer_verdict(elapsed_ms, wall_ms)
    finally:
        for obj in (fbo, target, vao, prog):  # a moderngl Query has no release; it goes with the context
            obj.release()


def timer_verdict(elapsed_ms: float, wall_ms: float) -> tuple[bool, str]:
    """Whether a timer query's `elapsed_ms` for the calibration fill measures the device, whose fill took
    `wall_ms` from the first command to the end of glFinish; and why, in words for the report."""
    said = f"the timer query answered {elapsed_ms:.3g} ms for a fill that took {wall_ms:.3g} ms wall"
    if not 0.0 < elapsed_ms < (2**32 - 1) / 1e6 or not wall_ms >= TIMER_CALIBRATION_MS:
        return False, f"{said}: no time; it does not measure device time on this driver"
    if elapsed_ms < TIMER_MIN_SHARE * wall_ms or elapsed_ms > 1.05 * wall_ms:
        return False, f"{said} (outside {TIMER_MIN_SHARE:g}x to 1.05x): it does not measure device time"
    return True, f"{said}: it measures device time"


def timer_measures_device(ctx) -> tuple[bool, str]:
    """Whether this driver's GL_TIME_ELAPSED queries measure device time, and the calibration that says so:
    a fill grown until it takes TIMER_CALIBRATION_MS of wall time must be timed at no less than
    TIMER_MIN_SHARE of that (and not more than it). Once per process and renderer."""
    name = renderer(ctx)
    if name not in _timer_verdicts:
        if any(soft in name.lower() for soft in ("llvmpipe", "softpipe", "swrast")):
            # a software rasteriser has no device to time; the calibration agrees (measured), this makes it a rule
            _timer_verdicts[name] = (False, f"{name.split(' |')[0]} is a software rasteriser: its timer queries "
                                            f"do not measure a device, {_timer_calibration(ctx)[1]}")
        else:
            _timer_verdicts[name] = _timer_calibration(ctx)
    return _timer_verdicts[name]


_timer_verdicts: dict[str, tuple[bool, str]] = {}


def check(ctx, what: str) -> None:
    """Fail on the context's error state: GL reports a failed allocation or draw only there, and an image
    rendered after one is silently wrong (a shadow volume that was never allocated renders black)."""
    err = ctx.error
    if err != "GL_NO_ERROR":
        raise EnvironmentError_(f"GL error {err} {what}")


def describe(obj) -> str:
    """`1024x1024x511 texels, 1 x f4 = 2044.0 MiB` for an error message."""
    if hasattr(obj, "components"):
        dims = "x".join(map(str, obj.size))
        return f"{dims} texels, {obj.components} x {obj.dtype} = {texture_bytes(obj) / 2**20:.1f} MiB"
    return f"{getattr(obj, 'size', '?')} bytes"


def renderer(ctx) -> str:
    info = ctx.info
    return f"{info.get('GL_RENDERER', '?')} | {info.get('GL_VERSION', '?')}"


@functools.cache
def _shader_text(path: Path) -> str:
    # read once a process: a sequence's every update looks its kept programs up by their sources, and reading
    # six files each time was 0.7 ms of an orbit frame's 2.5 ms update, work no renderer does between frames
    # (keyed by the full path, so a SHADER_DIR pointed elsewhere reads its own files)
    return path.read_text()


def _source(name: str, header: str, with_common: bool, counting: bool, compute: bool = False) -> str:
    """#version, #defines, common.glsl, the shader; a counting variant renames the shader's main and wraps
    it in one that adds the invocation's counts to cost_counts (common.glsl)."""
    common = _shader_text(SHADER_DIR / "common.glsl") if with_common else ""
    body = _shader_text(SHADER_DIR / name)
    if not counting:
        return header + common + body
    lane = "gl_LocalInvocationIndex" if compute else "uint(gl_FragCoord.x) * 7u + uint(gl_FragCoord.y) * 13u"
    return header + common + "#define main cost_shaded_main\n" + body + _COUNTING_MAIN.replace("LANE", lane)


# Counts go to one of COST_SPREAD slots per program, picked by pixel or invocation: every invocation adding
# to the same words serialises on one cache line. Each count is 64 bits, (low, high) words with the carry
# taken by the add that wraps the low word: SVS at 4096 slices shades about 9e9 light fragments a frame.
COST_SPREAD = 64
COST_WORDS = 6  # per program and slot: invocations, 3-D fetches, 2-D fetches, each (low, high)
_COUNTING_MAIN = f"""
#undef main
void cost_add(uint i, uint x) {{
    if (x == 0u) return;
    uint old = atomicAdd(cost_counts[i], x);
    if (old > 0xFFFFFFFFu - x) atomicAdd(cost_counts[i + 1u], 1u);
}}
void main() {{
    cost_shaded_main();
    uint base = (uint(u_count_slot) * {COST_SPREAD}u + ((LANE) & {COST_SPREAD - 1}u)) * {COST_WORDS}u;
    cost_add(base, 1u);
    cost_add(base + 2u, cost_fetch3d);
    cost_add(base + 4u, cost_fetch2d);
}}
"""


def _header(defines: dict | None) -> str:
    # int-like values (flags, indices) or words (an image format)
    return "#version 430 core\n" + "".join(f"#define {k} {v if isinstance(v, str) else int(v)}\n"
                                           for k, v in (defines or {}).items())


_UNIFORM = re.compile(r"\buniform\s+([^;{]*?)\s*;")


def declared_uniforms(*sources: str) -> frozenset:
    """The names of the uniforms the sources declare (`uniform [qualifiers] type name[N];`)."""
    names = set()
    for src in sources:
        for decl in _UNIFORM.findall(re.sub(r"//[^\n]*", "", src)):
            names.add(re.findall(r"\w+", re.sub(r"\[[^\]]*\]", "", decl))[-1])
    return frozenset(names)


@functools.lru_cache(maxsize=1)
def all_declared_uniforms() -> frozenset:
    """Every uniform some shader of methods/shaders/ declares: what a broadcast may name."""
    return declared_uniforms(*(path.read_text() for path in sorted(SHADER_DIR.iterdir()) if path.is_file()))


def program(ctx, vertex: str, fragment: str, defines: dict | None = None):
    """Compile shaders from methods/shaders/, with `common.glsl` and #defines spliced in after #version; the
    session's compiled copy where there is one (`sharing`)."""
    header, counting = _header(defines), bool((defines or {}).get("COUNT_FETCHES"))
    sources = {"vertex_shader": _source(vertex, header, False, False),
               "fragment_shader": _source(fragment, header, True, counting)}
    return _compiled(ctx, sources, lambda: ctx.program(**sources))


def compute_program(ctx, shader: str, defines: dict | None = None):
    """A compute shader from methods/shaders/, with `common.glsl` and #defines, like `program`."""
    sources = {"compute_shader": _source(shader, _header(defines), True,
                                         bool((defines or {}).get("COUNT_FETCHES")), compute=True)}
    return _compiled(ctx, sources, lambda: ctx.compute_shader(sources["compute_shader"]))


def _compiled(ctx, sources: dict, compile_):
    """One compiled program per source text per session: llvmpipe takes tens of milliseconds a compile, and a
    stability run renders hundreds of cells with a handful of variants. A program taken from the session has
    every uniform reset to 0, as a fresh one has (GL zeroes a linked program's uniforms), so a render never
    sees its predecessor's values. Outside a session the caller owns (and releases) the program.
    Returns the program; `is_shared(prog)` says whether the session owns it."""
    key = (id(ctx), tuple(sorted(sources.items())))
    if _shared is not None and _shared["ctx"] is ctx and key in _shared["programs"]:
        prog = _shared["programs"][key]
        _zero_uniforms(prog)
        return prog
    prog = compile_()
    prog.extra = {"uniforms": declared_uniforms(*sources.values()), "shared": False}
    if _shared is not None and _shared["ctx"] is ctx:
        prog.extra["shared"] = True
        _shared["programs"][key] = prog
    return prog


def is_shared(prog) -> bool:
    return bool((prog.extra or {}).get("shared"))


def _zero_uniforms(prog) -> None:
    import moderngl

    for name in prog:
        member = prog[name]
        if isinstance(member, moderngl.Uniform):
            member.write(bytes(len(member.read())))


def copy_uniforms(source, target) -> None:
    """Every uniform value of `source` that `target` also has (a variant of the same shaders)."""
    import moderngl

    for name in source:
        member = source[name]
        if isinstance(member, moderngl.Uniform) and name in target:
            target[name].write(member.read())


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
    """Set uniforms by name. A name the program's sources do not declare is an error (a misspelt uniform would
    otherwise stay 0, silently); one they declare but the compiler removed for this variant (#defines) is
    skipped. 4x4 numpy matrices are row-major here and uploaded transposed (GLSL is column-major)."""
    _set(prog, (prog.extra or {}).get("uniforms"), values)


def broadcast_uniforms(prog, **values) -> None:
    """`set_uniforms` for values every program of a method gets (the scene's): a name need only be declared by
    some shader of methods/shaders/, since not every program reads every scene value."""
    _set(prog, all_declared_uniforms(), values)


def _set(prog, known, values: dict) -> None:
    for name, value in values.items():
        if name not in prog:
            if known is not None and name not in known:
                raise ValueError(f"uniform {name!r} is declared by no shader of this program: misspelt? "
                                 f"(declared: {', '.join(sorted(known))})")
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
    # the context, each scene's density texture, each compiled program, each draw sequence's counted cost
    _shared = {"ctx": create_context(), "volumes": {}, "programs": {}, "counted": {}}  # a missing GL fails now
    try:
        yield
    finally:
        for obj in [*_shared["volumes"].values(), *_shared["programs"].values()]:
            obj.release()
        _shared["ctx"].release()
        _shared = None


def session_cache(name: str) -> dict | None:
    """A dict that lives as long as the session (`sharing`), or None outside one."""
    return None if _shared is None else _shared[name]


def acquire_context():
    """(context, shared?)"""
    if _shared is None:
        return create_context(), False
    return _shared["ctx"], True


def upload_volume(ctx, scene, texture=None):
    """The scene's density for one render alone (a sequence's frame, which the next replaces): written into
    `texture` where its resolution is the scene's, else into a new texture (and `texture` is released).
    (tex, shared?) with shared False: the render releases it."""
    zyx = np.ascontiguousarray(scene.density.transpose(2, 1, 0), dtype=np.float32)
    if texture is not None and tuple(texture.size) == tuple(scene.resolution):
        texture.write(zyx.tobytes())
        return texture, False
    if texture is not None:
        texture.release()
    tex = ctx.texture3d(scene.resolution, 1, zyx.tobytes(), dtype="f4")
    tex.repeat_x = tex.repeat_y = tex.repeat_z = False
    return tex, False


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
