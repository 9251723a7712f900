"""Clouds that move (docs/design.md §16): four sequences of the cumulus, every real-time method, the cached
variants, which pay their rebuilds in the frames whose sun or cloud changed, and the ray marcher amortised over
frames (a quarter or a sixteenth of its pixels marched each frame, the rest reprojected: §9), each frame scored
against the quadrature of that frame; and grid diffusion's multiple scattering on the sun sweep and the evolving
cloud, each frame's solve warm-started against cold (`diffusion_table`).

- `orbit`: the camera circles the cloud under a fixed sun, through the SVS case switch (v . l = 0, where svs and
  half_angle turn their compositing order around). At 15 degrees a frame its largest jump is the slicing
  artefacts sweeping across the image as much as the switch's pop (the committed full run has svs's at frame 13,
  one after the switch): the popping gate (`cloudbench check`, `switch_orbit`) turns 0.05 degrees a frame instead,
  where the switch's pop is the largest jump;
- `sun_sweep`: the sun climbs from 7 to 77 degrees above the horizon under a fixed view: every frame invalidates
  a cached shadow or light volume;
- `evolving`: the cumulus evolves in time (`volume.time`) under a fixed view and sun: every frame uploads a new
  density and invalidates every cache;
- `cut`: the shipped view, then from half the frames on the cloud's far side: a jump cut, after which what a
  renderer keeps from earlier frames is wrong (the amortised marcher's ghosting).

Mitsuba renders every frame of the four at quick size, in both runs: the ground truth the quadrature must agree
with, frame by frame, to within the path tracer's own noise (the verdict).
"""

from __future__ import annotations

import json
import math

import numpy as np

from cloudbench.experiment import Experiment
from cloudbench.report import figure, markdown, ok_rows
from cloudbench.runner import Cell

from .common import quadrature, realtime_methods

SCENE = "cumulus"
SUN = np.array([0.4, -0.3, 0.87])  # the scene's own sun, normalised below
RADIUS, HEIGHT = 4.03, 0.45  # the scene's camera distance from the box's centre, and its height
# the orbit's azimuths (degrees, about +z from +x): the shipped camera is at -85.7; the switch, where v . l = 0
# for a camera looking at the centre, is at -138.2 (`switch_azimuth`)
ORBIT_FROM, ORBIT_TO = -100.0, -175.0
SUN_LOW, SUN_HIGH = [0.9, -0.35, 0.12], [0.2, -0.1, 0.97]
EVOLVE_TO = 2.0  # volume.time at the last frame of `evolving`
# `cut`: the shipped view, then at half the frames a jump to the cloud's far side (azimuth CUT_TO), held: what a
# renderer that keeps state across frames (temporal amortisation) shows right after a sudden change
CUT_TO = 80.0
GHOST_FRAMES = 4  # the frames from the cut on whose mean error is the ghosting


def frames(quick: bool) -> int:
    return 6 if quick else 24


def size(quick: bool) -> int:
    return 32 if quick else 64


def _keys(points: list[dict]) -> str:
    """An [[animation.key]] array as one override's TOML value."""
    def value(v):
        return "[" + ",".join(f"{float(x):.9g}" for x in v) + "]" if isinstance(v, (list, tuple, np.ndarray)) \
            else f"{float(v):.9g}"
    return "[" + ", ".join("{" + ", ".join(f"{k}={value(v)}" for k, v in p.items()) + "}" for p in points) + "]"


def orbit_position(azimuth_deg: float) -> list[float]:
    a = math.radians(azimuth_deg)
    return [RADIUS * math.cos(a), RADIUS * math.sin(a), HEIGHT]


def switch_azimuth() -> float:
    """The azimuth where the view vector of a camera at the orbit's radius and height, looking at the box's
    centre, is perpendicular to the sun, between ORBIT_FROM and ORBIT_TO (bisection of v . l)."""
    sun = SUN / np.linalg.norm(SUN)

    def v_dot_l(az):
        p = np.asarray(orbit_position(az))
        return float(p @ sun) / np.linalg.norm(p)

    lo, hi = ORBIT_FROM, ORBIT_TO
    assert v_dot_l(lo) > 0 > v_dot_l(hi)
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if v_dot_l(mid) > 0 else (lo, mid)
    return (lo + hi) / 2


# The popping gate's orbit (`cloudbench check`, experiments/thresholds.toml's `*-switch-popping`): SWITCH_FRAMES
# frames SWITCH_STEP degrees apart on the orbit's circle, the switch half a step before frame SWITCH_FRAMES // 2.
# The slices' artefacts decorrelate within a fraction of a degree (svs, 32x32, measured: the jump of a frame away
# from the switch is 0.0022 at 0.5 degrees a frame and at 1 degree alike, 0.0017 at 0.25, 0.0005 at 0.05, 0.0001
# at 0.01, while the switch's own pop stays 0.0030 to 0.0033): at 0.05 degrees a frame (an orbit of 3 degrees a
# second at 60 frames a second) the pop is six times any other frame's jump, so the largest jump is the switch's.
SWITCH_STEP, SWITCH_FRAMES = 0.05, 6


