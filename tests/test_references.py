"""The two references against closed forms, against an independent filter, and against each other."""

from __future__ import annotations

import numpy as np
import pytest

from cloudbench.method import render
from cloudbench.metrics import rel_l2
from cloudbench.plugins import get_method
from cloudbench.scene import load_scene

from .conftest import beer_lambert, make_scene, slab_single_scattering, transmittance_numpy


def _mitsuba(scene, **params):
    return render(get_method("mitsuba"), scene, params)


def _bernoulli_z(estimate, expected, spp):
    """z-scores of Mitsuba's alpha-based transmittance, whose per-pixel variance is T (1 - T) / spp."""
    var = np.clip(expected * (1 - expected), 1.0 / spp, None) / spp  # floor: T in {0, 1} has no variance
    return (estimate - expected) / np.sqrt(var)


# ---------------------------------------------------------------------------- Beer-Lambert


def test_reference_transmittance_is_beer_lambert():
    scene = load_scene("homogeneous_box")
    expected = beer_lambert(scene)
    r = render(get_method("reference"), scene)
    # exact for a homogeneous medium whatever the step; float32 output
    np.testing.assert_allclose(r.transmittance, expected, atol=2e-6)


@pytest.mark.mitsuba
def test_mitsuba_transmittance_is_beer_lambert():
    scene = load_scene("homogeneous_box", ["camera.resolution=[48,48]"])
    spp = 512
    expected = beer_lambert(scene, subsamples=8)  # Mitsuba's box filter averages over the pixel
    z = _bernoulli_z(_mitsuba(scene, spp=spp).transmittance, expected, spp)
    # alpha is a Bernoulli estimate: z-scores are standard normal when unbiased
    assert abs(z.mean()) * np.sqrt(z.size) < 4.0, "mean transmittance biased"
    assert (z**2).mean() < 1.5, "per-pixel transmittance errors exceed their Bernoulli noise"


# ---------------------------------------------------------------------------- analytic slab


def test_reference_slab_converges_second_order():
    scene = load_scene("slab")
    exact = slab_single_scattering(scene)
    errors = []
    for step in (0.02, 0.01, 0.005):
        r = render(get_method("reference"), scene, {"step": step})
        errors.append(float(np.abs(r.radiance - exact).max() / exact.max()))
    # midpoint rule for the sun's optical depth and exact view attenuation per step: error ~ step^2, so each
    # halving divides it by 4 (measured 3.99 and 3.87; a first-order rule gives 2)
    assert errors[0] / errors[1] > 3.5 and errors[1] / errors[2] > 3.5, errors
    assert errors[-1] < 2e-4, errors


def test_reference_default_step_is_accurate_on_slab():
    scene = load_scene("slab")
    r = render(get_method("reference"), scene)
    # auto step (0.0041 here): measured relative L2 4.5e-5 against the closed form
    assert rel_l2(r.radiance, slab_single_scattering(scene)) < 1e-4


@pytest.mark.mitsuba
def test_mitsuba_max_depth_two_is_exactly_single_scattering():
    """max_depth 1 has no scattering, 2 matches the closed form within noise, 3 adds double scattering."""
    scene = load_scene("slab")
    exact = slab_single_scattering(scene)
    means = {}
    for depth in (1, 2, 3):
        r = _mitsuba(scene, max_depth=depth, spp=256, estimate_noise=True)
        means[depth] = (float(r.radiance.mean()), r.stats["noise_rmse"])
    n_values = exact.size
    standard_error = means[2][1] / np.sqrt(n_values)  # of the image mean, from two seeds
    assert means[1][0] == 0.0
    assert abs(means[2][0] - exact.mean()) < 3 * standard_error, (means, exact.mean(), standard_error)
    assert means[3][0] > 1.2 * exact.mean(), "depth 3 should add double scattering on a tau = 1 slab"


def test_hg_phase_matches_slab_closed_form():
    """Forward-scattering HG, sun low behind the slab's far side: checks the sign of cos(theta) = w . l."""
    scene = make_scene(box_min=(-6, -6, -0.1), box_max=(6, 6, 0.1), extinction=5.0, albedo=0.8, phase="hg",
                       hg_g=0.7, sun=(0.0, 0.9, 0.45), position=(0.05, -1.3, 2.0), fov=30.0, resolution=(32, 32))
    r = render(get_method("reference"), scene, {"step": 0.005})
    np.testing.assert_allclose(r.radiance, slab_single_scattering(scene), rtol=1e-3)


