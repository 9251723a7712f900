# Probe behind docs/design.md §9's fig4-size timing of a cheaper sun with empty-space skipping (issue 33's first
# Done-when: half today's fig4 frame at its error within 5%): fig4's scene and size (cumulus, 512x512), the view
# march with skipping at fewer steps, and the sun by fewer secondary-march samples (equal or quadratic
# intervals, light_spacing) or by a light volume rebuilt every frame. Each configuration is timed ROUNDS times
# in a shuffled order per round (drift of the machine falls on every configuration alike); the cost is the
# median over rounds of each round's median frame, as a ratio to today's fig4 row (steps 200, light_steps 32,
# no skipping) of the same run.
# (run from the repository root on an idle machine:
#  CLOUDBENCH_CACHE=... PYTHONPATH=. .venv/bin/python docs/probes/raymarch_fig4_sun.py [ROUNDS])
import random
import statistics
import sys

from cloudbench import plugins
from cloudbench.method import render
from cloudbench.metrics import rel_l2
from cloudbench.refcache import reference_for
from cloudbench.scene import load_scene

ROUNDS = int(sys.argv[1]) if len(sys.argv) > 1 else 4
SKIP, QUADRATIC = {"skip": "occupancy"}, {"light_spacing": "quadratic"}
CONFIGS = {
    "today (200, ls 32)": {"steps": 200},
    "128 skip": {"steps": 128, **SKIP},
    "128 skip ls 24": {"steps": 128, "light_steps": 24, **SKIP},
    "128 skip q16": {"steps": 128, "light_steps": 16, **SKIP, **QUADRATIC},
    "128 skip q20": {"steps": 128, "light_steps": 20, **SKIP, **QUADRATIC},
    "128 skip q24": {"steps": 128, "light_steps": 24, **SKIP, **QUADRATIC},
    "128 q20": {"steps": 128, "light_steps": 20, **QUADRATIC},
    "200 q20": {"steps": 200, "light_steps": 20, **QUADRATIC},
    "128 skip volume": {"steps": 128, "shadow": "volume", **SKIP},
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
base = statistics.median(times["today (200, ls 32)"])
print(f"{'configuration':22s} {'rel_l2':>8s} {'frame_ms':>9s} {'ratio':>6s}  per round")
for name in CONFIGS:
    ms = statistics.median(times[name])
    print(f"{name:22s} {error[name]:8.5f} {ms:9.1f} {ms / base:6.3f}  {' '.join(f'{t:.0f}' for t in times[name])}")
