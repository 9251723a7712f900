"""Stiff and extreme cases: the defaults stay finite, non-negative and bounded; the paper's formulation
fails where docs/design.md §3 says it does; the suite's assertion catches a planted NaN."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from cloudbench.experiments import stability
from cloudbench.experiments.common import quadrature
from cloudbench.method import render
from cloudbench.metrics import rel_l2
from cloudbench.plugins import get_method, method_names
from cloudbench.runner import Cell, run_cells
from cloudbench.scene import load_scene

RES = "camera.resolution=[32,32]"
# The quick suite's resolution and reference: no verdict these tests read judges the error, and in CI the quick
# suite has already rendered the references of the cases they share with it
REFERENCE = quadrature(True)


def _svs(scene, **params):
    return render(get_method("svs"), scene, params, warmup=0, frames=1)


@pytest.fixture(scope="module")
def stiff():
    return load_scene("cumulus", [RES, "medium.extinction=3000.0"])  # 100x: per-slice optical thickness ~40


def test_defaults_are_stable_on_stiff_media(stiff):
    bound = stability.single_scattering_bound(stiff)
    for method in (*method_names("slice"), "reference"):
        r = render(get_method(method), stiff, {}, warmup=0, frames=1)
        assert np.isfinite(r.radiance).all() and (r.radiance >= 0).all(), method
        assert r.radiance.max() <= bound * (1 + 1e-4), method
        assert np.isfinite(r.transmittance).all() and r.transmittance.min() >= 0, method


def test_linear_attenuation_goes_negative_when_stiff(stiff):
    r = _svs(stiff, attenuation="linear")  # explicit Euler: 1 - sigma dt < 0 once sigma dt > 1
    assert (r.radiance < 0).any() or not np.isfinite(r.radiance).all()


def test_riemann_sum_is_unbounded_when_stiff(stiff):
    bound = stability.single_scattering_bound(stiff)
    # C = sigma dt p E T_s exceeds the bound once sigma dt > 1 (measured 1.95x the bound here with the slices over
    # the occupied box, 3.7x when they spanned the whole box: the same 200 slices are thinner now)
    assert _svs(stiff, integration="riemann").radiance.max() > 1.5 * bound
    assert _svs(stiff, integration="exact").radiance.max() <= bound


def test_eight_bit_buffers_stop_converging():
    from cloudbench.refcache import reference_for

    scene = load_scene("cumulus", [RES])
    ref = reference_for(scene)  # the cached reference the slice-method tests share, not a render of its own
    # 100 and 400 slices: at 800 each render's 2048-texel light pass took 13 s of the suite's time budget
    err = {(bits, n): rel_l2(_svs(scene, precision=bits, slices=n).radiance, ref.radiance)
           for bits in (8, 32) for n in (100, 400)}
    assert err[(32, 400)] < err[(32, 100)] / 8  # float targets converge at second order (measured 17.5x)
    # 8 bits: each slice's attenuation rounds toward 1, more slices is worse (measured 0.049 -> 0.090)
    assert err[(8, 400)] > err[(8, 100)]


def test_mitsuba_refuses_what_it_cannot_do():
    from cloudbench.errors import Refused

    with pytest.raises(Refused, match="majorant steps per ray"):
        render(get_method("mitsuba"), load_scene("cumulus", [RES, "medium.extinction=3e5"]))
    with pytest.raises(Refused, match="inside the volume box"):
        render(get_method("mitsuba"), load_scene("cumulus", [RES, "camera.position=[0.75,-0.8,0.3]"]))


def test_suite_verdict_catches_a_planted_nan(tmp_path, monkeypatch):
    # the verdict reads no error: the quadrature without its error ladder (the stiff ladder was most of this test)
    cells = [Cell.make("cumulus", "svs", {}, (RES, *ov), {"case": name, "default_config": True, "samples_factor": 1},
                       reference=REFERENCE) for name, ov in (("plain", ()), ("dense", ("medium.extinction=3000.0",)))]
    table = run_cells(cells, tmp_path / "ok", warmup=0, frames=1, progress=False)
    assert stability.verdict(table) == []

    from cloudbench.methods.slice_method import GLSliceMethod

    original = GLSliceMethod.read

    def with_nan(self):
        radiance, transmittance = original(self)
        radiance = radiance.copy()
        radiance[0, 0, 0] = np.nan
        return radiance, transmittance

    monkeypatch.setattr(GLSliceMethod, "read", with_nan)
    table = run_cells(cells, tmp_path / "bad", warmup=0, frames=1, progress=False)
    problems = stability.verdict(table)
    assert len(problems) == 2 and "1 NaN/Inf" in problems[0]


def test_suite_covers_the_design_cases():
    names = " | ".join(c.name for c in stability.cases(False, RES))
    for needle in ("density x0.0001", "density x10000", "empty volume", "single voxel", "thin sheet", "grazing",
                   "v.l=+1", "v.l=-1", "v.l=+1e-3", "v.l=-1e-3", "fov 5", "fov 120", "box face", "inside the box",
                   "1 samples", "2 samples", "4096 samples", "light volume", "octaves (4", "albedo 0", "albedo 1",
                   "g=+0.99", "g=-0.99", "8-bit", "16-bit", "linear attenuation", "riemann", "beyond the device",
                   "memory budget"):
        assert needle in names, needle


def _br_limit_scene():
    return load_scene("cumulus", ["camera.resolution=[16,16]"])


def test_shadow_volume_beyond_the_device_or_budget_is_refused_not_black():
    """The committed code rendered these black (relative L2 1.0, transmittance still right): the driver
    rejected the shadow volume (GL_INVALID_VALUE above GL_MAX_3D_TEXTURE_SIZE, GL_OUT_OF_MEMORY) and nothing
    read the error."""
    from cloudbench.errors import Refused
    from cloudbench.methods import gl

    br, scene = get_method("behrens_ratering"), _br_limit_scene()
    too_big = min(2 * gl.device_limits()["max_3d_texture_size"], 8192)
    with pytest.raises(Refused) as refused:
        render(br, scene, {"shadow_resolution": too_big}, warmup=0, frames=1)
    assert refused.value.reason in ("device_limit", "memory_budget") and "shadow_volume" in refused.value.message
    with pytest.raises(Refused, match=r"buffers of 1207 MiB .* exceed memory_budget_mb = 1024") as refused:
        render(br, scene, {"light_slices": 1200, "memory_budget_mb": 1024.0}, warmup=0, frames=1)
    assert refused.value.reason == "memory_budget"


def test_a_failed_allocation_fails_the_render_naming_the_resource(monkeypatch):
    from cloudbench.errors import EnvironmentError_
    from cloudbench.methods import gl

    limit = gl.device_limits()["max_3d_texture_size"]
    if limit >= 8192:
        pytest.skip(f"GL_MAX_3D_TEXTURE_SIZE = {limit}: no shadow_resolution the parameter allows exceeds it")
    br = get_method("behrens_ratering")
    monkeypatch.setattr(br, "refuse", lambda self: None)  # past the declared refusal, as a driver could be
    with pytest.raises(EnvironmentError_, match=rf"GL_INVALID_VALUE allocating shadow_volume \({limit + 1}x"):
        render(br, _br_limit_scene(), {"shadow_resolution": limit + 1, "light_slices": 4}, warmup=0, frames=1)


def test_converges_means_the_promised_order_not_merely_a_smaller_error():
    """SVS with r = 0 at a grazing sun went 0.998 -> 0.989 at 4x the slices, a black image, and the suite
    called it converging. Now the error must fall at 0.75 of the rule's order (or end below 1e-3)."""
    def rows(coarse, fine, order):
        common = {"case": "c", "method": "svs", "status": "ok", "scene_overrides": json.dumps([RES]),
                  "default_config": True, "expected_refusal": "", "stat_order": order, "max_radiance": 0.0,
                  "nan_count": 0, "negative_count": 0}
        return pd.DataFrame([{**common, "samples_factor": 1, "rel_l2": coarse},
                             {**common, "samples_factor": 4, "rel_l2": fine}])

    def converges(coarse, fine, order):
        return bool(stability.judge(rows(coarse, fine, order)).iloc[0]["converges"])

    assert not converges(0.998, 0.989, 2)
    assert converges(0.016, 0.016 / 16, 2) and converges(0.016, 0.016 / 3.1, 1)
    assert not converges(0.016, 0.016 / 4, 2)  # first order where the rule promises second
    assert converges(0.002, 0.0009, 2)  # already below the absolute level


