"""Caches keyed by content: a reference renders again after an edit to its code (a comment is enough), a fit
is found again after an edit to what it renders, a dirty tree's identity is its changes; and listing the
multiple-scattering cells runs no calibration."""

from __future__ import annotations

import contextlib
import os
import pickle
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from cloudbench import plugins, provenance, refcache
from cloudbench.refcache import reference_for
from cloudbench.scene import load_scene

from .conftest import cache_entries

TINY = ["camera.resolution=[6,6]"]
CHEAP = {"error_estimate": False}  # the finest image alone: these tests are about keys, not the estimate


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    """A cache of the test's own: these tests count its entries and plant edits, never in the shared cache."""
    folder = tmp_path / "cache"
    monkeypatch.setattr(refcache, "CACHE_DIR", folder)
    return folder


def edited_copy(module, folder: Path, monkeypatch) -> Path:
    """An edit to `module` that changes nothing it computes (a comment), made on a copy the module is pointed
    at (its __file__), so the checkout others work in is never touched."""
    source = Path(module.__file__)
    folder.mkdir(parents=True, exist_ok=True)
    copy = folder / source.name
    copy.write_text(source.read_text() + "\n# an edit that changes no computation\n")
    monkeypatch.setattr(module, "__file__", str(copy))
    return copy


def counting_reference_hook(monkeypatch) -> list:
    """Every call of the quadrature's `reference` hook (a render of a reference), recorded."""
    cls = plugins.get_method("reference")
    hook = cls.reference.__func__
    calls = []

    def counted(c, scene, params):
        calls.append(1)
        return hook(c, scene, params)

    monkeypatch.setattr(cls, "reference", classmethod(counted))
    return calls


def test_an_edit_to_the_reference_renders_its_references_again(cache, tmp_path, monkeypatch):
    """Before, the key was a hand-bumped REFERENCE_CODE_VERSION: an edit to methods/reference.py without the
    bump scored new rows against images the old code made. Now the key holds the code it runs, by content."""
    import cloudbench.methods.geometry
    import cloudbench.methods.reference
    import cloudbench.methods.svs
    import cloudbench.scene.model

    scene = load_scene("homogeneous_box", TINY)
    calls = counting_reference_hook(monkeypatch)
    first = reference_for(scene, "reference", CHEAP)
    reference_for(scene, "reference", CHEAP)
    assert len(calls) == 1, "a cached reference is not rendered again"
    edited_copy(cloudbench.methods.reference, tmp_path / "a", monkeypatch)
    again = reference_for(scene, "reference", CHEAP)
    assert len(calls) == 2, "an edit to methods/reference.py (a comment) must render the reference again"
    assert len(cache_entries(cache)) == 2 and np.array_equal(again.radiance, first.radiance)
    # a module the quadrature does not run is not its code: no render
    edited_copy(cloudbench.methods.svs, tmp_path / "b", monkeypatch)
    reference_for(scene, "reference", CHEAP)
    assert len(calls) == 2
    # the modules it runs through are: one it imports (methods/geometry.py) and the scene model
    for i, module in enumerate((cloudbench.methods.geometry, cloudbench.scene.model)):
        edited_copy(module, tmp_path / f"c{i}", monkeypatch)
        reference_for(scene, "reference", CHEAP)
        assert len(calls) == 3 + i, module.__name__


def test_reference_parameters_are_keyed_resolved(cache, monkeypatch):
    """A parameter left at its default and the default named are one entry; another value is another."""
    scene = load_scene("homogeneous_box", TINY)
    calls = counting_reference_hook(monkeypatch)
    reference_for(scene, "reference", CHEAP)
    reference_for(scene, "reference", {**CHEAP, "step": 0.0, "pixel_samples": 1})
    assert len(calls) == 1
    reference_for(scene, "reference", {**CHEAP, "pixel_samples": 2})
    assert len(calls) == 2 and len(cache_entries(cache)) == 2


