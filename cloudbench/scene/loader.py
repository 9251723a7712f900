"""Loading a scene: a TOML file by name (the shipped scene folder) or path, overrides applied, every key
validated (docs/design.md §8), the volume read or generated, and the model built."""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import sys
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cloudbench import atomic, plugins
from cloudbench.errors import SceneError

from . import animation as animation_
from . import mie, schema
from .model import PHASES, Camera, Medium, Scene, Sun, sun_rgb_from_temperature
from .schema import Table
from .vdb import read_vdb
from .volumes import MAX_VOXELS, cache_folder, check_density, read_npy, read_vol


@dataclass(frozen=True)
class Generator:
    """A procedural volume: `make(resolution, seed, **options) -> float32 [x, y, z]`. It should sample a
    continuous field at cell centres, so that any resolution gives the same cloud."""

    name: str
    make: Callable[..., np.ndarray]
    help: str
    options: dict[str, tuple[type, object, str]] = field(default_factory=dict)  # key -> (type, default, help)


def available_scenes() -> list[str]:
    """Every scene name: the shipped folder's and the plug-in distributions' that load (cloudbench.plugins)."""
    return sorted(plugins.scene_files())


def resolve_scene_path(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise SceneError(f"scene file {str(p)!r}: no such file")
        return p
    candidate = plugins.scene_files().get(str(name_or_path), (None,))[0]
    broken = plugins.scene_folder_errors()
    if candidate is None and broken:  # it may be in the folder that failed to load: say so
        raise broken[0]
    if candidate is None:
        raise SceneError(f"scene {str(name_or_path)!r}: not a scene name ({', '.join(available_scenes())}) "
                         f"nor a file")
    return candidate


def _generator_keys() -> list[str]:
    """Keys only a generator reads: an override of volume.file drops them (a file has its own resolution)."""
    return ["generator", "resolution", "seed"] + [k for g in plugins.generators().values() for k in g.options]


def apply_overrides(doc: dict, overrides) -> dict:
    """The scene document with dotted overrides applied (see `schema.apply_overrides`)."""
    return schema.apply_overrides(doc, overrides, _generator_keys())


def _generate(name: str, resolution: tuple, seed: int, options: tuple, where: str) -> np.ndarray:
    """The generator's grid, an error naming the scene file (`where`) when it is not a density."""
    try:
        return _generated(name, resolution, seed, options)
    except SceneError as exc:
        raise SceneError(f"{where}: {exc}") from None


@functools.lru_cache(maxsize=8)
def _generated(name: str, resolution: tuple, seed: int, options: tuple) -> np.ndarray:
    """Generators are deterministic, and a 128x128x64 cumulus takes 0.4 s: scene variants (a sweep over suns or
    cameras, the suite's scene files of one cloud) share one read-only grid, whichever file asks for it (a key
    without the file: seven suite scenes are one cumulus). Large grids of the built-in generators are also kept on
    disk (`_grid_file`). A failure is not cached: the next file names itself."""
    gen = plugins.generators()[name]
    path = _grid_file(gen, resolution, seed, options)
    grid = _read_grid(path, resolution) if path is not None else None
    if grid is None:
        grid = check_density(gen.make(resolution, seed, **dict(options)), f"generator {name}")
        if path is not None:
            try:
                with atomic.atomic_path(path) as tmp, open(tmp, "wb") as f:
                    np.save(f, grid)
            except OSError:
                pass  # an unwritable cache costs a generation next time, nothing else
    grid.flags.writeable = False
    return grid


GRID_CACHE_DIR: Path | None = None  # tests point this at a folder of their own
# From this many voxels on (the default 128x128x64 cumulus among them, 0.4 s to generate) a built-in generator's
# grid is kept on disk: every process that loaded the suite's 256x256x128 cumulus (listing the scenes loads them
# all) paid 3.5 s for it.
GRID_CACHE_VOXELS = 1 << 20
_IMPORTED_AT = time.time()  # a generator module edited after this may not be the code this process runs


def grid_cache_dir() -> Path:
    return cache_folder("grids", GRID_CACHE_DIR)


def _grid_file(gen: Generator, resolution: tuple, seed: int, options: tuple) -> Path | None:
    """Where a generated grid is kept, by content: the generator's name, resolution, seed and options, and the
    bytes of the module that defines it. Only for the built-in generators (cloudbench.scenes.generators), whose
    code is all in that module; a plug-in's may call code elsewhere that the key would not see, so it is never
    kept. None: not kept."""
    module = getattr(gen.make, "__module__", "")
    if module != f"{plugins.SCENES}.generators" or int(np.prod(resolution)) < GRID_CACHE_VOXELS:
        return None
    source_file = Path(sys.modules[module].__file__)
    if source_file.stat().st_mtime > _IMPORTED_AT:
        return None  # edited while this process runs: its bytes may not be the code that would generate the grid
    # numpy's version too: the generators draw from its random streams and round in its SIMD kernels
    what = json.dumps([gen.name, list(resolution), seed, [list(o) for o in options], np.__version__],
                      default=str).encode()
    return grid_cache_dir() / f"{gen.name}-{hashlib.sha256(what + source_file.read_bytes()).hexdigest()[:20]}.npy"


def _read_grid(path: Path, resolution: tuple) -> np.ndarray | None:
    """The kept grid, checked as a generated one is (30 ms on 8M voxels); None where it is absent, unreadable, of
    another shape or type, or not a density: then it is generated again and the file rewritten."""
    try:
        grid = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError):  # EOFError: an empty file
        return None
    if grid.dtype != np.float32 or grid.shape != tuple(resolution):
        return None
    try:
        return check_density(grid, f"kept grid {path}")
    except SceneError:
        return None


