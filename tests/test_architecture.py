"""The harness's contracts: a missing back end fails a run instead of hiding in its rows; only a refusal a
method declares is a refused row, and it counts as not applicable, never as a pass; every registered
method meets the interface."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from cloudbench import experiment, plugins, refcache
from cloudbench.check import run_check
from cloudbench.cli import main
from cloudbench.errors import EnvironmentError_, Refused
from cloudbench.experiments import stability
from cloudbench.method import KINDS, Method, Refusal, render
from cloudbench.plugins import get_method, method_names
from cloudbench.report import refusal_problems as report_problems
from cloudbench.runner import Cell, run_cells
from cloudbench.scene import load_scene

from .conftest import make_scene

RES = "camera.resolution=[24,24]"
INSIDE = ("camera.position=[0.75,-0.8,0.3]", "camera.look_at=[0.0,0.0,0.0]")  # inside cumulus's box


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    monkeypatch.setattr(refcache, "CACHE_DIR", tmp_path / "cache")
    return tmp_path / "cache"


# ---------------------------------------------------------------------------- nothing ran: the run fails


@pytest.mark.parametrize("argv", [["run", "stability", "--quick"], ["run", "fig4", "--quick"],
                                  ["run", "frame_cost", "--quick"], ["check"]])
def test_without_gl_runs_and_the_gate_fail_naming_it(tmp_path, argv):
    """EGL made unavailable: every command that would render a slice method exits non-zero, says why, and
    leaves no report behind (the runs before this design reported 99 of 99 passing), and no table but one of
    the rows it scored before the failure (before, a run that failed at its first cell left an empty table)."""
    from cloudbench.scene.volumes import cache_folder

    out = tmp_path / "out"
    env = {**os.environ, "__EGL_VENDOR_LIBRARY_DIRS": "/nonexistent", "CLOUDBENCH_CACHE": str(tmp_path / "cache")}
    # the references' cache is the run's own, the droplets' Mie tables this test process's (keyed by content,
    # published atomically): stability's 12.5 um table took 35 of this run's 38 s, computed again in every fresh cache
    cache_folder("mie").mkdir(parents=True, exist_ok=True)
    (tmp_path / "cache").mkdir()
    (tmp_path / "cache" / "mie").symlink_to(cache_folder("mie"), target_is_directory=True)
    full = [*argv, "-o", str(out)] if argv[0] == "run" else argv
    done = subprocess.run([sys.executable, "-m", "cloudbench.cli", *full], capture_output=True, text=True,
                          timeout=300, env=env, cwd=tmp_path)
    assert done.returncode != 0, done.stdout[-2000:]
    assert "no GL context" in done.stderr, done.stderr[-2000:]
    assert not (out / "report.md").exists()
    if out.exists() and (out / "table.parquet").exists():
        table = pd.read_parquet(out / "table.parquet")
        assert len(table) > 0 and "refused" not in set(table["status"]), table


def test_only_an_old_llvm_is_refused_by_name_not_a_crash(monkeypatch):
    """Debian 12 without libllvm19: Dr.Jit would load LLVM 15 and abort the process at its first kernel."""
    from cloudbench import env
    from cloudbench.errors import EnvironmentError_

    monkeypatch.setenv("DRJIT_LIBLLVM_PATH", "")  # empty is unset to configure_llvm; restored afterwards
    monkeypatch.setattr(env, "_LLVM_CANDIDATES", ())
    monkeypatch.setattr(env, "_system_llvm_libraries",
                        lambda: ["/usr/lib/llvm-14/lib/libLLVM-14.so", "/usr/lib/x86_64-linux-gnu/libLLVM-15.so.1"])
    with pytest.raises(EnvironmentError_, match=r"only LLVM 14, 15.*libllvm19"):
        env.configure_llvm()
    assert os.environ["DRJIT_LIBLLVM_PATH"] == ""
    monkeypatch.setattr(env, "_system_llvm_libraries", lambda: ["/usr/lib/x86_64-linux-gnu/libLLVM-15.so",
                                                                "/usr/lib/x86_64-linux-gnu/libLLVM-17.so"])
    monkeypatch.setattr(env.os.path, "exists", lambda p: True)
    assert env.configure_llvm() == "/usr/lib/x86_64-linux-gnu/libLLVM-17.so"


def test_without_llvm_a_run_fails_naming_it(tmp_path):
    env = {**os.environ, "DRJIT_LIBLLVM_PATH": "/nonexistent/libLLVM.so", "CLOUDBENCH_CACHE": str(tmp_path / "c"),
           "CUDA_VISIBLE_DEVICES": ""}  # on a GPU machine CUDA would stand in for the missing LLVM
    done = subprocess.run([sys.executable, "-m", "cloudbench.cli", "run", "interval", "--quick", "-o",
                           str(tmp_path / "out")], capture_output=True, text=True, timeout=300, env=env, cwd=tmp_path)
    assert done.returncode != 0 and "neither an LLVM nor a CUDA backend" in done.stderr, done.stderr[-2000:]
    assert not (tmp_path / "out" / "report.md").exists()


def test_an_error_after_the_refusal_check_is_not_a_row(tmp_path, cache, monkeypatch):
    from cloudbench.methods.svs import SVS

    def broken(self):
        raise EnvironmentError_("planted: the GL driver went away")

    monkeypatch.setattr(SVS, "setup", broken)
    cells = [Cell.make("homogeneous_box", "reference", {}, (RES,)), Cell.make("homogeneous_box", "svs", {}, (RES,))]
    with pytest.raises(EnvironmentError_, match="planted"):
        run_cells(cells, tmp_path / "exp", warmup=0, frames=1, progress=False)
    table = pd.read_parquet(tmp_path / "exp" / "table.parquet")  # the row before the failure stays
    assert list(table["method"]) == ["reference"] and list(table["status"]) == ["ok"]


def test_an_undeclared_refusal_is_an_error():
    class Sloppy(Method):
        name, summary = "sloppy", "refuses for a reason it never declared"

        def refuse(self):
            return Refusal("mood", "not today")

    with pytest.raises(RuntimeError, match="undeclared reason 'mood'"):
        render(Sloppy, make_scene())


# ---------------------------------------------------------------------------- declared refusals: not applicable


def _inside_cells(expected: str):
    labels = {"case": "camera inside the box", "default_config": True, "samples_factor": 1}
    return [Cell.make("cumulus", m, {"spp": 4} if m == "mitsuba" else {}, (RES, *INSIDE),
                      {**labels, "expected_refusal": expected if m == "mitsuba" else ""})
            for m in ("mitsuba", "svs")]


def test_declared_refusal_counts_as_not_applicable_not_as_a_pass(tmp_path, cache):
    table = run_cells(_inside_cells("camera_in_medium"), tmp_path / "exp", warmup=0, frames=1, progress=False)
    mitsuba = table[table["method"] == "mitsuba"].iloc[0]
    assert mitsuba["status"] == "refused" and mitsuba["refusal"] == "camera_in_medium"
    assert "inside the volume box" in mitsuba["refusal_reason"]
    judged = stability.judge(table).set_index("method")
    assert judged.loc["mitsuba", "not_applicable"] and not judged.loc["mitsuba", "passes"]
    assert judged.loc["svs", "passes"] and not judged.loc["svs", "not_applicable"]
    assert stability.verdict(table) == []
    lines = "\n".join(stability.report(table, tmp_path / "exp", quick=True))
    assert "1 of 1 pass, 1 not applicable" in lines


def test_refusal_the_case_does_not_expect_fails_the_suite(tmp_path, cache):
    table = run_cells(_inside_cells(""), tmp_path / "exp", warmup=0, frames=1, progress=False)
    (problem,) = stability.verdict(table)
    assert "mitsuba on 'camera inside the box': status refused (mitsuba camera_in_medium" in problem
    assert problem.endswith("but the case expects a render")


def test_a_run_where_every_row_is_refused_reports_it(tmp_path, cache):
    cells = [Cell.make("cumulus", "mitsuba", {"spp": 4}, (RES, *INSIDE), {"case": "inside", "default_config": True,
                                                                           "samples_factor": 1})]
    table = run_cells(cells, tmp_path / "exp", warmup=0, frames=1, progress=False)
    exp = plugins.get_experiment("fig4")
    report = experiment.write_report(exp, "fig4", table, tmp_path / "exp", quick=True).read_text()
    assert "1 rows, none ok" in report and "camera_in_medium" in report
    assert stability.verdict(table) == ["nothing rendered: all 1 rows are refused"]
    assert report_problems(table) == ["nothing rendered: none of the 1 rows is ok"]


def test_the_gate_fails_a_refused_case(tmp_path):
    path = tmp_path / "thresholds.toml"
    path.write_text('[[check]]\nname = "inside"\nscene = "cumulus"\nmethod = "mitsuba"\nparams = { spp = 4 }\n'
                    f'overrides = ["{RES}", "{INSIDE[0]}"]\nmetric = "rel_l2"\nmax = 1.0  # measured: refused\n')
    assert list(run_check(path, verbose=False)["result"]) == ["REFUSED"]
    assert main(["check", "--thresholds", str(path)]) == 1


def test_render_command_reports_a_refusal_as_an_error(tmp_path, capsys):
    argv = ["render", "cumulus", "-m", "mitsuba", "-s", RES, *[a for o in INSIDE for a in ("-s", o)],
            "-o", str(tmp_path / "r")]
    assert main(argv) == 2
    assert "method mitsuba refuses" in capsys.readouterr().err
    assert not (tmp_path / "r").exists() or not any((tmp_path / "r").iterdir())


# ---------------------------------------------------------------------------- every registered method


def _conformance_params(name: str) -> dict:
    return {"spp": 4} if name == "mitsuba" else {}  # a path tracer at its default 64 spp is slow for a test


@pytest.mark.parametrize("name", method_names())
def test_every_method_meets_the_interface(name):
    """Every registered method, plug-ins from other installed distributions too (tests/test_plugins.py runs
    the same checks on examples/plugin-method where it is not installed)."""
    check_interface(get_method(name))


def check_interface(cls):
    name = cls.name
    assert cls.summary and cls.kind in KINDS and cls.kind != "other"
    assert all(isinstance(k, str) and v for k, v in cls.refusals.items())
    scene = load_scene("homogeneous_box", ["camera.resolution=[12,8]"])
    r = render(cls, scene, _conformance_params(name), warmup=0, frames=1)
    assert r.radiance.shape == (8, 12, 3) and r.radiance.dtype == np.float32
    assert r.transmittance.shape == (8, 12) and r.transmittance.dtype == np.float32
    assert np.isfinite(r.radiance).all() and r.radiance.min() >= 0 and r.radiance.max() > 0
    assert 0 <= r.transmittance.min() < 1 and r.transmittance.max() <= 1
    for key in ("setup_ms", "frame_ms", "frame_ms_spread", "frames", "warmup_frames", "frame_ms_all"):
        assert key in r.timings, key
    assert r.stats["passes"] and r.stats["renderer"]
    assert r.stats["memory_bytes"] == sum(r.stats["memory"].values()) > 0  # every method declares its memory
    assert r.params == cls.resolve_params(_conformance_params(name))
    assert isinstance(cls.label(r.params), str)


@pytest.mark.parametrize("name", method_names())
def test_every_method_leaves_out_the_shadow_without_a_sun(name):
    check_no_sun(get_method(name))


def check_no_sun(cls):
    name = cls.name
    scene = make_scene(sun=None, resolution=(12, 8))
    r = render(cls, scene, _conformance_params(name), warmup=0, frames=1)
    assert np.count_nonzero(r.radiance) == 0
    assert not any("shadow" in k for k in r.stats["memory"]) and not any("shadow" in p for p in r.stats["passes"])
    assert r.transmittance.min() < 0.5  # the volume is there and still attenuates


def test_refusals_are_declared_for_what_mitsuba_refuses():
    cls = get_method("mitsuba")
    assert set(cls.refusals) == {"stiff_majorant", "camera_in_medium"}
    inside = cls(load_scene("cumulus", [RES, *INSIDE]))
    stiff = cls(load_scene("cumulus", [RES, "medium.extinction=3e5"]))
    assert inside.refuse().reason == "camera_in_medium" and stiff.refuse().reason == "stiff_majorant"
    assert cls(load_scene("cumulus", [RES])).refuse() is None
    with pytest.raises(Refused):
        render(cls, load_scene("cumulus", [RES, *INSIDE]))


def test_registry_kinds_select_the_methods_experiments_expect():
    """Experiments and tests take their method lists from the registry by kind: a wrong or missing `kind`
    must not quietly empty them."""
    assert method_names("slice") == ["svs", "half_angle", "behrens_ratering"]
    assert method_names("reference") == ["reference"] and method_names("path_tracer") == ["mitsuba"]


def test_the_import_contract_covers_every_framework_module():
    import tomllib
    from pathlib import Path

    import cloudbench

    root = Path(cloudbench.__file__).parent
    modules = {f"cloudbench.{p.stem}" for p in root.glob("*.py") if p.stem not in ("__init__", "__main__")}
    modules |= {f"cloudbench.{p.name}" for p in root.iterdir() if (p / "__init__.py").exists()
                and p.name not in ("methods", "scenes", "experiments")}  # an installed copy holds the plug-ins
    doc = tomllib.loads((root.parent / "pyproject.toml").read_text())
    (forbidden,) = [c for c in doc["tool"]["importlinter"]["contracts"] if c["type"] == "forbidden"]
    assert set(forbidden["source_modules"]) == modules
    assert set(forbidden["forbidden_modules"]) == {"cloudbench.methods", "cloudbench.scenes", "cloudbench.experiments"}


# ---------------------------------------------------------------------------- the framework names no method


def _framework_files():
    from pathlib import Path

    import cloudbench

    root = Path(cloudbench.__file__).parent
    return sorted([*root.glob("*.py"), *(root / "scene").glob("*.py")])


def _code_words(path) -> list[tuple[int, str]]:
    """(line, text) of every identifier and string literal that is code, not a docstring or a comment."""
    import io
    import tokenize

    out, previous = [], tokenize.NEWLINE
    for tok in tokenize.generate_tokens(io.StringIO(path.read_text()).readline):
        if tok.type == tokenize.NAME or (tok.type == tokenize.STRING and previous not in
                                         (tokenize.NEWLINE, tokenize.NL, tokenize.INDENT, tokenize.DEDENT)):
            out.append((tok.start[0], tok.string))
        if tok.type not in (tokenize.COMMENT, tokenize.NL):
            previous = tok.type
    return out


def test_the_framework_knows_no_method_by_name():
    """cloudbench/ (and cloudbench/scene/) holds the protocol; every method's own columns, caches, problems and
    parameters are the method's (issue 35, item 6). Nowhere, comments included, a diffusion solve or a shadow
    volume; in code (identifiers and string literals, docstrings aside) no registered method's name and no light
    model's. Allowed, and why: `reference`, the default reference every error is measured against
    (plugins.DEFAULT_REFERENCE), and `mitsuba`, also the name of a library and of its `.vol` grid format, which
    the framework reads, versions and configures (provenance, env, scene.volumes) without the method."""
    import re

    from cloudbench.plugins import DEFAULT_REFERENCE

    everywhere = re.compile(r"diffusion|shadow_volume", re.IGNORECASE)
    names = [n for n in method_names(builtin=True) if n not in (DEFAULT_REFERENCE, "mitsuba")]
    assert {"svs", "half_angle", "behrens_ratering", "raymarch"} <= set(names)
    in_code = re.compile(r"\b(" + "|".join(names) + r")\b|octave|kniss", re.IGNORECASE)
    found = []
    for path in _framework_files():
        for i, line in enumerate(path.read_text().splitlines(), 1):
            if everywhere.search(line):
                found.append(f"{path.name}:{i}: {line.strip()}")
        found += [f"{path.name}:{i}: {text}" for i, text in _code_words(path) if in_code.search(text)]
    assert not found, "\n".join(found)
