"""Animated scenes (docs/design.md §16): an `[animation]` table of a frame count and keyframes, and the scene
of any frame, validated like a static one.

    [animation]
    frames = 48
    [[animation.key]]
    frame = 0
    camera.position = [3.0, -2.0, 0.6]
    sun.direction = [0.3, -0.2, 0.9]
    [[animation.key]]
    frame = 47
    camera.position = [-3.0, -2.0, 0.6]
    volume.time = 1.0

Each animated key is interpolated on its own, between the keyframes that set it: linearly, except the sun's
direction, which is slerped (a constant angular speed on the sphere, and always a unit vector); before its first
keyframe and after its last it holds. A key no keyframe sets keeps the scene's own value. `volume.time` is the
generator's `time` option (the procedural cumulus evolves continuously in it); a `volume.file` with `{frame}` in
it (`"cloud_{frame:04d}.vdb"`, as Houdini and EmberGen export sequences) names one file per frame. A frame's
scene is the scene document with its values set, validated by the same code as a static scene, so every frame
of a sequence is a scene like any other; a static scene is a sequence of one frame.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np

from cloudbench.errors import SceneError

from .schema import Table

# What a keyframe may set, and how it is read (schema kinds) and interpolated.
ANIMATED = {"camera.position": "vec3", "camera.look_at": "vec3", "camera.fov": "float", "sun.direction": "vec3",
            "volume.time": "float"}
MAX_FRAMES = 100_000


@dataclasses.dataclass(frozen=True)
class Animation:
    frames: int
    keys: dict  # animated key -> ((frame, value), ...) in frame order

    def values_at(self, frame: int) -> dict:
        """Every animated key's value at `frame` (an integer in [0, frames))."""
        return {key: _interpolate(key, points, frame) for key, points in self.keys.items()}


def _slerp(a: np.ndarray, b: np.ndarray, t: float) -> np.ndarray:
    a, b = a / np.linalg.norm(a), b / np.linalg.norm(b)
    omega = math.acos(float(np.clip(a @ b, -1.0, 1.0)))
    if omega < 1e-9:
        return a
    return (math.sin((1 - t) * omega) * a + math.sin(t * omega) * b) / math.sin(omega)


def _interpolate(key: str, points: tuple, frame: int):
    frames = [f for f, _ in points]
    if frame <= frames[0]:
        return points[0][1]
    if frame >= frames[-1]:
        return points[-1][1]
    i = int(np.searchsorted(frames, frame, side="right")) - 1
    (f0, v0), (f1, v1) = points[i], points[i + 1]
    t = (frame - f0) / (f1 - f0)
    if key == "sun.direction":
        return _slerp(np.asarray(v0), np.asarray(v1), t)
    return v0 + (v1 - v0) * t


def _flatten(data: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in data.items():
        name = f"{prefix}.{k}" if prefix else k
        if isinstance(v, dict):
            out.update(_flatten(v, name))
        else:
            out[name] = v
    return out


def parse(data, where: str, file_volume: bool = False) -> Animation:
    """The `[animation]` table, every key checked (errors name it as `animation.key[i].NAME` and the value).
    `file_volume`: the scene reads its volume from a file, which has no time to animate."""
    table = Table(data, "animation", where)
    frames = table.take("frames", "int", lo=1, hi=MAX_FRAMES)
    raw_keys = table.data.pop("key", [])
    table.resolved["key"] = None
    table.done()
    if not isinstance(raw_keys, list) or not all(isinstance(k, dict) for k in raw_keys):
        raise SceneError(f"{where}: animation.key must be an array of tables ([[animation.key]]), got {raw_keys!r}")
    points: dict[str, list] = {}
    last = -1
    for i, raw in enumerate(raw_keys):
        key = Table(_flatten(raw), f"animation.key[{i}]", where)
        frame = key.take("frame", "int", lo=0, hi=frames - 1)
        if frame <= last:
            key.reject("frame", f"must exceed the frame of the keyframe before it ({last}): keyframes in order")
        last = frame
        for name, kind in ANIMATED.items():
            if key.has(name):
                value = key.take(name, kind, lo=0.0 if name == "volume.time" else None)
                if name == "volume.time" and file_volume:
                    key.reject(name, "animates a generator's cloud, but [volume] reads a file (use {frame} in "
                                     "volume.file for a sequence of files)")
                if name == "camera.fov" and not 0.0 < value < 180.0:
                    key.reject(name, "must be in (0, 180) degrees")
                if name == "sun.direction":
                    if np.linalg.norm(value) < 1e-12:
                        key.reject(name, "must not be the zero vector")
                    value = value / np.linalg.norm(value)
                    if points.get(name) and float(np.asarray(points[name][-1][1]) @ value) < -1.0 + 1e-9:
                        key.reject(name, "is opposite the sun.direction of the keyframe before it: the slerp "
                                         "between them has no direction")
                points.setdefault(name, []).append((frame, value))
        key.done()
        if len(key.resolved) == 1:
            raise SceneError(f"{where}: animation.key[{i}] (frame {frame}) sets nothing: it may set "
                             f"{', '.join(ANIMATED)}")
    return Animation(frames, {k: tuple(v) for k, v in points.items()})


def frame_document(doc: dict, animation: Animation | None, frame: int) -> dict:
    """The scene document of `frame`: the animated values set, `{frame}` in volume.file filled in."""
    if animation is None:
        return copy.deepcopy(doc)  # a static scene's file name is taken as written, braces and all
    out = copy.deepcopy(doc)
    for key, value in animation.values_at(frame).items():
        table, name = key.split(".")
        if isinstance(out.get(table, {}), dict):  # else scene_from_dict names what is wrong with the table
            out.setdefault(table, {})[name] = value.tolist() if isinstance(value, np.ndarray) else float(value)
    volume = out.get("volume")
    file = volume.get("file") if isinstance(volume, dict) else None
    if isinstance(file, str) and "{" in file:
        try:
            volume["file"] = file.format(frame=frame)
        except (KeyError, IndexError, ValueError, AttributeError, TypeError) as exc:
            raise SceneError(f"volume.file = {file!r}: a sequence's name may use only {{frame}} "
                             f"(e.g. \"cloud_{{frame:04d}}.vdb\"): {exc}") from None
    return out