_OPTIONAL_TABLES = ("volume", "medium", "sun", "camera", "background", "display")


def _pop_table(top: Table, name: str) -> dict:
    if name not in top.data:
        raise SceneError(f"{top.where}: missing required table [{name}]")
    return top.data.pop(name)


def load_scene(name_or_path: str | Path, overrides=(), frame: int | None = None) -> Scene:
    """The scene of a file (by name or path) with overrides; of an animated one, the frame `frame`, which must be
    named: the first frame alone is not the animation (`load_sequence` gives every frame)."""
    seq = load_sequence(name_or_path, overrides)
    if frame is None and seq.frames > 1:
        raise SceneError(f"scene file {str(seq.path)!r} is animated ({seq.frames} frames): give one with frame = "
                         f"0 .. {seq.frames - 1}, or take every frame (load_sequence, render_sequence)")
    return seq.scene(0 if frame is None else frame)


@dataclass(frozen=True)
class Sequence:
    """A scene file's frames (docs/design.md §16): one for a static scene, `[animation] frames` for an animated
    one. `scene(i)` is frame i's scene, validated as any scene is."""

    name: str
    doc: dict  # the scene document without [animation], overrides applied
    animation: animation_.Animation | None
    base_dir: Path
    path: Path

    @property
    def frames(self) -> int:
        return 1 if self.animation is None else self.animation.frames

    def document(self, frame: int) -> dict:
        index = None if isinstance(frame, bool) else getattr(frame, "__index__", lambda: None)()
        if index is None or not 0 <= index < self.frames:
            raise SceneError(f"scene file {str(self.path)!r}: frame {frame!r} is not an integer in "
                             f"[0, {self.frames - 1}]")
        return animation_.frame_document(self.doc, self.animation, index)

    def scene(self, frame: int = 0) -> Scene:
        """Frame `frame`'s scene; of an animated file it knows its frame (`Scene.frame`), a static one has none."""
        doc = self.document(frame)
        if self.animation is None:
            return scene_from_dict(doc, name=self.name, base_dir=self.base_dir, path=self.path)
        try:
            scene = scene_from_dict(doc, name=self.name, base_dir=self.base_dir, path=self.path)
        except SceneError as exc:
            raise SceneError(f"{exc} (at animation frame {frame})") from None
        return dataclasses.replace(scene, frame=int(frame))


