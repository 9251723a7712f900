"""Error against run time and against texture fetches: slice or step counts 16 to 1024 for every real-time
method (the slice methods and the ray marcher with both shadow modes), samples per pixel for Mitsuba, step
for the quadrature, on `cumulus`; log-log with the Pareto front, what each method needs to reach stated
error targets, and each slice method's fill-rate floor ratio."""

from __future__ import annotations

import pandas as pd

from cloudbench.experiment import Experiment
from cloudbench.report import error_vs_time_plot, markdown, ok_rows, pareto_rows, time_to_reach
from cloudbench.runner import Cell

from .common import SHIPPED_MARCH, realtime_methods, resolution, sampling

SCENE = "cumulus"
TARGETS = (0.05, 0.02, 0.01)


def cells(quick: bool) -> list[Cell]:
    res = [resolution(quick)]
    counts = (16, 64, 256) if quick else (16, 32, 64, 128, 256, 512, 1024)
    out = []
    for method in realtime_methods():
        for n in counts:
            p, labels = sampling(method, n), {"samples": n}
            out.append(Cell.make(SCENE, method, p, res, labels))
            if method == "svs":  # the committed fixed buffer beside the auto one: the cost of the accuracy
                out.append(Cell.make(SCENE, method, {**p, "shadow_resolution": 512}, res, labels))
            if method == "behrens_ratering":
                out.append(Cell.make(SCENE, method, {**p, "cache_shadow_volume": True}, res, labels))
            if method == "raymarch":
                out.append(Cell.make(SCENE, method, {**p, **SHIPPED_MARCH}, res, labels))
                for cached in (False, True):
                    out.append(Cell.make(SCENE, method, {**p, "shadow": "volume", "cache_shadow_volume": cached},
                                         res, labels))
    for spp in ((4, 16) if quick else (4, 16, 64, 256)):
        out.append(Cell.make(SCENE, "mitsuba", {"spp": spp}, res))
    # the quadrature at coarser steps than the cached reference (which is at half the auto step)
    from cloudbench import plugins
    from cloudbench.scene import load_scene

    h = plugins.get_method("reference")(load_scene(SCENE, res)).auto_step()
    for k in ((8,) if quick else (16, 8, 4, 2)):
        out.append(Cell.make(SCENE, "reference", {"step": h * k}, res))
    return out


def _floors(t) -> list[str]:
    """Where each curve's floor comes from, with this run's numbers."""
    def at(variant, n):
        row = t[(t["variant"] == variant) & (t["samples"] == n)]
        return (float(row["rel_l2"].iloc[0]), float(row["frame_ms"].iloc[0])) if len(row) else (float("nan"),) * 2

    top = int(t["samples"].max())
    auto, fixed, br = at("svs", top), at("svs (shadow 512)", top), at("behrens_ratering", top)
    rm, rv, rs = at("raymarch", top), at("raymarch (volume)", top), at("raymarch (skip, quadratic sun)", top)
    return ["Where each curve's floor comes from. SVS and half-angle keep second order out to the highest slice "
            "count because their shadow buffer grows with the slices (default shadow_resolution = 0: 2.5 x slices, "
            "rounded up to a power of two, docs/design.md §3.7); that accuracy costs a light pass of R^2 texels per "
            f"slice: at {top} slices SVS gives {auto[0]:.2g} in {auto[1]:.0f} ms with the auto buffer and "
            f"{fixed[0]:.2g} in {fixed[1]:.0f} ms with a fixed 512-texel one, whose own error is that floor. "
            f"Behrens-Ratering ends at {br[0]:.2g}: from about 512 slices on its error is the floor of its 512-texel "
            "shadow volume, whatever the slice count. The ray marcher's secondary march takes light_steps = 32 "
            f"samples toward the sun whatever the view steps (at {top} steps: {rm[0]:.2g}); "
            + (f"as games ship it, with skipping and {SHIPPED_MARCH['light_steps']} quadratic sun intervals, "
               f"shortest at the sample, it floors at {rs[0]:.2g}; " if rs[0] == rs[0] else "")
            + "its light volume, at "
            f"the density grid's resolution, is read trilinearly, which overstates the sun's transmittance between "
            f"texel centres (at {top} steps: {rv[0]:.2g}). Mitsuba's floor "
            "is its noise, falling as 1/sqrt(spp); the quadrature at coarser steps converges to the reference, "
            f"whose own estimated error is {float(t['reference_noise'].max()):.2g} (`reference_noise`)."]


def _front(t, cost, unit) -> str:
    rows = pareto_rows(t, cost)
    return "; ".join(f"{r['variant']}" + (f" at {int(r['samples'])}" if pd.notna(r.get("samples")) else "")
                     + f" ({r['rel_l2']:.2g} in {r[cost]:.4g} {unit})" for _, r in rows.iterrows())


def _floor_ratios(t) -> str:
    g = t[t["fill_rate_floor_ratio"].notna()].groupby("variant")["fill_rate_floor_ratio"]
    return markdown(g.agg(["min", "median", "max"]).reset_index().rename(
        columns={"min": "floor ratio min", "median": "median", "max": "max"}))


def report(table, out, quick):
    t = ok_rows(table)
    gl_rows = t[t["fetches_per_pixel"].notna()]
    lines = [error_vs_time_plot(t, out / "error_vs_time.png", "cumulus: error against frame time"), "",
             "Relative L2 error of linear radiance against the quadrature reference, over median frame time "
             "(wall time after glFinish on this machine). The dashed line joins the runs no other run beats on "
             "both axes.", "",
             *_floors(t), "",
             "Time to reach each error target (ms, smallest median frame time of any run at or "
             "below it; blank: never reached in this sweep):", "", markdown(time_to_reach(t, TARGETS)), "",
             "On the error-time front: " + _front(t, "frame_ms", "ms") + ".", "",
             error_vs_time_plot(gl_rows, out / "error_vs_fetches.png", "cumulus: error against texture fetches",
                                time="fetches_per_pixel", xlabel="texture fetches per image pixel (counted)"), "",
             "The same GL runs against a cost that does not depend on the rasteriser: texture fetches per image "
             "pixel per frame (3-D and 2-D, shadow and light passes included, counted exactly in a separate "
             "counting frame; docs/design.md §11).", "",
             "Fetches per pixel to reach each error target:", "",
             markdown(time_to_reach(gl_rows, TARGETS, cost="fetches_per_pixel", unit="fetches/px")), "",
             "On the error-fetches front: " + _front(gl_rows, "fetches_per_pixel", "fetches/px") + ".", "",
             "Fill-rate floor ratio of each slice method over its runs: frame time over the same draws with "
             "shaders that only fetch and blend, timed in this run (1 = the method costs no more than its "
             "fetches and blending):", "", _floor_ratios(t), "",
             "All runs:", ""]
    cols = ["variant", "samples", "param_spp", "param_step", "stat_shadow_resolution", "rel_l2", "rel_l2_cloud",
            "flip_cloud", "frame_ms", "frame_ms_spread", "fetches_per_pixel", "draw_calls", "fill_rate_floor_ratio",
            "memory_bytes"]
    lines.append(markdown(t[[c for c in cols if c in t]].sort_values(["variant", "frame_ms"])))
    return lines


EXPERIMENT = Experiment(
    title="error against median frame time and against texture fetches for every method on cumulus",
    cells=cells,
    report=report,
    floor_frames=3,
    cost=True,
)
