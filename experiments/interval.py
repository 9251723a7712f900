"""Per-pixel against constant eye interval (paper section 3.3) as the field of view widens; the camera
moves in so the cloud keeps filling the view."""

from __future__ import annotations

import math

from cloudbench.experiment import Experiment
from cloudbench.report import figure, markdown, ok_rows
from cloudbench.runner import Cell

from .common import quadrature, resolution

SCENE = "cumulus"


def _camera(fov: float) -> list[str]:
    distance = max(1.0 / math.tan(math.radians(fov) / 2.0) + 0.9, 1.15)  # outside the box (y = -1)
    return [f"camera.fov={fov}", f"camera.position=[0.1,{-distance:.4f},0.2]"]


def cells(quick: bool) -> list[Cell]:
    res = resolution(quick)
    fovs = (10.0, 90.0) if quick else (5.0, 10.0, 20.0, 40.0, 60.0, 80.0, 100.0, 120.0)
    reference = quadrature(quick)
    out = [Cell.make(SCENE, "svs", {"eye_interval": mode}, [res, *_camera(fov)], {"fov": fov}, reference=reference)
           for fov in fovs for mode in ("per_pixel", "constant")]
    # the ray marcher steps along each ray itself, so its interval is exact per pixel: the baseline at each fov
    return out + [Cell.make(SCENE, "raymarch", {}, [res, *_camera(fov)], {"fov": fov}, reference=reference)
                  for fov in fovs]


def report(table, out, quick):
    t = ok_rows(table)

    t["series"] = t.apply(lambda r: f"svs {r['param_eye_interval']}" if r["method"] == "svs" else r["variant"], axis=1)

    def draw(fig, ax):
        for mode, g in t.groupby("series"):
            g = g.sort_values("fov")
            ax.semilogy(g["fov"], g["rel_l2"], marker="o", label=mode)
        ax.set_xlabel("vertical field of view [deg]")
        ax.set_ylabel("relative L2 error")
        ax.grid(True, alpha=0.3)
        ax.legend()

    wide = t.pivot_table(index="fov", columns="series", values="rel_l2").reset_index()
    bent = t[t["series"] == "svs per_pixel"][["fov", "stat_ratio_used", "stat_order_violation_fraction"]]
    return [figure(out / "interval.png", draw), "",
            "SVS at its defaults with the eye interval per pixel, d / |cos(w_p, n)|, and constant, "
            "d / cos(theta_e): they agree at a narrow view and part as the view widens. `raymarch` (200 steps, "
            "its defaults) steps along each ray, so its eye interval is exact at every field of view.", "",
            markdown(wide), "",
            "The ratio each field of view was rendered with: where r = 1/3 would composite some pixels out of "
            "order (`stat_order_violation_fraction` of those that see the box), the normal is bent toward the "
            "eye axis (docs/design.md §3.3).", "", markdown(bent.sort_values("fov")), ""]


EXPERIMENT = Experiment(
    title="per-pixel against constant eye interval over the field of view",
    cells=cells,
    report=report,
)