@pytest.mark.parametrize("back_end", ["reference", pytest.param("mitsuba", marks=pytest.mark.mitsuba)])
def test_mie_single_scattering_matches_slab_closed_form(back_end):
    """The Mie table (12.5 um droplets) through each back end's own phase function, at scattering angles of 70
    to 98 degrees, where the droplets' phase function has ripples a degree or so wide, narrower than a pixel:
    the quadrature (pixel centres) at rtol 1e-3 as with HG; Mitsuba's tabphase, single scattering alone
    (max_depth 2), against the closed form averaged over 16 x 16 rays a pixel (its box filter: at pixel centres
    the closed form is up to 12% off Mitsuba's, in the rows where a ripple falls), its image mean within 3
    standard errors (seen 1.0 below) and its pixels' RMS within 1.5 times their noise (seen 1.04)."""
    scene = make_scene(box_min=(-6, -6, -0.1), box_max=(6, 6, 0.1), extinction=5.0, albedo=0.8, phase="mie",
                       mie_effective_radius=12.5, sun=(0.0, 0.9, 0.45), position=(0.05, -1.3, 2.0), fov=30.0,
                       resolution=(16, 16))
    if back_end == "reference":
        r = render(get_method("reference"), scene, {"step": 0.005})
        np.testing.assert_allclose(r.radiance, slab_single_scattering(scene), rtol=1e-3)
        return
    exact = slab_single_scattering(scene, subsamples=16)[..., 0]
    r = _mitsuba(scene, max_depth=2, spp=1024, estimate_noise=True)
    per_pixel, radiance = r.stats["noise_rmse"], r.radiance[..., 0]  # the three channels are one: grey albedo
    assert abs(float(radiance.mean()) - exact.mean()) < 3 * per_pixel / np.sqrt(exact.size)
    assert np.sqrt(np.mean((radiance - exact) ** 2)) < 1.5 * per_pixel


# ---------------------------------------------------------------------------- grid convention


def _convention_scene(**kw):
    """A coarse grid with strong, asymmetric gradients: a half-voxel shift, an axis flip or a transposed
    index order each change the optical depth along these oblique rays by far more than the tolerances."""
    rng = np.random.default_rng(3)
    density = rng.uniform(0.0, 1.0, size=(5, 4, 3)).astype(np.float32)
    density[0, :, :] *= 0.1  # make -x thin and +x thick
    density[:, :, 2] += 1.0  # thick top layer
    return make_scene(density, box_min=(-0.6, -0.4, -0.3), box_max=(0.4, 0.4, 0.3), extinction=3.0,
                      position=(0.55, -2.2, 0.9), look_at=(-0.08, 0.0, 0.02), fov=26.0, **kw)


def test_reference_grid_convention_matches_independent_filter():
    scene = _convention_scene(resolution=(24, 24))
    expected = transmittance_numpy(scene, samples=4000)
    r = render(get_method("reference"), scene, {"step": 0.002})
    np.testing.assert_allclose(r.transmittance, expected, atol=2e-4)  # midpoint rule at 4000 vs step 0.002


@pytest.mark.mitsuba
def test_mitsuba_grid_convention_matches_independent_filter():
    scene = _convention_scene(resolution=(24, 24))
    spp = 1024
    # 150 midpoints per ray: within 5.6e-6 of 600 (measured), against a per-pixel noise of at least 0.006 at 1024 spp
    expected = transmittance_numpy(scene, samples=150, subsamples=6)
    z = _bernoulli_z(_mitsuba(scene, spp=spp).transmittance, expected, spp)
    assert abs(z.mean()) * np.sqrt(z.size) < 4.0, "mean transmittance biased: grid placement differs"
    assert (z**2).mean() < 1.5, "per-pixel transmittance differs from the cell-centred trilinear model"


@pytest.mark.mitsuba
def test_references_agree_on_radiance_of_convention_grid():
    """Radiance also runs through the shadow rays' lookups; block means compared within their noise."""
    scene = _convention_scene(resolution=(32, 32))
    q = render(get_method("reference"), scene, {"step": 0.002, "pixel_samples": 4}).radiance
    _assert_agree_within_noise(scene, q, spp=256, block=4)


