"""Findings of the code audit (issue 19) that belong to no other module's tests: a path tracer's
transmittance scored as it computed it, and no test module that skips on a missing declared dependency."""

from __future__ import annotations

import ast
import importlib.metadata
import re
import sys
import tomllib
from pathlib import Path

import numpy as np

from cloudbench import metrics, runner
from cloudbench.methods.mitsuba_volpath import MitsubaVolpath
from cloudbench.scene import load_scene

ROOT = Path(__file__).resolve().parent.parent


class _Film:
    """Stands in for Mitsuba: `render` returns a fixed RGBA film whose alpha leaves [0, 1] on both sides."""

    __version__ = "fake"

    def __init__(self, alpha):
        self.alpha = np.asarray(alpha, np.float32)

    def render(self, scene, spp, seed):
        rgba = np.zeros((*self.alpha.shape, 4), np.float32)
        rgba[..., :3], rgba[..., 3] = 0.1, self.alpha
        return rgba


def _same(a, b) -> bool:
    return a == b or (a != a and b != b)  # NaN where both are NaN


def test_mitsuba_transmittance_is_scored_unclipped(monkeypatch):
    """T = 1 - alpha reaches the row as computed: an alpha of 1.25 or -0.5 (a film or filter bug) gives T of
    -0.25 and 1.5, and the row's metrics are those of these values, which differ from those of the clipped
    0 and 1 that the row had before (whatever the metrics make of out-of-range values)."""
    film = _Film([[1.25, -0.5], [0.3, 1.0]])

    def setup(self):  # the film instead of a Mitsuba scene: nothing is path traced
        self.mi, self.variant, self.mi_scene = film, "fake", None

    monkeypatch.setattr(MitsubaVolpath, "setup", setup)
    overrides = ("camera.resolution=[2,2]",)
    row, result, ref = runner.evaluate(runner.Cell.make("homogeneous_box", "mitsuba", {"spp": 4}, overrides))
    expected = 1.0 - film.alpha
    assert np.array_equal(result.transmittance, expected)  # bit for bit: no clip, no other conversion
    scene = load_scene("homogeneous_box", list(overrides))
    scored, clipped = (metrics.compare(scene, result.radiance, t, ref.radiance, ref.transmittance)
                       for t in (expected, np.clip(expected, 0.0, 1.0)))
    assert all(_same(row[k], v) for k, v in scored.items())
    assert any(not _same(scored[k], clipped[k]) for k in scored)  # the row can tell the two apart


def _declared_distributions() -> set[str]:
    """The distributions pyproject's [project] dependencies install, an extra's requirements included
    (`dask[distributed]` declares `distributed` too), with normalised names."""
    def norm(name):
        return re.sub(r"[-_.]+", "-", name).lower()

    names = set()
    for spec in tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]:
        name, extras = re.match(r"\s*([A-Za-z0-9_.-]+)\s*(?:\[([^\]]*)\])?", spec).groups()
        names.add(norm(name))
        for extra in filter(None, (e.strip() for e in (extras or "").split(","))):
            for req in importlib.metadata.requires(name) or ():
                if re.search(rf"extra\s*==\s*['\"]{re.escape(extra)}['\"]", req):
                    names.add(norm(re.match(r"\s*([A-Za-z0-9_.-]+)", req).group(1)))
    return names


def test_no_test_module_skips_on_a_missing_declared_dependency():
    """A declared dependency that does not import is a broken install: the tests that need it fail, they are
    not skipped (tests/test_dask.py did `pytest.importorskip("distributed")`, and passed with no Dask)."""
    declared = _declared_distributions()
    assert {"dask", "distributed", "mitsuba", "numpy"} <= declared  # the parse above read pyproject
    provides = importlib.metadata.packages_distributions()  # import name -> distributions
    found = []
    for path in sorted((ROOT / "tests").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                    and node.func.attr == "importorskip" and node.args and isinstance(node.args[0], ast.Constant)):
                module = node.args[0].value.split(".")[0]
                dists = {re.sub(r"[-_.]+", "-", d).lower() for d in provides.get(module, [module])}
                if dists & declared:
                    found.append(f"{path.name}:{node.lineno} importorskip({node.args[0].value!r})")
    assert not found, f"skips on a declared dependency: {found}"


def test_the_package_imports_only_what_pyproject_declares():
    """Every module the package's code imports (cloudbench/, methods/, scenes/, experiments/; at any depth, in any
    function) is the standard library's, the package's own, or provided by a distribution [project] dependencies
    installs: CI's non-editable install (.ci/installed-package) takes its dependencies from the test environment,
    which has the test extras too, so a missing declaration would not show there."""
    declared = _declared_distributions()
    provides = importlib.metadata.packages_distributions()
    # run by Debian's /usr/bin/python3, which setup.sh gives python3-openvdb (PyPI has no current wheel)
    system_python = {"cloudbench/scene/vdb_tool.py"}
    found = []
    folders = [ROOT / f for f in ("cloudbench", "methods", "scenes", "experiments")]
    for path in sorted(p for folder in folders for p in folder.rglob("*.py")):
        if path.resolve() in {(ROOT / p).resolve() for p in system_python}:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                modules = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                modules = [node.module]
            else:
                continue
            for module in (m.split(".")[0] for m in modules):
                if module in sys.stdlib_module_names or module == "cloudbench" or module == "__future__":
                    continue
                # a bare extension module (OpenEXR's) is in no package list: its distribution has its name
                dists = {re.sub(r"[-_.]+", "-", d).lower() for d in provides.get(module, [module])}
                if not dists & declared:
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {module} (from {sorted(dists)})")
    assert not found, "imports no [project] dependency provides: " + "; ".join(found)
