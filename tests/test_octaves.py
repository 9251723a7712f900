"""Wrenninge's octave approximation of multiple scattering in every GL method (docs/design.md §10):
one octave is single scattering, the octaves match their closed form on the slab, extra light channels
exist only when used, and the radiance stays under the octave model's energy bound."""

from __future__ import annotations

import numpy as np
import pytest

from cloudbench.errors import ParameterError
from cloudbench.method import render
from cloudbench.metrics import rel_l2
from cloudbench.plugins import get_method
from cloudbench.scene import load_scene

from .conftest import make_scene, slab_octaves

GL = ["svs", "half_angle", "behrens_ratering", "raymarch"]
OCTAVES = {"scattering": "octaves", "octaves": 3, "octave_scattering": 0.5, "octave_extinction": 0.6,
           "octave_phase": 0.7}


def _render(method, scene, **params):
    return render(get_method(method), scene, params, warmup=0, frames=1)


@pytest.fixture(scope="module")
def small_cumulus():
    return load_scene("cumulus", ["camera.resolution=[32,32]", 'medium.phase="hg"', "medium.hg_g=0.6"])


@pytest.mark.parametrize("method", GL)
def test_one_octave_is_single_scattering(small_cumulus, method):
    """Through the octave code path (four light channels, the octave loop) one octave gives the single-
    scattering image; float rounding is all that may differ."""
    single = _render(method, small_cumulus)
    one = _render(method, small_cumulus, scattering="octaves", octaves=1, octave_scattering=0.3,
                  octave_extinction=0.4, octave_phase=0.2)
    assert np.allclose(one.radiance, single.radiance, rtol=1e-5, atol=1e-7)
    assert np.array_equal(one.transmittance, single.transmittance)  # the view keeps sigma_t


# one lobe, and two (a forward lobe and a backward one, as production cloud renderers blend them): each lobe's
# asymmetry scales by c^i per octave
SLAB_PHASES = {"hg": ['medium.phase="hg"', "medium.hg_g=0.5"],
               "two_hg": ['medium.phase="two_hg"', "medium.hg_g=0.8", "medium.hg_g2=-0.4", "medium.hg_weight=0.7"],
               # small droplets: a table like a cumulus's (every entry read by the same lookup), sooner computed
               "mie": ['medium.phase="mie"', "medium.mie_effective_radius=2", "medium.mie_effective_variance=0.1"]}


@pytest.mark.parametrize("phase", SLAB_PHASES)
@pytest.mark.parametrize("method", GL)
def test_octaves_match_the_closed_form_on_the_slab(method, phase):
    """Each octave on the homogeneous slab is single scattering with the sun's extinction scaled by b^i,
    in closed form (conftest.slab_octaves). The slab is 0.2 thick in a box 12 wide, so 200 slices put few
    across it: the slice methods' single-scattering error there is 4.4% (SVS) and 5.4% (BR), measured with
    HG; the octaves must be no further off than that, the ray marcher at 1000 steps within 0.5%."""
    scene = load_scene("slab", SLAB_PHASES[phase])
    exact, single_exact = slab_octaves(scene, 3, 0.5, 0.6, 0.7), slab_octaves(scene, 1, 1.0, 1.0, 1.0)
    extra = {"steps": 1000} if method == "raymarch" else {}
    octaves = _render(method, scene, **OCTAVES, **extra)
    single = _render(method, scene, **extra)
    error, single_error = rel_l2(octaves.radiance, exact), rel_l2(single.radiance, single_exact)
    assert error <= 1.1 * single_error + 1e-3 and error < (0.005 if method == "raymarch" else 0.06), error
    assert octaves.radiance.mean() > 1.2 * single.radiance.mean()  # the octaves add light


