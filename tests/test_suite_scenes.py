"""The benchmark suite's standard scenes (experiments/suite.py SCENES, issue 36): each loads, and each is what its
name and description claim, computed from the loaded Scene. Volumes are stubbed where only the scene's other tables
matter (a 128x128x64 cumulus takes 0.4 s, the 256x256x128 one 3 s); the stratus deck's shape is measured on
its real grid."""

from __future__ import annotations

import dataclasses
import math
import tomllib

import numpy as np
import pytest

from cloudbench import plugins
from cloudbench.errors import SceneError
from cloudbench.experiments.suite import SCENES as SUITE
from cloudbench.scene import load_scene, loader
from cloudbench.scenes.generators import stratus

BASE = "suite_frontlit"  # the cumulus every other cumulus scene is a variant of


@pytest.fixture
def stub_volumes(monkeypatch):
    """Every generator returns ones of the resolution asked for, so a scene loads in milliseconds; the loader's
    in-process grid cache is emptied on both sides, so no stub outlives the test and no real grid hides it."""
    gens = plugins.generators()
    for name, gen in list(gens.items()):
        monkeypatch.setitem(gens, name, dataclasses.replace(
            gen, make=lambda resolution, seed=0, **options: np.ones(tuple(resolution), np.float32)))
    loader._generated.cache_clear()
    yield
    loader._generated.cache_clear()


def _document(name: str) -> dict:
    return tomllib.loads(plugins.scene_files()[name][0].read_text())


def _v_dot_l(scene) -> float:
    return float(scene.camera.view_vector @ scene.sun.direction)


def _outside(point, box_min, box_max) -> bool:
    return bool(np.any(point < box_min) or np.any(point > box_max))


def test_the_suite_names_distinct_shipped_scenes_each_saying_what_it_stresses(stub_volumes):
    assert len(SUITE) == len(set(SUITE)) >= 10
    files = plugins.scene_files()
    descriptions = []
    for name in SUITE:
        assert files[name][1] == plugins.BUILTIN, name  # shipped in scenes/, not a plug-in's
        scene = load_scene(name)
        assert scene.description and "\n" not in scene.description, name
        descriptions.append(scene.description)
        # the files render at 256x256; a suite run sets its own resolution
        assert (scene.camera.width, scene.camera.height) == (256, 256), name
    assert len(set(descriptions)) == len(descriptions)


@pytest.mark.parametrize("name", SUITE)
def test_each_suite_scene_loads_with_its_real_volume(name):
    """The real generator or file, at an eighth of each axis for a generator (the same field, sampled coarser)."""
    volume = _document(name)["volume"]
    overrides = []
    if "generator" in volume:
        overrides = [f"volume.resolution={[max(n // 8, 2) for n in volume['resolution']]}"]
    scene = load_scene(name, overrides)
    assert scene.density.dtype == np.float32 and np.isfinite(scene.density).all()
    assert scene.density.max() > 0.5, name  # a cloud, not an empty box
    assert _outside(scene.camera.position, scene.box_min, scene.box_max), name


# What each cumulus variant may change from the base scene; everything else (the volume, the medium, the sun,
# the camera) must be the base's, so that the variant differs in what its name says and in nothing else.
# [display] is free: the exposure is a viewing choice.
VARIES = {
    "suite_backlit": {"sun"},
    "suite_switch": {"sun"},
    "suite_vdb": {"volume"},
    "suite_dense": {"medium"},
    "suite_wispy": {"medium"},
    "suite_widefield": {"camera"},
    "suite_large": {"volume"},
    "suite_hg": {"medium", "sun"},
}


@pytest.mark.parametrize("name", sorted(VARIES))
def test_each_cumulus_variant_differs_from_the_base_only_where_it_says(name, stub_volumes):
    base, variant = load_scene(BASE).source, load_scene(name).source
    tables = {"volume", "medium", "sun", "camera"}
    changed = {t for t in tables if base[t] != variant[t]}
    assert changed == VARIES[name], (name, changed)


def test_front_lit_backlit_and_near_the_switch_by_v_dot_l(stub_volumes):
    """v points from the scene to the eye, l to the sun: v.l > 0 is SVS case (b), < 0 case (a), 0 the switch.
    Front-lit more than 15 degrees from the switch, backlit more than 30 (v.l < -0.5), the switch scene within 5
    degrees of it but not on it."""
    assert _v_dot_l(load_scene("suite_frontlit")) > math.sin(math.radians(15.0))
    assert _v_dot_l(load_scene("suite_backlit")) < -0.5
    near = _v_dot_l(load_scene("suite_switch"))
    assert 1e-3 < abs(near) < math.sin(math.radians(5.0)), near


