"""The ray marcher (docs/design.md §9): convergence to the quadrature, the closed-form slab, what it leaves
out without a sun, early termination within its stated bias, jitter, the light volume cache, and the
passes that keep llvmpipe's loop limit from truncating rays."""

from __future__ import annotations

import numpy as np
import pytest

from cloudbench.method import render
from cloudbench.metrics import rel_l2
from cloudbench.plugins import get_method
from cloudbench.refcache import reference_for
from cloudbench.scene import load_scene

from .conftest import make_scene, slab_single_scattering

RAYMARCH = get_method("raymarch")


def _march(scene, **params):
    return render(RAYMARCH, scene, params, warmup=0, frames=1, count=True)


@pytest.fixture(scope="module")
def cumulus():
    scene = load_scene("cumulus", ["camera.resolution=[96,96]"])
    return scene, reference_for(scene, "reference", {"error_estimate": False})  # no test here reads its estimate


@pytest.mark.parametrize("shadow", ["march", "volume"])
def test_within_two_percent_at_its_defaults(cumulus, shadow):
    """200 steps per chord: march 0.0032, volume 0.0167 at 64x64 (its floor: trilinear transmittance between
    texels), measured; with the world step diagonal / steps of before: 0.0070 and 0.0178."""
    scene, ref = cumulus
    assert rel_l2(_march(scene, shadow=shadow).radiance, ref.radiance) <= 0.02


def test_view_march_is_second_order_in_its_steps(cumulus):
    """With the sun's march fine (256 steps) the view march's own order shows: 50 -> 200 steps per chord divides
    the error by 14.4 (0.0118 -> 0.00082, measured); first order would give 4. At the default 32 light steps the
    sun march's error is the floor from about 100 steps on."""
    scene, ref = cumulus
    coarse, fine = (rel_l2(_march(scene, steps=n, light_steps=256).radiance, ref.radiance) for n in (50, 200))
    assert coarse >= 12 * fine, (coarse, fine)


def test_refined_view_and_light_march_reach_the_quadrature(cumulus):
    """With both marches fine the only difference left is the quadrature's own: 7e-5 measured at 1600 x 256
    (which needs several passes on llvmpipe)."""
    scene, ref = cumulus
    assert rel_l2(_march(scene, steps=1600, light_steps=256).radiance, ref.radiance) < 5e-4


@pytest.mark.parametrize("shadow", ["march", "volume"])
def test_slab_matches_closed_form(shadow):
    """The slab is 0.2 thick in a box 17 across its diagonal: with the world step diagonal / steps, 200 steps
    put about two samples across it (1.8% off, measured); per chord every ray gets its 200. The light volume has
    64 texels across its thickness."""
    scene = load_scene("slab")
    exact = slab_single_scattering(scene)
    r = _march(scene, shadow=shadow)
    assert rel_l2(r.radiance, exact) < 0.005


def test_no_sun_makes_no_light_volume_and_no_light_pass():
    scene = make_scene(sun=None, resolution=(16, 16))
    r = _march(scene, shadow="volume")
    assert r.stats["passes"] == ["march"] and "light_volume" not in r.stats["memory"]
    assert float(np.abs(r.radiance).max()) == 0.0 and r.transmittance.min() < 0.9
    assert r.stats["program_invocations_march"] == 16 * 16 and "program_invocations_light" not in r.stats


def test_early_termination_stays_within_its_bound(cumulus):
    scene, _ = cumulus
    exact = _march(scene, min_transmittance=0.0)
    early = _march(scene, min_transmittance=1e-2)  # large enough that the bias is visible at all
    bound = early.stats["termination_bias_bound"]
    difference = float(np.abs(early.radiance - exact.radiance).max())
    assert 0 < difference <= bound, (difference, bound)
    assert early.stats["texture_fetches"] < exact.stats["texture_fetches"]
    assert exact.stats["termination_bias_bound"] == 0.0


