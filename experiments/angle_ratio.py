"""The angle ratio r = theta_e / (theta_e + theta_s) from 0 (view-aligned) to 1 (light-aligned), with
SVS's 1/3 and half-angle's 1/2 marked, for several sun angles, at fixed and at varying slice counts."""

from __future__ import annotations

import numpy as np

from cloudbench.experiment import Experiment
from cloudbench.report import figure, markdown, ok_rows
from cloudbench.runner import Cell

from .common import quadrature, resolution, sun_at_angle

SCENE = "cumulus"


def _grid(quick):
    ratios = (0.0, 1 / 3, 0.5, 1.0) if quick else tuple(np.round(np.linspace(0, 1, 13), 4)) + (1 / 3,)
    sun_angles = (40.0, 130.0) if quick else (20.0, 50.0, 80.0, 100.0, 130.0, 160.0)
    counts = (64,) if quick else (64, 128, 256)
    return sorted(set(ratios)), sun_angles, counts


def cells(quick: bool) -> list[Cell]:
    res = resolution(quick)
    ratios, sun_angles, counts = _grid(quick)
    out = []
    for angle in sun_angles:
        over = [res, sun_at_angle(SCENE, angle, [res])]
        for n in counts:
            for r in ratios:
                out.append(Cell.make(SCENE, "svs", {"slices": n, "ratio": float(r)}, over, {"sun_angle": angle},
                                     reference=quadrature(quick)))
    return out


def report(table, out, quick):
    t = ok_rows(table)
    # the grid holds 1/3 exactly beside its 4-decimal neighbour 0.3333: one column in the heat map
    t["param_ratio"] = t["param_ratio"].round(3)
    n_fixed = 128 if 128 in set(t["param_slices"]) else int(t["param_slices"].min())
    fixed = t[t["param_slices"] == n_fixed]
    heat = fixed.pivot_table(index="sun_angle", columns="param_ratio", values="rel_l2", aggfunc="mean")

    def draw_heat(fig, ax):
        im = ax.imshow(np.log10(heat.to_numpy()), aspect="auto", origin="lower", cmap="viridis",
                       extent=(-0.5, len(heat.columns) - 0.5, -0.5, len(heat.index) - 0.5))
        ax.set_xticks(range(len(heat.columns)), [f"{c:.2f}" for c in heat.columns], rotation=60, fontsize=7)
        ax.set_yticks(range(len(heat.index)), [f"{a:g}" for a in heat.index])
        for r, name in ((1 / 3, "svs"), (0.5, "half")):
            cols = list(np.round(heat.columns, 3))
            if round(r, 3) in cols:
                ax.axvline(cols.index(round(r, 3)), color="w", ls="--", lw=1)
                ax.text(cols.index(round(r, 3)), -0.4, name, color="w", fontsize=8, ha="center")
        ax.set_xlabel("ratio r")
        ax.set_ylabel("angle between v and l [deg]")
        ax.set_title(f"log10 relative L2 error, {n_fixed} slices")
        fig.colorbar(im, ax=ax)

    def draw_curves(fig, ax):
        for (angle, n), g in t.groupby(["sun_angle", "param_slices"]):
            g = g.sort_values("param_ratio")
            ax.semilogy(g["param_ratio"], g["rel_l2"], marker=".", label=f"{angle:g} deg, {n} slices")
        for r in (1 / 3, 0.5):
            ax.axvline(r, color="k", ls=":", lw=1)
        ax.set_xlabel("ratio r (1/3 = SVS, 1/2 = half-angle)")
        ax.set_ylabel("relative L2 error")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=6, ncol=2)

    best = t.loc[t.groupby(["sun_angle", "param_slices"])["rel_l2"].idxmin(),
                 ["sun_angle", "param_slices", "param_ratio", "rel_l2"]]
    at = {r: t[np.isclose(t["param_ratio"], round(r, 3))].groupby(["sun_angle", "param_slices"])["rel_l2"].mean()
          for r in (1 / 3, 0.5)}
    best = best.set_index(["sun_angle", "param_slices"]).assign(rel_l2_at_one_third=at[1 / 3], rel_l2_at_half=at[0.5])
    return [figure(out / "angle_ratio_heatmap.png", draw_heat), "",
            "Error over r and the sun angle at a fixed slice count; dashed lines mark SVS (1/3) and half-angle (1/2).",
            "", figure(out / "angle_ratio_curves.png", draw_curves), "",
            "The same as curves, for every slice count: how the best r moves with the sun angle and the count.", "",
            "Best ratio per sun angle and slice count, against r = 1/3 and r = 1/2:", "",
            markdown(best.reset_index()), ""]


EXPERIMENT = Experiment(
    title="SVS error over the angle ratio r for several sun angles",
    cells=cells,
    report=report,
)
