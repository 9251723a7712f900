"""Method registry. Adding a method: one module here (with its shaders) and one entry below.

Entries are import paths, so listing methods imports no heavy back end: a module imports
Mitsuba, Dr.Jit or moderngl only inside the method that uses it.
"""

from __future__ import annotations

import importlib

from cloudbench.errors import ParameterError

from .base import Method, Param, RenderResult, render

REGISTRY: dict[str, str] = {
    "reference": "methods.reference:Reference",
    "mitsuba": "methods.mitsuba_volpath:MitsubaVolpath",
    "svs": "methods.svs:SVS",
    "half_angle": "methods.svs:HalfAngle",
    "behrens_ratering": "methods.behrens_ratering:BehrensRatering",
}


def method_names() -> list[str]:
    return list(REGISTRY)


def get_method(name: str) -> type[Method]:
    if name not in REGISTRY:
        raise ParameterError(f"method {name!r}: unknown (registered: {', '.join(REGISTRY)})")
    module_name, cls_name = REGISTRY[name].split(":")
    return getattr(importlib.import_module(module_name), cls_name)


__all__ = ["Method", "Param", "RenderResult", "REGISTRY", "get_method", "method_names", "render"]