def test_jitter_is_deterministic_and_trades_banding_for_noise(cumulus):
    scene, ref = cumulus
    plain = _march(scene, steps=50)
    a, b = _march(scene, steps=50, jitter="hash"), _march(scene, steps=50, jitter="hash")
    assert np.array_equal(a.radiance, b.radiance) and not np.array_equal(a.radiance, plain.radiance)
    # the same number of samples: neither much better nor much worse on average
    assert 0.5 < rel_l2(a.radiance, ref.radiance) / rel_l2(plain.radiance, ref.radiance) < 2.0


def test_cached_light_volume_is_built_once(cumulus):
    scene, _ = cumulus
    live = render(RAYMARCH, scene, {"shadow": "volume"}, warmup=1, frames=2)
    cached = render(RAYMARCH, scene, {"shadow": "volume", "cache_shadow_volume": True}, warmup=1, frames=2)
    assert live.stats["shadow_volume_builds"] == 3 and cached.stats["shadow_volume_builds"] == 1
    assert cached.timings["shadow_volume_ms"] > 0 and live.timings["shadow_volume_ms"] is None
    assert np.array_equal(live.radiance, cached.radiance)
    assert live.stats["memory"]["light_volume"] == 128 * 128 * 64 * 4


def _passes_of(n):
    return lambda self: [(first, min(n, self.p["steps"] + 1 - first)) for first in range(0, self.p["steps"] + 1, n)]


def test_pass_plan_counts_every_loop_iteration(monkeypatch):
    """An optically thin box, where every interval marches the sun and no ray stops early: the default plan
    must equal passes of 200 intervals (far from the limit). Counting 1 + light_steps iterations an
    interval, as the first plan did, left most pixels up to 2% off here (the loop's failing exit test
    counts too); this test fails on that plan."""
    from cloudbench.methods import gl

    if gl.device_limits()["loop_iterations"] is None:
        pytest.skip("this device has no loop limit: the march is one pass")
    scene = make_scene(extinction=0.05, resolution=(16, 16))
    params = {"steps": 4096, "light_steps": 32, "min_transmittance": 0.0}
    planned = _march(scene, **params)
    monkeypatch.setattr(RAYMARCH, "march_passes", _passes_of(200))
    safe = _march(scene, **params)
    assert planned.stats["march_passes"] > 1
    assert np.allclose(planned.radiance, safe.radiance, rtol=1e-5, atol=0)


def test_split_passes_carry_their_state_at_full_precision(cumulus, monkeypatch):
    """With 8-bit buffers only the final image is quantised: the state between passes is float (carried
    at 8 bits, 21 passes were 1.7% off one pass)."""
    scene, _ = cumulus
    one = _march(scene, steps=400, precision=8)
    monkeypatch.setattr(RAYMARCH, "march_passes", _passes_of(20))
    split = _march(scene, steps=400, precision=8)
    assert split.stats["march_passes"] == 21 and "march_state_1" in split.stats["memory"]
    assert float(np.abs(split.radiance - one.radiance).max()) <= 1.0 / 255 + 1e-6


def test_llvmpipe_loop_limit_is_split_into_passes_not_truncated(cumulus, monkeypatch):
    from cloudbench.methods import gl

    if gl.device_limits()["loop_iterations"] is None:
        pytest.skip("this device has no loop limit: the march is one pass")
    scene, ref = cumulus
    # 400 x 256 iterations: two passes (1600 steps took 7, and a third of this file's time)
    params = {"steps": 400, "light_steps": 256}
    split = _march(scene, **params)
    assert split.stats["march_passes"] > 1
    # planted: one pass over the whole march, as before the split; llvmpipe cuts the longest rays short (measured:
    # 0.0285 against 0.00023, 124x)
    monkeypatch.setattr(RAYMARCH, "march_passes", _passes_of(10**6))
    whole = _march(scene, **params)
    assert rel_l2(whole.radiance, ref.radiance) > 20 * rel_l2(split.radiance, ref.radiance)


# ---------------------------------------------------------------------------- quadratic sun intervals


