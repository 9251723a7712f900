"""The fixed cost of a frame: each GL method at a tiny image (8x8, 8-texel shadow buffers, so nothing is
filled) against its slice or step count, beside its fill-rate floor (the same draws and target switches with
shaders that only fetch and blend, timed in the same run). From these rows: the cost per slice, per draw and
per target switch, and the share of the default frame at a large image that does not shrink with pixels.
On a GPU the fixed cost is most of a frame; if Python's share of it grows, that decides slicing against ray
marching by itself (docs/design.md §11)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from cloudbench.experiment import Experiment
from cloudbench.report import figure, markdown, ok_rows
from cloudbench.runner import Cell

from .common import quadrature

SCENE = "cumulus"
TINY = "camera.resolution=[8,8]"


def _large(quick: bool) -> str:
    n = 128 if quick else 512
    return f"camera.resolution=[{n},{n}]"


# (series, method, parameters at count n); the 8-texel buffers keep the fill out of the fixed cost
SERIES = [
    ("svs", "svs", lambda n: {"slices": n, "shadow_resolution": 8}),
    ("half_angle", "half_angle", lambda n: {"slices": n, "shadow_resolution": 8}),
    ("behrens_ratering", "behrens_ratering", lambda n: {"slices": n, "light_slices": n, "shadow_resolution": 8}),
    ("behrens_ratering (cached)", "behrens_ratering",
     lambda n: {"slices": n, "light_slices": 8, "shadow_resolution": 8, "cache_shadow_volume": True}),
    ("raymarch", "raymarch", lambda n: {"steps": n}),
]
DEFAULTS = {"svs": {}, "half_angle": {}, "behrens_ratering": {}, "raymarch": {}}


def cells(quick: bool) -> list[Cell]:
    counts = (25, 100, 200) if quick else (25, 50, 100, 200, 400, 800)
    out = [Cell.make(SCENE, method, params(n), (TINY,), {"series": series, "count": n},
                      reference=quadrature(quick))
           for series, method, params in SERIES for n in counts]
    for method, params in DEFAULTS.items():  # the default frame, tiny and large: the share that stays
        for res in (TINY, _large(quick)):
            out.append(Cell.make(SCENE, method, params, (res,), {"series": f"{method} default", "count": 0},
                                 reference=quadrature(quick)))
    return out


def unit_costs(t):
    """Least squares over the tiny slice-method rows: frame_ms = a_series + draws c_draw + switches c_switch +
    copies c_copy. BR cached has draws without switches, svs two of each per slice, BR a copy per light slice,
    so the three are told apart. Returns ({term: ms}, residual rms in ms)."""
    rows = t[t["method"] != "raymarch"]
    series = sorted(set(rows["series"]))
    design = np.column_stack([*(rows["series"] == s for s in series), rows["draw_calls"], rows["target_switches"],
                              rows["copies"].fillna(0.0)]).astype(float)
    coef, *_ = np.linalg.lstsq(design, rows["frame_ms"].to_numpy(float), rcond=None)
    residual = rows["frame_ms"].to_numpy(float) - design @ coef
    c_draw, c_switch, c_copy = coef[len(series):]
    return {"draw": c_draw, "target switch": c_switch, "copy": c_copy}, float(np.sqrt(np.mean(residual**2)))


def _sweep(table):
    t = ok_rows(table)
    sweep = t[t["count"] > 0].copy()
    sweep["copies"] = sweep["stat_copies"] if "stat_copies" in sweep else np.nan
    return t, sweep


def report(table, out, quick):
    t, sweep = _sweep(table)

    def draw(fig, ax):
        for series, g in sweep.groupby("series"):
            g = g.sort_values("count")
            line, = ax.loglog(g["count"], g["frame_ms"], marker="o", label=series)
            if g["floor_frame_ms"].notna().any():
                ax.loglog(g["count"], g["floor_frame_ms"], ls=":", color=line.get_color())
        ax.set_xlabel("slices or steps")
        ax.set_ylabel("frame [ms] at 8x8 (dotted: fill-rate floor, the same draws)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)

    per_slice = []
    for series, g in sweep.groupby("series"):
        slope, _ = np.polyfit(g["count"].astype(float), g["frame_ms"].astype(float), 1)
        per_slice.append({"series": series, "ms_per_slice_or_step": slope,
                          "cpu_share": float((g["cpu_ms"] / g["frame_ms"]).median()),
                          "frame_over_floor_at_200": _at(g, 200, "fill_rate_floor_ratio")})
    costs, rms = unit_costs(sweep)
    share = []
    for method in DEFAULTS:
        d = t[t["series"] == f"{method} default"]
        tiny = d[d["scene_overrides"].str.contains("8,8")]["frame_ms"]
        large = d[~d["scene_overrides"].str.contains("8,8")]["frame_ms"]
        if len(tiny) and len(large):
            share.append({"method": method, "frame_ms_8x8": float(tiny.iloc[0]),
                          "frame_ms_large": float(large.iloc[0]), "fixed_share": float(tiny.iloc[0] / large.iloc[0])})
    big = _large(quick).split("=")[1]
    cols = ["series", "count", "frame_ms", "cpu_ms", "floor_frame_ms", "fill_rate_floor_ratio", "draw_calls",
            "target_switches"]
    return [figure(out / "frame_cost.png", draw), "",
            "Frames at 8x8 with 8-texel buffers: what a frame costs when it fills nothing. `cpu_ms` is the part "
            "spent issuing commands (on llvmpipe a target switch rasterises the queued draws before it returns, so "
            "it is most of the frame); the floor is the same draws and switches with shaders that only fetch and "
            "blend.", "", markdown(sweep[cols].sort_values(["series", "count"])), "",
            "Cost per slice (or step, for the ray marcher: its steps are shader work, one draw a frame), the median "
            "share of issue time, and the frame over its floor at 200:", "", markdown(pd.DataFrame(per_slice)), "",
            f"Unit costs, least squares over the slice methods' rows (residual {rms:.3g} ms rms): "
            + ", ".join(f"{k} {1e3 * v:.1f} us" for k, v in costs.items()) + ".", "",
            f"The default frame at 8x8 over the same at {big}: the share that does not shrink with pixels "
            "(the shadow buffer's fill stays; on a GPU the fill shrinks and this share grows).", "",
            markdown(pd.DataFrame(share)), ""]


def _at(g, count, column):
    row = g[g["count"] == count]
    return float(row[column].iloc[0]) if len(row) and column in row and row[column].notna().any() else np.nan


def headline(table) -> str:
    _, sweep = _sweep(table)
    svs = sweep[sweep["series"] == "svs"]
    costs, _ = unit_costs(sweep)
    frame, ratio = _at(svs, 200, "frame_ms"), _at(svs, 200, "fill_rate_floor_ratio")
    return (f"svs at 8x8, 200 slices: {frame:.3g} ms a frame, {ratio:.2f}x the same draws with trivial shaders; "
            f"a draw {1e3 * costs['draw']:.1f} us, a target switch {1e3 * costs['target switch']:.1f} us")


EXPERIMENT = Experiment(
    title="the fixed cost of a frame: per slice, per draw, per target switch",
    cells=cells,
    report=report,
    timing={"quick": (1, 3), "full": (2, 9)},
    floor_frames=5,
    headline=headline,
)