def switch_orbit() -> list[str]:
    """The overrides of the popping gate's orbit: a keyframe on the circle at every frame, descending azimuth
    (as `orbit`), the case switch v . l = 0 between frames SWITCH_FRAMES // 2 - 1 and SWITCH_FRAMES // 2."""
    az = switch_azimuth() - SWITCH_STEP * (np.arange(SWITCH_FRAMES) - (SWITCH_FRAMES - 1) / 2)
    keys = [{"frame": i, "camera.position": orbit_position(a)} for i, a in enumerate(az)]
    return [f"animation.frames={SWITCH_FRAMES}", f"animation.key={_keys(keys)}"]


def sequences(quick: bool) -> dict[str, list[str]]:
    """Each sequence's overrides of the cumulus: its frames and keyframes (the orbit a keyframe on the circle at
    every frame, so the camera's path is the circle itself, not chords of it)."""
    n = frames(quick)
    azimuths = np.linspace(ORBIT_FROM, ORBIT_TO, n)
    orbit = [{"frame": i, "camera.position": orbit_position(a)} for i, a in enumerate(azimuths)]
    sweep = [{"frame": 0, "sun.direction": SUN_LOW}, {"frame": n - 1, "sun.direction": SUN_HIGH}]
    evolve = [{"frame": 0, "volume.time": 0.0}, {"frame": n - 1, "volume.time": EVOLVE_TO}]
    c = cut_frame(quick)
    before, after = orbit_position(ORBIT_FROM), orbit_position(CUT_TO)
    cut = [{"frame": 0, "camera.position": before}, {"frame": c - 1, "camera.position": before},
           {"frame": c, "camera.position": after}, {"frame": n - 1, "camera.position": after}]
    return {name: [f"animation.frames={n}", f"animation.key={_keys(keys)}"]
            for name, keys in (("orbit", orbit), ("sun_sweep", sweep), ("evolving", evolve), ("cut", cut))}


def cut_frame(quick: bool) -> int:
    """The first frame of `cut` seen from the far side."""
    return frames(quick) // 2


def variants() -> list[tuple[str, dict]]:
    """Every real-time method at its defaults, and the cached variants (BR's shadow volume, the ray marcher's
    light volume) beside their uncached selves."""
    out = [(m, {}) for m in realtime_methods()]
    out.append(("behrens_ratering", {"cache_shadow_volume": True}))
    out += [("raymarch", {"shadow": "volume"}), ("raymarch", {"shadow": "volume", "cache_shadow_volume": True})]
    # temporal amortisation as engines ship it: a quarter and a sixteenth of the pixels marched each frame
    out += [("raymarch", {"temporal": "reproject", "interleave": n}) for n in (4, 16)]
    return out


# Multiple scattering in motion: grid diffusion (docs/design.md §14) on the sequences whose sun or cloud changes
# every frame, each frame's solve warm-started from the frame before's fluence and, beside it, cold (from zero,
# the multigrid solve's nested problems first), so that `diffusion_table` can pair them frame by frame
DIFFUSION_METHODS = ("svs", "behrens_ratering", "raymarch")
DIFFUSION_SEQUENCES = ("sun_sweep", "evolving")


def diffusion_variants(quick: bool) -> list[tuple[str, dict]]:
    """Each DIFFUSION_METHODS method with scattering = diffusion, warm-started and cold; the quick run (CI's budget)
    svs alone, solving on cells of 4 voxels as the multiple_scattering experiment's (the solve is the same code in
    every GL method)."""
    base = {"scattering": "diffusion", **({"diffusion_cell": 4} if quick else {})}
    methods = DIFFUSION_METHODS[:1] if quick else DIFFUSION_METHODS
    return [(m, {**base, **warm}) for m in methods for warm in ({}, {"diffusion_warm_start": False})]


