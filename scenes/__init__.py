"""The scene model and its loader: the one description every method reads the same way.

A scene is a TOML file in this folder (or anywhere, by path) with the keys of
DESIGN section 8. Every key is validated for type and range, unknown keys are
rejected, and errors name the key and the value. Overrides by dotted key
(``camera.resolution=[96,96]``) are applied to the TOML before validation, so
an override is checked exactly like a key in the file.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cloudbench.errors import SceneError

from .generators import GENERATORS
from .volumes import check_density, read_npy, read_vol

SCENE_DIR = Path(__file__).resolve().parent


# ---------------------------------------------------------------------------- model


@dataclass(frozen=True)
class Medium:
    extinction: float  # sigma_t per world unit at density 1
    albedo: np.ndarray  # single-scattering albedo, RGB
    phase: str  # "isotropic" | "hg"
    hg_g: float = 0.0  # Henyey-Greenstein asymmetry, used when phase == "hg"

    def phase_value(self, cos_theta):
        """Phase function [1/sr] for cos(theta) = w . l (theta = 0: looking straight at the sun)."""
        cos_theta = np.asarray(cos_theta, dtype=np.float64)
        if self.phase == "isotropic":
            return np.full_like(cos_theta, 1.0 / (4.0 * math.pi))
        g = self.hg_g
        return (1.0 - g * g) / (4.0 * math.pi * (1.0 + g * g - 2.0 * g * cos_theta) ** 1.5)


@dataclass(frozen=True)
class Sun:
    direction: np.ndarray  # unit vector from the scene toward the sun
    irradiance: np.ndarray  # RGB, on a plane perpendicular to the rays


@dataclass(frozen=True)
class Camera:
    position: np.ndarray
    look_at: np.ndarray
    up: np.ndarray
    fov: float  # vertical field of view, degrees
    width: int
    height: int

    @property
    def forward(self) -> np.ndarray:
        f = self.look_at - self.position
        return f / np.linalg.norm(f)

    @property
    def right(self) -> np.ndarray:
        r = np.cross(self.forward, self.up)
        return r / np.linalg.norm(r)

    @property
    def true_up(self) -> np.ndarray:
        return np.cross(self.right, self.forward)

    @property
    def view_vector(self) -> np.ndarray:
        """`v` of DESIGN 3: from the scene toward the eye, minus the camera's forward axis."""
        return -self.forward

    def pixel_directions(self, subsamples: int = 1) -> np.ndarray:
        """Unit ray directions, (height, width, 3) through pixel centres; row 0 is the top of the image.
        With `subsamples` = n > 1, (height, width, n * n, 3) on a stratified n x n grid inside each pixel,
        whose mean is the box-filtered pixel that a path tracer estimates."""
        n = int(subsamples)
        offsets = (np.arange(n) + 0.5) / n  # sub-pixel positions in [0, 1)
        tan_half = math.tan(math.radians(self.fov) / 2.0)
        aspect = self.width / self.height
        px = (np.arange(self.width)[:, None] + offsets[None, :]).ravel()  # (w * n)
        py = (np.arange(self.height)[:, None] + offsets[None, :]).ravel()
        sx = (px / self.width * 2.0 - 1.0) * tan_half * aspect
        sy = (1.0 - py / self.height * 2.0) * tan_half
        d = (self.forward[None, None, :] + sx[None, :, None] * self.right[None, None, :]
             + sy[:, None, None] * self.true_up[None, None, :])
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        if n == 1:
            return d
        d = d.reshape(self.height, n, self.width, n, 3).transpose(0, 2, 1, 3, 4)
        return d.reshape(self.height, self.width, n * n, 3)


@dataclass(frozen=True)
class Scene:
    name: str
    description: str
    density: np.ndarray  # float32 [x, y, z], values at cell centres, filtered trilinearly
    box_min: np.ndarray  # world box the grid fills
    box_max: np.ndarray
    medium: Medium
    sun: Sun | None
    camera: Camera
    background: np.ndarray | None  # RGB radiance behind the volume, None = black
    exposure: float  # stops applied before display encoding (previews, CIEDE2000, FLIP)
    source: dict  # the resolved TOML (overrides applied, defaults filled): what render.json records
    path: Path | None = None

    @property
    def resolution(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.density.shape)

    @property
    def voxel_size(self) -> np.ndarray:
        return (self.box_max - self.box_min) / np.asarray(self.resolution)

    @property
    def needs(self) -> list[str]:
        """What the scene asks of a method, for `cloudbench scenes` and for leaving out passes."""
        out = ["sun" if self.sun is not None else "no sun"]
        if self.background is not None:
            out.append("background")
        if self.medium.phase == "hg":
            out.append(f"hg g={self.medium.hg_g:g}")
        return out

    def content_hash(self) -> str:
        """Key for caches: changes whenever anything that affects an image changes."""
        h = hashlib.sha256()
        physical = {k: v for k, v in self.source.items() if k != "description"}
        h.update(json.dumps(physical, sort_keys=True, default=str).encode())
        h.update(np.ascontiguousarray(self.density).tobytes())
        return h.hexdigest()[:16]


