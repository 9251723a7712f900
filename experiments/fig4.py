"""The paper's figure 4: `cumulus` (128x128x64), SVS with 200 slices at 512x512, beside Behrens-Ratering
(with and without the cached shadow volume), half-angle, ray marching with 200 steps (secondary march, light
volume, cached light volume) and as games ship it (empty-space skipping, 128 steps, 20 quadratic sun intervals;
the 200-step march is its baseline), and Mitsuba single and multiple scattering, all scored against the
single-scattering quadrature. The main job of the README's first command."""

from __future__ import annotations

import json

import numpy as np

from cloudbench.experiment import Experiment
from cloudbench.report import figure, markdown, ok_rows
from cloudbench.runner import Cell

from .common import SHIPPED_MARCH, resolution

SCENE = "cumulus"
SHIPPED = {"steps": 128, **SHIPPED_MARCH}  # the marcher as games ship it; the 200-step march is its baseline


def cells(quick: bool) -> list[Cell]:
    res = [resolution(quick, full=512, small=96)]
    spp = 16 if quick else 64
    return [Cell.make(SCENE, m, p, res) for m, p in [
        ("svs", {"slices": 200}),
        ("half_angle", {"slices": 200}),
        ("behrens_ratering", {"slices": 200, "light_slices": 200}),
        ("behrens_ratering", {"slices": 200, "light_slices": 200, "cache_shadow_volume": True}),
        ("raymarch", {"steps": 200}),
        ("raymarch", SHIPPED),
        ("raymarch", {"steps": 200, "shadow": "volume"}),
        ("raymarch", {"steps": 200, "shadow": "volume", "cache_shadow_volume": True}),
        ("mitsuba", {"scattering": "single", "spp": spp}),
        ("mitsuba", {"scattering": "multiple", "spp": spp}),
    ]]


def _label(row) -> str:
    if row["method"] == "mitsuba":
        return f"mitsuba {row['param_scattering']}"
    return row["variant"]


def _gpu_timer_note(t) -> str:
    """Why `gpu_ms` has values or none: the GL methods' timer calibration (methods/gl.py), as the rows say."""
    verdicts = sorted(set(t.loc[t["method"] != "mitsuba", "gpu_timer"].dropna())) if "gpu_timer" in t else []
    if t["gpu_ms"].notna().any():
        return f"`gpu_ms` is the GL timer query, which this driver's calibration trusts ({'; '.join(verdicts)})."
    if verdicts:
        return ("`gpu_ms` is empty: the GL timer queries do not measure device time on this driver, so no row "
                f"reports one ({verdicts[0]}).")
    return "`gpu_ms` is empty: these rows predate the timer calibration."


def report(table, out, quick):
    t = ok_rows(table)
    t["label"] = t.apply(_label, axis=1)
    order = ["svs", "half_angle", "behrens_ratering", "behrens_ratering (cached)", "raymarch",
             "raymarch (skip, quadratic sun)", "raymarch (volume)", "raymarch (volume, cached)", "mitsuba single",
             "mitsuba multiple"]
    t = t.assign(_o=t["label"].map({k: i for i, k in enumerate(order)})).sort_values("_o").drop(columns="_o")
    t["fps"] = 1000.0 / t["frame_ms"]
    cols = ["label", "fps", "frame_ms", "frame_ms_spread", "cpu_ms", "gpu_ms", "setup_ms", "shadow_volume_ms", "rel_l2",
            "rel_l2_cloud", "delta_e_mean", "delta_e_mean_cloud", "delta_e_p95_cloud", "flip", "flip_cloud",
            "transmittance_mae", "reference_noise", "memory_bytes"]
    cost = ["label", "draw_calls", "target_switches", "fragments", "texture_fetches", "fetches_per_pixel",
            "floor_frame_ms", "fill_rate_floor_ratio"]
    share = float(t["cloud_fraction"].iloc[0])
    clipped = float(t["reference_clipped_fraction"].max())
    lines = [f"The cloud covers {share:.0%} of the frame: the `_cloud` columns measure over those pixels only "
             f"(reference view transmittance below 0.99); the others average in the black background. "
             f"{clipped:.1%} of the reference's pixels clip at the scene's display exposure.", "",
             "Errors against the `reference` quadrature of single scattering (so Mitsuba's multiple "
             "scattering row shows model error, not discretisation error); `reference_noise` is the "
             "quadrature's estimated own error. Frame times are wall time after glFinish on this machine; "
             "`cpu_ms` is the part of it spent issuing the frame's commands, before the finish (on llvmpipe a "
             "render-target switch rasterises the queued draws before it returns, so for the slice methods it is "
             "most of the frame, not Python). " + _gpu_timer_note(t), "",
             markdown(t[[c for c in cols if c in t]]), "", *_shipped(t),
             "What each GL frame costs whatever the rasteriser (docs/design.md §11): draw calls, render-target "
             "switches, fragments shaded (samples-passed query), texture fetches (3-D and 2-D, counted exactly in "
             "a separate counting frame) and fetches per image pixel; `fill_rate_floor_ratio` is the frame time "
             "over the same draws with shaders that only fetch and blend, timed in this run.", "",
             markdown(t[t["method"] != "mitsuba"][cost]), ""]
    grid = _image_grid(t, out)
    if grid:
        lines += [grid, "", "The images in row order of the table, then the reference; the second row shows "
                  "|image - reference| in linear radiance at the scene's exposure, scaled by 10.", ""]
    return lines