def _check_cameras(seq: Sequence) -> None:
    """What interpolation can break between valid keyframes, checked for every frame before any is built: the
    eye reaching the point it looks at, and the view direction turning parallel to camera.up."""
    where = f"scene file {str(seq.path)!r}"
    animated = seq.animation.keys if seq.animation is not None else {}
    if not ({"camera.position", "camera.look_at"} & set(animated)):
        return
    cam = seq.doc.get("camera", {})
    if not isinstance(cam, dict):
        return  # scene_from_dict names what is wrong with [camera]
    try:
        static = [np.asarray(cam.get(k, d), np.float64) for k, d in
                  (("position", [0.0, 0.0, 0.0]), ("look_at", [0.0, 0.0, 0.0]), ("up", [0.0, 0.0, 1.0]))]
    except (TypeError, ValueError):
        return  # a malformed static value: scene_from_dict names it, with its key
    if any(v.shape != (3,) for v in static):
        return
    for frame in range(seq.frames):
        values = seq.animation.values_at(frame)
        position = np.asarray(values.get("camera.position", static[0]), np.float64)
        look_at = np.asarray(values.get("camera.look_at", static[1]), np.float64)
        up = static[2]
        forward = look_at - position
        if np.linalg.norm(forward) < 1e-12:
            raise SceneError(f"{where}: at animation frame {frame} camera.position = {position.tolist()} reaches "
                             f"camera.look_at: the view direction is undefined")
        if np.linalg.norm(up) > 0 and np.linalg.norm(np.cross(forward / np.linalg.norm(forward),
                                                              up / np.linalg.norm(up))) < 1e-6:
            raise SceneError(f"{where}: at animation frame {frame} the view direction is parallel to camera.up")


def load_sequence(name_or_path: str | Path, overrides=()) -> Sequence:
    """A scene file's frames, with overrides applied to the whole document (`animation.frames=8` too)."""
    path = resolve_scene_path(name_or_path)
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise SceneError(f"scene file {str(path)!r}: malformed TOML ({exc})") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(f"scene file {str(path)!r}: cannot read ({exc})") from None
    doc = apply_overrides(doc, overrides)
    animated = doc.pop("animation", None)
    parsed = None if animated is None else animation_.parse(animated, f"scene file {str(path)!r}",
                                                             file_volume="file" in (doc.get("volume") or {}))
    seq = Sequence(path.stem, doc, parsed, path.parent, path)
    _check_cameras(seq)
    return seq


