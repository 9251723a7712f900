"""cloudbench: a benchmark harness for slice-based cloud rendering against path-traced ground truth.

The Python API (`cloudbench.api`, re-exported here and loaded on first use, so `import cloudbench` imports
no back end and not even numpy):

- `load_scene(name_or_path, overrides)` -> Scene
- `render(scene, method, **params)` -> `Render` (radiance, transmittance, timings, stats, memory, params;
  `Render.save(folder)` writes what `cloudbench render` writes)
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

_API = ("ExperimentInfo", "MethodInfo", "Render", "SceneInfo", "compare", "experiments", "load_scene", "methods",
        "render", "run", "scenes", "sweep")
__all__ = ["CloudbenchError", "__version__", *_API]

if TYPE_CHECKING:
    from cloudbench.api import (  # noqa: F401
        ExperimentInfo,
        MethodInfo,
        Render,
        SceneInfo,
        compare,
        experiments,
        load_scene,
        methods,
        render,
        run,
        scenes,
        sweep,
    )


class _Package(types.ModuleType):
    """`cloudbench.methods`, `.scenes`, `.experiments` and `.sweep` name both a module (the built-in plug-in
    packages, the sweep runner) and an API function. Importing a submodule sets the parent's attribute to it;
    these properties keep the attribute the function (`cb.methods()`), while `import cloudbench.methods` and
    `from cloudbench.methods.svs import SVS` still find the module through sys.modules."""

    def _listing(name):
        def get(self):
            from cloudbench import api

            return getattr(api, name)

        def keep(self, module):  # the import system's setattr(parent, name, submodule)
            self.__dict__[f"_{name}_package"] = module

        return property(get, keep)

    methods = _listing("methods")
    scenes = _listing("scenes")
    experiments = _listing("experiments")
    sweep = _listing("sweep")


sys.modules[__name__].__class__ = _Package


def __getattr__(name: str):
    if name in _API:
        from cloudbench import api

        return getattr(api, name)
    raise AttributeError(f"module 'cloudbench' has no attribute {name!r}")


def __dir__():
    return sorted([*globals(), *_API])