# ---------------------------------------------------------------------------- cumulus


def _assert_agree_within_noise(scene, quadrature, spp, block):
    a = _mitsuba(scene, spp=spp, seed=0).radiance.astype(np.float64)
    b = _mitsuba(scene, spp=spp, seed=1).radiance.astype(np.float64)
    h, w = quadrature.shape[:2]

    def blocks(img):
        return img[: h // block * block, : w // block * block].reshape(h // block, block, w // block, block, 3)

    m, q = blocks((a + b) / 2).mean(axis=(1, 3)), blocks(quadrature).mean(axis=(1, 3))
    # standard error of a block mean of the two-seed average, from the seeds' difference
    se = blocks(a - b).std(axis=(1, 3), ddof=1) / 2.0 / block
    lit = q > 1e-3 * q.max()
    z = (m - q)[lit] / np.maximum(se[lit], 1e-12)
    assert np.abs(z).max() < 4.0 and (z**2).mean() < 2.0, (np.abs(z).max(), (z**2).mean())
    mean_se = np.sqrt((se[lit] ** 2).sum()) / lit.sum()
    assert abs((m - q)[lit].mean()) < 3 * mean_se, "image means differ by more than three standard errors"


@pytest.mark.mitsuba
def test_mitsuba_and_quadrature_agree_on_cumulus():
    # 64x64 in 8x8 blocks, each block mean from 64 pixels x 512 paths: the quadrature 2% too bright fails it
    # (largest |z| 6.9, mean z^2 13.3; measured), as at 96x96
    scene = load_scene("cumulus", ["camera.resolution=[64,64]"])
    q = render(get_method("reference"), scene, {"pixel_samples": 3}).radiance
    _assert_agree_within_noise(scene, q, spp=256, block=8)


def test_reference_converges_on_cumulus():
    scene = load_scene("cumulus", ["camera.resolution=[64,64]"])
    ref = get_method("reference")
    coarse = render(ref, scene)
    fine = render(ref, scene, {"step": coarse.stats["step"] / 2})
    # second order: the default step is within ~4/3 of this difference of the converged answer
    assert rel_l2(coarse.radiance, fine.radiance) < 3e-3
    assert np.abs(coarse.transmittance - fine.transmittance).max() < 2e-3


def test_quadrature_reports_the_optical_thickness_its_steps_span():
    """The auto step keeps 0.1 optical thickness per step until its floor (occupied diagonal / 4096) takes
    over on stiff media; the stats say what a step really spans instead of the docstring's promise."""
    for extinction, bound in ((30.0, 0.1), (3000.0, None)):
        scene = load_scene("cumulus", ["camera.resolution=[8,8]", f"medium.extinction={extinction}"])
        r = render(get_method("reference"), scene)
        sigma_max = extinction * float(scene.density.max())
        assert r.stats["max_step_optical_thickness"] == pytest.approx(sigma_max * r.stats["step"])
        if bound is not None:
            assert r.stats["max_step_optical_thickness"] <= bound * (1 + 1e-9)
        else:  # x100: the floor wins, measured 1.7 per step
            assert r.stats["max_step_optical_thickness"] > 1.0


def test_quadrature_reference_error_estimate_bounds_its_true_error():
    """The reference is the quadrature at a quarter of its auto step, its error estimated by Richardson with
    the convergence ratio measured over three steps. The committed estimate, (coarse - fine) / 3, assumed the
    ratio 4 of second order where about 3 is measured, and came out below the true error (0.96x)."""
    R = get_method("reference")
    scene = load_scene("cumulus", ["camera.resolution=[16,16]"])
    ref = R.reference(scene, {})
    h = R(scene).auto_step()
    truth = render(R, scene, {"step": h / 16, "shadow_step": h / 16}).radiance
    true = rel_l2(ref.radiance, truth)
    # measured at 32x32: estimated 3.2e-5 against a true 1.8e-5 (against h / 32); at 16x16 (this test, 13 s against
    # 24x24's 23 s) 3.3e-5 against 1.45e-5, ratio 2.7. The ratio grows toward 4 as the step shrinks, so the estimate
    # errs high by a bounded factor
    assert true <= ref.noise <= 3 * true, (true, ref.noise)
    assert 2.5 < ref.stats["convergence_ratio"] < 4.0, ref.stats


def test_quadrature_reference_without_its_error_estimate_is_the_same_image_and_says_so(tmp_path, monkeypatch):
    """The h, h/2, h/4 ladder only where its estimate is used: with `error_estimate = false` the reference is the
    finest image alone, the same bit for bit, and its noise is NaN (an estimate not made), never a 0 that would
    read as an exact reference: so through the cache and into a row's `reference_noise`."""
    from cloudbench import refcache, runner

    R = get_method("reference")
    overrides = ["camera.resolution=[12,12]"]
    scene = load_scene("cumulus", overrides)
    full, cheap = R.reference(scene, {}), R.reference(scene, {"error_estimate": False})
    assert np.array_equal(full.radiance, cheap.radiance) and np.array_equal(full.transmittance, cheap.transmittance)
    assert full.noise > 0 and np.isnan(cheap.noise) and cheap.stats["step"] == full.stats["step"]
    monkeypatch.setattr(refcache, "CACHE_DIR", tmp_path / "cache")  # an entry per estimate, stored here
    refcache.store(scene, "reference", {}, full)
    refcache.store(scene, "reference", {"error_estimate": False}, cheap)
    assert np.isnan(refcache.lookup(scene, "reference", {"error_estimate": False}).noise)
    for params, estimated in (({}, True), ({"error_estimate": False}, False)):
        cell = runner.Cell.make("cumulus", "reference", {"step": 0.05}, overrides, reference=("reference", params))
        row, _, _ = runner.evaluate(cell)
        assert (row["reference_noise"] == full.noise) if estimated else np.isnan(row["reference_noise"]), row


def test_quadrature_reference_refine_sets_the_finest_step_and_its_estimate_ladder():
    """`refine` r: the reference is the render at the step / r, bit for bit (r = 1 the auto step itself, which
    the animation experiment scores Mitsuba's noisy frames against), and its error estimate is Richardson's over
    the ladder 4, 2 and 1 times that step, rendered here by hand."""
    R = get_method("reference")
    scene = load_scene("cumulus", ["camera.resolution=[12,12]"])
    h = R(scene).auto_step()

    def at(step):
        return render(R, scene, {"step": step, "shadow_step": step}).radiance.astype(np.float64)

    for r in (1, 4):
        ref = R.reference(scene, {"error_estimate": False, "refine": r})
        assert np.array_equal(ref.radiance, at(h / r)) and ref.stats["step"] == h / r and ref.stats["refine"] == r
    for r in (1, 8):
        ref = R.reference(scene, {"refine": r})
        coarse, middle, fine = (at(h * k / r) for k in (4, 2, 1))
        q = np.linalg.norm(coarse - middle) / np.linalg.norm(middle - fine)
        # q converging (> 1); at refine 1 the ladder's 4h is past the asymptotic range (q 5.1 here, 3 at h/4)
        assert np.isclose(ref.stats["convergence_ratio"], q, rtol=1e-12) and q > 1.0, (r, q)
        expected = np.linalg.norm(middle - fine) / (q - 1) / np.linalg.norm(fine)
        assert np.isclose(ref.noise, expected, rtol=1e-6) and ref.stats["refine"] == r, (r, ref.noise, expected)
    # and it means something: the finer reference estimates a smaller error (second order: about a quarter)
    assert 0 < 2 * R.reference(scene, {"refine": 8}).noise < R.reference(scene, {}).noise


# ---------------------------------------------------------------------------- the path tracer's noise check


def test_noise_check_passes_gaussian_noise_and_flags_a_heavy_tail():
    """Synthetic estimates with 1 / sqrt(spp) noise (a quarter of the samples: twice the noise) pass; a
    firefly planted in one pixel, or noise that does not fall with the samples, is a warning, whatever
    small noise number it also gives."""
    from cloudbench.methods.mitsuba_volpath import noise_statistics

    rng = np.random.default_rng(7)
    base = rng.uniform(0.1, 0.5, (64, 64, 3))
    sigma = 0.01

    def estimate(scale):
        return base + rng.normal(0.0, sigma * scale, base.shape)

    first, quarters = estimate(1.0), [estimate(2.0) for _ in range(4)]
    clean = noise_statistics(first, quarters)
    assert "noise_warning" not in clean and 1.8 < clean["spp_scaling"] < 2.2 and clean["tail_share"] < 0.05
    assert clean["noise_rel_l2"] == pytest.approx(sigma * np.sqrt(base.size) / np.linalg.norm(first), rel=0.05)
    firefly = first.copy()
    firefly[10, 20] += 3.0  # one pixel 3.0 too bright, as with roulette at albedo 0.99
    flagged = noise_statistics(firefly, quarters)
    assert "heavy tail" in flagged["noise_warning"] and flagged["tail_share"] > 0.5
    stuck = noise_statistics(first, [estimate(1.0) for _ in range(4)])  # quarters as noisy as the whole
    assert "1 / sqrt(spp)" in stuck["noise_warning"]
    # a non-finite image has no noise that means anything: NaN, never the 0 of a black image
    broken = first.copy()
    broken[3, 4, 1] = np.nan
    assert np.isnan(noise_statistics(broken, quarters)["noise_rel_l2"])
    assert noise_statistics(np.zeros_like(first), [np.zeros_like(first)] * 4)["noise_rel_l2"] == 0.0


@pytest.mark.mitsuba
def test_a_mitsuba_sequence_draws_each_frame_from_its_own_seeds():
    """Frame f of a sequence renders with seed + 5f (its noise estimate's quarters the next four): each frame is,
    bit for bit, the static render of its scene at that seed, and frame 0 the static render as it always was."""
    from cloudbench.method import render_sequence
    from cloudbench.methods.mitsuba_volpath import SEEDS_PER_FRAME

    cls = get_method("mitsuba")
    scenes = [load_scene("homogeneous_box", ["camera.resolution=[8,8]", f"camera.fov={fov}"]) for fov in (30, 31, 32)]
    frames = render_sequence(cls, scenes, {"spp": 8, "estimate_noise": True})
    assert [r.stats["seed"] for r in frames] == [0, SEEDS_PER_FRAME, 2 * SEEDS_PER_FRAME]
    for i, (scene, r) in enumerate(zip(scenes, frames)):
        static = render(cls, scene, {"spp": 8, "estimate_noise": True, "seed": SEEDS_PER_FRAME * i})
        assert np.array_equal(r.radiance, static.radiance), i
        assert r.stats["noise_rel_l2"] == static.stats["noise_rel_l2"], i


ANIMATED_BOX = ["camera.resolution=[8,8]", "animation.frames=3",
                "animation.key=[{frame=0, camera.fov=30.0}, {frame=2, camera.fov=32.0}]"]


@pytest.mark.mitsuba
def test_cloudbench_render_of_frame_k_alone_is_frame_k_of_its_sequence_bit_for_bit(tmp_path):
    """`--frame K` draws from frame K's seeds, as the sequence does (the scene knows its frame), not from frame
    0's: the same image, bit for bit, and the same seed recorded."""
    import json

    from cloudbench.cli import main
    from cloudbench.imageio import read_exr

    args = ["homogeneous_box", "-m", "mitsuba", "-p", "spp=16", "--warmup", "0", "--timed-frames", "1"]
    args += [a for o in ANIMATED_BOX for a in ("-s", o)]
    assert main(["render", *args, "-o", str(tmp_path / "seq")]) == 0
    for k in (1, 2):
        assert main(["render", *args, "--frame", str(k), "-o", str(tmp_path / f"one{k}")]) == 0
        whole, alone = tmp_path / "seq" / f"frame_{k:04d}", tmp_path / f"one{k}"
        assert np.array_equal(read_exr(alone / "radiance.exr"), read_exr(whole / "radiance.exr")), k
        assert np.array_equal(read_exr(alone / "transmittance.exr"), read_exr(whole / "transmittance.exr")), k
        seeds = [json.loads((f / "render.json").read_text())["stats"]["seed"] for f in (alone, whole)]
        assert seeds == [5 * k, 5 * k], seeds


def test_a_back_end_left_at_auto_is_keyed_as_what_it_resolves_to_here():
    """An entry rendered on CUDA is not the LLVM image: "auto" is keyed as the variant (Mitsuba) or back end (the
    quadrature) it picks on this machine, so naming that one is the same entry and the other one another."""
    from cloudbench.methods.mitsuba_volpath import _pick_variant
    from cloudbench.refcache import key

    scene = load_scene("homogeneous_box", ["camera.resolution=[6,6]"])
    here = _pick_variant("auto")
    other = {"llvm_ad_rgb": "cuda_ad_rgb", "cuda_ad_rgb": "llvm_ad_rgb"}[here]
    assert key(scene, "mitsuba", {}) == key(scene, "mitsuba", {"variant": here})
    assert key(scene, "mitsuba", {}) != key(scene, "mitsuba", {"variant": other})
    backend = here.partition("_")[0]  # llvm or cuda, as the variant's
    assert key(scene, "reference", {}) == key(scene, "reference", {"backend": backend})
    elsewhere = {"llvm": "cuda", "cuda": "llvm"}[backend]
    assert key(scene, "reference", {}) != key(scene, "reference", {"backend": elsewhere})


def test_a_mitsuba_reference_of_frame_k_is_keyed_by_frame_ks_seed():
    """Frame K of an animated scene draws from seed + 5K: its cache entry is the static render's at that seed, not
    the one at seed 0 of the same content (the quadrature's, which draws nothing, is the same for both)."""
    import dataclasses

    from cloudbench.refcache import key
    from cloudbench.scene import load_sequence

    frame = load_sequence("homogeneous_box", ANIMATED_BOX).scene(2)
    static = dataclasses.replace(frame, frame=None)
    assert frame.frame == 2 and frame.content_hash() == static.content_hash()
    assert key(frame, "mitsuba", {}) == key(static, "mitsuba", {"seed": 10})
    assert key(frame, "mitsuba", {}) != key(static, "mitsuba", {})
    assert key(frame, "reference", {}) == key(static, "reference", {})


def test_mitsuba_multiple_scattering_has_roulette_off_and_noise_that_falls_as_one_over_sqrt_spp():
    """With roulette off (the default) the noise of a quarter of the samples is twice that of all of them
    and no handful of pixels carries it; albedo 0.99 is where roulette made fireflies."""
    scene = load_scene("cumulus", ["camera.resolution=[24,24]", "medium.albedo=0.99"])
    r = _mitsuba(scene, scattering="multiple", spp=256, estimate_noise=True)
    assert r.stats["rr_depth"] > r.stats["max_depth"] >= 1 << 16
    assert "noise_warning" not in r.stats, r.stats.get("noise_warning")
    assert 1.5 < r.stats["spp_scaling"] < 2.7 and r.stats["tail_share"] < 0.25  # measured 1.96, 0.089
    # planted: roulette from depth 5, as before; measured scaling 1.25 (noise twice as high, not falling)
    with_roulette = _mitsuba(scene, scattering="multiple", spp=256, estimate_noise=True, rr_depth=5)
    assert "1 / sqrt(spp)" in with_roulette.stats["noise_warning"]


@pytest.mark.mitsuba
@pytest.mark.parametrize("phase", [{"phase": "isotropic"}, {"phase": "hg", "hg_g": 0.7},
                                   {"phase": "two_hg", "hg_g": 0.85, "hg_g2": -0.3, "hg_weight": 0.75},
                                   {"phase": "mie", "mie_effective_radius": 12.5, "mie_effective_variance": 0.1}])
def test_mitsuba_phase_function_is_the_scene_models(phase):
    # the plugin Mitsuba renders with (mitsuba_volpath._phase_plugin: blendphase's weight is its second phase's)
    # evaluated against Medium.phase_value at scattering angles from forward to backward; Mitsuba's wi points
    # back along the incoming ray, so cos theta = -wi . wo
    import drjit as dr

    from cloudbench.methods import mitsuba_volpath as mv

    scene = make_scene(**phase)
    mi = mv.import_mitsuba()
    mv._set_variant(mi, "llvm_ad_rgb")
    plugin = mi.load_dict(mv._phase_plugin(scene.medium))
    interaction = dr.zeros(mi.MediumInteraction3f)
    interaction.wi = mi.Vector3f(0.0, 0.0, 1.0)
    interaction.sh_frame = mi.Frame3f(interaction.wi)
    # and inside a table's forward peak (a Mie table's entries are 7.6e-6 apart in cos theta)
    cos_theta = np.concatenate([np.linspace(-1.0, 1.0, 9), 1.0 - np.geomspace(1e-6, 1e-2, 9)])
    wo = mi.Vector3f(np.sqrt(1.0 - cos_theta**2), 0.0 * cos_theta, -cos_theta)
    value, pdf = plugin.eval_pdf(mi.PhaseFunctionContext(), interaction, wo)
    expected = scene.medium.phase_value(cos_theta)
    # 1e-5: float32's rounding. In a table's peak float32 places cos theta to 6e-8 and, as an index into 2^18
    # entries, to 1/64 of an entry, where the peak's value changes by up to 15% an entry: 1.4e-3 seen (12.5 um)
    rtol = 2e-3 if phase["phase"] == "mie" else 1e-5
    assert np.allclose(np.asarray(value)[0], expected, rtol=rtol)
    assert np.allclose(np.asarray(pdf), expected, rtol=rtol)  # sampled as it is evaluated


@pytest.mark.mitsuba
def test_mitsuba_samples_the_mie_table():
    # Mitsuba's tabphase draws directions by its own inversion of the table: 2^20 of them, binned in cos theta on
    # the table's own entries (so a bin's probability, 2 pi x the trapezoid over the entries it spans, is exact
    # for the piecewise-linear function), must fit the table by a chi-square test, the bins finest in the peak.
    # The same samples against the table with 5% of its light moved out of the peak into isotropic scattering
    # (Medium.phase_value at scale 0.95) fail it: chi-square 20404 for 198 degrees of freedom, against its own
    # table 209 (measured; the sharpest droplets the table holds, 12.5 um).
    import drjit as dr

    from cloudbench.methods import mitsuba_volpath as mv
    from cloudbench.scene import mie

    medium = make_scene(phase="mie", mie_effective_radius=12.5, mie_effective_variance=0.1).medium
    mi = mv.import_mitsuba()
    mv._set_variant(mi, "llvm_ad_rgb")
    plugin = mi.load_dict(mv._phase_plugin(medium))
    n = 2**20
    rng = np.random.default_rng(7)
    interaction = dr.zeros(mi.MediumInteraction3f, n)
    interaction.wi = mi.Vector3f(0.0, 0.0, 1.0)
    interaction.sh_frame = mi.Frame3f(interaction.wi)
    u = rng.random((3, n))
    wo, *_ = plugin.sample(mi.PhaseFunctionContext(), interaction, mi.Float(u[0]), mi.Point2f(u[1], u[2]))
    cos_theta = -np.asarray(wo.z, np.float64)
    last = mie.TABLE_SIZE - 1
    # entries: bins regular in theta (dense in cos theta toward the peak), at most about 64 a bin's share
    edges = np.unique(np.round((1.0 - np.cos(np.linspace(np.pi, 0.0, 200))) / 2.0 * last).astype(int))
    grid = mie.cosines()

    def chi_square(values):
        mass = np.concatenate([[0.0], np.cumsum((values[1:] + values[:-1]) / 2.0 * (grid[1] - grid[0]))])
        expected = np.diff(2.0 * np.pi * mass[edges]) * n
        counts, _ = np.histogram(cos_theta, bins=grid[edges])
        keep = expected > 20  # chi-square's normal approximation
        return float(np.sum((counts[keep] - expected[keep]) ** 2 / expected[keep])), int(keep.sum()) - 1

    statistic, dof = chi_square(medium.mie_table.values)
    assert statistic < dof + 5.0 * np.sqrt(2.0 * dof), (statistic, dof)
    flattened, _ = chi_square(medium.phase_value(grid, 0.95))
    assert flattened > dof + 5.0 * np.sqrt(2.0 * dof)  # the test tells the tables apart


@pytest.mark.mitsuba
def test_mitsuba_multiple_agrees_with_disorts_slab_table():
    # DISORT's test problem 3 (experiments/disort.py): every intensity within 1% and 3 standard errors of the
    # table, and at tau = 1, mu = 1 within 2% (the table's own 16-stream value there is 1.3% above an independent
    # Monte Carlo). At 4096 spp a standard error is 0.2-0.9% (measured); at 32768 (the disort experiment's report)
    # 11 values are within 0.34% and tau = 1, mu = 1 is 1.8% low. With g planted at 0.7 every value is 8-32% off
    # (docs/probes/disort_slab.py 4096 --g 0.7).
    from cloudbench.experiments.disort import LOOSE, TABLE, mitsuba_intensity

    for (tau, mu), expected in TABLE.items():
        value, error = mitsuba_intensity(tau, mu, 4096)
        allowed = LOOSE.get((tau, mu), 0.01) * expected + 3.0 * error
        assert abs(value - expected) < allowed, (tau, mu, value, expected, error)