def scene_from_dict(doc: dict, name: str = "scene", base_dir: Path | None = None, path: Path | None = None,
                    density: np.ndarray | None = None) -> Scene:
    """Validate a scene document. `density` (array [x, y, z]) stands in for [volume] generator/file, so that
    tests can build scenes in a few lines."""
    where = f"scene {name!r}" if path is None else f"scene file {str(path)!r}"
    top = Table(doc, "", where)
    description = top.take("description", "str")
    resolved: dict = {"description": description}

    vol = Table(_pop_table(top, "volume"), "volume", where)
    file_box = None  # a .vol or .vdb file places its grid; the scene's box_min / box_max override it
    if vol.has("grid") and not str(vol.data.get("file", "")).endswith(".vdb"):
        vol.fail("grid", vol.data["grid"], "names a grid in an OpenVDB file: only used with volume.file = \"*.vdb\"")
    if density is not None:
        grid = check_density(density, f"{where}: volume")
        vol.resolved["source"] = "array"
    elif vol.has("file") and vol.has("generator"):
        vol.fail("file", vol.data["file"], "give either volume.file or volume.generator, not both")
    elif vol.has("file"):
        rel = vol.take("file", "str")
        fpath = (base_dir or Path.cwd()) / rel
        if fpath.suffix == ".vol":
            grid, file_box = read_vol(fpath)
        elif fpath.suffix == ".vdb":
            found = read_vdb(fpath, vol.take("grid", "str", "density"))
            grid, file_box = found.density, (found.box_min, found.box_max)
            vol.resolved["openvdb_index_min"] = list(found.index_min)  # where the grid sat in the file
        elif fpath.suffix == ".npy":
            grid = read_npy(fpath)
        else:
            vol.fail("file", rel, "must end in .vdb (OpenVDB), .vol (Mitsuba grid) or .npy (NumPy array [x, y, z])")
    elif vol.has("generator"):
        broken = plugins.generator_error(str(vol.data["generator"]))
        if broken is not None:
            raise broken
        gen_name = vol.take("generator", "str", choices=tuple(plugins.generators()))
        gen = plugins.generators()[gen_name]
        res = vol.take("resolution", "int3", lo=1)
        if int(np.prod(res)) > MAX_VOXELS:
            vol.fail("resolution", res.tolist(), f"more than {MAX_VOXELS} (1024^3) voxels")
        seed = vol.take("seed", "int", 0, lo=0)
        options = {k: vol.take(k, {float: "float", int: "int"}[t], d, lo=0.0) for k, (t, d, _) in gen.options.items()}
        if options.get("time") == 0.0:  # the static cloud: not recorded, so a static scene's identity (its
            vol.resolved.pop("time", None)  # content hash, every cache key) is what it was before clouds moved
        grid = _generate(gen_name, tuple(int(n) for n in res), seed, tuple(sorted(options.items())), where)
    else:
        raise SceneError(f"{where}: [volume] needs a generator ({', '.join(plugins.generators())}) or a file")
    if file_box is None or vol.has("box_min") or vol.has("box_max"):
        box_min = vol.take("box_min", "vec3")
        box_max = vol.take("box_max", "vec3")
    else:
        box_min = vol.take("box_min", "vec3", np.asarray(file_box[0], np.float64).tolist())
        box_max = vol.take("box_max", "vec3", np.asarray(file_box[1], np.float64).tolist())
    if np.any(box_max <= box_min):
        vol.reject("box_max", f"must exceed box_min = {box_min.tolist()} on every axis")
    resolved["volume"] = vol.done()

    med = Table(_pop_table(top, "medium"), "medium", where)
    extinction = med.take("extinction", "float", lo=0.0)
    albedo = med.take("albedo", "rgb", lo=0.0, hi=1.0)
    phase = med.take("phase", "str", "isotropic", choices=PHASES)
    lobes = {"hg_g": ("hg", "two_hg"), "hg_g2": ("two_hg",), "hg_weight": ("two_hg",),  # field: its phases
             "mie_effective_radius": ("mie",), "mie_effective_variance": ("mie",)}
    for key, phases in lobes.items():
        if phase not in phases and med.has(key):
            med.fail(key, med.data[key], "only used with phase = " + " or ".join(f'"{p}"' for p in phases))
    hg = {}
    if phase == "hg":
        hg["hg_g"] = med.take("hg_g", "float", 0.0, lo=-1.0, hi=1.0, lo_open=True, hi_open=True)
    if phase == "two_hg":  # every field given: a blend of two lobes has no default
        hg["hg_g"] = med.take("hg_g", "float", lo=-1.0, hi=1.0, lo_open=True, hi_open=True)
        hg["hg_g2"] = med.take("hg_g2", "float", lo=-1.0, hi=1.0, lo_open=True, hi_open=True)
        hg["hg_weight"] = med.take("hg_weight", "float", lo=0.0, hi=1.0)
    if phase == "mie":  # the defaults: a cumulus's droplets (Hansen & Travis 1974's standard water cloud)
        hg["mie_effective_radius"] = med.take("mie_effective_radius", "float", 10.0, lo=mie.RADIUS_RANGE_UM[0],
                                              hi=mie.RADIUS_RANGE_UM[1])
        hg["mie_effective_variance"] = med.take("mie_effective_variance", "float", 0.1, lo=mie.VARIANCE_RANGE[0],
                                                hi=mie.VARIANCE_RANGE[1])
    resolved["medium"] = med.done()
    medium = Medium(extinction, np.asarray(albedo, np.float64), phase, **hg)
    if phase == "mie":  # the table is computed (or read from its cache) here, so a peak it cannot hold fails the load
        mie.check_resolved(medium.mie_table, f"{where}: medium.mie_effective_radius = {medium.mie_effective_radius:g} "
                           f"(mie_effective_variance = {medium.mie_effective_variance:g})")

    sun = None
    if "sun" in top.data:
        st = Table(top.data.pop("sun"), "sun", where)
        direction = st.take("direction", "vec3")
        if np.linalg.norm(direction) < 1e-12:
            st.reject("direction", "must not be the zero vector")
        if st.has("irradiance") and (st.has("temperature") or st.has("magnitude")):
            st.fail("irradiance", st.data["irradiance"], "give irradiance or temperature + magnitude, not both")
        if st.has("temperature"):
            temperature = st.take("temperature", "float", lo=1667.0, hi=25000.0)  # range of Kang et al. 2002
            magnitude = st.take("magnitude", "float", 1.0, lo=0.0)
            irradiance = sun_rgb_from_temperature(temperature, magnitude)
        else:
            irradiance = st.take("irradiance", "rgb", lo=0.0)
        resolved["sun"] = st.done()
        resolved["sun"]["direction"] = (direction / np.linalg.norm(direction)).tolist()
        resolved["sun"]["irradiance_rgb"] = np.asarray(irradiance).tolist()
        sun = Sun(direction / np.linalg.norm(direction), np.asarray(irradiance, np.float64))

    cam = Table(_pop_table(top, "camera"), "camera", where)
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
        bt = Table(top.data.pop("background"), "background", where)
        background = np.asarray(bt.take("radiance", "rgb", lo=0.0), np.float64)
        resolved["background"] = bt.done()

    exposure = 0.0
    if "display" in top.data:
        dt = Table(top.data.pop("display"), "display", where)
        exposure = dt.take("exposure", "float", 0.0, lo=-30.0, hi=30.0)
        resolved["display"] = dt.done()

    top.resolved.update({k: None for k in _OPTIONAL_TABLES})  # so an unknown-key error lists the tables
    top.done()
    return Scene(name=name, description=description, density=grid, box_min=box_min, box_max=box_max,
                 medium=medium, sun=sun, camera=camera, background=background, exposure=exposure,
                 source=resolved, path=path)


def scene_to_doc(scene: Scene, volume: dict) -> dict:
    """A scene document that loads, with `volume` as its [volume] table, to `scene`: the inverse of
    `scene_from_dict`, for exports. Derived values are written as what they resolved to (a sun given by
    temperature as its RGB irradiance, a direction normalised)."""
    cam, med = scene.camera, scene.medium
    doc = {
        "description": scene.description,
        "volume": dict(volume),
        "medium": {"extinction": float(med.extinction), "albedo": np.asarray(med.albedo, float).tolist(),
                   "phase": med.phase, **med.phase_fields()},
        "camera": {"position": cam.position.tolist(), "look_at": cam.look_at.tolist(), "up": cam.up.tolist(),
                   "fov": float(cam.fov), "resolution": [int(cam.width), int(cam.height)]},
    }
    if scene.sun is not None:
        doc["sun"] = {"direction": scene.sun.direction.tolist(), "irradiance": scene.sun.irradiance.tolist()}
    if scene.background is not None:
        doc["background"] = {"radiance": np.asarray(scene.background, float).tolist()}
    if scene.exposure:
        doc["display"] = {"exposure": float(scene.exposure)}
    return doc
