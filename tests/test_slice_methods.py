"""The slice methods on moderngl against the quadrature reference, at CI size (64 pixels).

Errors are relative L2 on linear radiance. Thresholds carry the measurement they came from; the
planted regressions they were seen to catch are listed in the closing note of the issue.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest

from cloudbench.check import load_thresholds
from cloudbench.experiments.common import sun_at_angle
from cloudbench.method import render
from cloudbench.metrics import rel_l2
from cloudbench.plugins import get_method, method_names
from cloudbench.scene import load_scene

from .conftest import make_scene, slab_single_scattering

SLICE_METHODS = tuple(method_names("slice"))
RES = "camera.resolution=[64,64]"


def _gl(method, scene, **params):
    if method == "behrens_ratering" and "slices" in params:
        params.setdefault("light_slices", params["slices"])
    return render(get_method(method), scene, params, warmup=0, frames=1)


def _ref(scene):
    return render(get_method("reference"), scene)


def _ref_cached(scene):
    """The cached reference (at a quarter of the quadrature's step, error about 2e-5): at 800 slices the
    slice methods' error is 4e-4, where the plain quadrature's own 6e-5 would blur the ratios."""
    from cloudbench.refcache import reference_for

    return reference_for(scene)


def _sun_at(v_dot_l: float) -> str:
    """A scene override putting the sun at a given v . l, tilted upward from the view axis."""
    return sun_at_angle("cumulus", math.degrees(math.acos(v_dot_l)), [RES])


@pytest.fixture(scope="module")
def cumulus():
    scene = load_scene("cumulus", [RES])
    return scene, _ref(scene)


# ---------------------------------------------------------------------------- convergence


# The accuracy of each default at 64x64 is the CI gate's (experiments/thresholds.toml, with the value
# measured on llvmpipe beside each maximum); the tests read it from there rather than repeat it.
DEFAULT_CHECK = {"svs": "svs-default", "half_angle": "half-angle-default", "behrens_ratering": "br-default"}


def _threshold(method: str) -> float:
    (case,) = [c for c in load_thresholds() if c["name"] == DEFAULT_CHECK[method]]
    assert case["scene"] == "cumulus" and case["metric"] == "rel_l2" and case["overrides"] == [RES]
    return case["max"]


@pytest.mark.parametrize("method", SLICE_METHODS)
def test_converges_on_cumulus(cumulus, method):
    scene, ref = cumulus
    errors = [rel_l2(_gl(method, scene, slices=n).radiance, ref.radiance) for n in (50, 200)]
    # the exact rule is second order: 4x the slices divide the error by 16 (measured 15.3 svs, 15.2
    # half_angle, 25 BR with its light slices too); a first-order rule gives 4
    assert errors[0] / errors[1] > 12, errors
    assert errors[1] < _threshold(method), errors
    default = _gl(method, scene)
    assert rel_l2(default.radiance, ref.radiance) < _threshold(method)
    assert np.abs(default.transmittance - ref.transmittance).mean() < 1e-3


BACK_TO_FRONT_SUN = "sun.direction=[-0.054161639,0.722155192,0.689607421]"  # 130 degrees from the view: case (a)


@pytest.mark.parametrize("sun", [None, BACK_TO_FRONT_SUN])
def test_second_order_in_the_slice_spacing(sun, method="svs"):
    """Heterogeneous medium, oblique sun, both compositing cases: each halving of the spacing divides the
    error by about 4, 100 to 400 slices, with the auto shadow buffer growing with the slices. A fixed 512-texel
    buffer stalls (measured per doubling 4.08 3.47, case (a) 3.45 1.95; at 800 slices 6.7x instead of 16x over
    200 -> 800). svs only: half_angle is svs at ratio 1/2 bit for bit (test_svs_with_ratio_half_is_half_angle),
    and the ratio tilts the slices without changing their spacing's order. 100-400 rather than 200-800: the
    800-slice render's 2048-texel light pass was 13 s of the suite's time budget, and the order shows as well."""
    scene = load_scene("cumulus", [RES] + ([sun] if sun else []))
    ref = _ref_cached(scene)
    errors = [rel_l2(_gl(method, scene, slices=n).radiance, ref.radiance) for n in (100, 200, 400)]
    # measured per doubling: 4.16 4.11; case (a): 4.07 4.10. 3.7 leaves 8% for the next order's term and fails
    # the fixed buffer's 3.47
    assert all(a / b > 3.7 for a, b in zip(errors, errors[1:])), errors
    assert errors[0] / errors[2] > 15, errors  # measured 17.1 and 16.7; the fixed buffer 14.2 and 6.7


def test_the_auto_shadow_buffer_grows_with_the_slices_past_the_rendered_tests():
    """The rule the renders below hold to second order out to 400 slices (1024 texels) goes on growing: 2.5 texels
    a slice, rounded up to a power of two, to its cap and the device's limit (a cap of 1024 would pass every
    render test here, which stop at 400 slices for the suite's time budget)."""
    from cloudbench.methods.slice_method import AUTO_SHADOW_MAX, auto_shadow_resolution

    assert [auto_shadow_resolution(n, 16384) for n in (100, 200, 400, 800, 1600)] == [256, 512, 1024, 2048, 4096]
    assert AUTO_SHADOW_MAX >= 4096 and auto_shadow_resolution(1600, 2048) == 2048


def test_default_shadow_buffer_does_not_limit_accuracy():
    """At 400 slices the auto shadow resolution (1024) is as good as twice it (measured 0.001580 / 0.001557);
    half of it, 512, gives 0.001871 (1.20x). test_second_order_in_the_slice_spacing holds the auto buffer to the
    slices' order from 100 to 400 slices, and the rule's growth beyond is checked without a render."""
    scene = load_scene("cumulus", [RES])
    ref = _ref_cached(scene)
    auto = _gl("svs", scene, slices=400)
    assert auto.stats["shadow_resolution"] == 1024
    fine = _gl("svs", scene, slices=400, shadow_resolution=2048)
    assert rel_l2(auto.radiance, ref.radiance) < 1.05 * rel_l2(fine.radiance, ref.radiance)


@pytest.mark.parametrize("method", SLICE_METHODS)
def test_converges_on_homogeneous_box(method):
    scene = load_scene("homogeneous_box", [RES])
    ref = _ref(scene)
    errors = [rel_l2(_gl(method, scene, slices=n).radiance, ref.radiance) for n in (50, 200)]
    # hard box edges make slicing first order here: measured 3.1% -> 0.76% (svs)
    assert errors[1] < errors[0] / 3 and errors[1] < 0.012, errors


def test_integration_rules_match_design_table_on_half_space():
    """The table of docs/design.md §3: homogeneous half-space lit and viewed along the slice normal, x = sigma d = 0.5.
    Sun behind the viewer (v . l = 1, case (b)), so n = d_l = -v and every rule's ratio is closed form."""
    sigma, depth, n = 10.0, 2.0, 40  # tau = 20: a half-space to 1e-17
    scene = make_scene(box_min=(-1, -1, -depth), box_max=(1, 1, 0), extinction=sigma, albedo=1.0, sun=(0, 0, 1),
                       position=(0, 0, 3.0), look_at=(0, 0, -1), up=(0, 1, 0), fov=2.0, resolution=(8, 8))
    x = sigma * depth / n
    expected = {"riemann": 2 * x / (1 - math.exp(-2 * x)), "exact_step": 2 / (1 + math.exp(-x)),
                "exact": 1 / math.cosh(x / 2), "analytic": 1.0}
    exact = 1.0 / (4 * math.pi) / 2  # albedo p E mu0 / (mu + mu0), mu = mu0 = 1
    for rule, ratio in expected.items():
        r = _gl("svs", scene, slices=n, integration=rule)
        assert r.stats["case"] == "b"
        assert r.radiance[3:5, 3:5].mean() / exact == pytest.approx(ratio, rel=2e-4), rule


def test_analytic_rule_is_exact_back_to_front():
    """Case (a): a slab lit from below, seen from above (v . l = -1). Single scattering is closed form,
    L = albedo p(0) E tau exp(-tau), and the analytic rule is exact for constant density at any count."""
    sigma, thick = 4.0, 0.5
    scene = make_scene(box_min=(-1, -1, -thick), box_max=(1, 1, 0), extinction=sigma, albedo=1.0, sun=(0, 0, -1),
                       position=(0, 0, 3.0), look_at=(0, 0, -1), up=(0, 1, 0), fov=2.0, resolution=(8, 8))
    tau = sigma * thick
    exact = 1.0 / (4 * math.pi) * tau * math.exp(-tau)
    for n in (5, 40):
        r = _gl("svs", scene, slices=n, integration="analytic")
        assert r.stats["case"] == "a"
        assert r.radiance[3:5, 3:5].mean() / exact == pytest.approx(1.0, rel=5e-4), n


# ---------------------------------------------------------------------------- the case switch


@pytest.mark.parametrize("method", ("svs", "half_angle"))
def test_no_blow_up_at_the_case_switch(method):
    near = {s: load_scene("cumulus", [RES, _sun_at(s)]) for s in (-0.02, 0.02)}
    far = {s: load_scene("cumulus", [RES, _sun_at(s)]) for s in (-math.sin(math.radians(20)),
                                                                       math.sin(math.radians(20)))}
    refs = {s: _ref(sc) for s, sc in {**near, **far}.items()}
    imgs = {s: _gl(method, sc) for s, sc in {**near, **far}.items()}
    err = {s: rel_l2(imgs[s].radiance, refs[s].radiance) for s in refs}
    assert imgs[-0.02].stats["case"] == "a" and imgs[0.02].stats["case"] == "b"
    # Measured (svs): 2.43% / 2.25% at v.l = -/+0.02, 1.36% / 1.52% at 20 degrees away. The error grows
    # smoothly toward the switch because theta_s -> 2/3 * 90 degrees lengthens the light interval
    # (1/cos theta_s: 1.46 -> 2.0); what must not happen is a jump or a blow-up.
    worst_far = max(err[s] for s in far)
    for s in near:
        assert err[s] < 2.0 * worst_far, err
    assert abs(err[-0.02] - err[0.02]) < 0.25 * max(err[-0.02], err[0.02]), err  # no jump across it
    # both sides converge to the same image: they differ by no more than their errors (plus the
    # references' own difference, since the sun moved by 2.3 degrees)
    gap = rel_l2(imgs[-0.02].radiance, imgs[0.02].radiance)
    assert gap <= err[-0.02] + err[0.02] + rel_l2(refs[-0.02].radiance, refs[0.02].radiance)
    # and at the switch more slices still help
    fine = _gl(method, near[0.02], slices=800)
    assert rel_l2(fine.radiance, refs[0.02].radiance) < err[0.02] / 3


# ---------------------------------------------------------------------------- variants


def test_svs_with_ratio_half_is_half_angle(cumulus):
    scene, _ = cumulus
    a = _gl("svs", scene, ratio=0.5).radiance
    b = _gl("half_angle", scene).radiance
    assert np.array_equal(a, b)
    assert get_method("half_angle").resolve_params({})["ratio"] == 0.5
    assert "ratio" not in {p.name for p in get_method("half_angle").params}


def test_per_pixel_eye_interval_matters_only_at_wide_fov():
    def errors(fov, distance):
        scene = load_scene("cumulus", [RES, f"camera.fov={fov}", f"camera.position=[0.1,{-distance},0.2]"])
        ref = _ref(scene)
        per_pixel, constant = _gl("svs", scene), _gl("svs", scene, eye_interval="constant")
        return (rel_l2(per_pixel.radiance, ref.radiance), rel_l2(constant.radiance, ref.radiance),
                rel_l2(per_pixel.radiance, constant.radiance))

    pp, const, _ = errors(90.0, 1.9)  # measured 1.7% against 3.6%
    assert pp < 0.7 * const, (pp, const)
    _, _, gap = errors(10.0, 14.0)  # measured 0.28%: the interval varies by 0.4% across a 10 degree view
    assert gap < 0.006


# ---------------------------------------------------------------------------- leave out what is not needed


@pytest.mark.parametrize("method", SLICE_METHODS)
def test_no_sun_makes_no_shadow_resources(method):
    import dataclasses

    scene = load_scene("cumulus", [RES])
    unlit = dataclasses.replace(scene, sun=None, source={k: v for k, v in scene.source.items() if k != "sun"})
    r = _gl(method, unlit)
    assert r.stats["passes"] == ["eye"]
    assert not any("shadow" in name for name in r.stats["memory"]), r.stats["memory"]
    assert np.count_nonzero(r.radiance) == 0
    ref = _ref(unlit)
    assert np.abs(r.transmittance - ref.transmittance).max() < 0.02  # measured 0.0021 (svs and BR, 200 slices)


def test_behrens_ratering_reports_and_caches_its_shadow_volume(cumulus):
    scene, ref = cumulus
    params = {"shadow_resolution": 64, "light_slices": 50}
    live = render(get_method("behrens_ratering"), scene, params, warmup=0, frames=2)
    cached = render(get_method("behrens_ratering"), scene, {**params, "cache_shadow_volume": True},
                    warmup=0, frames=2)
    assert live.stats["memory"]["shadow_volume"] == 64 * 64 * 51 * 4
    assert live.stats["shadow_volume_builds"] == 2 and cached.stats["shadow_volume_builds"] == 1
    assert cached.timings["shadow_volume_ms"] > 0 and live.timings["shadow_volume_ms"] is None
    assert np.array_equal(live.radiance, cached.radiance)


def test_svs_makes_no_shadow_volume(cumulus):
    scene, _ = cumulus
    r = _gl("svs", scene, shadow_resolution=128)
    assert r.stats["passes"] == ["eye", "shadow"]
    assert r.stats["memory"]["shadow_buffer"] == 128 * 128 * 4
    assert "shadow_volume" not in r.stats["memory"]
    assert r.stats["renderer"]


def test_gl_render_imports_neither_mitsuba_nor_drjit(tmp_path):
    code = ("import sys; from cloudbench.cli import main; "
            f"rc = main(['render', 'homogeneous_box', '-m', 'svs', '-s', 'camera.resolution=[16,16]', "
            f"'--warmup', '0', '--frames', '1', '-o', {str(tmp_path)!r}]); "
            "heavy = [m for m in ('mitsuba', 'drjit') if m in sys.modules]; "
            "print('heavy:', heavy); sys.exit(rc or bool(heavy))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=os.path.dirname(os.path.dirname(__file__)))
    assert done.returncode == 0, done.stdout + done.stderr
    assert (tmp_path / "radiance.exr").exists()


@pytest.mark.parametrize("angle, measured", [(85.0, 0.248), (95.0, 0.157)])
def test_wide_field_near_the_switch_composites_every_pixel_in_order(angle, measured):
    """At fov 120 with the sun near the case switch, half-angle's normal puts some pixels' rays on the other
    side of the slices: the committed code composited 6.7% (85 degrees) and 2.4% (95 degrees) of the box's
    pixels in reverse, relative L2 1.83 and 1.24 there, not improved by more slices. The normal is now bent
    toward the eye axis until every pixel that sees the box keeps the order with |cos(w, n)| >= sin 10 deg."""
    from cloudbench.methods import slicing
    from cloudbench.methods.geometry import ray_box

    base = [RES, "camera.fov=120.0", "camera.position=[0.1,-0.9,0.15]"]
    scene = load_scene("homogeneous_box", [*base, sun_at_angle("homogeneous_box", angle, base)])
    ref = _ref(scene)
    dirs = scene.camera.pixel_directions()
    t0, t1 = ray_box(scene.camera.position, dirs, scene.box_min, scene.box_max)
    wanted = slicing.slice_axes(scene.camera.view_vector, scene.sun.direction, 0.5)
    reversed_ = (t1 > t0) & (slicing.order_margins(wanted, dirs) <= 0)
    assert reversed_.mean() > 0.01  # the case does reach the problem
    r = _gl("half_angle", scene)
    assert r.stats["order_violation_fraction"] == pytest.approx(reversed_.sum() / (t1 > t0).sum())
    assert r.stats["ratio_used"] < 0.5
    used = slicing.slice_axes(scene.camera.view_vector, scene.sun.direction, r.stats["ratio_used"])
    assert slicing.order_margins(used, dirs[t1 > t0]).min() >= slicing.ORDER_MARGIN - 1e-9
    err = rel_l2(r.radiance[reversed_], ref.radiance[reversed_])
    assert err < 1.5 * measured, err  # tolerance: another GPU's filtering; the unbent code gives 1.2 to 1.8
    # those pixels converge now: at 400 slices measured 0.133 and 0.094 (1.87x and 1.68x; 800 gave 0.064 and 0.063,
    # at 10 s a render of the suite's time budget), where the reversed order did not improve with slices
    fine = _gl("half_angle", scene, slices=400)
    assert rel_l2(fine.radiance[reversed_], ref.radiance[reversed_]) < err / 1.5


# A stratus deck: a wide, thin layer (box 400 x 400 x 1, vertical optical depth 0.7), sun 30 degrees from its
# normal, seen 50 degrees from it. Its single scattering is closed form (conftest.slab_single_scattering).
def _deck():
    sun = (math.sin(math.radians(30.0)), 0.0, math.cos(math.radians(30.0)))
    view = math.radians(50.0)
    return make_scene(box_min=(-200.0, -200.0, -0.5), box_max=(200.0, 200.0, 0.5), extinction=0.7, albedo=0.9,
                      sun=sun, position=(0.0, -3.0 * math.sin(view), 3.0 * math.cos(view)), look_at=(0.0, 0.0, 0.0),
                      up=(0.0, 1.0, 0.0), fov=20.0, resolution=(16, 16))


def test_the_ray_marcher_is_within_half_a_percent_of_a_thin_layer_at_its_defaults():
    """Every ray takes its 200 steps over its own chord: 4e-6 from the closed form (measured). With the world
    step diagonal / steps of before it was 9.2% off: about one sample per ray."""
    scene = _deck()
    r = render(get_method("raymarch"), scene, {}, warmup=0, frames=1)
    assert rel_l2(r.radiance, slab_single_scattering(scene)) < 5e-3


# Slices span the occupied box's extent along their normal, 260 of the deck's 400 units at its tilt of about 40
# degrees: at 200 slices the spacing (1.5) is wider than the layer (1), and the error is 36% (svs), 38%
# (half_angle), 28% (behrens_ratering), measured, against the march's 4e-6 at 200 steps. Slicing converges as
# the slices grow (a fact of the method: docs/design.md §3); measured from 800 to 3200 slices 0.102 -> 0.021
# (svs) and 0.104 -> 0.023 (half_angle) with a 512-texel buffer, and BR from 200 to 800 view and light slices
# 0.224 -> 0.076 (256 texels: its shadow volume at 3200 layers would be beyond the budget).
@pytest.mark.parametrize("method,coarse,fine,fall", [
    ("svs", {"slices": 800, "shadow_resolution": 512}, {"slices": 3200, "shadow_resolution": 512}, 3.5),
    ("half_angle", {"slices": 800, "shadow_resolution": 512}, {"slices": 3200, "shadow_resolution": 512}, 3.5),
    ("behrens_ratering", {"slices": 200, "light_slices": 200, "shadow_resolution": 256},
     {"slices": 800, "light_slices": 800, "shadow_resolution": 256}, 2.5)])
def test_slicing_a_thin_layer_converges_as_the_slices_grow(method, coarse, fine, fall):
    scene = _deck()
    exact = slab_single_scattering(scene)
    errors = [rel_l2(render(get_method(method), scene, p, warmup=0, frames=1).radiance, exact) for p in (coarse, fine)]
    assert errors[0] > fall * errors[1], errors