def _shipped(t) -> list[str]:
    """The marcher as games ship it against its 200-step baseline, in this run (issue 33's bar: half the frame
    at the baseline's error within 5%). The verdict allows for each row's interquartile range of frames; rows
    timed minutes apart can drift more than that (the interleaved probe of docs/design.md §9 does not)."""
    labels = ("raymarch", "raymarch (skip, quadratic sun)")
    base, shipped = (t[t["label"] == k] for k in labels)
    missing = [k for k, rows in zip(labels, (base, shipped)) if not len(rows)]
    if missing:  # a refused or failed row, or a table from before the row existed: said, never left out
        return [f"The ray marcher as games ship it against its baseline: no verdict, no rendered row of "
                f"{' or '.join(repr(k) for k in missing)} in this table.", ""]
    b, s = base.iloc[0], shipped.iloc[0]
    values = [float(v) for v in (b["frame_ms"], s["frame_ms"], b["rel_l2"], s["rel_l2"])]
    if not all(np.isfinite(values)) or min(values) <= 0:
        return ["The ray marcher as games ship it has no finite frame time or error beside its baseline here: "
                "no verdict.", ""]
    ratio, error = values[1] / values[0], values[3] / values[2]
    half_b, half_s = 0.5 * float(b["frame_ms_spread"]), 0.5 * float(s["frame_ms_spread"])
    best = (values[1] - half_s) / (values[0] + half_b)
    worst = (values[1] + half_s) / max(values[0] - half_b, 1e-9)
    if error > 1.05 or best > 0.5:
        verdict = "outside the bar"
    elif worst <= 0.5:
        verdict = "within the bar"
    else:
        verdict = f"the frames' spread leaves it unresolved ({best:.2f} to {worst:.2f})"
    size = next(("x".join(str(n) for n in json.loads(o.split("=", 1)[1])) for o in json.loads(s["scene_overrides"])
                 if o.startswith("camera.resolution=")), "the scene's resolution")
    return [f"The ray marcher as games ship it ({', '.join(f'{k} = {v}' for k, v in SHIPPED.items())}) takes "
            f"{ratio:.2f} of its 200-step baseline's frame at {size} ({values[1]:.0f} against {values[0]:.0f} ms) "
            f"at {error:.2f} of its rel-L2 ({values[3]:.4f} against {values[2]:.4f}). Against the bar of half the "
            f"frame at the baseline's error within 5%: {verdict}.", ""]


def _image_grid(t, out):
    from cloudbench.imageio import display_srgb

    renders = out / "renders"
    keys = [(row["label"], renders / row["cell_key"] / "radiance.npy") for _, row in t.iterrows()]
    keys = [(label, p) for label, p in keys if p.exists()]
    if not keys:  # report rebuilt without the (uncommitted) renders: keep the committed figure
        return ""
    from cloudbench.refcache import reference_for
    from cloudbench.scene import load_scene

    scene = load_scene(SCENE, json.loads(t["scene_overrides"].iloc[0]))
    ref = reference_for(scene)
    images = [(label, np.load(p)) for label, p in keys] + [("reference", ref.radiance)]

    def draw(fig, ax):
        ax.remove()
        n = len(images)
        for i, (label, img) in enumerate(images):
            a = fig.add_subplot(2, n, i + 1)
            a.imshow(display_srgb(img, scene.exposure))
            a.set_title(label, fontsize=7)
            a.axis("off")
            b = fig.add_subplot(2, n, n + i + 1)
            b.imshow(np.clip(np.abs(img - ref.radiance).max(axis=2) * 10 * 2**scene.exposure, 0, 1), cmap="magma",
                     vmin=0, vmax=1)
            b.axis("off")

    return figure(out / "fig4_images.png", draw, size=(2.0 * len(images), 4.4))


EXPERIMENT = Experiment(
    title="the paper's figure 4 (cumulus, 200 slices, 512x512) for every method",
    cells=cells,
    report=report,
    save_images=True,
    floor_frames=3,
    cost=True,
)