# Mitsuba (single scattering, its default) at quick size in both runs: the ground truth of every frame, beside
# the quadrature that scores the real-time methods. Its own noise floor comes with every frame (estimate_noise:
# a second estimate from four quarter-spp seeds), so its difference from the quadrature reads against it.
MITSUBA_SPP = {True: 64, False: 256}
# Mitsuba's pixel is a box filter: against the pixel-centre quadrature a 32-pixel cumulus differs by 16% in
# rel-L2 from the filter alone (measured). Its frames are scored against the quadrature's box average of 4 x 4
# rays a pixel, 0.7% from 8 x 8's, at the auto step (refine 1: 1e-4 from a quarter of it) - both far under the
# path tracer's noise (0.1 rel-L2 at 64 spp, 32x32), at 1.2 s a frame instead of 70 s (measured, quick volume).
BOX_QUADRATURE = ("reference", {"error_estimate": False, "pixel_samples": 4, "refine": 1})
# A Mitsuba frame agrees with the quadrature where its rel-L2 from it is at most this many times its own
# noise: rel_l2^2 ~ noise^2 + bias^2, so 1.5 lets through a bias of at most 1.1 times the noise (0.11 at 64 spp,
# 0.06 at 256); measured, the largest ratio of each sequence: 1.06 to 1.12 (quick run, 64 spp), 1.13 to 1.20 (full
# run, 256 spp).
MITSUBA_AGREEMENT = 1.5
# The per-frame bound lets a bias of 1.1 noises through (6% at 256 spp), far above the quadrature's errors it vouches
# for (0.16 to 1.9%), so each sequence's pooled bias is gated too, in units of its noise: bias_estimate over the rms
# noise, sqrt(max(pooled_ratio^2 - 1, 0)), at most MITSUBA_POOLED_BIAS. Its scatter without a bias, measured over 8
# seeds (the quick run's Mitsuba cells with seed 0, 1000, .., 7000: 24 pooled estimates, 6 frames each, 32x32, 64 spp;
# docs/probes/mitsuba_pooled_bias.py at 5950276, 50 s a seed here): pooled_ratio 1.004 +- 0.020 (sd; 0.977 to 1.041),
# pooled_ratio^2 - 1 0.0086 +- 0.0407, mean + 3 sd 0.131, whose root is 0.36: a bias of 0.036 at 64 spp, about 0.018
# at 256 (where 24 frames halve the scatter, so the full run's gate is the looser). The committed full run (fded7b8:
# pooled 1.025 to 1.034, bias 1.1 to 1.3%) is 0.22 to 0.26 noises. Planted (seed 0), Mitsuba's radiance x1.05 is 0.50
# to 0.58 noises (bias 0.051 to 0.054) and fails every sequence, whose largest per-frame ratios (1.24 to 1.30) pass;
# x1.02 is 0.17 to 0.20 noises (bias 0.017 to 0.018) and passes at 64 spp (at 256, noise 0.05, the same bias is about
# 0.36 noises: at the bound).
# The box reference at refine 1 is within what this resolves: the 4 x 4 box is 0.7% from 8 x 8's and refine 1 1e-4
# from a quarter step, so the quadrature's own error adds at most 0.007^2 to bias^2, 4% of the tolerance's square at
# 64 spp (0.036^2) and 15% at 256 (0.018^2). The no-bias mean of rel_l2^2 - noise^2 above, about 7.7e-5 +- 8e-5
# (its sd over the 24, 3.9e-4, over sqrt(24)), is a bias of 0.9% or less: that 0.7% and Mitsuba's at most 0.2%
# (4096 spp, static). What it checks is the quadrature's kernel, which the real-time rows' reference (pixel
# centres, refine 4; 2 in the quick run) runs too, with another pixel filter and step.
MITSUBA_POOLED_BIAS = 0.36


def cells(quick: bool) -> list[Cell]:
    n, q = size(quick), size(True)
    volume = ["volume.resolution=[64,64,32]"] if quick else []
    out = [Cell.make(SCENE, method, params, (f"camera.resolution=[{n},{n}]", *volume, *over), {"sequence": name},
                     reference=quadrature(quick))
           for name, over in sequences(quick).items() for method, params in variants()]
    out += [Cell.make(SCENE, method, params, (f"camera.resolution=[{n},{n}]", *volume, *sequences(quick)[name]),
                      {"sequence": name}, reference=quadrature(quick))
            for name in DIFFUSION_SEQUENCES for method, params in diffusion_variants(quick)]
    out += [Cell.make(SCENE, "mitsuba", {"spp": MITSUBA_SPP[quick], "estimate_noise": True},
                      (f"camera.resolution=[{q},{q}]", *volume, *over), {"sequence": name}, reference=BOX_QUADRATURE)
            for name, over in sequences(quick).items()]
    return out


def realtime(t):
    """The rows of the real-time methods' single scattering, which the quadrature scores (every variant but the
    path tracer's and the diffusion variants', whose own table is `diffusion_table`)."""
    return t[(t["method"] != "mitsuba") & ~diffusion_rows(t)]


def diffusion_rows(t):
    return t["param_scattering"].eq("diffusion") if "param_scattering" in t else t["method"].ne(t["method"])


