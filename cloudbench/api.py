"""The Python API: what the command line does, as functions that return arrays and tables.

    import cloudbench as cb
    scene = cb.load_scene("cumulus", ["camera.resolution=[64,64]"])
    r = cb.render(scene, "svs", slices=128)          # a Render: radiance, transmittance, timings, stats
    cb.compare(r, "reference")                        # the project's metrics against the quadrature
    table = cb.sweep("cumulus", "svs", {"slices": [32, 64, 128]}, ["camera.resolution=[32,32]"])

Every function validates its input as the CLI does and raises `cloudbench.CloudbenchError` (or a subclass) with
the CLI's one-line message; the CLI (`cloudbench.cli`) is a thin layer over these functions. Nothing here
imports a back end (moderngl, Mitsuba, Dr.Jit) until a method that needs it renders.
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from cloudbench import atomic, imageio, metrics, plugins, provenance
from cloudbench.errors import CloudbenchError, ParameterError

if TYPE_CHECKING:
    import pandas as pd

    from cloudbench.scene import Scene

__all__ = ["ExperimentInfo", "MethodInfo", "Render", "SceneInfo", "compare", "experiments", "load_scene",
           "methods", "render", "render_sequence", "run", "save_sequence", "scenes", "sweep"]


def load_scene(name_or_path: str | Path, overrides: Sequence[str] = (), *, frame: int | None = None) -> Scene:
    """A scene by name (the shipped scenes and plug-ins') or by path to a `.toml` file, with dotted overrides
    (`"camera.resolution=[64,64]"`, TOML values), every key validated. Of an animated file, the frame `frame`,
    which must be named (its first frame alone is not the animation: `render_sequence` renders every frame)."""
    from cloudbench.scene import load_scene as _load_scene

    if isinstance(overrides, str):  # one override, not its characters
        overrides = [overrides]
    return _load_scene(name_or_path, list(overrides), frame)


@dataclasses.dataclass(frozen=True)
class Render:
    """One render by the shared measuring protocol (docs/design.md §5)."""

    method: str
    scene: Scene
    radiance: np.ndarray  # float32 (height, width, 3), linear RGB over black [W sr^-1 m^-2]
    transmittance: np.ndarray  # float32 (height, width): the view transmittance through the volume
    timings: dict  # setup_ms, frame_ms (median of the timed frames), frame_ms_spread, frames, ...
    stats: dict  # passes, renderer, memory (bytes per buffer), memory_bytes, and what the method reports
    params: dict  # every parameter of the method, resolved (defaults filled in)
    # where and when it rendered: versions, commit, cpu, date (taken when it rendered, not when it is saved)
    provenance: dict = dataclasses.field(default_factory=dict)
    frame: int | None = None  # of an animated scene: which frame (its index in the sequence rendered)

    @property
    def memory(self) -> dict[str, int]:
        """Bytes per buffer the method allocated (the sum is `stats["memory_bytes"]`)."""
        return dict(self.stats.get("memory", {}))

    @property
    def problems(self) -> list[str]:
        """What the method found wrong with this image, one line each (a solve that stopped on its budget, not its
        tolerance): `cloudbench render` exits 1 naming each. Empty: the image is what the method claims."""
        return list(self.stats.get("problems", ()))

    @property
    def invalid_output(self) -> bool:
        """Whether any radiance is NaN, infinite or negative, or any transmittance outside [0, 1]."""
        return bool(metrics.output_counts(self.radiance, self.transmittance)["invalid_output"])

    def record(self) -> dict:
        """What `render.json` holds: the method, its parameters, the scene, timings, stats, counts of invalid
        values, and where and when it ran."""
        return {
            "method": self.method,
            "params": self.params,
            "scene": {"name": self.scene.name, "content_hash": self.scene.content_hash(), **self.scene.source},
            **({} if self.frame is None else {"frame": self.frame}),
            "timings": self.timings,
            "stats": self.stats,
            **metrics.output_counts(self.radiance, self.transmittance),  # NaN, Inf, negative values
            **(self.provenance or _provenance()),
        }

    def save(self, folder: str | Path) -> Path:
        """Write what `cloudbench render` writes into `folder`: radiance.exr, transmittance.exr, preview.png and
        render.json. The folder is replaced whole (`atomic.replace_dir`): the old files or the new, never a mix
        with an earlier render's (a sequence's frame folders); a folder that holds anything else is refused."""
        return atomic.replace_dir(lambda tmp: _write_all(tmp, [("", self)]), folder, render_output)

    def _write(self, target, prefix: str = "") -> None:
        imageio.write_exr(target.path(f"{prefix}radiance.exr"), self.radiance)
        imageio.write_exr(target.path(f"{prefix}transmittance.exr"), self.transmittance)
        imageio.write_png(target.path(f"{prefix}preview.png"),
                          imageio.preview(self.scene, self.radiance, self.transmittance))
        target.path(f"{prefix}render.json").write_text(json.dumps(self.record(), indent=2,
                                                                  default=_json_default) + "\n")


RENDER_FILES = ("radiance.exr", "transmittance.exr", "preview.png", "render.json")
_FRAME_FOLDER = re.compile(r"frame_\d{4,}")


def render_output(path: str) -> str | None:
    """What a render writes at `path` (relative, "/"-separated) in its output folder, for `atomic.replace_dir`:
    "file" for a file of RENDER_FILES, at the top or in a sequence's frame folder, "folder" for a frame folder,
    else None."""
    parts = path.split("/")
    if len(parts) == 1 and _FRAME_FOLDER.fullmatch(path):
        return "folder"
    if len(parts) == 2 and not _FRAME_FOLDER.fullmatch(parts[0]):
        return None
    return "file" if len(parts) <= 2 and parts[-1] in RENDER_FILES else None


def _write_all(folder: Path, renders) -> None:
    with atomic.AtomicDir(folder) as target:
        for prefix, r in renders:
            r._write(target, prefix)


def save_sequence(renders: Sequence[Render], folder: str | Path) -> Path:
    """Write a sequence's renders (`render_sequence`) as `folder/frame_0000/`, `frame_0001/`, ... (by position),
    each what `Render.save` writes; the folder is replaced whole, as by `Render.save`: every frame of this
    sequence, and nothing of an earlier one."""
    return atomic.replace_dir(lambda tmp: _write_all(tmp, [(f"frame_{i:04d}/", r) for i, r in enumerate(renders)]),
                              folder, render_output)


def _provenance() -> dict:
    return {"versions": provenance.versions(), "commit": provenance.commit(), "cpu": provenance.cpu(),
            "date": provenance.now()}


def _json_default(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    return str(obj)


def _scene_of(scene: Scene | str | Path, frame: int | None, overrides: Sequence[str], what: str) -> Scene:
    """The Scene to render: a Scene as given (it is one frame already, and knows which: `Scene.frame`); of a
    file, with `overrides`, its only frame, or frame `frame` of an animated one, which must be named, as
    `load_scene` asks."""
    if not isinstance(scene, (str, Path)):
        if frame is not None:
            raise ParameterError(f"{what}: frame = {frame!r} with a Scene, which is one frame already: give the "
                                 f"scene's file, or load the frame (load_scene(path, frame={frame!r}))")
        if overrides:
            raise ParameterError(f"{what}: overrides = {list(overrides)!r} with a Scene: override the file")
        return scene
    return load_scene(scene, overrides, frame=frame)


def _renamed(cls, params: dict, what: str) -> None:
    """`frames`, the timed count's first name, beside `frame`: said as what it became, not as an unknown parameter
    (unless the method declares a parameter of that name)."""
    if "frames" in params and not any(p.name == "frames" for p in cls.params):
        raise ParameterError(f"{what}: frames = {params['frames']!r}: the timed frames are timed_frames (frame is "
                             f"which frame of an animated file)")


def render(scene: Scene | str | Path, method: str, *, frame: int | None = None, overrides: Sequence[str] = (),
           warmup: int | None = None, timed_frames: int | None = None, **params: Any) -> Render:
    """Render `scene` (a Scene, or a name or path to load with `overrides`; of an animated file, its frame
    `frame`) with `method` and its parameters (`slices=128`), by the shared measuring protocol: set-up timed
    apart, `warmup` frames, then `timed_frames` (median and spread; each default the method's), then the untimed
    counting frame whose cost is in `stats`. A frame of an animated scene renders as its sequence renders it
    (a path tracer's seeds too). A refusal raises `cloudbench.errors.Refused`."""
    from cloudbench.method import render as _render

    scene = _scene_of(scene, frame, overrides, "render")
    cls = plugins.get_method(method)
    _renamed(cls, params, "render")
    cls.resolve_params(params)  # unknown names and values out of range fail before any work
    with cls.session():
        result = _render(cls, scene, params, warmup=warmup, frames=timed_frames, count=True)
    return Render(method, scene, result.radiance, result.transmittance, result.timings, result.stats,
                  result.params, _provenance(), scene.frame)


def render_sequence(scene: Sequence[Scene] | str | Path, method: str, *, overrides: Sequence[str] = (),
                    warmup: int | None = None, timed_frames: int | None = None, **params: Any) -> list[Render]:
    """Render every frame of an animated scene (a name or path, with `overrides`; or a list of Scenes) as the
    runner does (docs/design.md §16): one set-up, then per frame the method's update to that frame's scene and
    its `warmup` and `timed_frames`. Each Render's timings add `update_ms` and `frame_cost_ms`, what the frame
    cost with its update. A static scene is a sequence of one frame."""
    from cloudbench.method import render_sequence as _render_sequence
    from cloudbench.scene import load_sequence

    if isinstance(overrides, str):  # one override, not its characters
        overrides = [overrides]
    if isinstance(scene, (str, Path)):
        seq = load_sequence(scene, list(overrides))
        scenes = [seq.scene(i) for i in range(seq.frames)]
    else:
        if overrides:
            raise ParameterError(f"render_sequence: overrides = {list(overrides)!r} with Scenes: override the file")
        scenes = list(scene)
    cls = plugins.get_method(method)
    _renamed(cls, params, "render_sequence")
    cls.resolve_params(params)
    with cls.session():
        results = _render_sequence(cls, scenes, params, warmup=warmup, frames=timed_frames, count=True)
    where = _provenance()
    return [Render(method, s, r.radiance, r.transmittance, r.timings, r.stats, r.params, where, i)
            for i, (s, r) in enumerate(zip(scenes, results))]


def _radiance(what: str, value) -> np.ndarray:
    array = np.asarray(getattr(value, "radiance", value), np.float64)  # a Render, a cached reference, an array
    if array.ndim != 3 or array.shape[-1] != 3:
        raise ParameterError(f"compare: {what} has shape {array.shape}: expected radiance (height, width, 3)")
    return array


def compare(image: Render | np.ndarray, reference: Render | np.ndarray | str, *,
            reference_params: Mapping | None = None) -> dict:
    """The project's metrics of `image` against `reference`.

    With two Renders of the same scene (or a Render and a reference method's name, rendered on the Render's scene
    through the reference cache with that method's `reference_params` unless given), every error column a
    result row has: rel_l2, rmse, psnr, delta_e_mean, delta_e_p95, flip, transmittance_mae, the same over the
    cloud's pixels (`_cloud`), signed errors and counts of invalid values. With radiance arrays (height, width, 3),
    the metrics that need no scene: rel_l2, rmse and psnr. An invalid image (NaN, Inf, negative) gives NaN errors,
    never a cleaned score; an invalid reference is an error."""
    img = _radiance("image", image)
    if isinstance(reference, str):
        if not isinstance(image, Render):
            raise ParameterError(f"compare: reference = {reference!r} (a method) needs a Render, not an array")
        from cloudbench.refcache import reference_for

        cls = plugins.get_method(reference)
        params = cls.resolve_params(dict(cls.reference_params if reference_params is None else reference_params))
        reference = reference_for(image.scene, reference, params)
    ref = _radiance("reference", reference)
    if img.shape != ref.shape:
        raise ParameterError(f"compare: image {img.shape} and reference {ref.shape} differ in shape")
    ref_t = getattr(reference, "transmittance", None)
    bad = metrics.output_counts(ref, np.zeros(ref.shape[:2]) if ref_t is None else ref_t)
    if bad["invalid_output"]:
        raise ParameterError(f"compare: the reference is invalid ({metrics.describe_counts(bad)})")
    if isinstance(image, Render) and ref_t is not None:
        if isinstance(reference, Render) and reference.scene.content_hash() != image.scene.content_hash():
            raise ParameterError(f"compare: image and reference render different scenes ({image.scene.name!r}, "
                                 f"{reference.scene.name!r} after overrides)")
        return metrics.compare(image.scene, image.radiance, image.transmittance, ref, ref_t)
    counts = metrics.output_counts(img, np.zeros(img.shape[:2]))
    if counts["invalid_output"]:
        return {**counts, "rel_l2": float("nan"), "rmse": float("nan"), "psnr": float("nan")}
    return {**counts, "rel_l2": metrics.rel_l2(img, ref), "rmse": metrics.rmse(img, ref),
            "psnr": metrics.psnr(img, ref)}


# ---------------------------------------------------------------------------- what is registered


@dataclasses.dataclass(frozen=True)
class MethodInfo:
    name: str
    kind: str  # slice, march, reference, path_tracer, other
    summary: str
    params: tuple  # cloudbench.method.Param: name, type, default, help, choices, bounds
    refusals: dict  # reason -> when it applies
    distribution: str  # "cloudbench", or the plug-in distribution that provides it


@dataclasses.dataclass(frozen=True)
class SceneInfo:
    name: str
    path: Path
    description: str
    resolution: tuple  # voxels per axis
    needs: tuple  # what rendering it involves (sun, medium, ...): what a method may leave out
    distribution: str


@dataclasses.dataclass(frozen=True)
class ExperimentInfo:
    name: str
    title: str  # one line
    description: str  # the first paragraph of its module's docstring
    distribution: str


def methods() -> dict[str, MethodInfo]:
    """Every registered method (built-in, then plug-ins) with its declarations. A plug-in that fails to load
    raises its one error here; `cloudbench methods` lists the others and then reports it."""
    out = {}
    for name, entry in plugins.method_entries().items():
        cls = plugins.get_method(name)
        out[name] = MethodInfo(name, cls.kind, cls.summary, tuple(cls.params), dict(cls.refusals), entry.distribution)
    return out


def scenes() -> dict[str, SceneInfo]:
    """Every scene by name, each loaded (so an invalid scene file is an error here, naming it)."""
    from cloudbench.scene import load_sequence

    out = {}
    for name, (path, dist) in plugins.scene_files().items():
        scene = load_sequence(path).scene(0)  # an animated file's voxels and needs: its first frame's
        out[name] = SceneInfo(name, path, scene.description, tuple(int(n) for n in scene.resolution),
                              tuple(scene.needs), dist)
    return out


def experiments() -> dict[str, ExperimentInfo]:
    """Every registered experiment: its title and the first paragraph of its module's docstring."""
    import sys

    out = {}
    for name, entry in plugins.experiment_entries().items():
        exp = plugins.get_experiment(name)
        module = sys.modules.get(entry.path.partition(":")[0])
        doc = ((module.__doc__ if module else "") or "").strip().split("\n\n")[0]
        out[name] = ExperimentInfo(name, exp.title, " ".join(doc.split()), entry.distribution)
    return out


# ---------------------------------------------------------------------------- experiments and sweeps


def _executor(executor, workers: int | None, scheduler: str | None):
    from cloudbench.executor import Executor

    return executor if isinstance(executor, Executor) else Executor(executor, workers, scheduler)


def run(name: str, quick: bool = False, out: str | Path | None = None, executor: str = "local", *,
        workers: int | None = None, scheduler: str | None = None, progress: bool = True,
        check: bool = False, methods: Sequence[str] = (), scenes: Sequence[str | Path] = ()) -> pd.DataFrame:
    """Run an experiment (its quick, CI-sized version with `quick`) into `out` (default results/NAME[-quick]):
    its table, report and figures; an interrupted run resumes from the rows already written. Returns the
    table; `table.attrs["problems"]` lists what its verdict failed (empty: it passed), `table.attrs["out"]` the
    folder. With `check`, a failed verdict raises CloudbenchError naming every problem (after the table is
    written, as `cloudbench run` exits 1 after writing it). `methods` and `scenes` (names, or paths to scene
    files) select what an experiment that searches (`Experiment.studies`, such as the suite) runs; any other
    experiment refuses them."""
    import pandas as pd

    from cloudbench.experiment import Selection, problems, run_experiment

    exp = plugins.get_experiment(name)  # looked up once (an unknown name fails before any work), then passed on
    selection = Selection(tuple(_names(methods)), tuple(str(s) for s in _names(scenes)))
    folder = run_experiment(exp, name, quick, None if out is None else str(out), progress=progress,
                            executor=_executor(executor, workers, scheduler), selection=selection)
    table = pd.read_parquet(folder / "table.parquet")
    table.attrs["problems"] = problems(exp, table)
    table.attrs["out"] = str(folder)
    if check and table.attrs["problems"]:
        raise CloudbenchError(f"experiment {name!r}: " + "; ".join(table.attrs["problems"]))
    return table


def _names(values) -> list:
    """A list of names from a list, or from one name given alone (not its characters)."""
    if values is None:
        return []
    return [values] if isinstance(values, (str, Path)) else list(values)


def sweep(scene: str, method: str, grid: Mapping[str, Sequence] | Sequence[str] = (),
          overrides: Sequence[str] = (), out: str | Path | None = None, reference: str = plugins.DEFAULT_REFERENCE,
          executor: str = "local", *, workers: int | None = None, scheduler: str | None = None) -> pd.DataFrame:
    """Render `method` on `scene` over the product of `grid`'s values (`{"slices": [32, 64]}`, or the CLI's
    `["slices=32,64"]`), each cell scored against `reference`; writes table, report and plot into `out`
    (default results/sweep/SCENE-METHOD) and returns the table (refused cells are rows too)."""
    import pandas as pd

    from cloudbench.sweep import run_sweep

    if isinstance(grid, Mapping):  # values validated by the sweep, as the CLI's
        grid_items = [(name, np.asarray(v).tolist() if isinstance(v, np.ndarray) else
                       list(v) if isinstance(v, (list, tuple, range)) else [v]) for name, v in grid.items()]
    else:
        grid_items = [grid] if isinstance(grid, str) else list(grid)
    folder = run_sweep(scene, method, grid_items, list(overrides), None if out is None else str(out), reference,
                       _executor(executor, workers, scheduler))
    table = pd.read_parquet(folder / "table.parquet")
    table.attrs["out"] = str(folder)
    return table

