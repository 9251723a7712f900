"""Error and time as the angle between view and sun sweeps 0 to 180 degrees through the case switch at 90."""

from __future__ import annotations

from cloudbench.experiment import Experiment
from cloudbench.report import figure, markdown, ok_rows
from cloudbench.runner import Cell

from .common import quadrature, realtime_methods, resolution, sun_at_angle

SCENE = "cumulus"


def cells(quick: bool) -> list[Cell]:
    res = resolution(quick)
    angles = (0.0, 45.0, 89.0, 91.0, 135.0, 180.0) if quick else (
        0.0, 15.0, 30.0, 45.0, 60.0, 75.0, 85.0, 89.0, 89.9, 90.1, 91.0, 95.0, 105.0, 120.0, 135.0, 150.0, 165.0, 180.0)
    out = []
    for angle in angles:
        over = [res, sun_at_angle(SCENE, angle, [res])]
        for method in realtime_methods():
            out.append(Cell.make(SCENE, method, {}, over, {"sun_angle": angle}, reference=quadrature(quick)))
    return out


def report(table, out, quick):
    t = ok_rows(table)

    def draw(metric, ylabel):
        def _draw(fig, ax):
            for variant, g in t.groupby("variant"):
                g = g.sort_values("sun_angle")
                ax.plot(g["sun_angle"], g[metric], marker=".", label=variant)
            ax.axvline(90, color="k", ls=":", lw=1)
            ax.set_xlabel("angle between v and l [deg] (90: case switch)")
            ax.set_ylabel(ylabel)
            if metric == "rel_l2":
                ax.set_yscale("log")
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=8)
        return _draw

    cols = ["variant", "sun_angle", "slice_case", "stat_ratio_used", "rel_l2", "rel_l2_cloud", "flip_cloud",
            "frame_ms"]
    return [figure(out / "sun_angle_error.png", draw("rel_l2", "relative L2 error")), "",
            "Error at the default settings as the sun moves from behind the viewer (0) to straight ahead (180).", "",
            figure(out / "sun_angle_time.png", draw("frame_ms", "median frame time [ms]")), "",
            "Frame time over the same sweep: the slice polygons change with the slice normal.", "",
            markdown(t[cols].sort_values(["variant", "sun_angle"])), ""]


EXPERIMENT = Experiment(
    title="error and frame time against the view-sun angle, through the case switch",
    cells=cells,
    report=report,
)