def test_gl_reads_the_mie_tables_forward_peak():
    """The GL table lookup inside the peak, where it matters most and changes fastest: the sharpest droplets the
    table holds (12.5 um, the stability suite's), a thin slab seen from below looking up at the zenith sun
    through a 6-degree view, so the pixels' scattering angles run from 0.2 to 4.2 degrees, where p falls from 865
    to 1.6 per steradian. The ray marcher at 1000 steps against the quadrature (numpy's interpolation of the same
    table): within 4e-3, for float32's placing of cos theta among 2^18 entries and the march's steps (1.4e-3 at
    most, measured); the lookup one entry off is 1.36e-2 off (measured)."""
    scene = make_scene(box_min=(-6, -6, -0.1), box_max=(6, 6, 0.1), extinction=5.0, albedo=0.8, phase="mie",
                       mie_effective_radius=12.5, sun=(0.0, 0.0, 1.0), position=(0.0, 0.0, -2.0),
                       look_at=(0.01, 0.0, 0.0), up=(0.0, 1.0, 0.0), fov=6.0, resolution=(16, 16))
    cos = scene.camera.pixel_directions() @ scene.sun.direction
    assert np.degrees(np.arccos(cos.max())) < 0.5 and np.degrees(np.arccos(cos.min())) > 3.0
    gl = _render("raymarch", scene, steps=1000)
    quadrature = render(get_method("reference"), scene, {"step": 0.001})
    np.testing.assert_allclose(gl.radiance, quadrature.radiance, rtol=4e-3)


def test_a_sequence_rewrites_the_phase_table_where_the_droplets_change():
    """render_sequence keeps a frame's textures for the next: the Mie table's must follow the droplets (2 um, then
    3 um, then the sun moved and the droplets kept), each frame as a render of its own scene alone."""
    from cloudbench.method import render_sequence
    from cloudbench.methods import gl

    droplets = [("2", (0.3, -0.5, 0.81)), ("3", (0.3, -0.5, 0.81)), ("3", (0.1, -0.4, 0.9))]
    scenes = [load_scene("slab", ['medium.phase="mie"', f"medium.mie_effective_radius={r}", "camera.resolution=[16,16]",
                                  f"sun.direction=[{x},{y},{z}]"]) for r, (x, y, z) in droplets]
    with gl.sharing():
        sequence = render_sequence(get_method("raymarch"), scenes, {}, warmup=0, frames=1)
        alone = [_render("raymarch", scene) for scene in scenes]
    assert [sorted(f.stats.get("changed", "").split(",")) for f in sequence[1:]] == [["medium"], ["sun"]]
    for frame, single in zip(sequence, alone):
        np.testing.assert_allclose(frame.radiance, single.radiance, rtol=1e-6)
    assert not np.allclose(sequence[0].radiance, sequence[1].radiance, rtol=1e-2)  # the droplets do show


@pytest.mark.parametrize("method", GL)
def test_light_channels_only_where_used(method):
    scene = make_scene(resolution=(16, 16))
    params = {"shadow": "volume"} if method == "raymarch" else {}
    single = _render(method, scene, **params).stats["memory"]
    octaves = _render(method, scene, **params, **OCTAVES).stats["memory"]
    light = {"svs": ["shadow_buffer"], "half_angle": ["shadow_buffer"], "raymarch": ["light_volume"],
             "behrens_ratering": ["shadow_map", "shadow_volume", "copy_buffer"]}[method]
    for name in light:
        assert octaves[name] == 4 * single[name], name
    no_sun = _render(method, make_scene(sun=None, resolution=(16, 16)), **params, **OCTAVES).stats["memory"]
    assert not set(light) & set(no_sun)


@pytest.mark.parametrize("method", GL)
def test_octaves_stay_under_their_energy_bound_at_albedo_one(method):
    """No octave image exceeds sum_i a^i x albedo x max p_i x E (each octave's integral of T sigma is at
    most 1, its sun transmittance at most 1)."""
    scene = load_scene("cumulus", ["camera.resolution=[32,32]", "medium.albedo=1.0", 'medium.phase="hg"',
                                   "medium.hg_g=0.8", "sun.direction=[-0.3,0.2,0.93]"])
    params = {**OCTAVES, "octaves": 4, "octave_scattering": 0.9, "octave_extinction": 0.9}
    r = _render(method, scene, **params)
    m, E = scene.medium, float(scene.sun.irradiance.max())
    bound = sum(0.9**i * float(np.max(m.albedo)) * float(
        type(m)(m.extinction, m.albedo, "hg", m.hg_g * 0.5**i).phase_value(1.0)) * E for i in range(4))
    assert np.isfinite(r.radiance).all() and r.radiance.min() >= 0 and r.radiance.max() <= bound


def test_octaves_that_create_energy_are_refused_by_name():
    with pytest.raises(ParameterError, match="octave_scattering = 0.8 exceeds octave_extinction = 0.5"):
        _render("svs", make_scene(resolution=(8, 8)), scattering="octaves", octave_scattering=0.8,
                octave_extinction=0.5)
