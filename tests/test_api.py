"""The Python API (cloudbench.api, re-exported lazily by `cloudbench`): it returns what the CLI writes, validates
as the CLI does with the CLI's messages, and importing it loads no back end."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest

import cloudbench as cb
from cloudbench import plugins
from cloudbench.cli import main
from cloudbench.errors import CloudbenchError, ParameterError, SceneError

SMALL = ["camera.resolution=[12,8]"]


def test_importing_cloudbench_loads_no_back_end():
    code = ("import sys, cloudbench as cb; cb.load_scene; import cloudbench.api; "
            "print(sorted(m for m in ('moderngl', 'mitsuba', 'drjit') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and done.stdout.strip() == "[]", done.stderr
    bare = subprocess.run([sys.executable, "-c", "import sys, cloudbench; print('numpy' in sys.modules)"],
                          capture_output=True, text=True, timeout=120)
    assert bare.stdout.strip() == "False"  # `import cloudbench` alone: not even numpy


def test_the_readme_one_liner():
    code = ("import sys, cloudbench as cb; r = cb.render(cb.load_scene('cumulus', ['camera.resolution=[32,32]']), "
            "'svs', slices=64); print(r.radiance.shape, r.timings['frame_ms'] > 0, "
            "any(m in sys.modules for m in ('mitsuba', 'drjit')))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "(32, 32, 3) True False"


@pytest.mark.parametrize("call, argv", [
    (lambda: cb.render(cb.load_scene("homogeneous_box", SMALL), "svs", bogus=1),
     ["render", "homogeneous_box", "-m", "svs", "-p", "bogus=1"]),
    (lambda: cb.render(cb.load_scene("homogeneous_box", SMALL), "svs", slices=0),
     ["render", "homogeneous_box", "-m", "svs", "-p", "slices=0"]),
    (lambda: cb.render("homogeneous_box", "no_such_method"), ["render", "homogeneous_box", "-m", "no_such_method"]),
    (lambda: cb.load_scene("homogeneous_box", ["camera.fov=-3"]),
     ["render", "homogeneous_box", "-m", "svs", "-s", "camera.fov=-3"]),
])
def test_errors_are_the_clis_one_line_messages(call, argv, capsys, tmp_path):
    with pytest.raises(CloudbenchError) as raised:
        call()
    assert main([*argv, "-o", str(tmp_path / "out")]) == 2
    assert capsys.readouterr().err.strip() == f"cloudbench: error: {raised.value}"
    assert not (tmp_path / "out").exists()  # nothing written, not even the folder


def test_the_timed_count_is_timed_frames_and_frames_says_what_it_became():
    """`frame` is which frame of an animated file; the count of timed frames beside it is `timed_frames`, and the
    old name is an error that says so, not an unknown parameter of the method."""
    scene = cb.load_scene("homogeneous_box", SMALL)
    for call in (cb.render, cb.render_sequence):
        with pytest.raises(ParameterError, match=r"frames = 2: the timed frames are timed_frames"):
            call(scene if call is cb.render else [scene], "svs", frames=2)


def test_a_render_saves_what_the_cli_writes(tmp_path):
    r = cb.render(cb.load_scene("homogeneous_box", SMALL), "svs", slices=16, warmup=0, timed_frames=2)
    assert r.radiance.shape == (8, 12, 3) and r.transmittance.shape == (8, 12) and r.radiance.dtype == np.float32
    assert r.params == plugins.get_method("svs").resolve_params({"slices": 16})
    assert r.timings["frames"] == 2 and sum(r.memory.values()) == r.stats["memory_bytes"] > 0
    assert r.stats["texture_fetches_3d"] > 0  # the counting frame ran: the cost is in the stats, as on the CLI
    r.save(tmp_path / "api")
    assert main(["render", "homogeneous_box", "-m", "svs", "-p", "slices=16", "-s", SMALL[0],
                 "-o", str(tmp_path / "cli")]) == 0
    names = sorted(p.name for p in (tmp_path / "api").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "cli").iterdir()) == \
        ["preview.png", "radiance.exr", "render.json", "transmittance.exr"]
    api, cli = (json.loads((tmp_path / d / "render.json").read_text()) for d in ("api", "cli"))
    assert api["params"] == cli["params"] and api["scene"] == cli["scene"] and api.keys() == cli.keys()
    from cloudbench import imageio

    saved = imageio.read_exr(tmp_path / "api" / "radiance.exr")
    assert np.array_equal(saved, r.radiance)


def test_compare_is_the_result_rows_metrics(tmp_path):
    """compare(render, "reference") is the number a sweep's row has for the same render."""
    r = cb.render(cb.load_scene("homogeneous_box", SMALL), "svs", slices=16)
    errors = cb.compare(r, "reference")
    table = cb.sweep("homogeneous_box", "svs", {"slices": [16]}, SMALL, out=tmp_path / "sweep")
    assert errors["rel_l2"] == pytest.approx(float(table["rel_l2"].iloc[0]), rel=1e-6)
    assert cb.compare(r, r)["rel_l2"] == 0.0 and cb.compare(r, r)["flip"] == 0.0
    a = np.full((4, 4, 3), 2.0)
    assert cb.compare(a, 1.1 * a)["rel_l2"] == pytest.approx(0.1 / 1.1)
    broken = a.copy()
    broken[0, 0, 0] = np.nan
    out = cb.compare(broken, a)
    assert out["invalid_output"] and np.isnan(out["rel_l2"])  # never a cleaned score
    with pytest.raises(ParameterError, match="differ in shape"):
        cb.compare(a, np.ones((2, 2, 3)))
    with pytest.raises(ParameterError, match="the reference is invalid"):  # never a score against a broken one
        cb.compare(a, -a)
    with pytest.raises(ParameterError, match="expected radiance"):
        cb.compare(a[..., 0], a[..., 0])
    other = cb.render(cb.load_scene("homogeneous_box", [*SMALL, "medium.extinction=3.0"]), "svs", slices=16)
    with pytest.raises(ParameterError, match="different scenes"):
        cb.compare(r, other)
    with pytest.raises(ParameterError, match="bogus"):
        cb.compare(r, "reference", reference_params={"bogus": 1})


