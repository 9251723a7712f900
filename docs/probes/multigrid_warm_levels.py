"""Warm starts along the animation's sun sweep chained as a sequence chains them (each frame's multigrid solve
from the frame before's warm result, extrapolated from the two before where both exist), in numpy at svs's
defaults, one channel: the mean work over each frame's cold solve, frames 1-23, for three ways of getting the
coarse levels of the first cycles:
- `built`: a warm solve builds its own at refresh 1 (the rule before 776a217);
- `carried`: the frame before's last levels stand in for that first build (`solve_multigrid(coarse=...)`, the
  shipped rule), the next build REBUILD_EVERY refreshes later;
- `never rebuilt`: the carried levels kept for the whole warm solve and handed on (a rule not shipped, here
  because its levels go stale along the chain; the shipped solve hands on only levels it built, so the probe
  hands these on itself).
Usage: PYTHONPATH=. .venv/bin/python docs/probes/multigrid_warm_levels.py [FRAMES]"""

import sys

import numpy as np

from cloudbench.methods import multigrid as mg

sys.path.insert(0, "docs/probes")
from multigrid_warm_start import FRAMES, budget, limiter, sweep_problem, tol  # noqa: E402


def never_rebuilt(problem, start, coarse):
    """A warm solve that keeps `coarse` throughout (REBUILD_EVERY huge): (work, refreshes, its levels)."""
    kept, mg.REBUILD_EVERY = mg.REBUILD_EVERY, 10**9
    try:
        s = mg.solve_multigrid(problem, limiter, 0.0, tol, budget, initial=start, coarse=coarse)
    finally:
        mg.REBUILD_EVERY = kept
    return s


frames = int(sys.argv[1]) if len(sys.argv) > 1 else FRAMES
rules = ("built", "carried", "never rebuilt")
state = {rule: None for rule in rules}  # (phi, phi before, levels)
ratios = {rule: [] for rule in rules}
print("frame | cold work | " + " | ".join(f"{rule} work (refreshes)" for rule in rules))
for frame in range(frames):
    problem = sweep_problem(frame)
    cold = mg.solve_multigrid(problem, limiter, 0.0, tol, budget)
    cells = []
    for rule in rules:
        if frame == 0:
            state[rule] = (cold.phi, None, cold.levels)
            continue
        phi, before, levels = state[rule]
        start = phi if before is None else np.maximum(2.0 * phi - before, 0.0)
        if rule == "never rebuilt":
            s = never_rebuilt(problem, start, levels)
        else:
            s = mg.solve_multigrid(problem, limiter, 0.0, tol, budget, initial=start,
                                   coarse=levels if rule != "built" else None)
        assert s.converged
        ratios[rule].append(s.sweep_equivalents / cold.sweep_equivalents)
        state[rule] = (s.phi, phi, levels if rule == "never rebuilt" else s.levels)
        cells.append(f"{s.sweep_equivalents:.1f} ({s.refreshes})")
    print(f"{frame} | {cold.sweep_equivalents:.1f} | " + " | ".join(cells or ["-"] * 3), flush=True)
print("mean warm work over cold, frames 1 on: "
      + ", ".join(f"{rule} {np.mean(ratios[rule]):.4f}" for rule in rules))
