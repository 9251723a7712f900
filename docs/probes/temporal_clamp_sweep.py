# Probe behind README's and docs/design.md §9's figures on the neighbourhood clamp at the animation's sun sweep
# (issue 33): the sequence's first 4 frames at its size (cumulus, 64x64), the full marcher's images, how much each
# step moves them (rel-L2 of frame k + 1 against frame k), the amortised marcher at 1/4 and 1/16 with the clamp
# and without (rel-L2 against the full render of the same frame), and the clamp applied by a numpy twin of
# temporal.frag's to frame 1's own full render (what the clamp costs a perfect history) and to frame 0's (the
# history after one step, unmoved: the camera is still). Errors only, no timing.
# (run from the repository root: CLOUDBENCH_CACHE=... PYTHONPATH=. .venv/bin/python
#  docs/probes/temporal_clamp_sweep.py)
import numpy as np

from cloudbench.method import render, render_sequence
from cloudbench.methods import gl
from cloudbench.methods.raymarch import BLOCK_ORDER
from cloudbench.metrics import rel_l2
from cloudbench.plugins import get_method
from cloudbench.scene import load_sequence
from experiments import animation

RAYMARCH = get_method("raymarch")
seq = load_sequence("cumulus", ["camera.resolution=[64,64]", *animation.sequences(False)["sun_sweep"]])
scenes = [seq.scene(i) for i in range(4)]
full = [render(RAYMARCH, s, {}, warmup=0, frames=1).radiance for s in scenes]
print("each step moves the full render by:", " ".join(f"{rel_l2(full[k + 1], full[k]):.4f}" for k in range(3)))
for interleave in (4, 16):
    for clamp in ("minmax", "none"):
        with gl.sharing():
            out = render_sequence(RAYMARCH, scenes, {"temporal": "reproject", "interleave": interleave,
                                                     "history_clamp": clamp}, warmup=0, frames=1)
        print(f"1/{interleave} clamp {clamp:6s}: frames 0-3 against the full render:",
              " ".join(f"{rel_l2(o.radiance, f):.4f}" for o, f in zip(out, full)))


def clamped(history, truth, n, frame):
    """temporal.frag's resolve at a still camera: fresh pixels from `truth`, the rest `history` clamped to the
    range of the 4 x 4 fresh pixels around (GL orientation: row 0 at the bottom)."""
    h, t = history[::-1], truth[::-1]
    ox, oy = BLOCK_ORDER[n][frame % (n * n)]
    fresh = t[oy::n, ox::n]
    fy, fx = fresh.shape[:2]
    out = h.copy()
    for y in range(t.shape[0]):
        for x in range(t.shape[1]):
            if (x % n, y % n) == (ox, oy):
                out[y, x] = t[y, x]
                continue
            bx, by = (x - ox) // n, (y - oy) // n
            near = [fresh[min(max(by + j, 0), fy - 1), min(max(bx + i, 0), fx - 1)]
                    for j in range(-1, 3) for i in range(-1, 3)]
            out[y, x] = np.clip(h[y, x], np.min(near, axis=0), np.max(near, axis=0))
    return out[::-1]


for n in (2, 4):
    print(f"numpy twin, 1/{n * n}: the clamp costs frame 1's own render "
          f"{rel_l2(clamped(full[1], full[1], n, 1), full[1]):.4f}; frame 0 clamped as frame 1's history "
          f"{rel_l2(clamped(full[0], full[1], n, 1), full[1]):.4f}")
