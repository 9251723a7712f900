"""Light that spreads sideways (svs, half_angle; docs/design.md §10): the spread pass's blur has the variance
it states, a spread pass with no spread is the blended light pass, Kniss's indirect term maps its channels
as declared, the second buffer exists only where used, and the calibration's octave images add up."""

from __future__ import annotations

import numpy as np
import pytest

from cloudbench.errors import ParameterError
from cloudbench.method import render
from cloudbench.plugins import get_method
from cloudbench.scene import load_scene

from .conftest import make_scene

SPREADING = ["svs", "half_angle"]
OCTAVES = {"scattering": "octaves", "octaves": 4, "octave_scattering": 0.8, "octave_extinction": 0.8}


def _render(method, scene, **params):
    return render(get_method(method), scene, params, warmup=0, frames=1)


@pytest.fixture(scope="module")
def small_cumulus():
    return load_scene("cumulus", ["camera.resolution=[32,32]", 'medium.phase="hg"', "medium.hg_g=0.6"])


def _carry(pattern: np.ndarray, box_max, spread: float, slices: int = 64, params=None):
    """Write a pattern into the spread buffer, carry it down through a homogeneous box (extinction 8,
    density 0.5, height 1) with light-aligned slices (sun and eye straight above); the buffer after the
    last slice and the method (closed)."""
    res = pattern.shape[0]
    scene = make_scene(np.full((4, 4, 4), 0.5, np.float32), box_min=(-box_max[0], -box_max[1], -0.5),
                       box_max=(box_max[0], box_max[1], 0.5), extinction=8.0, sun=(0.0, 0.0, 1.0),
                       position=(0.0, 0.01, 5.0), up=(0.0, 1.0, 0.0))
    params = params or {**OCTAVES, "octave_scattering": 1.0, "octave_extinction": 1.0, "octave_spread": spread}
    method = get_method("svs")(scene, slices=slices, ratio=1.0, spread_resolution=res, **params)
    assert method.refuse() is None
    try:
        method.setup()
        method.spread_fbo.clear = lambda *_: method.spread_target.write(pattern.tobytes())
        method.draw_frame()
        method.ctx.finish()
        light = np.frombuffer(method.spread_target.read(), np.float32).reshape(res, res, 4)
    finally:
        method.close()
    return light, method


def _moments(profile):
    x = np.arange(profile.size, dtype=np.float64)
    mean = (profile * x).sum() / profile.sum()
    return mean, (profile * (x - mean) ** 2).sum() / profile.sum()