def diffusion_table(t, out) -> list[dict]:
    """Per sequence and method, the warm-started diffusion variant against its cold twin over the frames after the
    first (frame 0 is cold in both): the means of each one's solve (diffusion_ms), work (fine-grid sweep
    equivalents) and update_ms, their ratios, and what the warm start does to the images, with the cold frames
    as the reference: the largest per-frame rel-L2 between the two and the warm series' temporal error against
    the cold one's (cloudbench.runner.temporal_errors, from the saved renders; NaN where they are not here)."""
    from cloudbench.metrics import temporal_errors

    d = t[diffusion_rows(t)]
    rows = []
    for (name, method), g in d.groupby(["sequence", "method"], sort=True):
        warm_on = g["param_diffusion_warm_start"].astype(bool) if "param_diffusion_warm_start" in g else True
        warm, cold = g[warm_on].sort_values("frame"), g[~warm_on].sort_values("frame")
        if not len(warm) or not len(cold):
            continue
        later = [x[x["frame"] > 0] for x in (warm, cold)]
        means = [{k: float(x[k].mean()) for k in ("diffusion_ms", "diffusion_sweep_equivalents", "update_ms")}
                 for x in later]
        images = []
        for x in (warm, cold):
            paths = [out / "renders" / str(r["cell_key"]) / f"frame_{int(r['frame']):04d}" / "radiance.npy"
                     for _, r in x.iterrows()]
            images.append([np.load(p) for p in paths] if all(p.exists() for p in paths) else None)
        difference = temporal = math.nan
        if images[0] is not None and images[1] is not None and len(images[0]) == len(images[1]):
            difference = max(float(np.linalg.norm(a - b) / np.linalg.norm(b)) for a, b in zip(*images))
            temporal = float(temporal_errors(images[0], images[1])["temporal_error"])
        rows.append({"sequence": name, "method": method, "frames": len(warm),
                     "warm frames": int(warm["diffusion_warm"].fillna(False).astype(bool).sum()),
                     # frames whose first cycles took the frame before's coarse levels (its grid, the multigrid's)
                     "levels carried": int(warm["stat_diffusion_levels_carried"].fillna(False).astype(bool).sum())
                     if "stat_diffusion_levels_carried" in warm else math.nan,  # a table from before the stat
                     "cold ms": means[1]["diffusion_ms"], "warm ms": means[0]["diffusion_ms"],
                     "ms, warm / cold": means[0]["diffusion_ms"] / means[1]["diffusion_ms"],
                     "cold work": means[1]["diffusion_sweep_equivalents"],
                     "warm work": means[0]["diffusion_sweep_equivalents"],
                     "work, warm / cold": means[0]["diffusion_sweep_equivalents"]
                     / means[1]["diffusion_sweep_equivalents"],
                     "cold update_ms": means[1]["update_ms"], "warm update_ms": means[0]["update_ms"],
                     "largest rel-L2, warm vs cold": difference, "temporal error, warm vs cold": temporal,
                     "all converged": bool(g["diffusion_converged"].fillna(False).astype(bool).all())})
    return rows


def mitsuba_agreement(t) -> list[dict]:
    """Per sequence, Mitsuba's frames against the box-filtered quadrature: the median rel-L2 and noise floor, the
    largest ratio of the two and its frame, and over the frames (independent draws: each frame has its own seeds)
    the pooled ratio sqrt(sum rel_l2^2 / sum noise^2) and the bias it implies, sqrt(mean(rel_l2^2 - noise^2)).
    `problems` says why a sequence does not agree: a frame more than MITSUBA_AGREEMENT times its noise from the
    quadrature, a pooled bias above MITSUBA_POOLED_BIAS times the rms noise (`bias_in_noises`), a frame with no
    ratio to judge (an invalid image, no finite positive noise), a noise estimate not to be trusted
    (`noise_warning`), or frames missing."""
    m = t[t["method"] == "mitsuba"]
    out = []
    for name, g in m.groupby("sequence", sort=False):
        g = g.sort_values("frame")
        frame = g["frame"].to_numpy(int)
        rel = g["rel_l2"].to_numpy(float)
        noise = g["stat_noise_rel_l2"].to_numpy(float) if "stat_noise_rel_l2" in g else np.full(len(g), np.nan)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = rel / noise
        ok = np.isfinite(ratio) & np.isfinite(noise) & (noise > 0)  # an infinite noise would pass as ratio 0
        worst = int(np.argmax(np.where(ok, ratio, np.inf)))
        warned = frame[g["stat_noise_warning"].notna().to_numpy()] if "stat_noise_warning" in g else frame[:0]
        expected = int(g["sequence_frames"].iloc[0]) if "sequence_frames" in g else len(g)
        problems = [f"frame {f}: no ratio to judge it by (rel_l2 {r:.3g}, noise {n:.3g})"
                    for f, r, n in zip(frame[~ok], rel[~ok], noise[~ok])]
        problems += [f"frame {f}: {ratio[i]:.2f} times its own noise from the quadrature (at most "
                     f"{MITSUBA_AGREEMENT})" for i, f in enumerate(frame) if ok[i] and ratio[i] > MITSUBA_AGREEMENT]
        problems += [f"frame {f}: its noise estimate is not to be trusted" for f in warned]
        pooled = float(np.sqrt(np.sum(rel[ok] ** 2) / np.sum(noise[ok] ** 2))) if ok.any() else math.nan
        bias = float(np.sqrt(max(np.mean(rel[ok] ** 2 - noise[ok] ** 2), 0.0))) if ok.any() else math.nan
        in_noises = math.sqrt(max(pooled**2 - 1, 0.0)) if ok.any() else math.nan
        if in_noises > MITSUBA_POOLED_BIAS:
            problems.append(f"a pooled bias of {bias:.3g} over its frames, {in_noises:.2f} times its rms noise (at "
                            f"most {MITSUBA_POOLED_BIAS})")
        missing = sorted(set(range(expected)) - set(frame.tolist()))
        if missing or len(g) != expected:  # a frame twice hides one missing from a count of rows
            problems.append(f"{expected - len(missing)} of its {expected} frames rendered"
                            + (f" (frames {', '.join(map(str, missing))} missing)" if missing else "")
                            + (f", {len(g)} rows" if len(g) != expected - len(missing) else ""))
        out.append({"sequence": name, "frames": len(g), "spp": int(g["param_spp"].iloc[0]),
                    "median_rel_l2": float(np.median(rel)), "median_noise": float(np.median(noise)),
                    "largest_ratio": float(ratio[worst]), "at_frame": int(frame[worst]), "pooled_ratio": pooled,
                    "bias_estimate": bias, "bias_in_noises": in_noises,
                    "temporal_error": float(g["temporal_error"].iloc[0]),
                    "agrees": not problems, "problems": "; ".join(problems)})
    return out