def test_octave_rows_are_held_to_the_octave_bound(tmp_path):
    """The octaves add light, so their rows are bounded by sum_i a^i albedo max p_i E, not single
    scattering's bound, which a bright octave image exceeds."""
    octaves = {"scattering": "octaves", "octaves": 4, "octave_scattering": 0.9, "octave_extinction": 0.9}
    over = ("camera.resolution=[24,24]", "medium.albedo=1.0", "medium.extinction=300")
    cells = [Cell.make("cumulus", "raymarch", octaves, over, {"case": "octaves", "default_config": True,
                                                             "samples_factor": 1}, reference=REFERENCE)]
    judged = stability.judge(run_cells(cells, tmp_path / "exp", warmup=0, frames=1, progress=False)).iloc[0]
    single = stability.single_scattering_bound(load_scene("cumulus", list(over)))
    assert judged["bound"] == pytest.approx(single * (1 + 0.9 + 0.81 + 0.729))
    assert judged["max_radiance"] > single and judged["passes"]


def test_quick_suite_checks_convergence_on_named_cases_that_exist():
    """The quick suite renders 4x only on QUICK_CONVERGENCE: a renamed case must not leave it checking nothing,
    and the full suite keeps the 4x render of every case at each real-time method's defaults."""
    def finer(quick):
        return {(dict(c.labels)["case"], c.method) for c in stability.cells(quick)
                if dict(c.labels)["samples_factor"] == 4}

    quick, full = finer(True), finer(False)
    assert {case for case, _ in quick} == set(stability.QUICK_CONVERGENCE)
    assert {m for _, m in quick} == {"svs", "half_angle", "raymarch"}
    assert quick < full and len({case for case, _ in full}) > 30


