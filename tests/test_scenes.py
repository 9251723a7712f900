"""Scene loader: validation with errors that name the key and the value; volume files; generators."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

from cloudbench import plugins
from cloudbench.errors import SceneError
from cloudbench.scene import available_scenes, load_scene, parse_override, scene_from_dict
from cloudbench.scene.volumes import read_npy, read_vol, write_vol
from cloudbench.scenes.generators import cumulus


def _doc(**changes):
    doc = {
        "description": "d",
        "volume": {"generator": "homogeneous", "resolution": [2, 2, 2], "box_min": [0, 0, 0], "box_max": [1, 1, 1]},
        "medium": {"extinction": 1.0, "albedo": 0.5},
        "sun": {"direction": [0, 0, 1], "irradiance": 1.0},
        "camera": {"position": [0, -3, 0.5], "look_at": [0.5, 0.5, 0.5], "fov": 40.0, "resolution": [8, 8]},
    }
    for dotted, value in changes.items():
        *path, key = dotted.split("__")
        node = doc
        for p in path:
            node = node[p]
        if value is None:
            del node[key]
        else:
            node[key] = value
    return doc


def test_shipped_scenes_load():
    names = available_scenes()
    assert {"cumulus", "homogeneous_box", "slab"} <= set(names)
    for name in names:
        scene = load_scene(name)
        assert scene.description and scene.density.dtype == np.float32


@pytest.mark.parametrize("changes, message", [
    ({"camera__fov": 180.0}, "camera.fov = 180.0: must be < 180"),
    ({"camera__fov": 0}, "camera.fov = 0: must be > 0"),
    ({"camera__fov": "wide"}, "camera.fov = 'wide': must be a number"),
    ({"camera__position": None}, "missing required key camera.position"),
    ({"camera__zoom": 2}, "camera.zoom = 2: unknown key"),
    ({"camera__resolution": [8]}, "camera.resolution = [8]: must have 2 elements"),
    ({"camera__up": [0, 1, 0], "camera__look_at": [0, 0, 0.5]}, "camera.up = [0, 1, 0]: is parallel"),
    ({"camera__look_at": [0, -3, 0.5]}, "camera.look_at = [0, -3, 0.5]: equals camera.position"),
    ({"sun__direction": [0, 0, 0]}, "sun.direction = [0, 0, 0]: must not be the zero vector"),
    ({"medium__albedo": 1.5}, "medium.albedo = 1.5: must be <= 1"),
    ({"medium__extinction": -1.0}, "medium.extinction = -1.0: must be >= 0"),
    ({"medium__phase": "rayleigh"}, "medium.phase = 'rayleigh': must be one of"),
    ({"medium__hg_g": 0.5}, "medium.hg_g = 0.5: only used with phase"),
    ({"medium__phase": "hg", "medium__hg_g2": 0.2}, "medium.hg_g2 = 0.2: only used with phase = \"two_hg\""),
    ({"medium__phase": "two_hg", "medium__hg_g": 0.8, "medium__hg_weight": 0.5}, "missing required key medium.hg_g2"),
    ({"medium__phase": "two_hg", "medium__hg_g2": 0.8, "medium__hg_weight": 0.5}, "missing required key medium.hg_g"),
    ({"medium__phase": "two_hg", "medium__hg_g": 0.8, "medium__hg_g2": -0.3, "medium__hg_weight": 1.5},
     "medium.hg_weight = 1.5: must be <= 1"),
    ({"medium__phase": "two_hg", "medium__hg_g": 0.8, "medium__hg_g2": 1.0, "medium__hg_weight": 0.5},
     "medium.hg_g2 = 1.0: must be < 1"),
    ({"medium__mie_effective_radius": 8.0}, "medium.mie_effective_radius = 8.0: only used with phase = \"mie\""),
    ({"medium__phase": "mie", "medium__mie_effective_radius": 0.0}, "medium.mie_effective_radius = 0.0: must be >="),
    ({"medium__phase": "mie", "medium__mie_effective_variance": 0.5},
     "medium.mie_effective_variance = 0.5: must be <= 0.4"),
    ({"volume__generator": "smoke"}, "volume.generator = 'smoke': must be one of"),
    ({"volume__resolution": [2, 0, 2]}, "volume.resolution = [2, 0, 2]: must be >= 1"),
    ({"volume__box_max": [1, 0, 1]}, "volume.box_max = [1, 0, 1]: must exceed box_min"),
    ({"volume__density": -2.0}, "volume.density = -2.0: must be >= 0"),
    ({"lights": {}}, "lights = {...}: unknown key"),
    ({"medium": None}, "missing required table [medium]"),
])
def test_validation_names_key_and_value(changes, message):
    with pytest.raises(SceneError, match=None) as info:
        scene_from_dict(_doc(**changes))
    assert message in str(info.value), str(info.value)


def test_no_sun_and_background_are_optional():
    doc = _doc(sun=None)
    doc["background"] = {"radiance": [0.1, 0.2, 0.3]}
    scene = scene_from_dict(doc)
    assert scene.sun is None and scene.needs[0] == "no sun"
    np.testing.assert_allclose(scene.background, [0.1, 0.2, 0.3])


def test_sun_from_colour_temperature():
    warm = scene_from_dict(_doc(sun={"direction": [0, 0, 1], "temperature": 3000.0, "magnitude": 2.0})).sun
    cool = scene_from_dict(_doc(sun={"direction": [0, 0, 1], "temperature": 10000.0, "magnitude": 2.0})).sun
    assert warm.irradiance[0] > warm.irradiance[1] > warm.irradiance[2]  # reddish
    assert cool.irradiance[2] > cool.irradiance[0]  # bluish
    luminance = np.array([0.2126, 0.7152, 0.0722])  # sRGB Y weights: magnitude is the luminance
    assert warm.irradiance @ luminance == pytest.approx(2.0, rel=1e-3)
    with pytest.raises(SceneError, match="sun.temperature = 500.0"):
        scene_from_dict(_doc(sun={"direction": [0, 0, 1], "temperature": 500.0}))


def test_overrides_are_toml_and_validated():
    assert parse_override("camera.resolution=[96,96]") == (["camera", "resolution"], [96, 96])
    assert parse_override("medium.phase=hg") == (["medium", "phase"], "hg")  # bare word: a string
    scene = load_scene("homogeneous_box", ["camera.resolution=[16,12]", "medium.extinction=5.0"])
    assert (scene.camera.width, scene.camera.height) == (16, 12) and scene.medium.extinction == 5.0
    assert scene.source["camera"]["resolution"] == [16, 12]
    with pytest.raises(SceneError, match="camera.fov = -3"):
        load_scene("homogeneous_box", ["camera.fov=-3"])
    with pytest.raises(SceneError, match="expected KEY=VALUE"):
        load_scene("homogeneous_box", ["camera.fov"])


def test_malformed_and_missing_files(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("description = 'x'\n[volume\n")
    with pytest.raises(SceneError, match="malformed TOML"):
        load_scene(bad)
    with pytest.raises(SceneError, match="no such file"):
        load_scene(tmp_path / "nope.toml")
    with pytest.raises(SceneError, match="not a scene name"):
        load_scene("no_such_scene")


# ---------------------------------------------------------------------------- volume files


def test_vol_round_trip_and_scene_file(tmp_path):
    grid = np.random.default_rng(0).random((5, 4, 3)).astype(np.float32)
    write_vol(tmp_path / "g.vol", grid, (0, 0, 0), (1, 2, 3))
    back, (lo, hi) = read_vol(tmp_path / "g.vol")
    np.testing.assert_array_equal(back, grid)
    np.testing.assert_allclose(hi, [1, 2, 3])
    np.save(tmp_path / "g.npy", grid)
    for name in ("g.vol", "g.npy"):
        doc = _doc()
        doc["volume"] = {"file": name, "box_min": [0, 0, 0], "box_max": [1, 1, 1]}
        scene = scene_from_dict(doc, base_dir=tmp_path)
        np.testing.assert_array_equal(scene.density, grid)


def test_vol_layout_is_x_fastest(tmp_path):
    """Mitsuba's layout: ((z * ny + y) * nx + x); the in-memory grid is [x, y, z]."""
    grid = np.zeros((3, 2, 2), np.float32)
    grid[2, 0, 0] = 1.0  # x = 2: the third value in the file
    write_vol(tmp_path / "g.vol", grid)
    data = np.frombuffer((tmp_path / "g.vol").read_bytes()[48:], dtype="<f4")
    assert data[2] == 1.0 and data.sum() == 1.0