def _summary(t):
    """Per sequence and variant. The costs are the means over the frames after the first: frame 0's leaves out
    its set-up (and a cached variant's first build with it), every later frame pays its update."""
    g = t.groupby(["sequence", "variant"])
    out = g.agg(mean_rel_l2=("rel_l2", "mean"), temporal_error=("temporal_error", "first"),
                largest_jump=("largest_jump", "first"), at_frame=("largest_jump_frame", "first"))
    later = t[t["frame"] > 0].groupby(["sequence", "variant"])
    out = out.join(later.agg(mean_frame_cost_ms=("frame_cost_ms", "mean"), mean_update_ms=("update_ms", "mean")))
    return out.reset_index()


def ghosting(t, quick: bool):
    """On `cut`, per variant: the mean rel-L2 of the GHOST_FRAMES frames from the cut on (what a renderer that
    keeps history shows after a sudden change) beside the mean of the frames before it."""
    import pandas as pd

    s = t[t["sequence"] == "cut"]
    c = cut_frame(quick)
    rows = []
    for variant, g in s.groupby("variant", sort=True):
        after = g[(g["frame"] >= c) & (g["frame"] < c + GHOST_FRAMES)]
        rows.append({"variant": variant, "method": g["method"].iloc[0],
                     "before_cut_rel_l2": float(g[g["frame"] < c]["rel_l2"].mean()),
                     "ghost_rel_l2": float(after["rel_l2"].mean()), "ghost_frames": len(after),
                     "cut_frame_rel_l2": float(g[g["frame"] == c]["rel_l2"].mean())})
    out = pd.DataFrame(rows, columns=["variant", "method", "before_cut_rel_l2", "ghost_rel_l2", "ghost_frames",
                                      "cut_frame_rel_l2"])
    # the ghost itself: what a variant adds over its method's plain series (the same method at its defaults, whose
    # variant label is the method's name) on the same frames, which the far view's own error is part of
    plain = out.set_index("variant")["ghost_rel_l2"]
    out["ghost_over_plain"] = [r["ghost_rel_l2"] - plain.get(r["method"], float("nan")) for _, r in out.iterrows()]
    return out


# each cached variant and its uncached twin, by their series labels (Method.label)
CACHED_PAIRS = (("behrens_ratering (cached)", "behrens_ratering"), ("raymarch (volume, cached)", "raymarch (volume)"))


def cache_payment(t) -> list[dict]:
    """On the sun sweep, each cached variant against its uncached twin, over the frames after the first (whose
    sun changed): the medians of the cached variant's frame cost, the uncached one's, and the cached one's
    frame_ms (its eye pass alone: the cache is rebuilt in its update). Paid means cached >= uncached - eye, to
    within the timing's own spread: the median interquartile range of the uncached frames' timed repeats (0 with
    one timed frame, the quick run), since the two costs hold the same build and differ by noise."""
    s = t[(t["sequence"] == "sun_sweep") & (t["frame"] > 0)]
    out = []
    for cached, uncached in CACHED_PAIRS:
        a, b = s[s["variant"] == cached], s[s["variant"] == uncached]
        if not len(a) or not len(b):
            continue
        cost, twin, eye, spread = (float(np.median(x)) for x in (a["frame_cost_ms"], b["frame_cost_ms"],
                                                                  a["frame_ms"], b["frame_ms_spread"]))
        builds = int((a["stat_shadow_volume_builds"] == 1).sum()) if "stat_shadow_volume_builds" in a else 0
        out.append({"cached": cached, "frames": len(a), "frames_rebuilt": builds, "median_cost_ms": cost,
                    "uncached_median_cost_ms": twin, "eye_pass_ms": eye, "timing_spread_ms": spread,
                    "paid": cost >= twin - eye - spread})
    return out