def test_sweep_returns_its_table_and_validates_first(tmp_path):
    table = cb.sweep("homogeneous_box", "svs", {"slices": np.array([8, 16])}, SMALL, out=tmp_path / "sweep")
    assert sorted(table["param_slices"]) == [8, 16] and (table["status"] == "ok").all()
    assert table.attrs["out"] == str(tmp_path / "sweep") and (tmp_path / "sweep" / "report.md").exists()
    with pytest.raises(ParameterError, match="slices"):
        cb.sweep("homogeneous_box", "svs", {"slices": [8, 0]}, SMALL, out=tmp_path / "bad")
    with pytest.raises(SceneError):
        cb.sweep("homogeneous_box", "svs", {"slices": [8]}, ["camera.fov=-3"], out=tmp_path / "bad")
    assert not (tmp_path / "bad").exists()


def test_run_returns_the_table_and_what_failed(monkeypatch, tmp_path):
    from cloudbench.experiment import Experiment
    from cloudbench.runner import Cell

    exp = Experiment(title="api", cells=lambda quick: [Cell.make("homogeneous_box", "svs", {"slices": 8}, SMALL)],
                     report=lambda table, out, quick: ["one row"], timing={"quick": (0, 1), "full": (0, 1)})
    real = plugins.get_experiment
    monkeypatch.setattr(plugins, "get_experiment", lambda name: exp if name == "api_test" else real(name))
    table = cb.run("api_test", quick=True, out=tmp_path / "run", progress=False)
    assert len(table) == 1 and table["status"].iloc[0] == "ok" and table.attrs["problems"] == []
    failing = dataclasses.replace(exp, verdict=lambda table: ["planted: the verdict fails"])
    monkeypatch.setattr(plugins, "get_experiment", lambda name: failing if name == "api_test" else real(name))
    table = cb.run("api_test", quick=True, out=tmp_path / "run", progress=False)
    assert table.attrs["problems"] == ["planted: the verdict fails"]
    with pytest.raises(CloudbenchError, match="planted: the verdict fails"):
        cb.run("api_test", quick=True, out=tmp_path / "run", progress=False, check=True)
    with pytest.raises(ParameterError, match="experiment 'nope'"):
        cb.run("nope", out=tmp_path / "nope")


def test_listings_carry_the_declarations():
    methods = cb.methods()
    assert list(methods)[:6] == ["reference", "mitsuba", "svs", "half_angle", "behrens_ratering", "raymarch"]
    svs = methods["svs"]
    assert svs.kind == "slice" and svs.distribution == "cloudbench" and "slices" in [p.name for p in svs.params]
    scenes = cb.scenes()
    assert scenes["cumulus"].resolution == (128, 128, 64) and "sun" in scenes["cumulus"].needs
    experiments = cb.experiments()
    assert "multiple_scattering" in experiments and experiments["fig4"].title and experiments["fig4"].description