# ---------------------------------------------------------------------------- validation


class _Table:
    """A TOML table read key by key; whatever is left unread at `done()` is an unknown key."""

    def __init__(self, data, prefix: str, where: str):
        if not isinstance(data, dict):
            raise SceneError(f"{where}: {prefix or 'scene'} must be a table, got {data!r}")
        self.data, self.prefix, self.where = dict(data), prefix, where
        self.resolved: dict = {}
        self.raw: dict = {}  # values as written, for messages about keys already taken

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def fail(self, name: str, value, why: str):
        raise SceneError(f"{self.where}: {self.key(name)} = {_show(value)}: {why}")

    def reject(self, name: str, why: str):
        """Fail on a key already taken, quoting it as the user wrote it."""
        self.fail(name, self.raw.get(name, self.resolved.get(name)), why)

    def has(self, name: str) -> bool:
        return name in self.data

    def take(self, name: str, kind: str, default=..., *, lo=None, hi=None, lo_open=False, hi_open=False,
             choices=None):
        if name not in self.data:
            if default is ...:
                raise SceneError(f"{self.where}: missing required key {self.key(name)}")
            self.resolved[name] = default
            return _convert_default(default)
        raw = self.data.pop(name)
        self.raw[name] = raw
        value = self._convert(name, raw, kind)
        for v in np.atleast_1d(value) if kind not in ("str",) else []:
            if lo is not None and (v < lo or (lo_open and v == lo)):
                self.fail(name, raw, f"must be {'>' if lo_open else '>='} {lo}")
            if hi is not None and (v > hi or (hi_open and v == hi)):
                self.fail(name, raw, f"must be {'<' if hi_open else '<='} {hi}")
        if choices is not None and value not in choices:
            self.fail(name, raw, f"must be one of {', '.join(map(repr, choices))}")
        self.resolved[name] = value.tolist() if isinstance(value, np.ndarray) else value
        return value

    def _convert(self, name, raw, kind):
        def is_num(v):
            return isinstance(v, (int, float)) and not isinstance(v, bool)

        if kind == "str":
            if not isinstance(raw, str):
                self.fail(name, raw, "must be a string")
            return raw
        if kind == "float":
            if not is_num(raw):
                self.fail(name, raw, "must be a number")
            if not math.isfinite(raw):
                self.fail(name, raw, "must be finite")
            return float(raw)
        if kind == "int":
            if not isinstance(raw, int) or isinstance(raw, bool):
                self.fail(name, raw, "must be an integer")
            return int(raw)
        if kind in ("vec3", "rgb", "int3", "int2"):
            n = 2 if kind == "int2" else 3
            if kind == "rgb" and is_num(raw):
                raw_list = [raw] * 3
            elif isinstance(raw, list):
                raw_list = raw
            else:
                self.fail(name, raw, f"must be a list of {n} {'integers' if kind.startswith('int') else 'numbers'}"
                          + (" or one number" if kind == "rgb" else ""))
            if len(raw_list) != n:
                self.fail(name, raw, f"must have {n} elements, has {len(raw_list)}")
            if kind.startswith("int"):
                if not all(isinstance(v, int) and not isinstance(v, bool) for v in raw_list):
                    self.fail(name, raw, "must be integers")
                return np.array(raw_list, dtype=np.int64)
            if not all(is_num(v) for v in raw_list):
                self.fail(name, raw, "must be numbers")
            arr = np.array(raw_list, dtype=np.float64)
            if not np.isfinite(arr).all():
                self.fail(name, raw, "must be finite")
            return arr
        raise AssertionError(kind)

    def done(self):
        if self.data:
            name = sorted(self.data)[0]
            known = ", ".join(sorted(self.resolved)) or "none"
            self.fail(name, self.data[name], f"unknown key (known here: {known})")
        return self.resolved


def _convert_default(default):
    return np.array(default, dtype=np.float64) if isinstance(default, list) else default


def _show(value) -> str:
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, (dict,)):
        return "{...}"
    return json.dumps(value) if isinstance(value, (list, int, float, bool)) else repr(value)