@pytest.mark.parametrize("mutate, message", [
    (lambda raw: b"", "shorter than the 48-byte .vol header"),
    (lambda raw: raw[:-4], "truncated or mismatched"),
    (lambda raw: b"XOL" + raw[3:], "not a Mitsuba .vol file"),
    (lambda raw: raw[:3] + bytes([2]) + raw[4:], "version 2"),
])
def test_bad_vol_files(tmp_path, mutate, message):
    write_vol(tmp_path / "g.vol", np.ones((2, 2, 2), np.float32))
    (tmp_path / "g.vol").write_bytes(mutate((tmp_path / "g.vol").read_bytes()))
    with pytest.raises(SceneError, match=message):
        read_vol(tmp_path / "g.vol")


@pytest.mark.parametrize("value, message", [(np.nan, "non-finite voxels"), (np.inf, "non-finite voxels"),
                                            (-1.0, "negative voxels")])
def test_bad_voxels_are_rejected(tmp_path, value, message):
    grid = np.ones((2, 3, 4), np.float32)
    grid[1, 2, 3] = value
    np.save(tmp_path / "g.npy", grid)
    with pytest.raises(SceneError, match=rf"{message}, first at \[x, y, z\] = \[1, 2, 3\]"):
        read_npy(tmp_path / "g.npy")