def fake_fit_renders(monkeypatch) -> list:
    """The fit without GL or Mitsuba: each render an image that depends on its parameters (so the search has
    something to choose), the reference a constant; sessions do nothing. The code hashed is untouched (these
    replace attributes, not files). Returns the list of rendered parameter sets."""
    import cloudbench.method

    rendered = []

    def render(cls, scene, params=None, **kw):
        params = dict(params or {})
        rendered.append(params)
        level = 0.1 + 0.01 * params.get("octaves", 0) + 0.1 * params.get("octave_extinction", 0.0) \
            + 0.05 * params.get("indirect_spread", 0.0) + 0.02 * params.get("octave_spread", 0.0)
        shape = (scene.camera.height, scene.camera.width)
        return SimpleNamespace(radiance=np.full((*shape, 3), level, np.float32))

    def reference(scene, method=plugins.DEFAULT_REFERENCE, params=None, use_cache=True):
        return SimpleNamespace(radiance=np.full((scene.camera.height, scene.camera.width, 3), 0.3, np.float32))

    monkeypatch.setattr(cloudbench.method, "render", render)
    monkeypatch.setattr(refcache, "reference_for", reference)
    for name in ("svs", "mitsuba"):
        monkeypatch.setattr(plugins.get_method(name), "session", classmethod(lambda cls: contextlib.nullcontext()))
    return rendered


def test_a_fit_is_found_again_after_an_edit_to_what_it_renders_and_only_then(cache, tmp_path, monkeypatch):
    """Before, a fit was keyed by a hand-bumped FIT_VERSION and the commit: an uncommitted edit to a shader kept
    the key (a dirty tree was `<sha>-dirty` whatever the edit), and every new commit refitted. Now: by content."""
    import cloudbench.methods.gl
    import cloudbench.methods.mitsuba_volpath
    import cloudbench.methods.reference
    from cloudbench.experiments import multiple_scattering as ms

    rendered = fake_fit_renders(monkeypatch)
    fit = ms.calibrate("iso", True)
    n = len(rendered)
    assert n > 10 and set(fit) >= {"single", "octaves", "kniss", "octaves_spread"}
    assert ms.calibrate("iso", True) == fit and len(rendered) == n, "a cached fit is not searched again"
    # the quadrature is not what the fit renders nor what it is scored against (Mitsuba is): no refit
    edited_copy(cloudbench.methods.reference, tmp_path / "a", monkeypatch)
    ms.calibrate("iso", True)
    assert len(rendered) == n
    # a shader the fit's method compiles: a comment at the end of common.glsl
    shaders = tmp_path / "shaders"
    shutil.copytree(cloudbench.methods.gl.SHADER_DIR, shaders)
    with open(shaders / "common.glsl", "a") as f:
        f.write("\n// an edit\n")
    monkeypatch.setattr(cloudbench.methods.gl, "SHADER_DIR", shaders)
    ms.calibrate("iso", True)
    assert len(rendered) == 2 * n, "an edited shader must refit"
    # the reference it is scored against
    edited_copy(cloudbench.methods.mitsuba_volpath, tmp_path / "b", monkeypatch)
    ms.calibrate("iso", True)
    assert len(rendered) == 3 * n, "an edited reference must refit"
    # the fit's own code
    edited_copy(ms, tmp_path / "c", monkeypatch)
    ms.calibrate("iso", True)
    assert len(rendered) == 4 * n, "an edited fit must refit"
    assert len(list(cache.glob("fit-*.json"))) == 4


CANNED = {"single": {"params": {}, "rel_l2": 0.5},
          "octaves": {"params": {"scattering": "octaves", "octaves": 3, "octave_scattering": 0.41,
                                 "octave_extinction": 0.5, "octave_phase": 0.5}, "rel_l2": 0.2},
          "octaves_spread": {"params": {"scattering": "octaves", "octaves": 4, "octave_scattering": 0.3,
                                        "octave_extinction": 0.9, "octave_phase": 0.5, "octave_spread": 4.0},
                             "rel_l2": 0.1},
          "kniss": {"params": {"scattering": "kniss", "indirect_scattering": 0.7, "indirect_spread": 1.0,
                               **{f"indirect_extinction_{c}": 0.1 for c in "rgb"}}, "rel_l2": 0.15}}


