"""Animated scenes (cloudbench/scene/animation.py, docs/design.md §16): keyframes interpolated as stated
(linear, the sun slerped), every frame a scene validated like a static one, a static scene a one-frame sequence,
the cumulus continuous in time, and volume sequences from files. Expectations are the interpolation formulas."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cloudbench.errors import SceneError
from cloudbench.scene import load_scene, load_sequence

BOX = (Path(__file__).resolve().parents[1] / "scenes" / "homogeneous_box.toml").read_text()


def animated(tmp_path: Path, animation: str, base: str = BOX, name: str = "moving") -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(base + "\n" + animation)
    return path


ORBIT = """
[animation]
frames = 5
[[animation.key]]
frame = 0
camera.position = [2.0, 0.0, 0.5]
camera.fov = 30.0
sun.direction = [1.0, 0.0, 0.0]
[[animation.key]]
frame = 4
camera.position = [0.0, 2.0, 1.5]
camera.fov = 50.0
sun.direction = [0.0, 0.0, 1.0]
"""


def test_keyframes_interpolate_linearly_and_the_sun_by_slerp(tmp_path):
    seq = load_sequence(animated(tmp_path, ORBIT))
    assert seq.frames == 5
    mid = seq.scene(2)
    assert np.allclose(mid.camera.position, [1.0, 1.0, 1.0]) and mid.camera.fov == pytest.approx(40.0)
    # slerp from +x to +z: at t = 1/2 the direction is 45 degrees from both, a unit vector (a linear blend
    # normalised would agree only at the midpoint, so check t = 1/4 too: 22.5 degrees from +x)
    assert np.allclose(mid.sun.direction, [math.sqrt(0.5), 0.0, math.sqrt(0.5)])
    quarter = seq.scene(1).sun.direction
    assert np.allclose(quarter, [math.cos(math.pi / 8), 0.0, math.sin(math.pi / 8)])
    assert np.allclose(seq.scene(0).camera.position, [2.0, 0.0, 0.5])
    assert np.allclose(seq.scene(4).camera.position, [0.0, 2.0, 1.5])
    # a key no keyframe sets keeps the scene's value
    assert np.allclose(mid.camera.look_at, [0.0, 0.0, 0.0]) and mid.medium.extinction == 2.0


def test_a_key_holds_before_its_first_and_after_its_last_keyframe(tmp_path):
    seq = load_sequence(animated(tmp_path, """
[animation]
frames = 6
[[animation.key]]
frame = 2
camera.fov = 20.0
[[animation.key]]
frame = 3
camera.fov = 60.0
"""))
    assert [seq.scene(i).camera.fov for i in range(6)] == [20.0, 20.0, 20.0, 60.0, 60.0, 60.0]


def test_a_static_scene_is_a_sequence_of_one_frame():
    seq = load_sequence("homogeneous_box")
    assert seq.frames == 1 and seq.scene(0).content_hash() == load_scene("homogeneous_box").content_hash()
    with pytest.raises(SceneError, match=r"frame 1 is not an integer in \[0, 0\]"):
        seq.scene(1)


@pytest.mark.parametrize("animation, match", [
    ("[animation]\nframes = 0\n", r"animation.frames = 0: must be >= 1"),
    ("[animation]\nframes = 3\n[[animation.key]]\nframe = 3\ncamera.fov = 30.0\n",
     r"animation.key\[0\].frame = 3: must be <= 2"),
    ("[animation]\nframes = 3\n[[animation.key]]\nframe = 1\ncamera.fov = 30.0\n[[animation.key]]\nframe = 1\n"
     "camera.fov = 40.0\n", r"animation.key\[1\].frame = 1: must exceed the frame of the keyframe before it"),
    ("[animation]\nframes = 3\n[[animation.key]]\nframe = 0\nmedium.extinction = 3.0\n",
     r"animation.key\[0\].medium.extinction = 3.0: unknown key"),
    ("[animation]\nframes = 3\n[[animation.key]]\nframe = 0\ncamera.fov = 190.0\n",
     r"animation.key\[0\].camera.fov = 190.0: must be in \(0, 180\)"),
    ("[animation]\nframes = 3\n[[animation.key]]\nframe = 0\nsun.direction = [0.0, 0.0, 1.0]\n[[animation.key]]\n"
     "frame = 2\nsun.direction = [0.0, 0.0, -2.0]\n", r"sun.direction = \[0.0, 0.0, -2.0\]: is opposite"),
    ("[animation]\nframes = 3\n[[animation.key]]\nframe = 0\n", r"animation.key\[0\] \(frame 0\) sets nothing"),
    ("[animation]\nframes = 3\nspeed = 2\n", r"animation.speed = 2: unknown key"),
    # the eye passes through the point it looks at between two valid keyframes
    ("[animation]\nframes = 3\n[[animation.key]]\nframe = 0\ncamera.position = [1.0, 0.0, 0.0]\n[[animation.key]]\n"
     "frame = 2\ncamera.position = [-1.0, 0.0, 0.0]\n", r"at animation frame 1 camera.position = \[0.0, 0.0, 0.0\]"),
])
def test_bad_animation_is_one_error_naming_the_key_and_value(tmp_path, animation, match):
    with pytest.raises(SceneError, match=match):
        load_sequence(animated(tmp_path, animation))


def test_volume_time_on_a_file_is_refused_at_load(tmp_path):
    np.save(tmp_path / "cloud.npy", np.ones((4, 4, 4), np.float32))
    base = BOX.replace('generator = "homogeneous"\nresolution = [4, 4, 4]\ndensity = 1.0\n', 'file = "cloud.npy"\n')
    with pytest.raises(SceneError, match=r"animation.key\[0\].volume.time = 1.0: .* reads a file"):
        load_sequence(animated(tmp_path, "[animation]\nframes = 2\n[[animation.key]]\nframe = 0\nvolume.time = 1.0\n",
                               base=base))


def test_a_frame_is_validated_like_any_scene(tmp_path):
    """volume.time on a generator without a time option: the frame's [volume] has an unknown key."""
    timed = "[animation]\nframes = 2\n[[animation.key]]\nframe = 1\nvolume.time = 1.0\n"
    seq = load_sequence(animated(tmp_path, timed))
    with pytest.raises(SceneError, match=r"volume.time = 1.0: unknown key .*at animation frame 1"):
        seq.scene(1)