def verdict(table) -> list[str]:
    """A cached variant must rebuild its cache in every frame of the sun sweep after the first (its sun moved
    in each): a frame that kept it would render a stale shadow and cost less than it should. Mitsuba's every
    frame, on every sequence, must agree with the quadrature to within its own noise (`mitsuba_agreement`):
    the quadrature scores every other method's frames."""
    t = ok_rows(table)
    if not len(t):
        return [f"nothing rendered: all {len(table)} rows are refused"]
    paid = cache_payment(t)
    missing = [f"{cached} or {uncached}: no rows on the sun sweep to compare" for cached, uncached in CACHED_PAIRS
               if cached not in {p["cached"] for p in paid}]
    stale = [f"{p['cached']}: rebuilt its cache in {p['frames_rebuilt']} of the sun sweep's {p['frames']} frames "
             f"whose sun moved" for p in paid if p["frames_rebuilt"] != p["frames"]]
    agreement = mitsuba_agreement(t)
    expected = set(table["sequence"].unique())
    truth = [f"mitsuba: no rendered frames on the {name} sequence to check the quadrature against"
             for name in sorted(expected - {a["sequence"] for a in agreement})]
    truth += [f"mitsuba on the {a['sequence']} sequence, against the quadrature that scores every frame: "
              f"{a['problems']}" for a in agreement if not a["agrees"]]
    return missing + stale + truth


# each tile of a video upscaled this many times (nearest), so a 32- or 64-pixel frame is not a speck
VIDEO_SCALE = {True: 4, False: 2}
VIDEO_FPS = 4


# the video's difference tiles: full colour at this share of the reference's peak luminance
VIDEO_DIFF_SCALE = 0.2


