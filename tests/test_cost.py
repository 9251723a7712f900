"""The cost that does not depend on the rasteriser (docs/design.md §11): the counting frame's fragment and
fetch counts against counts computed in numpy from the geometry on tiny scenes, and the samples-passed
query against the counter."""

from __future__ import annotations

import numpy as np
import pytest

from cloudbench.method import render
from cloudbench.methods import slicing
from cloudbench.methods.geometry import ray_box
from cloudbench.plugins import get_method

from .conftest import make_scene

W, H = 24, 16


@pytest.fixture(scope="module")
def tiny():
    return make_scene(resolution=(W, H))


def _covered(clip_from_world: np.ndarray, triangles: np.ndarray, width: int, height: int) -> int:
    """Pixel centres inside the projected triangles (GL's rule up to ties on shared edges)."""
    xyzw = np.c_[triangles, np.ones(len(triangles))] @ clip_from_world.T
    screen = (xyzw[:, :2] / xyzw[:, 3:] + 1.0) / 2.0 * np.array([width, height])
    px, py = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    total = 0
    for a, b, c in screen.reshape(-1, 3, 2):
        def edge(p, q):
            return (q[0] - p[0]) * (py - p[1]) - (q[1] - p[1]) * (px - p[0])
        e = np.stack([edge(a, b), edge(b, c), edge(c, a)])
        total += int((np.all(e >= 0, axis=0) | np.all(e <= 0, axis=0)).sum())
    return total


def test_raymarch_fetches_match_the_interval_count(tiny):
    """Homogeneous box, no early termination: every interval a ray crosses costs one density fetch and
    light_steps more toward the sun."""
    steps, light = 20, 5
    r = render(get_method("raymarch"), tiny, {"steps": steps, "light_steps": light, "min_transmittance": 0.0},
               warmup=0, frames=1, count=True)
    intervals = _intervals(tiny, steps)
    assert r.stats["texture_fetches_3d"] == intervals * (1 + light) and r.stats["texture_fetches_2d"] == 0
    assert r.stats["fragments_query"] == r.stats["fragments_counted"] == W * H * r.stats["march_passes"]
    assert r.stats["draw_calls"] == r.stats["march_passes"]


def test_raymarch_light_volume_fetches(tiny):
    params = {"steps": 20, "shadow": "volume", "shadow_resolution": 8, "light_steps": 3, "min_transmittance": 0.0}
    r = render(get_method("raymarch"), tiny, params, warmup=0, frames=1, count=True)
    # one dispatch per layer of 8 x 8 texels, each texel marching 3 steps; the march reads the volume once
    # per interval besides the density
    assert r.stats["dispatches"] == 8 and r.stats["compute_invocations"] == 8 * 8 * 8
    assert r.stats["program_fetches_light"] == 8 * 8 * 8 * 3
    assert r.stats["program_fetches_march"] == 2 * _intervals(tiny, 20)


def _intervals(scene, steps) -> int:
    """Every ray that crosses the occupied box marches its chord in `steps` intervals (docs/design.md §9)."""
    cam = scene.camera
    t0, t1 = ray_box(cam.position, cam.pixel_directions(), *scene.occupied_box)
    return int((t1 > t0).sum()) * steps


def test_svs_fragments_and_fetches_match_the_geometry(tiny):
    svs = get_method("svs")
    slices, res = 8, 32
    r = render(svs, tiny, {"slices": slices, "shadow_resolution": res}, warmup=0, frames=1, count=True)
    m = svs(tiny, slices=slices, shadow_resolution=res)
    axes = m.frame_axes(tiny.sun.direction, m.p["ratio"])
    stack = slicing.slice_stack(axes.normal, slices, tiny.box_min, tiny.box_max)
    eye = _covered(slicing.view_projection(tiny.camera, tiny.box_min, tiny.box_max), stack.vertices, W, H)
    light_frame = slicing.light_frame(tiny.sun.direction, tiny.box_min, tiny.box_max)
    light = _covered(slicing.light_projection(light_frame), stack.vertices, res, res)
    s = r.stats
    assert abs(s["program_invocations_eye"] - eye) <= 0.01 * eye, (s["program_invocations_eye"], eye)
    assert abs(s["program_invocations_light"] - light) <= 0.01 * light, (s["program_invocations_light"], light)
    shaded = s["program_invocations_eye"] + s["program_invocations_light"]
    assert s["fragments_query"] == s["fragments_counted"] == shaded
    # the eye pass reads density and shadow buffer, the light pass density only
    assert s["texture_fetches_3d"] == s["program_invocations_eye"] + s["program_invocations_light"]
    assert s["texture_fetches_2d"] == s["program_invocations_eye"]
    drawn = int((stack.count > 0).sum())
    assert s["draw_calls"] == 2 * drawn and s["target_switches"] == 1 + 2 * drawn


