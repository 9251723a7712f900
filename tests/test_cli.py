"""The command line: what `render` writes, and one clear error with no output for bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from cloudbench.cli import main
from cloudbench.errors import ParameterError
from cloudbench.imageio import read_exr
from cloudbench.plugins import get_method, method_names

SMALL = ["-s", "camera.resolution=[24,16]"]


def test_render_writes_the_four_files(tmp_path):
    out = tmp_path / "r"
    assert main(["render", "homogeneous_box", "-m", "reference", *SMALL, "-o", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["preview.png", "radiance.exr", "render.json",
                                                    "transmittance.exr"]
    radiance, transmittance = read_exr(out / "radiance.exr"), read_exr(out / "transmittance.exr")
    assert radiance.shape == (16, 24, 3) and radiance.dtype == np.float32 and transmittance.shape == (16, 24)
    assert 0.0 < transmittance.min() < 1.0 and radiance.max() > 0
    record = json.loads((out / "render.json").read_text())
    for key in ("method", "params", "scene", "timings", "stats", "versions", "commit"):
        assert key in record
    for key in ("setup_ms", "frame_ms", "frame_ms_spread", "frames"):
        assert key in record["timings"]
    for key in ("passes", "memory_bytes", "renderer"):
        assert key in record["stats"]
    assert record["scene"]["camera"]["resolution"] == [24, 16]  # the resolved scene, overrides applied


@pytest.mark.parametrize("argv, message", [
    (["render", "homogeneous_box", "-m", "nosuch"], "method 'nosuch': unknown"),
    (["render", "homogeneous_box", "-m", "reference", "-p", "steps=3"], "unknown parameter 'steps'"),
    (["render", "homogeneous_box", "-m", "reference", "-p", "step=-1"], "parameter step = -1.0: must be >= 0"),
    (["render", "homogeneous_box", "-m", "reference", "-p", "step=fast"], "parameter step = 'fast': not a float"),
    (["render", "homogeneous_box", "-m", "reference", "-s", "camera.fov=190"], "camera.fov = 190: must be < 180"),
    (["render", "nosuch_scene", "-m", "reference"], "scene 'nosuch_scene': not a scene name"),
])
def test_bad_input_one_line_nonzero_no_output(tmp_path, capsys, argv, message):
    out = tmp_path / "r"
    assert main([*argv, "-o", str(out)]) != 0
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes anywhere; the permission check cannot fail")
def test_unwritable_output(tmp_path, capsys):
    tmp_path.chmod(0o500)
    assert main(["render", "homogeneous_box", "-m", "reference", *SMALL, "-o", str(tmp_path / "r")]) != 0
    assert "not writable" in capsys.readouterr().err


def test_output_path_that_is_a_file(tmp_path, capsys):
    target = tmp_path / "taken"
    target.write_text("")
    assert main(["render", "homogeneous_box", "-m", "reference", *SMALL, "-o", str(target)]) != 0
    assert "not writable" in capsys.readouterr().err


def test_listing_commands(capsys):
    assert main(["scenes"]) == 0 and "cumulus" in capsys.readouterr().out
    assert main(["methods"]) == 0
    out = capsys.readouterr().out
    for name in method_names():
        assert f"{name}:" in out


def test_console_script_runs():
    exe = os.path.join(os.path.dirname(sys.executable), "cloudbench")
    done = subprocess.run([exe, "methods"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "reference" in done.stdout


def test_params_are_declared_and_validated():
    for name in method_names():
        cls = get_method(name)
        assert cls.resolve_params({}) == {**{p.name: p.default for p in cls.params}, **cls.fixed_params}
        for p in cls.params:  # every default lies in its declared range
            p.validate(p.default)
    ref = get_method("reference")
    assert ref.parse_params(["step=1/100"]) == {"step": 0.01}
    with pytest.raises(ParameterError, match="unknown parameter 'bogus'"):
        ref.resolve_params({"bogus": 1})
    with pytest.raises(ParameterError, match="must be one of"):
        ref.resolve_params({"backend": "metal"})


def test_an_unconverged_solve_exits_1_naming_residual_and_sweeps(tmp_path, capsys):
    """Issue 35 item 2: this render exited 0 and printed nothing, its render.json saying diffusion_converged false.
    The files stay, as for invalid output: they are what there is to look at."""
    out = tmp_path / "r"
    argv = ["render", "homogeneous_box", "-m", "svs", "-p", "scattering=diffusion", "-p", "diffusion_max_sweeps=2",
            "-s", "camera.resolution=[16,16]", "-o", str(out)]
    assert main(argv) == 1
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("cloudbench: error: svs on homogeneous_box: diffusion solve not converged: residual ")
    assert "sweep equivalents (" in line and "diffusion_max_sweeps 2" in line and str(out) in line
    record = json.loads((out / "render.json").read_text())
    assert record["stats"]["problems"] == [line.removeprefix("cloudbench: error: svs on homogeneous_box: ")
                                           .removesuffix(f" (files kept in {out})")]
    import cloudbench as cb

    r = cb.render(cb.load_scene("homogeneous_box", ["camera.resolution=[16,16]"]), "svs", scattering="diffusion",
                  diffusion_max_sweeps=2, warmup=0, timed_frames=1)
    assert len(r.problems) == 1 and "residual" in r.problems[0]
    converged = cb.render(cb.load_scene("homogeneous_box", ["camera.resolution=[16,16]"]), "svs",
                          scattering="diffusion", warmup=0, timed_frames=1)
    assert converged.problems == [] and converged.stats["diffusion_converged"]


@pytest.mark.parametrize("method, given, message", [
    ("svs", {"diffusion_cell": 4}, "parameter diffusion_cell = 4 does nothing with scattering = 'single'"),
    ("svs", {"scattering": "octaves", "indirect_spread": 2.0}, "indirect_spread = 2.0 does nothing with scattering "
                                                               "= 'octaves' (it applies with scattering = kniss)"),
    ("raymarch", {"scattering": "diffusion", "octaves": 2}, "octaves = 2 does nothing with scattering = 'diffusion'"),
    ("raymarch", {"cache_shadow_volume": True}, "cache_shadow_volume = True does nothing with shadow = 'march' (it "
                                                "applies with shadow = volume)"),
    ("half_angle", {"spread_resolution": 16}, "spread_resolution = 16 does nothing with scattering = 'single' (it "
                                              "applies with scattering = octaves | kniss)"),
])
def test_a_parameter_that_does_nothing_in_its_mode_is_an_error(method, given, message):
    """Issue 35 item 7: such a parameter was accepted silently and made a row of its own, the same render."""
    with pytest.raises(ParameterError) as error:
        get_method(method).resolve_params(given)
    assert str(error.value).startswith(f"method {method}: parameter ") and message in str(error.value), error.value
    cls = get_method(method)
    mode = next(p for p in cls.params if p.name == next(iter(k for k in given if cls.param(k).applies))).applies
    cls.resolve_params({**given, mode[0]: mode[1][0]})  # in its own mode it is a parameter like any other


def test_a_sweep_over_a_parameter_its_mode_ignores_fails_before_any_work(tmp_path, capsys):
    out = tmp_path / "s"
    assert main(["sweep", "homogeneous_box", "-m", "svs", "-p", "diffusion_cell=2,4", *SMALL, "-o", str(out)]) == 2
    assert "diffusion_cell = 2 does nothing with scattering = 'single'" in capsys.readouterr().err
    assert not out.exists()


def test_an_unconverged_solve_fails_a_sequence_on_every_frame_it_shows(tmp_path, capsys):
    """The second frame moves only the camera: it keeps the first frame's solve, unconverged, and says so too."""
    out = tmp_path / "seq"
    keys = "animation.key=[{frame=0, camera.position=[0.0,-3.0,0.3]}, {frame=1, camera.position=[0.3,-3.0,0.3]}]"
    argv = ["render", "homogeneous_box", "-m", "svs", "-p", "scattering=diffusion", "-p", "diffusion_max_sweeps=2",
            "-s", "camera.resolution=[8,8]", "-s", "animation.frames=2", "-s", keys, "--warmup", "0", "--frames", "1",
            "-o", str(out)]
    assert main(argv) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert [line.split(":")[2].strip() for line in lines] == ["svs on homogeneous_box, frame 0",
                                                              "svs on homogeneous_box, frame 1"]
    assert all("diffusion solve not converged" in line and "sweep equivalents (" in line for line in lines)
    assert sorted(p.name for p in out.iterdir()) == ["frame_0000", "frame_0001"]
    second = json.loads((out / "frame_0001" / "render.json").read_text())
    assert second["timings"]["diffusion_ms"] is None and second["stats"]["changed"] == "camera"  # kept, not solved


@pytest.mark.parametrize("no_site", [False, True])
def test_run_updates_the_site_page_unless_told_not_to(monkeypatch, tmp_path, no_site):
    """`cloudbench run NAME` rebuilds NAME's page of the results site after writing its table; `--no-site` leaves
    the site as it is (CI runs every experiment so, then builds the whole site once)."""
    import pandas as pd

    from cloudbench import api, experiment

    def fake_run(name, **kwargs):  # the experiment's table as a run returns it, nothing rendered
        table = pd.DataFrame({"method": ["svs"]})
        table.attrs.update(out=str(tmp_path / name), problems=[])
        return table

    built = []
    monkeypatch.setattr(api, "run", fake_run)
    monkeypatch.setattr(experiment, "write_site", lambda quick, only=None: built.append((quick, only)) or "site")
    assert main(["run", "interval", "--quick"] + ["--no-site"] * no_site) == 0
    assert built == ([] if no_site else [(True, ["interval"])])
