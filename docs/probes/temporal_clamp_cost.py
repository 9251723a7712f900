# Probe behind docs/design.md §9's figures for this part
# (run from the repository root: PYTHONPATH=. .venv/bin/python docs/probes/temporal_clamp_cost.py)
import numpy as np

from cloudbench.method import render
from cloudbench.metrics import rel_l2
from cloudbench.plugins import get_method
from cloudbench.scene import load_scene

rm = get_method("raymarch")
for n in (64, 256):
    F = render(rm, load_scene("cumulus", [f"camera.resolution=[{n},{n}]"]), {}, warmup=0, frames=1).radiance
    H, W, _ = F.shape
    for S in (2, 4):
        off = (1, 1)
        fresh = F[off[1]::S, off[0]::S]
        out = F.copy()
        for ring in (0, 1):
            for y in range(H):
                for x in range(W):
                    fy, fx = (y - off[1]) // S, (x - off[0]) // S
                    ys = np.clip(np.arange(fy - ring, fy + 2 + ring), 0, fresh.shape[0] - 1)
                    xs = np.clip(np.arange(fx - ring, fx + 2 + ring), 0, fresh.shape[1] - 1)
                    nb = fresh[np.ix_(ys, xs)].reshape(-1, 3)
                    out[y, x] = np.clip(F[y, x], nb.min(0), nb.max(0))
            print(n, S, "ring", ring, "clamp of the exact image:", f"{rel_l2(out, F):.4f}")