def test_bad_npy_files(tmp_path):
    (tmp_path / "junk.npy").write_bytes(b"not numpy")
    with pytest.raises(SceneError, match="not a readable .npy"):
        read_npy(tmp_path / "junk.npy")
    np.save(tmp_path / "flat.npy", np.ones(8, np.float32))
    with pytest.raises(SceneError, match="must be a 3-D array"):
        read_npy(tmp_path / "flat.npy")


# ---------------------------------------------------------------------------- generators


def test_a_large_generated_grid_is_kept_on_disk_by_content(tmp_path, monkeypatch):
    """From GRID_CACHE_VOXELS on, a built-in generator's grid is written once and read back by later processes:
    the same bits as generating it; a kept file is read (planted: a file of other values at that path is what
    loads, so the cache really is read); a file of another shape or type, an empty or broken one, or one that is no
    density is generated again and rewritten; the key holds everything the grid depends on, and a plug-in
    generator's grid is never kept."""
    from cloudbench.scene import loader

    monkeypatch.setattr(loader, "GRID_CACHE_DIR", tmp_path)
    over = ["volume.resolution=[128,128,64]"]  # exactly GRID_CACHE_VOXELS
    assert 128 * 128 * 64 == loader.GRID_CACHE_VOXELS

    def load():
        loader._generated.cache_clear()
        return load_scene("cumulus", over).density

    grid = load()
    (kept,) = tmp_path.glob("cumulus-*.npy")
    np.testing.assert_array_equal(grid, cumulus((128, 128, 64), seed=load_scene("cumulus").source["volume"]["seed"]))
    np.testing.assert_array_equal(np.load(kept), grid)
    np.save(kept, np.full((128, 128, 64), 0.25, np.float32))
    assert (load() == 0.25).all()  # read from the file, not generated
    for planted in (np.zeros((4, 4, 4), np.float32), np.full((128, 128, 64), 0.25, np.float64),
                    np.full((128, 128, 64), np.nan, np.float32), np.full((128, 128, 64), -1.0, np.float32), b"", b"x"):
        if isinstance(planted, bytes):
            kept.write_bytes(planted)
        else:
            np.save(kept, planted)
        np.testing.assert_array_equal(load(), grid)  # generated again ...
        np.testing.assert_array_equal(np.load(kept), grid)  # ... and kept again
    loader._generated.cache_clear()
    gen = plugins.generators()["cumulus"]
    key = loader._grid_file(gen, (128, 128, 64), 7, ())
    assert len({key, loader._grid_file(gen, (128, 128, 64), 8, ()), loader._grid_file(gen, (128, 64, 128), 7, ()),
                loader._grid_file(gen, (128, 128, 64), 7, (("time", 0.5),)),
                loader._grid_file(plugins.generators()["stratus"], (128, 128, 64), 7, ())}) == 5
    monkeypatch.setattr(np, "__version__", "0.0.1")
    assert loader._grid_file(gen, (128, 128, 64), 7, ()) != key  # another numpy may draw other numbers
    monkeypatch.undo()
    monkeypatch.setattr(loader, "GRID_CACHE_DIR", tmp_path)
    module = sys.modules[gen.make.__module__]
    edited = tmp_path / "generators.py"
    edited.write_bytes(Path(module.__file__).read_bytes() + b"\n# edited\n")
    os.utime(edited, (loader._IMPORTED_AT - 60,) * 2)  # edited before this process started
    monkeypatch.setattr(module, "__file__", str(edited))
    assert loader._grid_file(gen, (128, 128, 64), 7, ()) not in (key, None)  # the generator's code is in the key
    os.utime(edited, None)  # edited while this process runs: not kept at all, its code may be the older
    assert loader._grid_file(gen, (128, 128, 64), 7, ()) is None
    assert loader._grid_file(gen, (64, 64, 32), 7, ()) is None  # small: generated each time
    plugin = loader.Generator("plugin_ball", lambda resolution, seed: np.ones(resolution, np.float32), "a ball")
    assert loader._grid_file(plugin, (128, 128, 64), 7, ()) is None