def test_listing_the_multiple_scattering_cells_runs_no_calibration(monkeypatch):
    """Before, `cells()` ran both calibrations (minutes of renders, or a cache read) just to list the cells.
    Now the fitted cells carry their setting and find their fit when their parameters are asked for (the runner
    keys the cells before a run), and then are the cells `cells()` used to give: same parameters, labels and
    keys as a plain Cell with the fitted parameters."""
    from cloudbench.experiments import multiple_scattering as ms
    from cloudbench.runner import Cell

    monkeypatch.setattr(ms, "_FITS", {})
    calls = []

    def no_calibration(phase, quick):
        raise AssertionError(f"calibrate({phase!r}, {quick}) while listing cells")

    monkeypatch.setattr(ms, "calibrate", no_calibration)
    cells = ms.cells(True)
    fitted = [c for c in cells if dict(c.labels)["fitted_on"]]
    # 4 settings (quick: A and B, each iso and hg) x (svs, half_angle: 7 approximations, 3 of them fitted, and svs
    # the diffusion solve by the sweeps besides; behrens_ratering, raymarch: single and diffusion in the quick run)
    assert len(cells) == 76 and len(fitted) == 24 and all(isinstance(c, ms.FittedCell) for c in fitted)
    assert {dict(c.labels)["approximation"] for c in cells} >= {"octaves (fitted)", "kniss (fitted)"}

    monkeypatch.setattr(ms, "calibrate", lambda phase, quick: calls.append(phase) or CANNED)
    svs = plugins.get_method("svs")
    for cell in cells:
        labels = dict(cell.labels)
        expected = dict(ms.approximations(cell.method, CANNED, True))[labels["approximation"]]
        got = dict(cell.params)
        assert {k: got[k] for k in expected} == expected, (labels, got)
        plain = Cell.make(cell.scene, cell.method, got, cell.overrides, labels, reference=ms.reference(True),
                          supersample=ms.SUPERSAMPLE)
        assert plain.key("h") == cell.key("h") and plain.params == cell.params
        if labels["approximation"] == "kniss (fitted)" and labels["setting"] == "A-iso" and cell.method == "svs":
            assert got == {**CANNED["kniss"]["params"], **svs.sampling(200)}
    assert sorted(calls) == ["hg", "iso"], "each phase's fit is found once"
    # a resolved cell travels (to Dask workers) with its parameters, not its recipe
    assert pickle.loads(pickle.dumps(fitted[0])).key("h") == fitted[0].key("h")


# ---------------------------------------------------------------------------- a dirty tree's identity


@pytest.fixture()
def repo(tmp_path, monkeypatch):
    """A git repository standing in for the checkout (provenance.ROOT), with code, results/ and an ignored
    folder; commit() is computed afresh for each call and again for the real checkout afterwards."""
    root = tmp_path / "repo"
    (root / "methods").mkdir(parents=True)
    (root / "results").mkdir()
    (root / "methods" / "a.py").write_text("x = 1\n")
    (root / "results" / "table.csv").write_text("a\n")
    (root / ".gitignore").write_text("ignored/\n")

    def git(*args):
        subprocess.run(["git", "-C", str(root), *args], check=True, capture_output=True)

    git("init", "-q")
    git("add", "-A")
    git("-c", "user.email=t@t", "-c", "user.name=t", "commit", "-qm", "x")
    monkeypatch.setattr(provenance, "ROOT", root.resolve())
    yield root
    provenance.commit.cache_clear()


def identity() -> str:
    provenance.commit.cache_clear()
    return provenance.commit()


