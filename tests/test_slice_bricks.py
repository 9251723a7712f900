"""Slices clipped to the occupied bricks (`clip = bricks`, docs/design.md §3.9): the coarse cells whose density a
sample can read, on the CPU (Scene.occupancy) as the ray marcher's occupancy.comp makes them on the GPU; the bricks
cover every slice polygon where it can meet medium, once; the images are the box-clipped ones to float rounding
while fewer fragments are shaded; and the faults the clipping could have (a cell wrongly empty, a seam drawn twice,
a gap, a slice's run of bricks cut short) each change the image past that rounding."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from cloudbench.method import render, render_sequence
from cloudbench.methods import slicing
from cloudbench.plugins import get_method
from cloudbench.scene import load_scene

from .conftest import make_scene
from .test_sequences import ORBIT
from .test_sequences import _sequence as orbit_sequence

# What the box and the bricks may differ by: the bricks' fragments interpolate their world positions over other
# triangles than the box's fan, so a sample moves by float32 ulps (and GLSL's exp(0) may be a few ulps from 1 in
# the blend's identity). Measured 1e-6 to 1e-5 rel-L2 on cumulus_vdb at 100 slices; the faults below are >= 1e-3.
ROUNDING = 1e-4
# With 16-bit buffers a position moved by ulps can round a pixel's stored value to the neighbouring half float:
# two of its steps near 1 (2^-11 each) is the rounding there.
ROUNDING_HALF = 2.0 ** -10


def _vdb(pixels=(40, 32)):
    return load_scene("cumulus_vdb", [f"camera.resolution=[{pixels[0]},{pixels[1]}]"])


def _rel(a, b) -> float:
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


def _pair(method, scene, **params):
    cls = get_method(method)
    box = render(cls, scene, {k: v for k, v in params.items() if k != "clip_cell"}, warmup=0, frames=1, count=True)
    bricks = render(cls, scene, {**params, "clip": "bricks"}, warmup=0, frames=1, count=True)
    return box, bricks


# ---------------------------------------------------------------------------- occupancy and geometry

@pytest.mark.parametrize("cell", [1, 3, 8])
def test_the_cpu_occupancy_is_the_largest_density_a_cell_can_read_as_the_gpu_makes_it(cell):
    """Against its definition (voxels cB - 1 .. (c + 1) B, clamped) by brute force, and against occupancy.comp
    bit for bit (a maximum of float32 values rounds nothing)."""
    scene = load_scene("cumulus_vdb")
    cpu, d = scene.occupancy(cell), scene.density
    dims = [-(-n // cell) for n in d.shape]
    brute = np.zeros(dims, np.float32)
    for c in np.ndindex(*dims):
        lo = [max(k * cell - 1, 0) for k in c]
        hi = [min((k + 1) * cell, n - 1) + 1 for k, n in zip(c, d.shape)]
        brute[c] = d[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].max()
    assert np.array_equal(cpu, brute)
    assert 0.0 < (cpu == 0).mean() < 1.0  # cells of both kinds

    march = get_method("raymarch")(scene, skip="occupancy", skip_cell=cell)
    try:
        march.setup()
        march.finish()
        gpu = np.frombuffer(march.occupancy.read(), np.float32).reshape(march.occupancy_dims()[::-1])
        assert np.array_equal(cpu, gpu.transpose(2, 1, 0))
    finally:
        march.close()


def _area(polygon: np.ndarray, normal: np.ndarray) -> float:
    if len(polygon) < 3:
        return 0.0
    return 0.5 * abs(float(np.dot(normal, sum(np.cross(polygon[i], polygon[(i + 1) % len(polygon)])
                                              for i in range(len(polygon))))))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_slice_is_covered_by_its_run_of_bricks_exactly(seed):
    """Every cell occupied: per slice, the polygons of the bricks in its run (slicing.clip_plane_to_box, the CPU
    reference of slice.vert) add up to the box's polygon, and no brick outside the run meets the plane."""
    rng = np.random.default_rng(seed)
    normal = rng.normal(size=3)
    normal /= np.linalg.norm(normal)
    lo, hi = np.array([-0.5, -0.4, -0.2]), np.array([0.5, 0.3, 0.25])
    occupancy = np.ones((5, 4, 3), np.float32)  # 10 x 8 x 5 voxels in cells of 2, the slice box inside the grid
    bricks = slicing.bricks(occupancy, np.array([-0.6, -0.5, -0.3]), np.array([0.6, 0.5, 0.3]), 2, (10, 8, 5), lo, hi)
    plan = slicing.slice_plan(normal, 24, lo, hi)
    order = slicing.brick_order(bricks, plan)
    corners = order.texels.reshape(-1, 4)[:2 * len(bricks.lo), :3].astype(np.float64)
    for i in range(plan.n):
        s = plan.plane(i)
        whole = _area(slicing.clip_plane_to_box(normal, s, slicing.box_corners(lo, hi)), normal)
        run = range(order.first[i], order.first[i] + order.count[i])
        parts = [_area(slicing.clip_plane_to_box(normal, s, slicing.box_corners(corners[2 * j], corners[2 * j + 1])),
                       normal) for j in range(len(bricks.lo))]
        assert sum(parts[j] for j in run) == pytest.approx(whole, rel=1e-5), i
        assert all(parts[j] == 0.0 for j in range(len(parts)) if j not in run), i