def test_cumulus_is_deterministic_and_resolution_independent():
    a = cumulus((64, 64, 32), seed=7)
    np.testing.assert_array_equal(a, cumulus((64, 64, 32), seed=7))
    assert not np.array_equal(a, cumulus((64, 64, 32), seed=8))
    fine = cumulus((128, 128, 64), seed=7)
    coarse_from_fine = fine.reshape(64, 2, 64, 2, 32, 2).mean(axis=(1, 3, 5))
    # the same continuous field sampled twice as finely: box-averaged, it matches the coarse grid
    assert np.abs(coarse_from_fine - a).mean() < 0.1 * a.mean()


def test_cumulus_looks_like_a_cumulus():
    d = cumulus((64, 64, 32), seed=7)
    occupied = d > 0.5
    area = occupied.sum(axis=(0, 1))  # horizontal cross-section per height
    levels = np.nonzero(area)[0]
    base, top = levels[0], levels[-1]
    # flat base: the lowest level is already wide; a blob or sphere would start from a point
    assert area[base] > 0.3 * area.max()
    # a dome: the cross-section shrinks towards the top
    assert area[top] < 0.3 * area.max()
    # soft edges: many voxels between empty and full
    assert ((d > 0.05) & (d < 0.5)).sum() > 0.1 * occupied.sum()
    # not touching the box: the cloud fits with margin on every side
    assert not occupied[[0, -1]].any() and not occupied[:, [0, -1]].any() and not occupied[:, :, -1].any()
    # billowy, cauliflower top: the column mass has several separate peaks, where a blob has one
    mass = d.sum(axis=2)
    windows = np.lib.stride_tricks.sliding_window_view(np.pad(mass, 3), (7, 7))
    strict = (windows == mass[:, :, None, None]).sum(axis=(2, 3)) == 1  # ties of a symmetric blob don't count
    peaks = (mass == windows.max(axis=(2, 3))) & strict & (mass > 0.3 * mass.max())
    assert peaks.sum() >= 4, peaks.sum()


