"""Probe (docs/design.md §16, `experiments/animation.py` MITSUBA_POOLED_BIAS): Mitsuba's pooled bias over seeds on
the animation experiment's quick sequences (32x32, 64 spp), scored against the box quadrature as the experiment
scores them. The gate's 0.36 noises is the root of mean + 3 sd of pooled_ratio^2 - 1 over seeds 0, 1000, ..., 7000
(24 estimates), measured at 5950276 (35-57 s a seed here).

    .venv/bin/python docs/probes/mitsuba_pooled_bias.py 0,1000,2000,3000,4000,5000,6000,7000
    .venv/bin/python docs/probes/mitsuba_pooled_bias.py 0 1.05     # Mitsuba planted 5% too bright

One JSON line per (seed, sequence), then the seed's wall time."""
import json
import sys
import time

import pandas as pd

from cloudbench.experiments import animation as A
from cloudbench.runner import Cell, evaluate_sequence, load_frames, sessions

seeds = [int(s) for s in sys.argv[1].split(",")]
scale = float(sys.argv[2]) if len(sys.argv) > 2 else 1.0
if scale != 1.0:
    from cloudbench.methods.mitsuba_volpath import MitsubaVolpath as M
    real = M._render
    def _render(self, seed):
        rgb, t = real(self, seed)
        return rgb * scale, t
    M._render = _render
out = []
for seed in seeds:
    t0 = time.time()
    rows = []
    for name, over in A.sequences(True).items():
        cell = Cell.make(A.SCENE, "mitsuba", {"spp": 64, "estimate_noise": True, "seed": seed},
                         ("camera.resolution=[32,32]", "volume.resolution=[64,64,32]", *over), {"sequence": name},
                         reference=A.BOX_QUADRATURE)
        with sessions([cell]):
            frames = load_frames(cell.scene, cell.overrides)
            r, _ = evaluate_sequence(cell, frames, cell.key(frames.content_hash()))
        rows += r
    t = pd.DataFrame(rows)
    for a in A.mitsuba_agreement(t):
        a["seed"] = seed
        out.append(a)
        keys = ("seed", "sequence", "pooled_ratio", "bias_estimate", "bias_in_noises", "largest_ratio",
                "median_noise", "agrees", "problems")
        print(json.dumps({k: a[k] for k in keys}), flush=True)
    print("seed", seed, f"{time.time()-t0:.0f}s", flush=True)
