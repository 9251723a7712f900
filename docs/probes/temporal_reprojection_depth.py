# Probe behind docs/design.md §9's figures for this part
# (run from the repository root: PYTHONPATH=. .venv/bin/python docs/probes/temporal_reprojection_depth.py)
import tempfile
from pathlib import Path

from cloudbench.metrics import rel_l2
from tests.test_reprojection import CAMERA, _amortised, _full, _sequence

d = Path(tempfile.mkdtemp())
for move in ("camera.position = [0.34, -3.98, 0.46]\n", "camera.position = [0.45, -3.95, 0.5]\n"):
    scenes = _sequence(d, CAMERA, move, frames=2, pixels=64)
    full = _full(scenes)
    for il in (4, 16):
        a = _amortised(scenes, interleave=il, history_clamp="none")
        print(move.strip(), il, f"{rel_l2(a[1].radiance, full[1].radiance):.4f}",
              "still-history:", f"{rel_l2(full[0].radiance, full[1].radiance):.4f}")