def test_behrens_ratering_counts_both_passes(tiny):
    br = get_method("behrens_ratering")
    r = render(br, tiny, {"slices": 6, "light_slices": 5, "shadow_resolution": 16}, warmup=0, frames=1, count=True)
    s = r.stats
    assert s["copies"] == 5 + 1  # layer 0 and one per light slice
    assert s["texture_fetches_3d"] == 2 * s["program_invocations_eye"] + s["program_invocations_light"]
    assert s["fragments_query"] == s["fragments_counted"]
    cached = render(br, tiny, {"slices": 6, "light_slices": 5, "shadow_resolution": 16, "cache_shadow_volume": True},
                    warmup=0, frames=1, count=True).stats
    assert cached["program_invocations_light"] == 0 and cached["copies"] == 0  # pass 1 ran in set-up only


@pytest.mark.parametrize("name", ["svs", "behrens_ratering"])
def test_floor_shaders_fetch_what_the_method_fetches(tiny, name):
    """The fill-rate floor is only a floor if its shaders make the method's fetches: counted in a frame
    of FLOOR programs, per program, they equal the method's own counting frame."""
    m = get_method(name)(tiny, slices=12, shadow_resolution=32)
    try:
        m.setup()
        m.frame()
        m.finish()
        m.count_frame()
        plain = {k: v for k, v in m.cost.items() if k.startswith("program_")}
        m.count_frame(floor=True)
        floor = {k: v for k, v in m.cost.items() if k.startswith("program_")}
    finally:
        m.close()
    assert floor == plain and len(plain) == 4 and all(plain.values())


def test_floor_frames_time_the_fetch_only_shaders(tiny):
    r = render(get_method("svs"), tiny, {"slices": 16}, warmup=0, frames=1, floor_frames=2, count=True)
    assert r.timings["floor_frame_ms"] > 0
    assert r.timings["fill_rate_floor_ratio"] == pytest.approx(r.timings["frame_ms"] / r.timings["floor_frame_ms"])
    march = render(get_method("raymarch"), tiny, {}, warmup=0, frames=1, floor_frames=2)
    assert "floor_frame_ms" not in march.timings and "texture_fetches" not in march.stats  # not counted


def test_timer_verdict_trusts_only_a_query_that_tracks_the_wall_time():
    from cloudbench.methods import gl

    assert gl.timer_verdict(19.5, 20.5)[0]  # a device: the fill is nearly all of the wall time
    assert not gl.timer_verdict(4.46, 36.5)[0]  # llvmpipe, measured: it answers before its rasteriser has run
    assert not gl.timer_verdict((2**32 - 1) / 1e6, 24.4)[0]  # llvmpipe with one thread, measured: 2^32 - 1 ns
    assert not gl.timer_verdict(0.0, 30.0)[0] and not gl.timer_verdict(40.0, 30.0)[0]
    assert not gl.timer_verdict(5.0, 5.1)[0]  # a fill too short to tell the device from the submission


@pytest.mark.parametrize("method", ["svs", "behrens_ratering", "raymarch"])
def test_every_gl_frame_has_its_issue_time_and_llvmpipe_no_device_time(tiny, method):
    """fig4 published gpu_ms from llvmpipe (BR cached 24.7 ms against a 473 ms frame): now gpu_ms is only where
    the driver's timer queries pass the calibration, and every GL render has cpu_ms, the issue time."""
    from cloudbench.methods import gl

    r = render(get_method(method), tiny, {}, warmup=1, frames=3)
    t = r.timings
    assert 0 < t["cpu_ms"] <= t["frame_ms"] * (1 + 1e-9)  # each frame's issue time is inside its wall time
    software = "llvmpipe" in r.stats["renderer"]
    assert (t["gpu_ms"] is None) == software and t["gpu_timer"]
    ctx = gl.create_context()
    try:  # the calibration itself, not only the rule that a software rasteriser has no device to time
        assert gl._timer_calibration(ctx)[0] is not software and gl.timer_measures_device(ctx)[0] is not software
    finally:
        ctx.release()


def test_frame_cost_unit_costs_recover_planted_costs():
    """The least squares of experiments/frame_cost.py tells draws, switches and copies apart from how the
    series mix them (BR cached: draws only; svs: two draws and two switches a slice; BR: copies too)."""
    import pandas as pd

    from cloudbench.experiments.frame_cost import unit_costs

    rows = []
    for n in (25, 100, 400):
        for series, draws, switches, copies, base in (("svs", 2 * n, 2 * n + 1, 0, 0.3), ("cached", n, 1, 0, 0.1),
                                                      ("br", 2 * n, 2, n + 1, 0.2)):
            rows.append({"method": "x", "series": series, "draw_calls": draws, "target_switches": switches,
                         "copies": copies, "frame_ms": base + 0.004 * draws + 0.017 * switches + 0.019 * copies})
    costs, rms = unit_costs(pd.DataFrame(rows))
    assert costs == pytest.approx({"draw": 0.004, "target switch": 0.017, "copy": 0.019}, rel=1e-6) and rms < 1e-9
