"""Bad input through the command line: one line naming the key or file and the value, a non-zero exit,
no half-written output."""

from __future__ import annotations

import numpy as np
import pytest

from cloudbench.cli import main

SCENE = """description = "bad-input test"
[volume]
{volume}
box_min = [-0.5, -0.5, -0.5]
box_max = [0.5, 0.5, 0.5]
[medium]
extinction = 2.0
albedo = 0.9
[sun]
direction = {sun}
irradiance = 1.0
[camera]
position = [0.9, -2.6, 1.1]
look_at = [0.0, 0.0, 0.0]
up = {up}
fov = {fov}
resolution = [16, 16]
"""


def _scene(tmp_path, volume='file = "grid.npy"', sun="[0.3, -0.5, 0.81]", up="[0.0, 0.0, 1.0]", fov="40.0"):
    path = tmp_path / "scene.toml"
    path.write_text(SCENE.format(volume=volume, sun=sun, up=up, fov=fov))
    return path


def _run(tmp_path, capsys, argv):
    out = tmp_path / "out"
    code = main([*argv, "-o", str(out)])
    err = capsys.readouterr().err.strip()
    assert code != 0
    assert len(err.splitlines()) == 1, err
    assert not out.exists() or not any(out.iterdir()), "half-written output"
    return err


@pytest.mark.parametrize("grid, message", [
    (np.full((2, 2, 2), np.nan, np.float32), "8 non-finite voxels, first at [x, y, z] = [0, 0, 0] with value nan"),
    (np.array([[[1.0, -0.5]]], np.float32), "1 negative voxels, first at [x, y, z] = [0, 0, 1] with value -0.5"),
    (np.zeros((0, 2, 2), np.float32), "density grid is empty"),
    (np.ones((4, 4), np.float32), "must be a 3-D array"),
])
def test_bad_npy_volume(tmp_path, capsys, grid, message):
    np.save(tmp_path / "grid.npy", grid)
    err = _run(tmp_path, capsys, ["render", str(_scene(tmp_path)), "-m", "reference"])
    assert "grid.npy" in err and message in err, err


def test_truncated_vol(tmp_path, capsys):
    from cloudbench.scene.volumes import write_vol

    write_vol(tmp_path / "grid.vol", np.ones((3, 3, 3), np.float32))
    (tmp_path / "grid.vol").write_bytes((tmp_path / "grid.vol").read_bytes()[:-7])
    err = _run(tmp_path, capsys, ["render", str(_scene(tmp_path, 'file = "grid.vol"')), "-m", "reference"])
    assert "grid.vol" in err and "truncated or mismatched" in err


def test_missing_volume_file(tmp_path, capsys):
    err = _run(tmp_path, capsys, ["render", str(_scene(tmp_path, 'file = "nope.vol"')), "-m", "reference"])
    assert "nope.vol" in err and "cannot read" in err


@pytest.mark.parametrize("kw, message", [
    ({"sun": "[0, 0, 0]"}, "sun.direction = [0, 0, 0]: must not be the zero vector"),
    ({"up": "[0, 0, 0]"}, "camera.up = [0, 0, 0]: must not be the zero vector"),
    ({"up": "[-0.9, 2.6, -1.1]"}, "camera.up = [-0.9, 2.6, -1.1]: is parallel to the view direction"),
    ({"fov": "0.0"}, "camera.fov = 0.0: must be > 0"),
    ({"fov": "180"}, "camera.fov = 180: must be < 180"),
    ({"fov": "nan"}, "camera.fov = nan: must be finite"),
    ({"fov": '"wide"'}, "camera.fov = 'wide': must be a number"),
])
def test_bad_scene_keys(tmp_path, capsys, kw, message):
    np.save(tmp_path / "grid.npy", np.ones((2, 2, 2), np.float32))
    err = _run(tmp_path, capsys, ["render", str(_scene(tmp_path, **kw)), "-m", "reference"])
    assert message in err, err


def test_malformed_toml_through_cli(tmp_path, capsys):
    path = tmp_path / "scene.toml"
    path.write_text("description = 'x'\n[camera\n")
    assert "malformed TOML" in _run(tmp_path, capsys, ["render", str(path), "-m", "reference"])


@pytest.mark.parametrize("argv, message", [
    (["-m", "svs", "-p", "slices=0"], "parameter slices = 0: must be >= 1"),
    (["-m", "svs", "-p", "ratio=2"], "parameter ratio = 2.0: must be <= 1"),
    (["-m", "svs", "-p", "precision=12"], "parameter precision = 12: must be one of 8, 16, 32"),
    (["-m", "svs", "-p", "slices"], "expected NAME=VALUE"),
    (["-m", "svs", "-s", "camera.zoom=2"], "camera.zoom = 2: unknown key"),
    (["-m", "svs", "-s", "medium.albedo=[1,2]"], "medium.albedo = [1, 2]: must have 3 elements"),
])
def test_bad_parameters_and_overrides(tmp_path, capsys, argv, message):
    assert message in _run(tmp_path, capsys, ["render", "homogeneous_box", *argv])


def test_no_gl_context_names_the_debian_packages(tmp_path, capsys, monkeypatch):
    import moderngl

    def fail(**kwargs):
        raise Exception("eglGetDisplay failed")

    monkeypatch.setattr(moderngl, "create_standalone_context", fail)
    err = _run(tmp_path, capsys, ["render", "homogeneous_box", "-m", "svs", "-s", "camera.resolution=[8,8]"])
    assert "no GL context" in err and "libegl1 libegl-mesa0 libgl1-mesa-dri" in err