def video(t, name: str, out, quick: bool) -> str:
    """One MP4 (H.264, imageio's ffmpeg) of a sequence: a row per variant, its frame beside the quadrature's and
    their difference; the markdown (raw HTML) that plays it, or "" where the frames were not kept."""
    import imageio.v3 as iio

    from cloudbench import atomic
    from cloudbench.imageio import display_srgb
    from cloudbench.refcache import lookup
    from cloudbench.scene import load_sequence
    from cloudbench.site import difference_map

    # the real-time variants, at the run's size and scored against the pixel-centre quadrature the tiles show
    # (Mitsuba's frames are box-filtered, at quick size, and its noise is in its own table)
    s = realtime(t[t["sequence"] == name])
    if not len(s):
        return ""
    path = out / f"animation_{name}.mp4"
    variants = sorted(s["variant"].unique())
    caption = (f"{name}: each row one real-time variant ({', '.join(variants)}), beside the frame's quadrature and "
               f"their difference (red brighter, blue darker, full at {VIDEO_DIFF_SCALE:.0%} of the reference's peak), "
               f"{VIDEO_FPS} frames a second.")
    # where the renders or references are not here (a fresh clone has neither), the video made with them stays
    kept = f'<video src="{path.name}" controls loop muted playsinline></video>\n\n{caption}' if path.exists() else ""
    first = s.iloc[0]
    seq = load_sequence(SCENE, json.loads(first["scene_overrides"]))
    rows = []
    for i in range(seq.frames):
        scene = seq.scene(i)
        ref = lookup(scene, first["reference_method"], json.loads(first["reference_params"]))  # what scored them
        if ref is None:
            return kept
        tiles = []
        for variant in variants:
            row = s[(s["variant"] == variant) & (s["frame"] == i)]
            if not len(row):
                return kept
            saved = out / "renders" / str(row["cell_key"].iloc[0]) / f"frame_{i:04d}" / "radiance.npy"
            if not saved.exists():
                return kept
            image = np.load(saved)
            difference = difference_map(image, ref.radiance, VIDEO_DIFF_SCALE, shrink=False)
            tiles.append(np.concatenate([display_srgb(image, scene.exposure),
                                         display_srgb(ref.radiance, scene.exposure), difference], axis=1))
        rows.append(np.concatenate(tiles, axis=0))
    k = VIDEO_SCALE[quick]
    frames = [np.repeat(np.repeat(np.round(f * 255).astype(np.uint8), k, axis=0), k, axis=1) for f in rows]
    frames = [f[: f.shape[0] // 2 * 2, : f.shape[1] // 2 * 2] for f in frames]  # yuv420p: even sides
    with atomic.atomic_path(path) as tmp:
        iio.imwrite(tmp, np.stack(frames), extension=".mp4", fps=VIDEO_FPS, codec="libx264",
                    pixelformat="yuv420p", output_params=["-movflags", "+faststart"], macro_block_size=1)
    width = frames[0].shape[1]
    return f'<video src="{path.name}" controls loop muted playsinline width="{width}"></video>\n\n{caption}'


def report(table, out, quick):
    import pandas as pd

    t = ok_rows(table)
    lines = []
    for name in sequences(quick):
        s = t[(t["sequence"] == name) & ~diffusion_rows(t)]  # what the quadrature scores, and the path tracer

        def draw(fig, ax, s=s, name=name):
            for variant, g in s.groupby("variant"):
                g = g.sort_values("frame")
                if variant == "mitsuba":
                    ax.plot(g["frame"], g["rel_l2"], "k--", marker=".", label=f"mitsuba ({size(True)}x{size(True)}, "
                            f"{int(g['param_spp'].iloc[0])} spp; box-filtered quadrature)")
                else:
                    ax.plot(g["frame"], g["rel_l2"], marker=".", label=variant)
            if name == "orbit":  # between the frames either side of v . l = 0
                az = np.linspace(ORBIT_FROM, ORBIT_TO, frames(quick))
                ax.axvline(float(np.interp(switch_azimuth(), az[::-1], np.arange(len(az))[::-1])), color="k",
                           ls=":", lw=1)
            ax.set_xlabel("frame")
            ax.set_ylabel("relative L2 error against the frame's quadrature")
            ax.set_yscale("log")
            ax.set_title(name)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7)

        lines += [figure(out / f"animation_{name}_error.png", draw), ""]
        clip = video(t, name, out, quick)
        if clip:
            lines += [clip, ""]
    summary = _summary(realtime(t))

    def draw_cost(fig, ax):
        for name, g in summary.groupby("sequence"):
            ax.scatter(g["mean_frame_cost_ms"], g["temporal_error"], label=name)
            for _, r in g.iterrows():
                ax.annotate(r["variant"], (r["mean_frame_cost_ms"], r["temporal_error"]), fontsize=5)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("mean frame cost, update included [ms]")
        ax.set_ylabel("temporal error")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)

    lines += [f"Error over the frames of each sequence (the orbit's dotted line: the SVS case switch, v . l = 0, "
              f"at azimuth {switch_azimuth():.1f} degrees).", "",
              figure(out / "animation_temporal_vs_cost.png", draw_cost), "",
              "Temporal error (the frame-to-frame change the reference does not have, over the images: "
              "docs/design.md §16) against the mean frame cost with its update.", "",
              "Per sequence and variant: the mean rel-L2, the temporal error, the largest jump and its frame, and "
              "the mean frame cost (update_ms + frame_ms) and update:", "",
              markdown(summary), ""]
    agreement = mitsuba_agreement(t)
    if agreement:
        lines += [f"Mitsuba, the ground truth, at {size(True)}x{size(True)} on every frame of each sequence (each "
                  f"frame its own seeds), against the quadrature's box filter ({BOX_QUADRATURE[1]['pixel_samples']}^2 "
                  f"rays a pixel, as Mitsuba's pixel): its rel-L2 beside its own noise floor (a second estimate). "
                  f"`agrees`: no frame is more than {MITSUBA_AGREEMENT} times its noise from the quadrature, the "
                  f"pooled bias is at most {MITSUBA_POOLED_BIAS} times the rms noise (`bias_in_noises`), every noise "
                  f"estimate is trusted and every frame rendered (`problems` says which failed). Over the "
                  f"frames, `pooled_ratio` = sqrt(sum rel_l2^2 / sum noise^2) and the bias it implies, "
                  f"`bias_estimate` = sqrt(mean(rel_l2^2 - noise^2)), 0 where the noise explains it all. Its "
                  f"temporal error is its noise's flicker, not popping.", "", markdown(pd.DataFrame(agreement)), ""]
    ghost = ghosting(realtime(t), quick)
    if len(ghost):
        counted = int(ghost["ghost_frames"].max())
        lines += [f"The jump cut (`cut`: the camera jumps to the cloud's far side at frame {cut_frame(quick)}): each "
                  f"variant's mean rel-L2 before it, at the cut's frame, and over the {counted} frames from it on "
                  "(`ghost_rel_l2`: a renderer that keeps history across frames shows the old view there), and "
                  "`ghost_over_plain`, that less its method's plain series' on the same frames: the ghost itself.",
                  "", markdown(ghost), ""]
    trade = amortisation(realtime(t))
    if len(trade):
        lines += ["Temporal amortisation against the full marcher it amortises, per sequence, over the frames after "
                  "the first: its median frame cost (update + frame) over the full marcher's (`cost_ratio`; issue "
                  "33's bar on the orbit: at most a third at 1/16), both mean errors and both temporal errors. "
                  "Every frame of the orbit and the sun sweep is a step of about 3 degrees, and at 1/16 a 4x4 "
                  f"block's fresh pixels are 4 pixels apart, so the clamp's neighbourhood spans 16 of the image's "
                  f"{size(quick)} pixels.", "", markdown(trade), ""]
    lines += [figure(out / "animation_error_vs_cost.png", lambda fig, ax: _error_vs_cost(ax, summary)), "",
              "Mean error per frame against mean frame cost, per sequence: every variant, the ray marcher's full "
              "and amortised frames joined (each amortised frame marches a quarter or a sixteenth of the pixels "
              "and reprojects the rest).", ""]
    warm = diffusion_table(t, out)
    if warm:
        w = pd.DataFrame(warm)
        lines += ["Multiple scattering in motion: grid diffusion (docs/design.md §14, the multigrid solve) on the "
                  "sequences whose sun or cloud changes every frame, each frame's solve warm-started from the frame "
                  "before's fluence against the same variant cold, over the frames after the first (frame 0 is cold "
                  "in both): the solve's time (`diffusion_ms`, inside `update_ms`), its work in fine-grid sweep "
                  "equivalents, and what the warm start does to the images, the cold frames the reference (the "
                  "largest per-frame rel-L2 between the two, and the warm series' temporal error against the cold "
                  "one's). A frame starts cold where the solve before it did not converge: `warm frames` counts "
                  "those that did not (a new grid is no reason: the fluence is resampled onto it), and `levels "
                  "carried` those whose first cycles took the frame before's coarse levels instead of building "
                  "them (where its grid is the frame's: the evolving cloud's moves). Their error "
                  "against the "
                  "truth is not here: the frames' reference is single scattering's quadrature, and Mitsuba's "
                  "multiple scattering of every frame is not rendered.", "", markdown(w, floatfmt=".3g"), "",
                  f"- warm over cold, the solve's time: {w['ms, warm / cold'].min():.2f} to "
                  f"{w['ms, warm / cold'].max():.2f}; its work: {w['work, warm / cold'].min():.2f} to "
                  f"{w['work, warm / cold'].max():.2f}.", ""]
    paid = cache_payment(t)
    if paid:
        lines += ["On the sun sweep (frames after the first, medians): a cached variant rebuilds its cache in the "
                  "update of every frame, so its cost is at least its uncached twin's minus its own eye pass "
                  "(`paid`, to within the uncached frames' timing spread):", "",
                  markdown(pd.DataFrame(paid)), ""]
    return lines