def test_quadratic_sun_intervals_tile_the_path():
    """In a homogeneous medium the midpoint rule is exact whatever the intervals, so long as they tile the path
    to the box's exit: 3 quadratic intervals give the image of 64 equal ones to float rounding (1.9e-6 of the peak,
    measured; intervals (2j + 2) units long, a plant, over-attenuate by a third of the path)."""
    scene = make_scene(resolution=(24, 24))
    quadratic = _march(scene, steps=64, light_steps=3, light_spacing="quadratic").radiance
    equal = _march(scene, steps=64, light_steps=64).radiance
    assert float(equal.max()) > 0 and float(np.abs(quadratic - equal).max()) < 1e-5 * float(equal.max())


def test_quadratic_sun_is_more_accurate_at_equal_samples_and_converges(cumulus):
    """The path to the box's exit is mostly air past the cloud's edge; quadratic intervals put their short ones
    at the sample, in the cloud. At 200 view steps and 20 sun samples: 0.25% against equal intervals' 1.00%
    (measured, 96x96; 0.32% at 32 equal samples, the default); at 64 quadratic samples it keeps falling (refined to
    1600 x 256 it reaches 3.3e-5, measured, too slow a render for this file's budget)."""
    scene, ref = cumulus
    equal, quadratic = (rel_l2(_march(scene, light_steps=20, light_spacing=sp).radiance, ref.radiance)
                        for sp in ("equal", "quadratic"))
    assert quadratic < 0.4 * equal, (quadratic, equal)
    finer = rel_l2(_march(scene, light_steps=64, light_spacing="quadratic").radiance, ref.radiance)
    assert finer < 0.5 * quadratic, (finer, quadratic)  # converging with the sun samples


# ---------------------------------------------------------------------------- empty-space skipping


@pytest.fixture(scope="module")
def holes():
    """The OpenVDB cumulus: a real file's cloud, about half of whose coarse cells of 8 voxels are empty."""
    return load_scene("cumulus_vdb", ["camera.resolution=[40,32]"])


@pytest.mark.parametrize("params, cell", [
    ({}, 8), ({"shadow": "volume"}, 8), ({"integration": "riemann", "jitter": "hash"}, 8),
    ({"integration": "exact_step"}, 8), ({}, 1), ({"steps": 300, "light_steps": 64}, 3),
    ({"steps": 24, "light_steps": 6}, 2), ({"steps": 24, "light_steps": 6, "jitter": "hash"}, 8),
    ({"shadow": "volume", "light_steps": 6}, 2), ({"steps": 24, "light_steps": 6, "light_spacing": "quadratic"}, 2),
], ids=["march", "volume", "riemann-jitter", "exact_step", "cell-1", "cell-3", "coarse", "coarse-jitter",
        "coarse-volume", "coarse-quadratic-sun"])
def test_skipping_empty_space_gives_the_same_image(holes, params, cell):
    """Every sample a march skips lies in a coarse cell whose trilinear footprint is zero, where the march without
    skipping reads density 0 and adds nothing: the images are the same, bit for bit (the jump's rounding may only
    re-sample a zero, or skip a sample within a rounding of a cell's face, still in its footprint). The coarse
    cases put samples farther apart than the half voxel past a cell's face that its footprint still covers, so a
    jump one sample too far loses cloud there."""
    plain = _march(holes, skip="none", **params)
    skipped = _march(holes, skip="occupancy", skip_cell=cell, **params)
    assert float(plain.radiance.max()) > 0
    assert np.array_equal(skipped.radiance, plain.radiance) and np.array_equal(skipped.transmittance,
                                                                               plain.transmittance)
    assert 0.2 < skipped.stats["occupancy_empty_fraction"] < 0.9  # the test crosses empty and occupied cells


def test_skipping_saves_view_and_sun_samples(holes):
    """With a cached light volume the counted frame is the view march alone; with the volume built every frame,
    mostly the sun marches of its texels: both do fewer fetches with skipping, so both marches jump (each jump
    costs a fetch of the grid, so a cell must span several samples to pay: view samples at 200 steps are a third
    of a voxel apart, cells of 2 voxels; the light volume's marches at 32 steps, cells of 8)."""
    def ratio(cell, **params):
        runs = [_march(holes, skip=skip, skip_cell=cell, **params) if skip != "none" else _march(holes, **params)
                for skip in ("none", "occupancy")]
        return runs[1].stats["fetches_per_pixel"] / runs[0].stats["fetches_per_pixel"]

    assert ratio(2, shadow="volume", cache_shadow_volume=True) < 0.8
    assert ratio(8, shadow="volume") < 0.8