def test_two_lobes_are_a_normalised_blend_with_their_mean_cosine():
    # Medium.phase_value for phase = "two_hg": w HG(g1) + (1 - w) HG(g2), each lobe normalised, so the blend is
    # (Gauss-Legendre in cos theta, 200 nodes: exact to 1e-9 for these lobes, measured against 400); its mean
    # cosine, the P1 closure's g, is w g1 + (1 - w) g2; an octave's `scale` multiplies both asymmetries
    from cloudbench.scene.model import henyey_greenstein

    scene = scene_from_dict(_doc(medium__phase="two_hg", medium__hg_g=0.85, medium__hg_g2=-0.3,
                                 medium__hg_weight=0.75))
    m = scene.medium
    assert (m.hg_g, m.hg_g2, m.hg_weight) == (0.85, -0.3, 0.75)
    mu, weights = np.polynomial.legendre.leggauss(200)
    p = m.phase_value(mu)
    assert 2 * np.pi * np.sum(weights * p) == pytest.approx(1.0, abs=1e-9)
    assert 2 * np.pi * np.sum(weights * p * mu) == pytest.approx(0.75 * 0.85 + 0.25 * -0.3, abs=1e-9)
    assert m.mean_cosine == pytest.approx(0.75 * 0.85 + 0.25 * -0.3)
    assert np.allclose(p, 0.75 * henyey_greenstein(mu, 0.85) + 0.25 * henyey_greenstein(mu, -0.3))
    halved = 0.75 * henyey_greenstein(mu, 0.425) + 0.25 * henyey_greenstein(mu, -0.15)
    assert np.allclose(m.phase_value(mu, 0.5), halved)
    assert np.allclose(m.phase_value(mu, 0.0), 1 / (4 * np.pi))
    # the largest value is at an end of [-1, 1] (each lobe is convex in cos theta): the forward peak here
    assert m.phase_max() == pytest.approx(float(m.phase_value(1.0)), rel=1e-12) and m.phase_max() > p.max()
    assert "two_hg 0.75 x g=0.85 + 0.25 x g=-0.3" in scene.needs


def test_two_lobes_survive_an_export():
    # scene_to_doc (what `cloudbench export` writes) names every lobe, and the written scene loads as the same
    from cloudbench.scene.loader import scene_to_doc

    scene = scene_from_dict(_doc(medium__phase="two_hg", medium__hg_g=0.85, medium__hg_g2=-0.3,
                                 medium__hg_weight=0.75))
    doc = scene_to_doc(scene, {"generator": "homogeneous", "resolution": [2, 2, 2], "box_min": [0, 0, 0],
                               "box_max": [1, 1, 1]})
    assert doc["medium"] == {"extinction": 1.0, "albedo": [0.5, 0.5, 0.5], "phase": "two_hg", "hg_g": 0.85,
                             "hg_g2": -0.3, "hg_weight": 0.75}
    again = scene_from_dict(doc)
    assert again.medium.phase_fields() == scene.medium.phase_fields() and again.medium.phase == "two_hg"


def test_mie_table_is_normalised_and_holds_mie_theorys_asymmetry():
    # phase = "mie" (cloudbench/scene/mie.py): the table of cumulus droplets (the defaults, r_eff = 10 um,
    # v_eff = 0.1) integrates to 1 over the sphere exactly as the piecewise-linear function every method
    # interpolates (its trapezoid on the entries), and its mean cosine is Mie theory's within mie.RESOLVED_G;
    # water droplets of 10 um scatter with g = 0.86-0.87 in the visible (Hansen & Travis 1974, fig. 6)
    from cloudbench.scene import mie

    scene = scene_from_dict(_doc(medium__phase="mie"))
    m = scene.medium
    assert (m.mie_effective_radius, m.mie_effective_variance) == (10.0, 0.1)  # the loader's defaults
    zeroth, first = mie.moments(m.mie_table.values)
    assert zeroth == pytest.approx(1.0, abs=1e-12) and first == pytest.approx(m.mean_cosine, abs=1e-12)
    assert abs(m.mean_cosine - m.mie_table.mie_mean_cosine) <= mie.RESOLVED_G and 0.86 < m.mean_cosine < 0.87
    grid = mie.cosines()
    halfway = (grid[:-1] + grid[1:]) / 2.0  # linear between entries
    assert np.allclose(m.phase_value(halfway[::997]), (m.mie_table.values[:-1] + m.mie_table.values[1:])[::997] / 2)
    # an octave's scale blends toward isotropic: every moment scaled alike, the normalisation kept
    assert np.allclose(m.phase_value(grid, 0.25), 0.25 * m.mie_table.values + 0.75 / (4.0 * np.pi))
    assert m.phase_max() == pytest.approx(float(m.mie_table.values.max())) and m.phase_max() > 300.0
    assert any(line.startswith("mie r_eff=10um") for line in scene.needs)


