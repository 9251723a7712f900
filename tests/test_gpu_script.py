"""gpu/timing.py runs where only numpy and moderngl are: a pack made by hand, a run with every other
dependency made unimportable, and a table whose errors are scored against the packed references; the pack
carries each experiment's own timing protocol and the run renders each cell as the runner does
(`runner.render_cell`, supersampling included), so the GPU run keeps no protocol of its own."""

from __future__ import annotations

import csv
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from cloudbench import plugins, runner
from cloudbench.method import render
from cloudbench.metrics import rel_l2
from cloudbench.plugins import get_method
from cloudbench.runner import Cell
from cloudbench.scene import load_scene

ROOT = Path(__file__).resolve().parent.parent
OVERRIDES = ["camera.resolution=[16,16]"]

# what a numpy-and-moderngl machine lacks; importing any of them fails the run
BLOCK = """
import sys, importlib.abc
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in {'pandas', 'mitsuba', 'drjit', 'colour', 'matplotlib', 'scipy', 'pyarrow', 'tqdm'}:
            raise ImportError(f'{name} is not on the GPU machine')
sys.meta_path.insert(0, Block())
sys.argv = ['gpu/timing.py', 'run', '--folder', sys.argv[1]]
import runpy
runpy.run_path('gpu/timing.py', run_name='__main__')
"""


def test_gpu_run_needs_only_numpy_and_moderngl(tmp_path):
    scene = load_scene("homogeneous_box", OVERRIDES)
    key = scene.content_hash()
    reference = render(get_method("raymarch"), scene, {"steps": 400}, warmup=0, frames=1)
    pack = tmp_path / "pack"
    pack.mkdir()
    np.savez_compressed(pack / f"{key}.npz", radiance=reference.radiance, transmittance=reference.transmittance)
    protocol = {"warmup": 1, "frames": 3, "floor_frames": 2, "count": True}  # no experiment's: the pack's is used
    cells = [{"experiment": "fig4", "scene": "homogeneous_box", "method": m, "params": p, "overrides": OVERRIDES,
              "labels": {}, "scene_hash": key, "reference_noise": 0.0, "protocol": protocol, "supersample": k}
             for m, p, k in (("svs", {"slices": 16}, 1), ("raymarch", {"steps": 400}, 1), ("svs", {"slices": 16}, 2))]
    (pack / "manifest.json").write_text(json.dumps({"cells": cells, "quick": False, "commit": "test", "date": "-"}))
    done = subprocess.run([sys.executable, "-c", BLOCK, str(tmp_path)], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    rows = list(csv.DictReader((tmp_path / "table.csv").open()))
    assert [r["method"] for r in rows] == ["svs", "raymarch", "svs"]
    assert float(rows[1]["rel_l2"]) == 0.0 and 0 < float(rows[0]["rel_l2"]) < 0.1  # scored against the pack
    # the supersampled cell is the runner's: rendered at 32x32 and box-averaged to 16x16 before scoring, not the
    # plain cell's point samples again
    fine = runner.render_cell(Cell.make("homogeneous_box", "svs", {"slices": 16}, OVERRIDES, supersample=2), scene,
                              warmup=0, frames=1)
    assert rows[2]["rel_l2"] != rows[0]["rel_l2"]
    assert float(rows[2]["rel_l2"]) == pytest.approx(rel_l2(fine.radiance, reference.radiance), rel=1e-6)
    assert rows[2]["supersample"] == "2"
    assert all(r["renderer"] and float(r["frame_ms"]) > 0 and int(r["draw_calls"]) > 0 for r in rows)
    assert float(rows[0]["fill_rate_floor_ratio"]) > 0 and rows[1]["fill_rate_floor_ratio"] == ""
    assert all((r["warmup_frames"], r["frames"]) == ("1", "3") for r in rows)
    assert all(r["cpu"] and r["versions"] and r["commit"] for r in rows)  # the runner's provenance columns
    assert "1 warm-up, median of 3" in (tmp_path / "report.md").read_text()
    assert (tmp_path / "report.md").read_text().startswith("# GPU timings of the GL methods")


def test_gpu_run_refuses_a_pack_for_another_scene(tmp_path):
    pack = tmp_path / "pack"
    pack.mkdir()
    cells = [{"experiment": "fig4", "scene": "homogeneous_box", "method": "svs", "params": {}, "overrides": OVERRIDES,
              "labels": {}, "scene_hash": "0" * 16, "reference_noise": 0.0,
              "protocol": {"warmup": 0, "frames": 1, "floor_frames": 0, "count": True}}]
    (pack / "manifest.json").write_text(json.dumps({"cells": cells, "quick": False, "commit": "abc", "date": "-"}))
    done = subprocess.run([sys.executable, "gpu/timing.py", "run", "--folder", str(tmp_path)], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode != 0 and "not the scene of the packed reference" in done.stderr
    assert not (tmp_path / "table.csv").exists()


def _timing_script():
    spec = importlib.util.spec_from_file_location("gpu_timing", ROOT / "gpu" / "timing.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class _Experiment:
    """An experiment of one GL cell with a timing protocol no shipped experiment has."""

    timing = {"quick": (0, 4), "full": (3, 5)}
    floor_frames, cost = 1, False

    def __init__(self, cell):
        self.cell = cell

    def cells(self, quick):
        return [self.cell, Cell.make("homogeneous_box", "reference", {}, OVERRIDES)]  # not GL: not packed


def test_gpu_pack_carries_the_experiments_protocol(tmp_path, monkeypatch):
    """pack writes each cell's protocol as `cloudbench run` would render it (the experiment's timing for the
    size asked, its floor frames and cost), and a supersampled cell with its factor, which `run` renders as the
    runner does (test_gpu_run_needs_only_numpy_and_moderngl); it used to refuse one."""
    timing = _timing_script()
    experiment = _Experiment(Cell.make("homogeneous_box", "svs", {"slices": 8}, OVERRIDES))
    monkeypatch.setattr(timing, "EXPERIMENTS", ("planted",))
    monkeypatch.setattr(plugins, "get_experiment", lambda name: experiment)
    for quick, (warmup, frames) in ((True, (0, 4)), (False, (3, 5))):
        timing.pack(quick, tmp_path / str(quick))
        (cell,) = json.loads((tmp_path / str(quick) / "pack" / "manifest.json").read_text())["cells"]
        assert cell["protocol"] == {"warmup": warmup, "frames": frames, "floor_frames": 1, "count": False}
        assert (cell["supersample"], cell["repetition"]) == (1, 0)
    experiment.cell = Cell.make("homogeneous_box", "svs", {"slices": 8}, OVERRIDES, repetition=1, supersample=2)
    timing.pack(False, tmp_path / "super")
    (cell,) = json.loads((tmp_path / "super" / "pack" / "manifest.json").read_text())["cells"]
    assert (cell["supersample"], cell["repetition"]) == (2, 1) and timing._cell(cell) == experiment.cell
