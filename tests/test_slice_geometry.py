"""Slice polygons made on the GPU (shaders/slice.vert) against the CPU reference (slicing.clip_plane_to_box):
captured by transform feedback, every slice of every orientation is the reference polygon, in fan order,
its unused vertices repeating the last; and a frame issues no per-slice geometry from Python."""

from __future__ import annotations

import cProfile
import pstats

import numpy as np
import pytest

from cloudbench.method import render
from cloudbench.methods import gl, slicing
from cloudbench.plugins import get_method
from cloudbench.scene import load_scene

from .conftest import make_scene

K = slicing.SLICE_POLYGON_VERTICES


def _gpu_polygons(plan: slicing.SlicePlan) -> np.ndarray:
    """(n, 6, 3): the world positions slice.vert gives slice i's six vertices, captured by transform feedback."""
    import moderngl

    ctx = gl.create_context()
    try:
        ctx.simple_framebuffer((1, 1)).use()  # a surfaceless context has no default framebuffer to draw with
        src = "#version 430 core\n" + (gl.SHADER_DIR / "slice.vert").read_text()
        prog = ctx.program(vertex_shader=src, varyings=["v_world"])
        gl.set_uniforms(prog, u_slice_normal=plan.normal, u_slice_s_min=plan.s_min, u_slice_spacing=plan.spacing,
                        u_slice_lo=plan.lo, u_slice_hi=plan.hi, u_clip_from_world=np.eye(4))
        vbo = ctx.buffer(slicing.slice_vertex_index(plan.n).tobytes())
        out = ctx.buffer(reserve=plan.n * K * 12)
        vao = ctx.vertex_array(prog, [(vbo, "2f", "in_slice")])
        vao.transform(out, mode=moderngl.POINTS, vertices=plan.n * K)
        return np.frombuffer(out.read(), np.float32).reshape(plan.n, K, 3).astype(np.float64)
    finally:
        ctx.release()


def _fan_area(points: np.ndarray) -> float:
    return 0.5 * sum(np.linalg.norm(np.cross(points[k] - points[0], points[k + 1] - points[0]))
                     for k in range(1, len(points) - 1))


def _unit(*v):
    v = np.array(v, np.float64)
    return v / np.linalg.norm(v)


BOXES = [(np.array([-1.0, -1.0, -0.5]), np.array([1.0, 1.0, 0.5])),
         (np.array([-0.31, 0.02, -0.45]), np.array([0.27, 0.4, -0.05])),  # an occupied box inside a scene's
         (np.array([-200.0, -200.0, 0.0]), np.array([200.0, 200.0, 1.0]))]  # a thin deck
NORMALS = [_unit(0, 0, 1), _unit(1, 0, 0), _unit(1, 1, 1), _unit(-1, 1, 1), _unit(0.3, -0.8, 0.5),
           _unit(-0.054, 0.722, 0.690), _unit(1e-4, 0.0, -1.0), _unit(0.6, 0.8, 0.0)]


@pytest.mark.parametrize("box", range(len(BOXES)))
@pytest.mark.parametrize("normal", range(len(NORMALS)))
def test_gpu_slice_polygons_are_the_cpu_reference(box, normal):
    lo, hi = BOXES[box]
    n = NORMALS[normal]
    plan = slicing.slice_plan(n, 37, lo, hi)
    gpu = _gpu_polygons(plan)
    corners = slicing.box_corners(lo, hi)
    scale = float(np.max(hi - lo))
    # float32 on the GPU against float64 here; 4e-6 of the box: a few float32 roundings of its coordinates
    tol = 4e-6 * max(scale, float(np.max(np.abs(corners))))
    for i in range(plan.n):
        ref = slicing.clip_plane_to_box(n, plan.plane(i), corners)
        assert 3 <= len(ref) <= K
        # the reference polygon's vertices, in the reference's order up to where the fan starts
        fan = gpu[i, : len(ref)]
        start = int(np.argmin(np.linalg.norm(ref - fan[0], axis=1)))
        np.testing.assert_allclose(fan, np.roll(ref, -start, axis=0), atol=tol, err_msg=f"slice {i}")
        np.testing.assert_allclose(gpu[i, len(ref):], np.broadcast_to(gpu[i, len(ref) - 1], (K - len(ref), 3)),
                                   atol=0.0, err_msg=f"slice {i}: unused vertices must repeat the last")
        assert _fan_area(gpu[i]) == pytest.approx(_fan_area(ref), rel=1e-4, abs=tol * scale)


def test_a_plane_that_misses_the_box_draws_nothing():
    lo, hi = BOXES[0]
    plan = slicing.slice_plan(_unit(0.3, -0.8, 0.5), 8, lo, hi)
    outside = slicing.SlicePlan(plan.normal, plan.s_min + 10.0, plan.spacing, plan.n, plan.lo, plan.hi)
    gpu = _gpu_polygons(outside)
    assert np.all(gpu == gpu[:, :1])  # every vertex of a slice at one point: no area, no fragment


def test_a_frame_runs_no_slice_geometry_in_python():
    """The frame's Python is draws, uniforms and target switches: slicing's polygon code never runs in one
    (before: 60% of svs's 8x8 frame was slice_stack / clip_plane_to_box, the rest 400 draws)."""
    scene = load_scene("cumulus", ["camera.resolution=[8,8]"])
    params = {"slices": 200, "shadow_resolution": 8}
    profile = cProfile.Profile()
    profile.enable()
    render(get_method("svs"), scene, params, warmup=1, frames=3)
    profile.disable()
    stats = pstats.Stats(profile).stats
    called = {f"{fn[0].rsplit('/', 1)[-1]}:{fn[2]}" for fn in stats}
    assert not called & {"slicing.py:clip_plane_to_box", "slicing.py:slice_stack"}, called & {
        "slicing.py:clip_plane_to_box", "slicing.py:slice_stack"}


@pytest.mark.parametrize("method", ["svs", "half_angle", "behrens_ratering"])
def test_a_frame_uploads_nothing(method, monkeypatch):
    """The slice index buffer is made at set-up; no frame writes a buffer."""
    import moderngl

    scene = make_scene(resolution=(8, 8))
    writes = []
    original = moderngl.Buffer.write
    monkeypatch.setattr(moderngl.Buffer, "write", lambda self, *a, **kw: (writes.append(1), original(self, *a, **kw)))
    cls = get_method(method)
    m = cls(scene, slices=16)
    try:
        m.setup()
        m.finish()
        before = len(writes)
        for _ in range(3):
            m.frame()
            m.finish()
        assert len(writes) == before
    finally:
        m.close()