def _edge_cell(scene, cell: int) -> tuple[int, int, int]:
    """(x, y, z) of the coarse cell nearest the camera among those at the cloud's edge (at least half of its
    voxels empty, not all): where a march meets a zero sample (it consults the grid only there) and then cloud
    it can see."""
    density, res = scene.density, np.asarray(scene.density.shape)
    edge = [c for c in np.ndindex(*(-(-n // cell) for n in density.shape))
            if 0.5 <= (density[tuple(slice(k * cell, (k + 1) * cell) for k in c)] == 0).mean() < 1.0]

    def distance(c):
        centre = scene.box_min + (np.asarray(c) + 0.5) * cell / res * (scene.box_max - scene.box_min)
        return float(np.linalg.norm(centre - scene.camera.position))

    return min(edge, key=distance)


def test_a_cell_wrongly_marked_empty_changes_the_image(holes, monkeypatch):
    """The plant: after the grid is built, one occupied cell at the cloud's edge is marked empty (0.037 of the
    peak radiance changes, measured). Marches that reach a zero sample in it now jump over its cloud, and the
    image differs from the one without skipping: the equality above is what catches a wrong grid."""
    build = RAYMARCH.build_occupancy

    def wrong(self):
        build(self)
        peaks = np.frombuffer(self.occupancy.read(), np.float32).reshape(self.occupancy_dims()[::-1]).copy()
        peaks[_edge_cell(self.scene, self.p["skip_cell"])[::-1]] = 0.0
        self.occupancy.write(peaks.tobytes())

    plain = _march(holes)
    monkeypatch.setattr(RAYMARCH, "build_occupancy", wrong)
    skipped = _march(holes, skip="occupancy")
    assert np.abs(skipped.radiance - plain.radiance).max() > 0.01 * float(plain.radiance.max())


@pytest.fixture(scope="module")
def small_clouds():
    out = {}
    for name in ("cumulus", "cumulus_vdb"):
        scene = load_scene(name, ["camera.resolution=[32,32]"])
        out[name] = scene, reference_for(scene, "reference", {"error_estimate": False})
    return out


def test_steps_placed_on_the_occupied_length_do_better_at_equal_steps_and_converge(small_clouds):
    """placement = occupied cuts the occupied length (the chord's parts in occupied cells, joined) instead of the
    chord: the empty cells between add nothing, so leaving them out changes only where the samples fall. At 64
    steps (32 light) cumulus is 1.03% from the quadrature against 1.27% on the chord, the OpenVDB cloud 0.55% against
    0.85%; refined to 800 x 128, 1.4e-4 like the chord's (measured, 32x32). The bounds sit between those ratios
    (0.81, 0.64) and a plant's that cut the whole chord but mapped it onto the occupied segments (0.90, 0.85)."""
    for name, bound in (("cumulus", 0.86), ("cumulus_vdb", 0.75)):
        scene, ref = small_clouds[name]
        chord, occupied = (rel_l2(_march(scene, steps=64, placement=p).radiance, ref.radiance)
                           for p in ("chord", "occupied"))
        assert occupied < bound * chord, (name, occupied, chord)
    scene, ref = small_clouds["cumulus_vdb"]
    assert rel_l2(_march(scene, steps=800, light_steps=128, placement="occupied").radiance, ref.radiance) < 3e-4


def test_placed_steps_split_into_passes_are_the_one_pass_image(small_clouds, monkeypatch):
    """Each pass of a split march finds its first sample's occupied segment again from the ray's start (the cursor
    is not carried between passes): 20-interval passes give the one-pass image to float rounding."""
    scene, _ = small_clouds["cumulus_vdb"]
    params = {"steps": 100, "placement": "occupied", "jitter": "hash"}
    one = _march(scene, **params)
    monkeypatch.setattr(RAYMARCH, "march_passes", _passes_of(20))
    split = _march(scene, **params)
    assert split.stats["march_passes"] == 6
    assert np.allclose(split.radiance, one.radiance, rtol=1e-5, atol=1e-7)