def test_a_sequence_case_passes_only_where_every_frame_does(tmp_path, monkeypatch):
    """The sequence cases (an empty frame, the sun across the horizon, the camera through the box) at their
    defaults pass for svs and the ray marcher; a NaN planted in the empty frame alone fails its pair, naming
    frame 1, and the other frames' rows do not hide it."""
    from cloudbench.methods.gl_method import GLMethod

    sequences = [c for c in stability.cases(True, RES) if c.sequence]
    assert len(sequences) == 3
    cells = [Cell.make("cumulus", m, {get_method(m).samples_param: 32}, (RES, *c.overrides),
                       {"case": c.name, "default_config": True, "samples_factor": 1,
                        "expected_refusal": c.refusals.get(m, "")}, reference=REFERENCE)
             for c in sequences for m in ("svs", "raymarch")]
    # beside a static case and its 4x render, as in the suite: the convergence check reads the static rows only
    cells += [Cell.make("cumulus", "svs", {"slices": n}, (RES,), {"case": "plain", "default_config": True,
                                                                  "samples_factor": k, "expected_refusal": ""},
                        reference=REFERENCE) for n, k in ((32, 1), (128, 4))]
    table = run_cells(cells, tmp_path / "ok", warmup=0, frames=1, progress=False, count=False)
    assert len(table) == 3 * 2 * 3 + 2 and stability.verdict(table) == []
    pairs = stability.pairs(stability.judge(table))
    assert len(pairs) == 6 + 2 and pairs["passes"].all()
    assert pairs.loc[pairs["case"] == "plain", "observed_order"].notna().any()
    assert stability.report(table, tmp_path / "ok", quick=True)  # the report reads the same rows

    read = GLMethod.read

    def nan_when_empty(self):
        radiance, transmittance = read(self)
        if self.scene.occupied_box is None:
            radiance = radiance.copy()
            radiance[0, 0, 0] = np.nan
        return radiance, transmittance

    monkeypatch.setattr(GLMethod, "read", nan_when_empty)
    bad = run_cells(cells[:1], tmp_path / "bad", warmup=0, frames=1, progress=False, count=False)
    (problem,) = stability.verdict(bad)
    assert problem.startswith("svs on 'sequence: the volume empty for a frame' (frames 1): 1 NaN/Inf, 0 negative")


def test_a_diffusion_solve_too_bright_fails_the_suite(tmp_path, monkeypatch):
    """The bound of a diffusion row comes from the CPU reference solve of its scene, not from the row's own solve:
    before, a solve twice too bright doubled its own bound and passed (planted here: the GPU fluence x2, its stats
    saying so, as a real bug's would)."""
    from cloudbench.methods import diffusion_gl as dg

    labels = {"case": "diffusion, albedo 1", "default_config": True, "samples_factor": 1}
    cells = [Cell.make("cumulus", "svs", {"scattering": "diffusion", "diffusion_cell": 4},
                       (RES, "medium.albedo=1.0"), labels, reference=REFERENCE)]
    table = run_cells(cells, tmp_path / "ok", warmup=0, frames=1, progress=False)
    assert stability.verdict(table) == []
    original = dg.DiffusionSolve.solve

    def too_bright(self):
        original(self)
        tex = self.textures["diffusion_fluence"]
        raw = np.frombuffer(tex.read(), np.float32).copy().reshape(-1, 4)
        raw[:, :3] *= 2.0
        tex.write(raw.tobytes())
        self.fluence = self.fluence * 2.0
        self.stats.update(diffusion_max_fluence=2 * self.stats["diffusion_max_fluence"],
                          diffusion_min_fluence=2 * self.stats["diffusion_min_fluence"])
        return self.fluence

    monkeypatch.setattr(dg.DiffusionSolve, "solve", too_bright)
    bad = run_cells(cells, tmp_path / "bad", warmup=0, frames=1, progress=False)
    row = bad.iloc[0]
    assert row["stat_diffusion_max_fluence"] > 1.9 * table.iloc[0]["stat_diffusion_max_fluence"]
    assert row["max_radiance"] > table.iloc[0]["max_radiance"]  # the view reads the doubled fluence
    # the bound the suite had: the row's own max fluence (and flux) in the radiance bound, accepting the plant
    scene = load_scene("cumulus", [RES, "medium.albedo=1.0"])
    own = stability.radiance_bound(scene, {"scattering": "diffusion"},
                                   (row["stat_diffusion_max_fluence"] / stability.FLUENCE_MARGIN, 0.0))
    assert row["max_radiance"] <= own
    (problem,) = stability.verdict(bad)
    assert "svs on 'diffusion, albedo 1'" in problem and "above 1.01 x the reference solve's" in problem