def test_spread_variance_grows_as_stated_along_both_axes():
    """One lit texel on a dark buffer (the background stays exactly 0) carried through a box 2 x 1 wide
    (texels twice as long along one axis): channel i comes out blurred with variance (i s mfp)^2 x the
    optical depth crossed along each axis, in that axis's texels^2, as the parameter says, and in the shape
    of a Gaussian (no comb: every offset within 2 standard deviations gets light; taps 3 texels apart give
    an L1 distance of 1.33). Tolerance 3%: the variance is exact per pass; the slices' spacing times their
    count covers the box height to within a slice."""
    res, spread, depth = 128, 0.15, 8.0 * 0.5 * 1.0
    dot = np.zeros((res, res, 4), np.float32)
    dot[res // 2, res // 2, :] = 1.0
    light, method = _carry(dot, (1.0, 0.5), spread)
    assert method.substeps > 1  # the widest channel needs several passes per slice: they are exercised
    texel = method.light.size / res  # world units per texel along u (columns) and v (rows)
    for i in range(4):
        dark = light[:, :, i].astype(np.float64)
        # attenuated once per slice, not once per sub-step: the light left is exp(-depth) (b = 1)
        assert dark.sum() == pytest.approx(np.exp(-depth), rel=1e-3), i
        for axis, size in ((0, texel[0]), (1, texel[1])):  # summed over rows (v): the profile along u, ...
            mean, variance = _moments(dark.sum(axis=axis))
            expected = (i * spread * (1.0 / 8.0) / size) ** 2 * depth
            assert mean == pytest.approx(res // 2, abs=1e-2)
            assert variance == pytest.approx(expected, rel=0.03, abs=1e-4), (i, axis)
            if i == 3:
                profile = dark.sum(axis=axis) / dark.sum()
                x = np.arange(res) - mean
                gauss = np.exp(-0.5 * x**2 / variance)
                gauss /= gauss.sum()
                assert np.abs(profile - gauss).sum() < 0.05, (axis, np.abs(profile - gauss).sum())
                assert (profile[np.abs(x) <= 2 * np.sqrt(variance)] > 0.1 * profile.max()).all()


def test_kniss_spreads_its_indirect_channels_only():
    """Kniss's channels 1-3 (indirect, extinction 1 here) blur with variance spread^2 mfp^2 x depth; channel
    0, the direct sun, does not blur."""
    res = 128
    dot = np.zeros((res, res, 4), np.float32)
    dot[res // 2, res // 2, :] = 1.0
    kniss = {"scattering": "kniss", "indirect_spread": 0.3,
             **{f"indirect_extinction_{c}": 1.0 for c in "rgb"}}
    light, method = _carry(dot, (1.0, 1.0), 0.0, params=kniss)
    texel_u = method.light.size[0] / res
    for i in range(4):
        _, variance = _moments(light[:, :, i].astype(np.float64).sum(axis=0))
        expected = 0.0 if i == 0 else (0.3 * (1.0 / 8.0) / texel_u) ** 2 * 4.0
        assert variance == pytest.approx(expected, rel=0.03, abs=1e-4), i


@pytest.mark.parametrize("method", SPREADING)
@pytest.mark.parametrize("where", ["cumulus", "medium at the box's faces"])
def test_a_spread_pass_without_spread_is_the_blended_light_pass(small_cumulus, method, where):
    """The spread pass and its copy (the spread buffer at the shadow buffer's resolution, no blending) at a
    spread too small to move light: the image of the blended light pass, to float rounding. With medium up
    to the box's faces and the sun along an axis a spread buffer that wrapped around at its edges would
    differ by up to 7% of the peak (found in review)."""
    scene = small_cumulus if where == "cumulus" else make_scene(sun=(0.0, 0.0, 1.0), resolution=(48, 48))
    same = {"shadow_resolution": 128, "spread_resolution": 128}
    blended = _render(method, scene, **OCTAVES, **same)
    spread = _render(method, scene, **OCTAVES, **same, octave_spread=1e-9)
    assert "spread_buffer" in spread.stats["memory"] and "spread_buffer" not in blended.stats["memory"]
    assert np.allclose(spread.radiance, blended.radiance, rtol=1e-5, atol=1e-7)


@pytest.mark.parametrize("method", SPREADING)
def test_kniss_channels(small_cumulus, method):
    """w = 0 is single scattering; with one indirect extinction per colour only that colour changes, and
    less extinction gives more indirect light (channel 1 is red, 3 blue: a swap shows)."""
    single = _render(method, small_cumulus)
    kniss = {"scattering": "kniss", "indirect_spread": 2.0}
    off = _render(method, small_cumulus, **kniss, indirect_scattering=0.0)
    assert np.allclose(off.radiance, single.radiance, rtol=1e-5, atol=1e-7)
    grey = _render(method, small_cumulus, **kniss, indirect_extinction_r=0.3, indirect_extinction_g=0.3,
                   indirect_extinction_b=0.3).radiance
    assert np.array_equal(grey[..., 0], grey[..., 2])
    red = _render(method, small_cumulus, **kniss, indirect_extinction_r=0.05, indirect_extinction_g=0.3,
                  indirect_extinction_b=0.3).radiance
    assert np.array_equal(red[..., 2], grey[..., 2])
    assert red[..., 0].mean() > 1.05 * grey[..., 0].mean()
    assert grey.mean() > 1.1 * single.radiance.mean()


@pytest.mark.parametrize("method", SPREADING)
def test_second_buffer_only_where_used(method):
    scene = make_scene(resolution=(16, 16))
    assert "spread_buffer" not in _render(method, scene).stats["memory"]
    assert "spread_buffer" not in _render(method, scene, **OCTAVES).stats["memory"]
    assert "spread_buffer" not in _render(method, scene, scattering="kniss", indirect_spread=0.0).stats["memory"]
    r = _render(method, scene, scattering="kniss", shadow_resolution=64)
    used, n = r.stats["memory"], r.stats["spread_resolution"]
    assert used["spread_buffer"] == used["spread_scratch"] == n * n * 16 and used["shadow_buffer"] == 64 * 64 * 4
    no_sun = make_scene(sun=None, resolution=(16, 16))
    memory = _render(method, no_sun, **OCTAVES, octave_spread=2.0).stats["memory"]
    assert not {"spread_buffer", "shadow_buffer"} & set(memory)


@pytest.mark.parametrize("method", ["behrens_ratering", "raymarch"])
def test_kniss_is_refused_where_no_light_buffer_propagates(method):
    with pytest.raises(ParameterError, match="scattering"):
        get_method(method)(make_scene(), scattering="kniss")
    assert "octave_spread" not in {p.name for p in get_method(method).params}


@pytest.mark.parametrize("params", [{**OCTAVES, "octave_spread": 3.0},
                                    {"scattering": "kniss", "indirect_scattering": 4.0, "indirect_spread": 8.0}])
def test_spread_stays_under_its_bound_at_albedo_one(params):
    from cloudbench.experiments.stability import radiance_bound

    scene = load_scene("cumulus", ["camera.resolution=[32,32]", "medium.albedo=1.0", "sun.direction=[-0.3,0.2,0.93]"])
    r = _render("svs", scene, **params)
    assert np.isfinite(r.radiance).all() and r.radiance.min() >= 0.0
    assert r.radiance.max() <= radiance_bound(scene, get_method("svs").resolve_params(params)) * (1 + 1e-4)


def test_octave_images_add_up_to_a_render(small_cumulus):
    """The calibration's shortcut: four renders at a = b give the octaves' images, and any (N, a) is their
    weighted sum; it must equal a direct render (float32 rounding, amplified by 1 / b^3)."""
    from cloudbench.experiments.multiple_scattering import _octave_images

    svs = get_method("svs")

    def render_image(params):
        return _render("svs", small_cumulus, **params).radiance.astype(np.float64)

    base = {"scattering": "octaves", "octave_extinction": 0.7, "octave_phase": 0.6, "octave_spread": 1.0}
    images = _octave_images(render_image, base)
    direct = render_image({**base, "octaves": 3, "octave_scattering": 0.4})
    summed = images[0] + 0.4 * images[1] + 0.16 * images[2]
    assert np.allclose(summed, direct, rtol=1e-4, atol=1e-6)
    assert svs.param("octave_scattering").hi == 1.0
