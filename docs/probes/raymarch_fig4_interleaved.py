# Probe behind docs/design.md §9's fig4-size timing of empty-space skipping and fewer steps (issue 33):
# fig4's scene and size (cumulus, 512x512), each configuration timed ROUNDS times in a shuffled order per round,
# so drift of the machine falls on every configuration alike; the cost is the median over rounds of each round's
# median frame, given as a ratio to today's fig4 row (steps 200, no skipping) of the same run.
# (run from the repository root on an idle machine:
#  CLOUDBENCH_CACHE=... PYTHONPATH=. .venv/bin/python docs/probes/raymarch_fig4_interleaved.py [ROUNDS])
import random
import statistics
import sys

from cloudbench import plugins
from cloudbench.method import render
from cloudbench.metrics import rel_l2
from cloudbench.refcache import reference_for
from cloudbench.scene import load_scene

ROUNDS = int(sys.argv[1]) if len(sys.argv) > 1 else 4
CONFIGS = {
    "today (200)": {"steps": 200},
    "200 skip": {"steps": 200, "skip": "occupancy"},
    "128": {"steps": 128},
    "128 skip": {"steps": 128, "skip": "occupancy"},
    "112": {"steps": 112},
    "112 skip": {"steps": 112, "skip": "occupancy"},
    "128 skip occupied": {"steps": 128, "skip": "occupancy", "placement": "occupied"},
}
cls = plugins.get_method("raymarch")
scene = load_scene("cumulus", ["camera.resolution=[512,512]"])
ref = reference_for(scene, "reference", {})  # the runner's default reference, as fig4's cells are scored
error, times = {}, {k: [] for k in CONFIGS}
rng = random.Random(0)
for r in range(ROUNDS):
    order = list(CONFIGS)
    rng.shuffle(order)
    for name in order:
        out = render(cls, scene, CONFIGS[name], warmup=1, frames=5)
        times[name].append(out.timings["frame_ms"])
        error.setdefault(name, rel_l2(out.radiance, ref.radiance))
    print(f"round {r + 1} of {ROUNDS} done", flush=True)
base = statistics.median(times["today (200)"])
print(f"{'configuration':20s} {'rel_l2':>8s} {'frame_ms':>9s} {'ratio':>6s}  per round")
for name in CONFIGS:
    ms = statistics.median(times[name])
    print(f"{name:20s} {error[name]:8.5f} {ms:9.1f} {ms / base:6.3f}  {' '.join(f'{t:.0f}' for t in times[name])}")