def test_dense_and_wispy_are_ten_times_and_a_tenth_the_base_extinction(stub_volumes):
    base = load_scene(BASE).medium.extinction
    assert load_scene("suite_dense").medium.extinction == pytest.approx(10.0 * base, rel=1e-12)
    assert load_scene("suite_wispy").medium.extinction == pytest.approx(0.1 * base, rel=1e-12)


def test_the_hg_scene_is_forward_peaked_and_seen_against_the_sun(stub_volumes):
    scene = load_scene("suite_hg")
    assert (scene.medium.phase, scene.medium.hg_g) == ("hg", 0.8)
    # seen against the sun (w.l = -v.l > 0.5), where g = 0.8 departs most from isotropic scattering
    w_dot_l = -_v_dot_l(scene)
    assert w_dot_l > 0.5
    assert scene.medium.phase_value(w_dot_l) > 2.0 / (4.0 * math.pi)  # at the image centre: 2.8x isotropic


def test_the_large_volume_is_at_least_256x256x128_of_the_base_cloud(stub_volumes):
    scene = load_scene("suite_large")
    assert np.all(np.asarray(scene.density.shape) >= (256, 256, 128)), scene.density.shape
    base = load_scene(BASE).source["volume"]
    assert {k: v for k, v in scene.source["volume"].items() if k != "resolution"} == \
        {k: v for k, v in base.items() if k != "resolution"}


def test_the_vdb_scene_reads_the_shipped_openvdb_file():
    scene = load_scene("suite_vdb")
    assert scene.source["volume"]["file"].endswith(".vdb")
    assert tuple(scene.density.shape) == (64, 64, 32)


def test_the_wide_field_camera_is_close_to_the_cloud_and_outside_its_box(stub_volumes):
    scene = load_scene("suite_widefield")
    cam = scene.camera
    assert cam.fov >= 90.0
    assert _outside(cam.position, scene.box_min, scene.box_max)
    # close: nearer the box than a quarter of its largest extent (the base camera is 1.5 extents away)
    gap = np.linalg.norm(np.maximum(0.0, np.maximum(scene.box_min - cam.position, cam.position - scene.box_max)))
    assert gap < 0.25 * np.max(scene.box_max - scene.box_min), gap


def _occupied_box(scene, threshold=0.01):
    """World-space bounds of the voxels whose density exceeds `threshold`."""
    idx = np.argwhere(scene.density > threshold)
    voxel = (scene.box_max - scene.box_min) / np.asarray(scene.density.shape)
    return scene.box_min + idx.min(0) * voxel, scene.box_min + (idx.max(0) + 1) * voxel


def test_the_stratus_deck_is_a_thin_wide_layer_of_several_voxels_seen_at_a_grazing_angle():
    scene = load_scene("suite_stratus")  # the real grid: 256x256x16, 1 s
    lo, hi = _occupied_box(scene)
    extent = hi - lo
    assert extent[2] / min(extent[0], extent[1]) < 0.05, extent  # measured 0.525 / 23.8 = 0.022
    # not the one-voxel sheet: its cloudy columns are several voxels thick, and its top is not flat
    occupied = scene.density > 0.01
    columns = occupied.any(axis=2)
    depth = occupied.sum(axis=2)[columns]
    assert depth.mean() >= 4.0, depth.mean()  # measured 6.8
    top = scene.density.shape[2] - 1 - np.argmax(occupied[..., ::-1], axis=2)[columns]
    assert top.max() - top.min() >= 3, (top.min(), top.max())
    # grazing-ish: the view axis 60 to 80 degrees from the deck's normal, from above it, outside its box
    forward = -scene.camera.view_vector
    assert 60.0 < math.degrees(math.acos(abs(forward[2]))) < 80.0
    assert scene.camera.position[2] > scene.box_max[2]


@pytest.mark.parametrize("coverage", [0.6, 0.9])
def test_stratus_coverage_is_about_the_share_of_cloudy_columns(coverage):
    """Away from the faded sides, the share of columns holding cloud is within 0.06 of `coverage` (measured
    over seeds 0 to 3: 0.59 to 0.64 at 0.6, 0.85 to 0.93 at 0.9; 0.61 and 0.85 for seed 3, the deck's)."""
    density = stratus((64, 64, 4), seed=3, coverage=coverage)
    share = float((density > 0.01).any(axis=2)[6:-6, 6:-6].mean())
    assert abs(share - coverage) < 0.06, share


@pytest.mark.parametrize("value", [0.0, 1.5])
def test_stratus_coverage_out_of_range_is_one_error_naming_it(value):
    with pytest.raises(SceneError, match=rf"volume.coverage = {value}: must be in \(0, 1\]"):
        load_scene("suite_stratus", [f"volume.coverage={value}", "volume.resolution=[8,8,2]"])