# ---------------------------------------------------------------------------- images

@pytest.mark.parametrize("method, params", [
    ("svs", {}), ("half_angle", {}), ("behrens_ratering", {}), ("behrens_ratering", {"cache_shadow_volume": True}),
    ("svs", {"integration": "riemann"}), ("svs", {"integration": "analytic"}), ("svs", {"precision": 16}),
    ("svs", {"attenuation": "linear"}), ("svs", {"clip_cell": 3}),
    ("svs", {"scattering": "octaves", "octaves": 3, "octave_spread": 0.5}), ("svs", {"scattering": "kniss"}),
], ids=lambda v: v if isinstance(v, str) else ",".join(f"{k}={x}" for k, x in v.items()) or "defaults")
def test_bricks_give_the_box_image_with_fewer_fragments(method, params):
    """On the shipped OpenVDB cloud (56% of its 8^3 cells empty): the same image to float rounding, fewer
    fragments shaded (the samples-passed query of the timed frame)."""
    box, bricks = _pair(method, _vdb(), slices=64, **params)
    rounding = ROUNDING_HALF if params.get("precision") == 16 else ROUNDING
    assert _rel(bricks.radiance, box.radiance) < rounding
    assert np.abs(bricks.transmittance - box.transmittance).max() < rounding
    assert bricks.stats["fragments"] < 0.9 * box.stats["fragments"]
    assert bricks.stats["brick_instances"] > 0 and 0.3 < bricks.stats["clip_empty_fraction"] < 0.9
    assert not bricks.stats["clip_medium_at_box_face"]


# Where the medium reaches a face of the box, the slice's rim there carries density, and a pixel whose centre lies
# within float rounding of that rim can fall on either side of it: the box's rim is one edge, the bricks' the same
# line in pieces whose ends are rounded. Measured on the homogeneous cube at 40x32, 48 slices: svs 1.5e-4 (a box one
# float32 ulp wider moves svs by 3.7e-4 itself), behrens_ratering 3.5e-3 (a flipped rim texel of a light slice
# stays in every layer after it). A missing brick or a seam drawn twice is >= 1e-3 on cumulus_vdb, and here:
RIM_ROUNDING = 1e-2


@pytest.mark.parametrize("method", ["svs", "behrens_ratering"])
def test_a_full_box_and_a_scene_without_sun_keep_their_images(method):
    """Every cell occupied and the medium touching every face (all seams, every rim), and no sun."""
    cube = make_scene(np.ones((12, 12, 12), np.float32), resolution=(40, 32))
    box, bricks = _pair(method, cube, slices=48, clip_cell=4)
    assert _rel(bricks.radiance, box.radiance) < RIM_ROUNDING
    assert bricks.stats["clip_empty_fraction"] == 0.0 and bricks.stats["clip_medium_at_box_face"]
    assert abs(bricks.stats["fragments"] - box.stats["fragments"]) <= 1e-4 * box.stats["fragments"]
    dark = make_scene(np.ones((12, 12, 12), np.float32), resolution=(40, 32), sun=None)
    box, bricks = _pair(method, dark, slices=48, clip_cell=4)
    assert _rel(bricks.transmittance, box.transmittance) < RIM_ROUNDING


def test_a_sequence_clips_each_frame_to_its_own_orientation():
    """An orbit: each frame's slices are sorted along that frame's normal (an update rebuilds what it released)."""
    import pathlib
    import tempfile

    with tempfile.TemporaryDirectory() as folder:
        scenes = orbit_sequence(pathlib.Path(folder), *ORBIT, frames=3)
    box = render_sequence(get_method("svs"), scenes, {"slices": 32}, warmup=0, frames=1)
    bricks = render_sequence(get_method("svs"), scenes, {"slices": 32, "clip": "bricks", "clip_cell": 4}, warmup=0,
                             frames=1)
    for a, b in zip(box, bricks):
        assert _rel(b.radiance, a.radiance) < ROUNDING


