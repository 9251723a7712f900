"""Error against run time: slice counts 16 to 1024 for every slice method, samples per pixel for Mitsuba,
step for the quadrature, on `cumulus`; log-log with the Pareto front, and the time each method needs
to reach stated error targets."""

from __future__ import annotations

from cloudbench.experiment import Experiment
from cloudbench.report import error_vs_time_plot, markdown, ok_rows, time_to_reach
from cloudbench.runner import Cell

from .common import resolution, slice_methods

SCENE = "cumulus"
TARGETS = (0.05, 0.02, 0.01)


def cells(quick: bool) -> list[Cell]:
    res = [resolution(quick)]
    counts = (16, 64, 256) if quick else (16, 32, 64, 128, 256, 512, 1024)
    out = []
    for method in slice_methods():
        for n in counts:
            p = {"slices": n, "light_slices": n} if method == "behrens_ratering" else {"slices": n}
            out.append(Cell.make(SCENE, method, p, res))
            if method == "svs":  # the committed fixed buffer beside the auto one: the cost of the accuracy
                out.append(Cell.make(SCENE, method, {**p, "shadow_resolution": 512}, res))
            if method == "behrens_ratering":
                out.append(Cell.make(SCENE, method, {**p, "cache_shadow_volume": True}, res))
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
        row = t[(t["variant"] == variant) & (t["param_slices"] == n)]
        return (float(row["rel_l2"].iloc[0]), float(row["frame_ms"].iloc[0])) if len(row) else (float("nan"),) * 2

    top = int(t["param_slices"].max())
    auto, fixed, br = at("svs", top), at("svs (shadow 512)", top), at("behrens_ratering", top)
    return ["Where each curve's floor comes from. SVS and half-angle keep second order out to the highest slice "
            "count because their shadow buffer grows with the slices (default shadow_resolution = 0: 2.5 x slices, "
            "rounded up to a power of two, docs/design.md §3.7); that accuracy costs a light pass of R^2 texels per "
            f"slice: at {top} slices SVS gives {auto[0]:.2g} in {auto[1]:.0f} ms with the auto buffer and "
            f"{fixed[0]:.2g} in {fixed[1]:.0f} ms with a fixed 512-texel one, whose own error is that floor. "
            f"Behrens-Ratering ends at {br[0]:.2g}: from about 512 slices on its error is the floor of its 512-texel "
            "shadow volume, whatever the slice count. Mitsuba's floor "
            "is its noise, falling as 1/sqrt(spp); the quadrature at coarser steps converges to the reference, "
            f"whose own estimated error is {float(t['reference_noise'].max()):.2g} (`reference_noise`)."]


def report(table, out, quick):
    t = ok_rows(table)
    lines = [error_vs_time_plot(t, out / "error_vs_time.png", "cumulus: error against frame time"), "",
             "Relative L2 error of linear radiance against the quadrature reference, over median frame time "
             "(wall time after glFinish on this machine). The dashed line joins the runs no other run beats on "
             "both axes.", "",
             *_floors(t), "",
             "Time to reach each error target (ms, smallest median frame time of any run at or "
             "below it; blank: never reached in this sweep):", "", markdown(time_to_reach(t, TARGETS)), "",
             "All runs:", ""]
    cols = ["variant", "param_slices", "param_spp", "param_step", "stat_shadow_resolution", "rel_l2", "rel_l2_cloud",
            "flip_cloud", "frame_ms", "frame_ms_spread", "memory_bytes"]
    lines.append(markdown(t[[c for c in cols if c in t]].sort_values(["variant", "frame_ms"])))
    return lines


EXPERIMENT = Experiment(
    title="error against median frame time for every method on cumulus",
    cells=cells,
    report=report,
)
