"""Where the framework finds its plug-ins, and the only place that names them.

Two sources, merged. The repository's top-level folders `methods/`, `scenes/` and `experiments/` are installed
as the packages `cloudbench.methods`, `cloudbench.scenes` and `cloudbench.experiments`; each holds a registry
of import paths (`REGISTRY` in `methods/__init__.py` and `experiments/__init__.py`, `GENERATORS` in
`scenes/generators.py`) and its package data. Other distributions add theirs through the entry-point groups
`cloudbench.methods` (name = "package.module:MethodClass"), `cloudbench.experiments` (name =
"package.module:EXPERIMENT") and `cloudbench.scenes` (name = "package" for a folder of scene files, or
"package.module:generator" for a `cloudbench.scene.Generator`). A name two distributions both provide is one
error naming both; a plug-in that fails to load is one error naming it and its distribution, raised when it
is looked up, so the others still list and run.

The framework never imports a plug-in module by name: it looks entries up here at run time, so the import
contract in `pyproject.toml` (lint-imports) can forbid every static import from the framework up into a
plug-in.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import importlib.metadata
from importlib import resources
from pathlib import Path

from cloudbench.errors import CloudbenchError, ParameterError

METHODS = "cloudbench.methods"
# The method every error is measured against unless a cell names another (an entry of the methods' REGISTRY).
DEFAULT_REFERENCE = "reference"
SCENES = "cloudbench.scenes"
EXPERIMENTS = "cloudbench.experiments"
BUILTIN = "cloudbench"  # the distribution that provides the built-in registries


class PluginError(CloudbenchError):
    """A plug-in from another distribution clashes with one already registered, or fails to load."""


@dataclasses.dataclass(frozen=True)
class Entry:
    """One registered plug-in: its name, import path and the distribution that provides it."""

    name: str
    path: str
    distribution: str

    @property
    def builtin(self) -> bool:
        return self.distribution == BUILTIN

    def load(self, what: str):
        try:
            return _load(self.path)
        except Exception as exc:  # whatever a broken plug-in raises at import, named once
            if self.builtin:
                raise
            raise PluginError(f"{what} {self.name!r} from distribution {self.distribution!r}: cannot load "
                              f"{self.path!r} ({type(exc).__name__}: {exc})") from exc


def _load(path: str):
    """`'package.module:attribute'` -> the attribute; `'package.module'` -> the module."""
    module_name, _, attr = path.partition(":")
    module = importlib.import_module(module_name)
    return getattr(module, attr) if attr else module


def package_path(package: str, *parts: str) -> Path:
    """A file or folder shipped inside a plug-in package, as a real path (packages are installed unzipped)."""
    return Path(str(resources.files(package).joinpath(*parts)))


def _distribution(ep) -> str:
    dist = getattr(ep, "dist", None)
    return dist.name if dist is not None else "?"


def _merged(group: str, builtin: dict[str, str], what: str) -> dict[str, Entry]:
    """The built-in entries, then every installed distribution's entries of `group`; a clash is an error."""
    out = {name: Entry(name, path, BUILTIN) for name, path in builtin.items()}
    for ep in sorted(importlib.metadata.entry_points(group=group), key=lambda e: (e.name, _distribution(e))):
        entry = Entry(ep.name, ep.value, _distribution(ep))
        if ep.name in out:
            if out[ep.name].path == entry.path:  # the same distribution seen twice on sys.path (an editable install)
                continue
            raise PluginError(f"{what} {ep.name!r}: provided by both distribution {out[ep.name].distribution!r} "
                              f"({out[ep.name].path}) and distribution {entry.distribution!r} ({entry.path})")
        out[ep.name] = entry
    return out


def _is_a(obj, module: str, name: str, subclass: bool = False) -> bool:
    """isinstance / issubclass by the class's name: the plug-in layer sits below the modules that define the
    interfaces (cloudbench.method, cloudbench.scene), which import it."""
    if subclass and not isinstance(obj, type):
        return False
    mro = obj.__mro__ if subclass else type(obj).__mro__
    return any(c.__module__ == module and c.__qualname__ == name for c in mro)


def clear_caches() -> None:
    """Forget the merged registries (after installing or removing a distribution in this process)."""
    for f in (_method_entries, _experiment_entries, _scene_entries, _scene_folders, _generators, get_method):
        f.cache_clear()


# ---------------------------------------------------------------------------- methods


@functools.lru_cache(maxsize=1)
def _method_entries() -> dict[str, Entry]:
    return _merged(METHODS, importlib.import_module(METHODS).REGISTRY, "method")


def method_entries() -> dict[str, Entry]:
    """Every registered method: name -> where it comes from."""
    return dict(_method_entries())


def method_names(kind: str | None = None, builtin: bool = False) -> list[str]:
    """Registered methods in registry order (the built-in ones first); with `kind` ("slice", "reference", ...)
    those of that kind; with `builtin` only this distribution's (what the built-in experiments compare: a
    plug-in takes part through render, sweep, check and its own experiments, and changes no committed result)."""
    names = [n for n, e in _method_entries().items() if e.builtin or not builtin]
    return names if kind is None else [n for n in names if get_method(n).kind == kind]