def _sun_colour_from_temperature(temperature: float, magnitude: float) -> np.ndarray:
    """Linear sRGB of a Planckian source at `temperature` K, scaled so its luminance Y equals `magnitude`."""
    import colour

    xy = colour.temperature.CCT_to_xy_Kang2002(temperature)
    rgb = colour.XYZ_to_sRGB(colour.xy_to_XYZ(xy), apply_cctf_encoding=False)
    # Very low temperatures fall outside sRGB; clipping the negative lobe keeps irradiance physical.
    rgb = np.clip(np.asarray(rgb, dtype=np.float64), 0.0, None)
    luminance = float(np.dot(colour.RGB_COLOURSPACES["sRGB"].matrix_RGB_to_XYZ[1], rgb))
    return rgb * (magnitude / luminance)


# ---------------------------------------------------------------------------- loading


def available_scenes() -> list[str]:
    return sorted(p.stem for p in SCENE_DIR.glob("*.toml"))


def resolve_scene_path(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise SceneError(f"scene file {str(p)!r}: no such file")
        return p
    candidate = SCENE_DIR / f"{name_or_path}.toml"
    if not candidate.is_file():
        raise SceneError(f"scene {str(name_or_path)!r}: not a scene name ({', '.join(available_scenes())}) "
                         f"nor a file")
    return candidate


def parse_override(text: str) -> tuple[list[str], object]:
    """`camera.fov=60` -> (['camera', 'fov'], 60). The value is TOML; a bare word is taken as a string."""
    if "=" not in text:
        raise SceneError(f"scene override {text!r}: expected KEY=VALUE, e.g. camera.fov=60")
    key, value_text = text.split("=", 1)
    parts = key.strip().split(".")
    if not all(parts):
        raise SceneError(f"scene override {text!r}: key {key!r} is not a dotted path like camera.fov")
    try:
        value = tomllib.loads(f"v = {value_text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = value_text.strip()
    return parts, value


def apply_overrides(doc: dict, overrides) -> dict:
    doc = copy.deepcopy(doc)
    for item in overrides or ():
        parts, value = parse_override(item) if isinstance(item, str) else item
        node = doc
        for part in parts[:-1]:
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise SceneError(f"scene override {'.'.join(parts)}: {part} is not a table")
            node = child
        node[parts[-1]] = value
        # `file` and `generator` exclude each other: overriding one replaces the other, with the keys
        # only a generator reads (a file carries its own resolution)
        if parts == ["volume", "file"]:
            for key in ["generator", "resolution", "seed"] + [k for g in GENERATORS.values() for k in g.options]:
                doc["volume"].pop(key, None)
        elif parts == ["volume", "generator"]:
            doc["volume"].pop("file", None)
    return doc


@functools.lru_cache(maxsize=8)
def _generate(name: str, resolution: tuple, seed: int, options: tuple, where: str) -> np.ndarray:
    """Generators are deterministic, and a 128x128x64 cumulus takes 1.5 s: scene variants (a sweep over
    suns or cameras) share one read-only grid."""
    grid = check_density(GENERATORS[name].make(resolution, seed, **dict(options)), f"{where}: generator {name}")
    grid.flags.writeable = False
    return grid


_OPTIONAL_TABLES = ("volume", "medium", "sun", "camera", "background", "display")


def _pop_table(top: _Table, name: str) -> dict:
    if name not in top.data:
        raise SceneError(f"{top.where}: missing required table [{name}]")
    return top.data.pop(name)


def load_scene(name_or_path: str | Path, overrides=()) -> Scene:
    path = resolve_scene_path(name_or_path)
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"scene file {str(path)!r}: malformed TOML ({exc})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"scene file {str(path)!r}: cannot read ({exc})") from None
    return scene_from_dict(apply_overrides(doc, overrides), name=path.stem, base_dir=path.parent, path=path)


def scene_from_dict(doc: dict, name: str = "scene", base_dir: Path | None = None, path: Path | None = None,
                    density: np.ndarray | None = None) -> Scene:
    """Validate a scene document. `density` (array [x, y, z]) stands in for [volume] generator/file, so that
    tests can build scenes in a few lines."""
    where = f"scene {name!r}" if path is None else f"scene file {str(path)!r}"
    top = _Table(doc, "", where)
    description = top.take("description", "str")
    resolved: dict = {"description": description}

    vol = _Table(_pop_table(top, "volume"), "volume", where)
    box_min = vol.take("box_min", "vec3")
    box_max = vol.take("box_max", "vec3")
    if np.any(box_max <= box_min):
        vol.reject("box_max", f"must exceed box_min = {box_min.tolist()} on every axis")
    if density is not None:
        grid = check_density(density, f"{where}: volume")
        vol.resolved["source"] = "array"
    elif vol.has("file") and vol.has("generator"):
        vol.fail("file", vol.data["file"], "give either volume.file or volume.generator, not both")
    elif vol.has("file"):
        rel = vol.take("file", "str")
        fpath = (base_dir or Path.cwd()) / rel
        if fpath.suffix == ".vol":
            grid, _ = read_vol(fpath)  # the scene's box overrides the file's bounding box
        elif fpath.suffix == ".npy":
            grid = read_npy(fpath)
        else:
            vol.fail("file", rel, "must end in .vol (Mitsuba grid) or .npy (NumPy array [x, y, z])")
    elif vol.has("generator"):
        gen_name = vol.take("generator", "str", choices=tuple(GENERATORS))
        gen = GENERATORS[gen_name]
        res = vol.take("resolution", "int3", lo=1)
        if int(np.prod(res)) > 1024**3:
            vol.fail("resolution", res.tolist(), "more than 1024^3 voxels")
        seed = vol.take("seed", "int", 0, lo=0)
        options = {k: vol.take(k, {float: "float", int: "int"}[t], d, lo=0.0) for k, (t, d, _) in gen.options.items()}
        grid = _generate(gen_name, tuple(int(n) for n in res), seed, tuple(sorted(options.items())), where)
    else:
        raise SceneError(f"{where}: [volume] needs a generator ({', '.join(GENERATORS)}) or a file")
    resolved["volume"] = vol.done()

    med = _Table(_pop_table(top, "medium"), "medium", where)
    extinction = med.take("extinction", "float", lo=0.0)
    albedo = med.take("albedo", "rgb", lo=0.0, hi=1.0)
    phase = med.take("phase", "str", "isotropic", choices=("isotropic", "hg"))
    hg_g = med.take("hg_g", "float", 0.0, lo=-1.0, hi=1.0, lo_open=True, hi_open=True) if phase == "hg" else 0.0
    if phase != "hg" and med.has("hg_g"):
        med.fail("hg_g", med.data["hg_g"], "only used with phase = \"hg\"")
    resolved["medium"] = med.done()
    medium = Medium(extinction, np.asarray(albedo, np.float64), phase, hg_g)

    sun = None
    if "sun" in top.data:
        st = _Table(top.data.pop("sun"), "sun", where)
        direction = st.take("direction", "vec3")
        if np.linalg.norm(direction) < 1e-12:
            st.reject("direction", "must not be the zero vector")
        if st.has("irradiance") and (st.has("temperature") or st.has("magnitude")):
            st.fail("irradiance", st.data["irradiance"], "give irradiance or temperature + magnitude, not both")
        if st.has("temperature"):
            temperature = st.take("temperature", "float", lo=1667.0, hi=25000.0)  # range of Kang et al. 2002
            magnitude = st.take("magnitude", "float", 1.0, lo=0.0)
            irradiance = _sun_colour_from_temperature(temperature, magnitude)
        else:
            irradiance = st.take("irradiance", "rgb", lo=0.0)
        resolved["sun"] = st.done()
        resolved["sun"]["direction"] = (direction / np.linalg.norm(direction)).tolist()
        resolved["sun"]["irradiance_rgb"] = np.asarray(irradiance).tolist()
        sun = Sun(direction / np.linalg.norm(direction), np.asarray(irradiance, np.float64))

    cam = _Table(_pop_table(top, "camera"), "camera", where)
    position = cam.take("position", "vec3")
    look_at = cam.take("look_at", "vec3")
    up = cam.take("up", "vec3", [0.0, 0.0, 1.0])
    fov = cam.take("fov", "float", 40.0, lo=0.0, hi=180.0, lo_open=True, hi_open=True)
    width, height = cam.take("resolution", "int2", [512, 512], lo=1, hi=16384)
    forward = look_at - position
    if np.linalg.norm(forward) < 1e-12:
        cam.reject("look_at", "equals camera.position: the view direction is undefined")
    if np.linalg.norm(up) < 1e-12:
        cam.reject("up", "must not be the zero vector")
    if np.linalg.norm(np.cross(forward / np.linalg.norm(forward), up / np.linalg.norm(up))) < 1e-6:
        cam.reject("up", "is parallel to the view direction (look_at - position)")
    resolved["camera"] = cam.done()
    camera = Camera(position, look_at, up, fov, int(width), int(height))

    background = None
    if "background" in top.data:
        bt = _Table(top.data.pop("background"), "background", where)
        background = np.asarray(bt.take("radiance", "rgb", lo=0.0), np.float64)
        resolved["background"] = bt.done()

    exposure = 0.0
    if "display" in top.data:
        dt = _Table(top.data.pop("display"), "display", where)
        exposure = dt.take("exposure", "float", 0.0, lo=-30.0, hi=30.0)
        resolved["display"] = dt.done()

    top.resolved.update({k: None for k in _OPTIONAL_TABLES})  # so an unknown-key error lists the tables
    top.done()
    return Scene(name=name, description=description, density=grid, box_min=box_min, box_max=box_max,
                 medium=medium, sun=sun, camera=camera, background=background, exposure=exposure,
                 source=resolved, path=path)