def test_two_different_uncommitted_edits_are_two_identities(repo):
    """Before, both were `<sha>-dirty`: a table resumed or a fit cached under one edit passed for the other's."""
    clean = identity()
    assert clean and "-dirty" not in clean and not clean.startswith("installed-")
    code = repo / "methods" / "a.py"
    code.write_text("x = 2\n")
    first = identity()
    code.write_text("x = 3\n")
    second = identity()
    assert first.startswith(clean + "-dirty") and second.startswith(clean + "-dirty") and first != second
    code.write_text("x = 2\n")
    assert identity() == first, "the same changes are the same identity"
    code.write_text("x = 1\n")
    assert identity() == clean
    # output under results/ is not code; an ignored file is not either
    (repo / "results" / "table.csv").write_text("b\n")
    (repo / "ignored").mkdir()
    (repo / "ignored" / "x.py").write_text("y = 1\n")
    assert identity() == clean
    # an untracked new module (a plug-in the registry could name) is, by its content
    new = repo / "methods" / "new.py"
    new.write_text("y = 1\n")
    one = identity()
    new.write_text("y = 2\n")
    assert one.startswith(clean + "-dirty") and identity() not in (one, clean)
    new.unlink()
    # a render written into the checkout (-o out/...) is output: it must not change the identity a resumed
    # table is matched against (found in review: every run inside the checkout re-rendered its rows)
    (repo / "out").mkdir()
    (repo / "out" / "render.json").write_text("{}\n")
    assert identity() == clean


# ---------------------------------------------------------------------------- the tests' cache


def test_tests_use_the_shared_cache_when_one_is_named():
    """CI names one cache (CLOUDBENCH_CACHE) for every stage and the tests: the references the quick runs
    rendered are not rendered again here. Without it, a session folder of the tests' own, never the checkout's
    results/cache."""
    shared = os.environ.get("CLOUDBENCH_CACHE")
    if shared:
        assert refcache.cache_dir() == Path(shared)
    else:
        assert Path.cwd() / "results" not in refcache.cache_dir().parents
        assert refcache.cache_dir() != Path.cwd() / "results" / "cache"


def test_the_tests_cache_is_the_named_one_in_a_session_of_its_own(tmp_path):
    """The same, seen from a pytest session started with CLOUDBENCH_CACHE set (the way CI runs the tests)."""
    shared = tmp_path / "shared"
    code = "from cloudbench import refcache\n\ndef test_cache():\n    print('CACHE', refcache.cache_dir())\n"
    (tmp_path / "test_probe.py").write_text(code)
    shutil.copy(Path(__file__).with_name("conftest.py"), tmp_path / "conftest.py")
    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider", str(tmp_path)],
                          capture_output=True, text=True, cwd=tmp_path, timeout=300,
                          env={**os.environ, "CLOUDBENCH_CACHE": str(shared)})
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert f"CACHE {shared}" in done.stdout, done.stdout[-2000:]


def test_processes_sharing_the_cache_render_a_reference_once(cache, monkeypatch):
    """Two renders of one missing reference at once (the test suite's workers, Dask workers on one host, CI
    stages): before, both rendered it; now the second waits for the first's entry. Threads stand in for the
    processes: an flock taken through two open() calls excludes within one process too."""
    import threading
    import time

    calls = counting_reference_hook(monkeypatch)
    hook = plugins.get_method("reference").reference.__func__

    def slow(c, scene, params):  # long enough that the second caller arrives while the first renders
        time.sleep(0.5)
        return hook(c, scene, params)

    monkeypatch.setattr(plugins.get_method("reference"), "reference", classmethod(slow))
    scene = load_scene("homogeneous_box", TINY)
    images = []
    threads = [threading.Thread(target=lambda: images.append(reference_for(scene, "reference", CHEAP)))
               for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(images) == 2 and np.array_equal(images[0].radiance, images[1].radiance)
    assert len(calls) == 1, f"rendered {len(calls)} times"
    assert len(cache_entries(cache)) == 1