@functools.cache
def get_method(name: str):
    entries = _method_entries()
    if name not in entries:
        raise ParameterError(f"method {name!r}: unknown (registered: {', '.join(entries)})")
    entry = entries[name]
    cls = entry.load("method")
    if not _is_a(cls, "cloudbench.method", "Method", subclass=True) or cls.name != name:
        raise PluginError(f"method {name!r} from distribution {entry.distribution!r}: {entry.path} must be a "
                          f"subclass of cloudbench.method.Method whose name is {name!r} (got {cls!r})")
    return cls


# ---------------------------------------------------------------------------- scenes


@functools.lru_cache(maxsize=1)
def _scene_entries() -> tuple[dict[str, Entry], dict[str, Entry]]:
    """(scene folders, generators) from other distributions, by entry name; a name two of them both use is an
    error naming both."""
    folders: dict[str, Entry] = {}
    gens: dict[str, Entry] = {}
    for ep in sorted(importlib.metadata.entry_points(group=SCENES), key=lambda e: (e.name, _distribution(e))):
        entry = Entry(ep.name, ep.value, _distribution(ep))
        kind, found = ("volume generator", gens) if ":" in ep.value else ("scene folder", folders)
        if ep.name in found:
            raise PluginError(f"{kind} {ep.name!r}: provided by both distribution {found[ep.name].distribution!r} "
                              f"({found[ep.name].path}) and distribution {entry.distribution!r} ({entry.path})")
        found[ep.name] = entry
    return folders, gens


def scene_dir() -> Path:
    """The built-in scene folder."""
    return package_path(SCENES)


@functools.lru_cache(maxsize=1)
def _scene_folders() -> tuple[dict[str, tuple[Path, str]], list[PluginError]]:
    out = {p.stem: (p, BUILTIN) for p in sorted(scene_dir().glob("*.toml"))}
    errors = []
    for entry in _scene_entries()[0].values():
        try:  # a folder that fails to load takes only its own scenes with it
            module = entry.load("scene folder")
        except PluginError as exc:
            errors.append(exc)
            continue
        folder = Path(str(resources.files(module.__name__)))
        for p in sorted(folder.glob("*.toml")):
            if p.stem in out:
                raise PluginError(f"scene {p.stem!r}: provided by both distribution {out[p.stem][1]!r} "
                                  f"({out[p.stem][0]}) and distribution {entry.distribution!r} ({p})")
            out[p.stem] = (p, entry.distribution)
    return out, errors


def scene_files() -> dict[str, tuple[Path, str]]:
    """Every scene file by name: the built-in folder's, then each plug-in folder's that loads (name -> (path,
    distribution)); a name two folders both have is an error naming both."""
    return dict(_scene_folders()[0])


def scene_folder_errors() -> list[PluginError]:
    """The plug-in scene folders that failed to load, one error each."""
    return list(_scene_folders()[1])


@functools.lru_cache(maxsize=1)
def _generators() -> tuple[dict, dict[str, PluginError]]:
    out = dict(_load(f"{SCENES}.generators:GENERATORS"))
    errors = {}
    for entry in _scene_entries()[1].values():
        if entry.name in out:
            raise PluginError(f"volume generator {entry.name!r}: provided by both distribution {BUILTIN!r} and "
                              f"distribution {entry.distribution!r} ({entry.path})")
        try:
            gen = entry.load("volume generator")
        except PluginError as exc:  # only the scenes that use it fail (scene.loader asks generator_error)
            errors[entry.name] = exc
            continue
        if not _is_a(gen, "cloudbench.scene.loader", "Generator"):
            errors[entry.name] = PluginError(f"volume generator {entry.name!r} from distribution "
                                             f"{entry.distribution!r}: {entry.path} must be a "
                                             f"cloudbench.scene.Generator (got {gen!r})")
            continue
        out[entry.name] = gen
    return out, errors


def generators() -> dict:
    """Every volume generator that loads, by name: the built-in ones, then the plug-ins' (`cloudbench.scenes`
    entries that name a `Generator`)."""
    return _generators()[0]


def generator_error(name: str) -> PluginError | None:
    """Why the plug-in generator `name` is not among `generators()`, if it is a plug-in's that failed to load."""
    return _generators()[1].get(name)


# ---------------------------------------------------------------------------- experiments


@functools.lru_cache(maxsize=1)
def _experiment_entries() -> dict[str, Entry]:
    return _merged(EXPERIMENTS, importlib.import_module(EXPERIMENTS).REGISTRY, "experiment")


def experiment_entries() -> dict[str, Entry]:
    return dict(_experiment_entries())


def experiment_names(builtin: bool = False) -> list[str]:
    return [n for n, e in _experiment_entries().items() if e.builtin or not builtin]


def get_experiment(name: str):
    entries = _experiment_entries()
    if name not in entries:
        raise ParameterError(f"experiment {name!r}: unknown (available: {', '.join(entries)})")
    return entries[name].load("experiment")


def thresholds_file() -> Path:
    return package_path(EXPERIMENTS, "thresholds.toml")
