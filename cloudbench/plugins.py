"""Where the framework finds its plug-ins, and the only place that names them.

The repository's top-level folders `methods/`, `scenes/` and `experiments/` are installed as the packages
`cloudbench.methods`, `cloudbench.scenes` and `cloudbench.experiments`. Each holds a registry of import
paths (`REGISTRY` in `methods/__init__.py` and `experiments/__init__.py`, `GENERATORS` in
`scenes/generators.py`) and its package data. The framework never imports a plug-in module by name: it
looks entries up here at run time, so the import contract in `pyproject.toml` (lint-imports) can forbid
every static import from the framework up into a plug-in.
"""

from __future__ import annotations

import functools
import importlib
from importlib import resources
from pathlib import Path

from cloudbench.errors import ParameterError

METHODS = "cloudbench.methods"
# The method every error is measured against unless a cell names another (an entry of the methods' REGISTRY).
DEFAULT_REFERENCE = "reference"
SCENES = "cloudbench.scenes"
EXPERIMENTS = "cloudbench.experiments"


def _load(path: str):
    """`'package.module:attribute'` -> the attribute; `'package.module'` -> the module."""
    module_name, _, attr = path.partition(":")
    module = importlib.import_module(module_name)
    return getattr(module, attr) if attr else module


def package_path(package: str, *parts: str) -> Path:
    """A file or folder shipped inside a plug-in package, as a real path (packages are installed unzipped)."""
    return Path(str(resources.files(package).joinpath(*parts)))


# ---------------------------------------------------------------------------- methods


def _method_registry() -> dict[str, str]:
    return importlib.import_module(METHODS).REGISTRY


def method_names(kind: str | None = None) -> list[str]:
    """Registered methods in registry order; with `kind` ("slice", "reference", ...), those of that kind."""
    names = list(_method_registry())
    return names if kind is None else [n for n in names if get_method(n).kind == kind]


def get_method(name: str):
    registry = _method_registry()
    if name not in registry:
        raise ParameterError(f"method {name!r}: unknown (registered: {', '.join(registry)})")
    return _load(registry[name])


# ---------------------------------------------------------------------------- scenes


def scene_dir() -> Path:
    return package_path(SCENES)


@functools.lru_cache(maxsize=1)
def generators() -> dict:
    return _load(f"{SCENES}.generators:GENERATORS")


# ---------------------------------------------------------------------------- experiments


def experiment_names() -> list[str]:
    return list(importlib.import_module(EXPERIMENTS).REGISTRY)


def get_experiment(name: str):
    registry = importlib.import_module(EXPERIMENTS).REGISTRY
    if name not in registry:
        raise ParameterError(f"experiment {name!r}: unknown (available: {', '.join(registry)})")
    return _load(registry[name])


def thresholds_file() -> Path:
    return package_path(EXPERIMENTS, "thresholds.toml")
