"""Does Behrens-Ratering with a cached shadow volume pay its rebuild on a sun sweep? A paired, interleaved
measurement of the question the animation experiment answers per cell (issue "Clouds that move": its per-frame
cost must be at least its uncached cost minus the eye pass).

The experiment renders the cached and the uncached variant as two cells, minutes apart, so the two costs carry
this machine's drift between them. Here both variants follow the same sun sweep in one process, frame by frame
in a random order at each frame, forward and back for `--passes` passes. At each step and for each variant the
update and the first render after it are timed together (`frame_cost`), and the cached variant renders a second
frame, its eye pass alone. The paired difference per step is

    d = cost_cached - (cost_uncached - eye_cached)

which is >= 0 when the cached variant pays its rebuild. The probe prints the median of d and a bootstrap 95%
interval of the median.

    .venv/bin/python docs/probes/cache_payment.py [--quick] [--passes 4] [--method behrens_ratering]
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> None:
    from cloudbench.experiments import animation
    from cloudbench.methods import gl
    from cloudbench.plugins import get_method
    from cloudbench.scene import load_sequence

    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--passes", type=int, default=4)
    ap.add_argument("--method", default="behrens_ratering", choices=("behrens_ratering", "raymarch"))
    args = ap.parse_args()
    n = animation.size(args.quick)
    seq = load_sequence("cumulus", [f"camera.resolution=[{n},{n}]", *animation.sequences(args.quick)["sun_sweep"]])
    scenes = [seq.scene(i) for i in range(seq.frames)]
    extra = {"shadow": "volume"} if args.method == "raymarch" else {}
    variants = {"uncached": extra, "cached": {**extra, "cache_shadow_volume": True}}
    cls = get_method(args.method)
    rng = np.random.default_rng(0)
    path = [*range(1, len(scenes)), *range(len(scenes) - 2, -1, -1)]  # forward, then back: the sun moves each step
    costs: dict[str, list[float]] = {k: [] for k in variants}
    eye: list[float] = []
    with gl.sharing():
        methods = {}
        for name, params in variants.items():
            m = cls(scenes[0], **params)
            m.in_sequence = True
            m.setup()
            m.frame()
            m.finish()
            methods[name] = m
        try:
            for _ in range(args.passes):
                for i in path:
                    for name in rng.permutation(list(variants)):
                        m = methods[name]
                        t0 = time.perf_counter()
                        m.update(scenes[i])
                        m.frame()
                        m.finish()
                        costs[name].append((time.perf_counter() - t0) * 1e3)
                        if name == "cached":
                            assert m.shadow_volume_builds == 1, "the cached variant kept its cache as the sun moved"
                            t0 = time.perf_counter()
                            m.frame()
                            m.finish()
                            eye.append((time.perf_counter() - t0) * 1e3)
        finally:
            for m in methods.values():
                m.close()
    cached, uncached, eye_ms = (np.asarray(x) for x in (costs["cached"], costs["uncached"], eye))
    d = cached - (uncached - eye_ms)
    boot = np.median(rng.choice(d, size=(2000, len(d))), axis=1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    print(f"{args.method}, sun sweep at {n}x{n}, {len(d)} paired steps ({args.passes} passes of {len(path)}):")
    print(f"  median frame cost: cached {np.median(cached):.1f} ms, uncached {np.median(uncached):.1f} ms, "
          f"cached eye pass {np.median(eye_ms):.1f} ms")
    print(f"  d = cached - (uncached - eye): median {np.median(d):.1f} ms, 95% interval of the median "
          f"[{lo:.1f}, {hi:.1f}] ms; d >= 0 in {np.mean(d >= 0):.0%} of the steps")


if __name__ == "__main__":
    main()