def test_mie_table_of_tiny_droplets_is_rayleighs():
    # far below the wavelength (x = 2 pi r / lambda = 0.03 at r = 0.002 um) Mie theory is Rayleigh scattering,
    # p = 3 (1 + cos^2) / (16 pi), g = 0; its next term is of order x^2 = 1e-3
    from cloudbench.scene import mie

    t = mie.table(0.002, 0.1)
    mu = mie.cosines()
    assert np.allclose(t.values, 3.0 * (1.0 + mu**2) / (16.0 * np.pi), rtol=2e-3)
    assert abs(t.mean_cosine) < 1e-3


def test_mie_table_refuses_a_peak_it_cannot_resolve(monkeypatch):
    # 2 um droplets (cheaper than a cumulus's to compute) on a table of 1025 entries: the peak's linear
    # interpolation overestimates its integral by 2.7% and its mean cosine by 4.8e-3 (measured); and any refusal
    # at load names the radius and the variance
    from cloudbench.scene import mie

    coarse = mie.table(2.0, 0.1, size=1025)
    assert coarse.raw_integral > 1.02 and coarse.mean_cosine - coarse.mie_mean_cosine > 3e-3
    with pytest.raises(SceneError, match="narrower than the 1025-point phase table resolves"):
        mie.check_resolved(coarse, "here")
    monkeypatch.setattr(mie, "RESOLVED_G", 0.0)
    with pytest.raises(SceneError, match=r"medium.mie_effective_radius = 2 \(mie_effective_variance = 0.1\)"):
        scene_from_dict(_doc(medium__phase="mie", medium__mie_effective_radius=2.0,
                             medium__mie_effective_variance=0.1))


def test_mie_table_is_computed_once_and_read_from_its_cache(tmp_path, monkeypatch):
    from cloudbench.scene import mie

    monkeypatch.setenv("CLOUDBENCH_CACHE", str(tmp_path))
    first = mie.table.__wrapped__(0.5, 0.1)
    assert len(list((tmp_path / "mie").glob("*.npz"))) == 1

    def computed(*_):
        raise AssertionError("computed again")

    monkeypatch.setattr(mie, "_compute", computed)
    again = mie.table.__wrapped__(0.5, 0.1)
    assert np.array_equal(again.values, first.values) and again.mie_mean_cosine == first.mie_mean_cosine


def test_mie_droplets_survive_an_export():
    from cloudbench.scene.loader import scene_to_doc

    scene = scene_from_dict(_doc(medium__phase="mie", medium__mie_effective_radius=2.0,
                                 medium__mie_effective_variance=0.15))
    doc = scene_to_doc(scene, {"generator": "homogeneous", "resolution": [2, 2, 2], "box_min": [0, 0, 0],
                               "box_max": [1, 1, 1]})
    assert doc["medium"] == {"extinction": 1.0, "albedo": [0.5, 0.5, 0.5], "phase": "mie",
                             "mie_effective_radius": 2.0, "mie_effective_variance": 0.15}
    again = scene_from_dict(doc)
    assert np.array_equal(again.medium.mie_table.values, scene.medium.mie_table.values)