AMORTISED = ("raymarch", "raymarch (reproject 1/4)", "raymarch (reproject 1/16)")  # joined, in this order


def amortisation(t):
    """Per sequence and amortised variant, over the frames after the first (frame 0 is a full render for every
    variant, and pays no update): its median frame cost (update + frame) over the full marcher's, the mean
    rel-L2 of both, and both series' temporal errors. Medians, as the other costs here: one frame that took 25
    times its update and frame (a sun sweep's first step, 387 ms against 16) once moved a mean ratio from 0.39
    to 0.74."""
    import pandas as pd

    rows = []
    later = t[t["frame"] > 0]
    for name, g in later.groupby("sequence", sort=False):
        by = {v: rows_ for v, rows_ in g.groupby("variant")}
        if AMORTISED[0] not in by:
            continue
        full = by[AMORTISED[0]]
        for variant in AMORTISED[1:]:
            if variant in by:
                r = by[variant]
                rows.append({"sequence": name, "variant": variant,
                             "cost_ratio": r["frame_cost_ms"].median() / full["frame_cost_ms"].median(),
                             "mean_rel_l2": r["rel_l2"].mean(), "full_mean_rel_l2": full["rel_l2"].mean(),
                             "temporal_error": r["temporal_error"].iloc[0],
                             "full_temporal_error": full["temporal_error"].iloc[0]})
    return pd.DataFrame(rows)


def _error_vs_cost(ax, summary) -> None:
    for k, (name, g) in enumerate(summary.groupby("sequence", sort=False)):
        colour = f"C{k}"
        ax.scatter(g["mean_frame_cost_ms"], g["mean_rel_l2"], color=colour, s=12, label=name)
        line = g.set_index("variant").reindex([v for v in AMORTISED if v in set(g["variant"])])
        ax.plot(line["mean_frame_cost_ms"], line["mean_rel_l2"], color=colour, lw=1)
        for _, r in g[g["variant"].isin(AMORTISED)].iterrows():
            ax.annotate(r["variant"].replace("raymarch", "rm"), (r["mean_frame_cost_ms"], r["mean_rel_l2"]),
                        fontsize=5)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("mean frame cost, update included [ms]")
    ax.set_ylabel("mean relative L2 error per frame")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)


def headline(table) -> str:
    """svs's largest jump on the orbit (the method whose compositing order switches there), and the largest of
    any real-time variant where another's is larger."""
    t = realtime(ok_rows(table))
    s = _summary(t)
    orbit = s[(s["sequence"] == "orbit")].sort_values("largest_jump", ascending=False)
    if not len(orbit):
        return "nothing rendered"
    worst = orbit.iloc[0]
    svs = orbit[orbit["variant"] == "svs"]
    text = (f"On the orbit through the SVS switch svs's largest frame-to-frame jump is "
            f"{svs['largest_jump'].iloc[0]:.3g} of the image, at frame {int(svs['at_frame'].iloc[0])}"
            if len(svs) else "On the orbit through the SVS switch")
    if not len(svs) or worst["variant"] != "svs":
        text += (f"{';' if len(svs) else ''} the largest of any variant is {worst['variant']}'s, "
                 f"{worst['largest_jump']:.3g} at frame {int(worst['at_frame'])}")
    return text + "."


EXPERIMENT = Experiment(
    title="clouds that move: per-frame error, temporal error and popping, and the cost of each frame",
    cells=cells,
    report=report,
    timing={"quick": (0, 1), "full": (1, 3)},
    save_images=True,
    verdict=verdict,
    headline=headline,
)