# sha256 of the cumulus generator's grid at (32, 32, 16), seed 7, before it had a time option (commit 1bd74ed)
CUMULUS_BEFORE_TIME = "6705b68a7729856d8812b46233645593448d80d7954b276152962ccaa9e5295e"


def test_the_cumulus_evolves_continuously_and_deterministically():
    """Called directly: the loader caches generated grids, so two loads could compare one grid with itself."""
    import hashlib

    from cloudbench.scenes.generators import cumulus

    res = (32, 32, 16)
    still = cumulus(res, 7)
    assert hashlib.sha256(still.tobytes()).hexdigest() == CUMULUS_BEFORE_TIME  # the shipped cloud, bit for bit
    assert np.array_equal(cumulus(res, 7, time=0.0), still)
    near, far = cumulus(res, 7, time=0.01), cumulus(res, 7, time=1.0)
    # continuous: 0.018 measured at dt = 0.01 (the densities are of order 1), against a change of order 1 at
    # dt = 1; deterministic: the same time twice is the same grid
    assert 0 < np.abs(near - still).max() < 0.05 and np.abs(far - still).max() > 0.5
    assert np.array_equal(cumulus(res, 7, time=1.0), far)
    with pytest.raises(SceneError, match="volume.time = -1.0: must be >= 0"):
        load_scene("cumulus", ["volume.resolution=[32,32,16]", "volume.time=-1.0"])


def test_a_static_cumulus_scene_keeps_its_identity():
    """time = 0 is left out of the record, so a static scene's content hash (every cache key) is unchanged."""
    plain = load_scene("cumulus", ["volume.resolution=[32,32,16]"])
    assert "time" not in plain.source["volume"]
    assert load_scene("cumulus", ["volume.resolution=[32,32,16]", "volume.time=0.0"]).content_hash() == \
        plain.content_hash()
    assert load_scene("cumulus", ["volume.resolution=[32,32,16]", "volume.time=0.5"]).content_hash() != \
        plain.content_hash()


def test_three_keyframes_pick_their_segment(tmp_path):
    seq = load_sequence(animated(tmp_path, """
[animation]
frames = 7
[[animation.key]]
frame = 0
camera.fov = 10.0
[[animation.key]]
frame = 2
camera.fov = 30.0
[[animation.key]]
frame = 6
camera.fov = 70.0
"""))
    assert [seq.scene(i).camera.fov for i in range(7)] == pytest.approx([10, 20, 30, 40, 50, 60, 70])
    assert seq.scene(np.int64(3)).camera.fov == pytest.approx(40.0)
    with pytest.raises(SceneError, match="frame True"):
        seq.scene(True)


def test_a_volume_sequence_from_files(tmp_path):
    for frame in range(3):
        np.save(tmp_path / f"cloud_{frame:04d}.npy", np.full((4, 4, 4), 0.5 + frame, np.float32))
    base = BOX.replace('generator = "homogeneous"\nresolution = [4, 4, 4]\ndensity = 1.0\n',
                       'file = "cloud_{frame:04d}.npy"\n')
    assert "cloud_{frame:04d}" in base
    seq = load_sequence(animated(tmp_path, "[animation]\nframes = 3\n", base=base))
    assert [float(seq.scene(i).density.mean()) for i in range(3)] == [0.5, 1.5, 2.5]
    (tmp_path / "cloud_0002.npy").unlink()
    with pytest.raises(SceneError, match="cloud_0002.npy"):
        seq.scene(2)
    bad = base.replace("{frame:04d}", "{index}")
    with pytest.raises(SceneError, match=r"may use only \{frame\}"):
        load_sequence(animated(tmp_path, "[animation]\nframes = 3\n", base=bad, name="bad")).scene(0)