@pytest.mark.parametrize("method", ["svs", "behrens_ratering"])
def test_an_empty_grid_and_an_update_that_changes_nothing_keep_working(method):
    """An all-zero grid with a sun has no occupied box and no brick: a clear, as with the box. A sequence whose
    second frame is the same scene loaded again (an update that changes nothing, with another density array)
    rebuilds the bricks, and no draw keeps an order that was released (Behrens-Ratering's light plan is set once,
    in set-up)."""
    cls = get_method(method)
    empty = make_scene(np.zeros((8, 8, 8), np.float32), resolution=(16, 16))
    box, bricks = _pair(method, empty, slices=16)
    assert np.array_equal(bricks.radiance, box.radiance) and np.array_equal(bricks.transmittance, box.transmittance)
    scenes = [_vdb((24, 24)), _vdb((24, 24))]
    params = {"slices": 32, **({"light_slices": 32} if method == "behrens_ratering" else {})}
    plain = render_sequence(cls, scenes, params, warmup=0, frames=2)
    clipped = render_sequence(cls, scenes, {**params, "clip": "bricks"}, warmup=0, frames=2)
    for a, b in zip(plain, clipped):
        assert _rel(b.radiance, a.radiance) < ROUNDING


def test_a_still_view_sorts_its_bricks_once(monkeypatch):
    calls = []
    original = slicing.brick_order
    monkeypatch.setattr(slicing, "brick_order", lambda *a: calls.append(1) or original(*a))
    m = get_method("svs")(_vdb((16, 16)), slices=16, clip="bricks")
    try:
        m.setup()
        for _ in range(3):
            m.frame()
            m.finish()
    finally:
        m.close()
    assert len(calls) == 1


# ---------------------------------------------------------------------------- faults that must show

def _planted(monkeypatch, fault):
    """The svs image on cumulus_vdb with the bricks (or their order) changed by `fault`, and the box's."""
    scene = _vdb()
    box = render(get_method("svs"), scene, {"slices": 64}, warmup=0, frames=1).radiance
    original_bricks, original_order = slicing.bricks, slicing.brick_order
    if fault in ("missing", "wider", "narrower", "twice"):
        def changed(*a, **kw):
            b = original_bricks(*a, **kw)
            # a brick the camera sees: the nearest to it of those whose cell holds at least half the peak density
            # (one deep inside the cloud is hidden from the eye and the sun alike)
            cells = np.argwhere(scene.occupancy(8) > 0)
            dense = scene.occupancy(8)[tuple(cells.T)] >= 0.5 * scene.occupancy(8).max()
            near = np.linalg.norm(0.5 * (b.lo + b.hi) - scene.camera.position, axis=1)
            k = int(np.argmin(np.where(dense, near, np.inf)))
            lo, hi = b.lo.copy(), b.hi.copy()
            quarter = (0.25 * (scene.box_max - scene.box_min) / np.asarray(scene.resolution)).astype(np.float32)
            if fault == "missing":
                lo, hi = np.delete(lo, k, 0), np.delete(hi, k, 0)
            elif fault == "wider":  # a quarter voxel into its neighbour: a seam's strip blended twice
                hi[k] += quarter
            elif fault == "narrower":  # a quarter voxel short of it: a gap
                hi[k] -= quarter
            else:
                lo, hi = np.vstack([lo, lo[k:k + 1]]), np.vstack([hi, hi[k:k + 1]])
            return dataclasses.replace(b, lo=lo, hi=hi)
        monkeypatch.setattr(slicing, "bricks", changed)
    else:  # every slice's run starts one brick late
        def late(*a, **kw):
            o = original_order(*a, **kw)
            return dataclasses.replace(o, first=o.first + 1, count=np.maximum(o.count - 1, 0))
        monkeypatch.setattr(slicing, "brick_order", late)
    bricks = render(get_method("svs"), scene, {"slices": 64, "clip": "bricks"}, warmup=0, frames=1).radiance
    return _rel(bricks, box)


@pytest.mark.parametrize("fault", ["missing", "wider", "narrower", "twice", "run_late"])
def test_a_wrong_brick_changes_the_image_past_rounding(monkeypatch, fault):
    assert _planted(monkeypatch, fault) > 10 * ROUNDING
