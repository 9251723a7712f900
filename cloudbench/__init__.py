"""cloudbench: a benchmark harness for slice-based cloud rendering against path-traced ground truth.

The Python API (`cloudbench.api`, re-exported here and loaded on first use, so `import cloudbench` imports
no back end and not even numpy):

- `load_scene(name_or_path, overrides)` -> Scene
- `render(scene, method, **params)` -> `Render` (radiance, transmittance, timings, stats, memory, params;
  `Render.save(folder)` writes what `cloudbench render` writes); of an animated file, `frame=K`
- `render_sequence(scene, method, **params)` -> a `Render` per frame of an animated scene, each frame's update
  timed in it; `save_sequence(renders, folder)`
- `compare(render_or_array, reference)` -> dict of the project's metrics
- `methods()`, `scenes()`, `experiments()`: what is registered, built in or from plug-in distributions
- `run(name, quick=False, out=None, executor="local")` -> pandas.DataFrame, and `sweep(...)` -> DataFrame

Every error of the input is a `CloudbenchError` with the command line's one-line message.
"""

from __future__ import annotations

import sys
import types
from typing import TYPE_CHECKING

from cloudbench.errors import CloudbenchError

__version__ = "0.1.0"

_API = ("ExperimentInfo", "MethodInfo", "Render", "SceneInfo", "compare", "load_scene", "render", "render_sequence",
        "run", "save_sequence")
__all__ = ["CloudbenchError", "__version__", *_API, "methods", "scenes", "experiments", "sweep"]

if TYPE_CHECKING:
    from cloudbench.api import (  # noqa: F401
        ExperimentInfo,
        MethodInfo,
        Render,
        SceneInfo,
        compare,
        load_scene,
        render,
        render_sequence,
        run,
        save_sequence,
    )


class _CallableModule(types.ModuleType):
    """A submodule that is also the API function of its name: `cloudbench.methods` is the built-in methods
    package (`import cloudbench.methods.svs`, `cloudbench.methods.svs.SVS`) and `cloudbench.methods()` is
    `cloudbench.api.methods()`; the same for `scenes`, `experiments` and `sweep`."""

    def __call__(self, *args, **kwargs):
        from cloudbench import api

        return getattr(api, self.__name__.rpartition(".")[2])(*args, **kwargs)

    def __reduce__(self):  # by name, as a plain module pickles (cloudpickle sends notebook closures to Dask)
        return _import_module, (self.__name__,)


def _import_module(name: str):
    import importlib

    return importlib.import_module(name)


class _Package(types.ModuleType):
    """`cloudbench.methods`, `.scenes`, `.experiments` and `.sweep` name both a module (the built-in plug-in
    packages, the sweep runner) and an API function. The attribute is the module, imported on first use and made
    callable (`_CallableModule`), so that every import form finds the module and a call reaches the function.
    Importing one of these modules sets the parent's attribute to it, which these properties keep."""

    def _callable_submodule(name):
        def get(self):
            module = self.__dict__.get(f"_{name}_module")
            if module is None:
                module = _import_module(f"cloudbench.{name}")
            if isinstance(module, types.ModuleType) and not isinstance(module, _CallableModule):
                module.__class__ = _CallableModule
            return module  # or whatever was set in its place (a test's stand-in)

        def keep(self, value):  # the import system's setattr(parent, name, submodule), or a patch
            self.__dict__[f"_{name}_module"] = value

        def forget(self):  # a patch undone: the module again on the next access
            self.__dict__.pop(f"_{name}_module", None)

        return property(get, keep, forget)

    def __reduce__(self):
        return _import_module, (self.__name__,)

    methods = _callable_submodule("methods")
    scenes = _callable_submodule("scenes")
    experiments = _callable_submodule("experiments")
    sweep = _callable_submodule("sweep")


sys.modules[__name__].__class__ = _Package


def __getattr__(name: str):
    if name in _API:
        from cloudbench import api

        return getattr(api, name)
    raise AttributeError(f"module 'cloudbench' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *_API, "methods", "scenes", "experiments", "sweep"])
