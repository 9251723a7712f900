"""Shadow memory against error: Behrens-Ratering's shadow volume and SVS's shadow buffer over their
resolution (and BR's layer count), with the bytes each allocates."""

from __future__ import annotations

from cloudbench.experiment import Experiment
from cloudbench.report import figure, markdown, ok_rows
from cloudbench.runner import Cell

from .common import quadrature, resolution

SCENE = "cumulus"


def cells(quick: bool) -> list[Cell]:
    res, reference = [resolution(quick)], quadrature(quick)
    sizes = (32, 128) if quick else (16, 32, 64, 128, 256, 512, 1024)
    out = []
    for n in sizes + (() if quick else (2048, 4096)):
        for slices in ((200,) if quick else (200, 800)):  # at 800 slices the buffer's floor shows
            out.append(Cell.make(SCENE, "svs", {"shadow_resolution": n, "slices": slices}, res, reference=reference))
    for n in sizes:
        for layers in ((200,) if quick else (50, 200)):
            out.append(Cell.make(SCENE, "behrens_ratering", {"shadow_resolution": n, "light_slices": layers}, res,
                                 reference=reference))
    return out


def report(table, out, quick):
    t = ok_rows(table)
    t["series"] = t.apply(lambda r: f"svs shadow buffer, {int(r['param_slices'])} slices" if r["method"] == "svs"
                          else f"BR shadow volume, {int(r['param_light_slices'])} layers", axis=1)

    def draw(fig, ax):
        for series, g in t.groupby("series"):
            g = g.sort_values("memory_bytes")
            ax.loglog(g["memory_bytes"] / 2**20, g["rel_l2"], marker="o", label=series)
            for _, r in g.iterrows():
                ax.annotate(str(int(r["param_shadow_resolution"])), (r["memory_bytes"] / 2**20, r["rel_l2"]),
                            fontsize=6, alpha=0.7)
        ax.set_xlabel("memory allocated by the method [MiB] (labels: shadow resolution)")
        ax.set_ylabel("relative L2 error")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)

    cols = ["series", "param_shadow_resolution", "rel_l2", "rel_l2_cloud", "memory_bytes", "frame_ms"]
    return [figure(out / "shadow_memory.png", draw), "",
            "Error against all the memory each method allocates (density texture, eye buffer, shadow buffer or "
            "volume), over the shadow resolution: SVS needs one light-space buffer, BR a volume of them. Each "
            "curve falls until its slicing error takes over: the buffer's own error shrinks as the resolution "
            "grows while the slicing error does not, so at 800 slices SVS needs a finer buffer than at 200 "
            "(its default, shadow_resolution = 0, takes 2.5 x slices rounded up to a power of two). BR's "
            "volume pays for resolution with layers x resolution^2 bytes.", "",
            markdown(t[cols].sort_values(["series", "param_shadow_resolution"])), ""]


EXPERIMENT = Experiment(
    title="error against shadow memory: BR shadow volume and SVS shadow buffer",
    cells=cells,
    report=report,
)
