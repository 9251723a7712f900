"""Numerical stability on the stiff and extreme cases of DESIGN 6, for every method.

Each case is a scene variant (and, for the paper-formulation variants, method parameters). Every method
renders it at its defaults unless the case is about a parameter; slice methods also render it at 4x
their slices, to see whether the error falls. A row passes when the image is finite, non-negative and
bounded by the single-scattering bound albedo * max p * E (no single-scattered radiance can exceed it),
or when the method refused the case before rendering and said why.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cloudbench.runner import Cell

from .common import figure, markdown, sun_at_angle

TITLE = "stiff and extreme cases: NaN, negative, bounded, convergent"
SCENE = "cumulus"
METHODS = ("svs", "half_angle", "behrens_ratering", "reference", "mitsuba")
SLICE = ("svs", "half_angle", "behrens_ratering")
SAVE_IMAGES = True
TIMING = {"quick": (0, 1), "full": (0, 1)}
VOLUME_DIR = Path(__file__).resolve().parent.parent / "scenes" / "data"


@dataclass(frozen=True)
class Case:
    name: str
    overrides: tuple = ()
    params: dict = field(default_factory=dict)  # method parameters, for slice methods only
    methods: tuple = METHODS
    default_config: bool = True  # False: a paper-formulation or precision variant, expected to misbehave


def _volume_file(name: str) -> str:
    return f'volume.file="{VOLUME_DIR / name}"'


def cases(quick: bool, res: str) -> list[Case]:
    angle = lambda a: sun_at_angle(SCENE, a, [res])  # noqa: E731
    out = [Case(f"density x{scale:g}", (f"medium.extinction={30.0 * scale:g}",))
           for scale in ((1e-4, 1.0, 1e4) if quick else (1e-4, 1e-2, 1.0, 1e2, 1e4))]
    out += [
        Case("empty volume", ("volume.generator=\"homogeneous\"", "volume.density=0.0", "volume.resolution=[4,4,4]",
                              "volume.seed=0")),
        Case("single voxel", (_volume_file("single_voxel.npy"),)),
        Case("thin sheet", (_volume_file("thin_sheet.npy"),)),
        Case("sun behind camera (v.l=+1)", (angle(0.0),)),
        Case("sun in front (v.l=-1)", (angle(180.0),)),
        Case("v.l=+1e-3", (angle(math.degrees(math.acos(1e-3))),)),
        Case("v.l=-1e-3", (angle(math.degrees(math.acos(-1e-3))),)),
        Case("sun grazing the slices (r=0, v.l=1e-3)", (angle(math.degrees(math.acos(1e-3))),),
             {"ratio": 0.0}, ("svs",), False),
        Case("fov 5", ("camera.fov=5.0", "camera.position=[0.6,-22.0,0.9]")),
        Case("fov 120", ("camera.fov=120.0", "camera.position=[0.1,-1.2,0.2]")),
        Case("camera on the box face", ("camera.position=[0.1,-1.0,0.2]",)),
        Case("camera inside the box", ("camera.position=[0.75,-0.8,0.3]", "camera.look_at=[0.0,0.0,0.0]")),
        Case("albedo 0", ("medium.albedo=0.0",)),
        Case("albedo 1", ("medium.albedo=1.0",)),
        Case("hg g=+0.99", ("medium.phase=\"hg\"", "medium.hg_g=0.99")),
        Case("hg g=-0.99", ("medium.phase=\"hg\"", "medium.hg_g=-0.99")),
    ]
    for n in (1, 2, 4096):
        out.append(Case(f"{n} slices", (), {"slices": n}, SLICE))
    for bits in (8, 16):
        out.append(Case(f"{bits}-bit buffers", (), {"precision": bits}, SLICE, False))
    for scale in ((1.0, 1e2) if quick else (1.0, 1e2, 1e4)):
        dens = (f"medium.extinction={30.0 * scale:g}",)
        out.append(Case(f"linear attenuation, density x{scale:g}", dens, {"attenuation": "linear"}, SLICE, False))
        out.append(Case(f"riemann, density x{scale:g}", dens, {"integration": "riemann"}, SLICE, False))
        if scale != 1.0:
            out.append(Case(f"8-bit buffers, density x{scale:g}", dens, {"precision": 8}, SLICE, False))
    return out


def write_volumes() -> None:
    """The two hand-made grids of the suite, shipped under scenes/data (regenerated if missing)."""
    VOLUME_DIR.mkdir(parents=True, exist_ok=True)
    if not (VOLUME_DIR / "single_voxel.npy").exists():
        grid = np.zeros((16, 16, 8), np.float32)
        grid[8, 8, 4] = 1.0
        np.save(VOLUME_DIR / "single_voxel.npy", grid)
    if not (VOLUME_DIR / "thin_sheet.npy").exists():
        grid = np.zeros((32, 32, 16), np.float32)
        grid[4:28, 4:28, 8] = 1.0  # one voxel thick: the shortest support the filter allows
        np.save(VOLUME_DIR / "thin_sheet.npy", grid)


def cells(quick: bool) -> list[Cell]:
    write_volumes()
    n = 40 if quick else 96
    res = f"camera.resolution=[{n},{n}]"
    spp = 16 if quick else 64
    out = []
    for case in cases(quick, res):
        for method in case.methods:
            params = dict(case.params) if method in SLICE else {}
            if method == "mitsuba":
                params = {"spp": spp}
            labels = {"case": case.name, "default_config": case.default_config, "slices_factor": 1}
            out.append(Cell.make(SCENE, method, params, (res, *case.overrides), labels))
            # at 4x slices BR's default shadow volume is 512 x 512 x 801 layers (840 MB): full runs only
            if method in SLICE and "slices" not in params and not (quick and method == "behrens_ratering"):
                base = params.get("slices", 200)
                finer = {**params, "slices": 4 * base}
                if method == "behrens_ratering":
                    finer["light_slices"] = 4 * base
                out.append(Cell.make(SCENE, method, finer, (res, *case.overrides), {**labels, "slices_factor": 4}))
    return out


def single_scattering_bound(scene) -> float:
    """albedo * max phase * E: a bound on single-scattered radiance, since integral T sigma dt <= 1."""
    if scene.sun is None:
        return 0.0
    m = scene.medium
    p_max = 1 / (4 * math.pi) if m.phase == "isotropic" else (1 + abs(m.hg_g)) / (4 * math.pi * (1 - abs(m.hg_g)) ** 2)
    return float(m.albedo.max() * p_max * scene.sun.irradiance.max())


def judge(table):
    """Add `bound`, `bounded`, `passes` and, for slice methods, `converges` (error at 4x slices lower)."""
    from scenes import load_scene

    t = table.copy()
    bounds = {}
    for ov in set(t["scene_overrides"].dropna()):
        bounds[ov] = single_scattering_bound(load_scene(SCENE, json.loads(ov)))
    t["bound"] = t["scene_overrides"].map(bounds)
    ok = t["status"] == "ok"
    # 1e-6 absolute: float32 rounding on images whose bound is about 0.1
    t["bounded"] = ok & (t["max_radiance"] <= t["bound"] * (1 + 1e-4) + 1e-6)
    t["finite"] = ok & (t["nan_count"] == 0)
    t["non_negative"] = ok & (t["negative_count"] == 0)
    t["refused"] = t["status"].str.startswith("refused")
    t["passes"] = t["refused"] | (t["finite"] & t["non_negative"] & t["bounded"])
    coarse = t[t["slices_factor"] == 1].set_index(["case", "method"])["rel_l2"]
    fine = t[t["slices_factor"] == 4].set_index(["case", "method"])["rel_l2"]
    conv = (fine < coarse.reindex(fine.index)).rename("converges")
    t = t.merge(conv.reset_index(), on=["case", "method"], how="left")
    return t


def verdict(table) -> list[str]:
    """The suite's assertion: every method at its default configuration passes every case."""
    t = judge(table)
    bad = t[(t["slices_factor"] == 1) & t["default_config"].astype(bool) & ~t["passes"]]
    return [f"{r['method']} on '{r['case']}': status {r['status']}, {r['nan_count']} NaN/Inf, {r['negative_count']} "
            f"negative, max {r['max_radiance']:.4g} against bound {r['bound']:.4g}" for _, r in bad.iterrows()]


def report(table, out, quick):
    t = judge(table)
    base = t[t["slices_factor"] == 1]
    summary = base.pivot_table(index="case", columns="method", values="passes", aggfunc="all")
    default = base[base["default_config"].astype(bool)]
    failures = base[~base["passes"]]
    cols = ["case", "method", "status", "nan_count", "negative_count", "max_radiance", "bound", "rel_l2", "converges"]
    lines = [f"{int(default['passes'].sum())} of {len(default)} (case, method) pairs at the default configuration "
             f"pass (finite, non-negative, bounded by albedo * max p * E, or refused with a reason); "
             f"{int(base['passes'].sum())} of {len(base)} including the paper-formulation and precision variants.",
             "", "Pass (True) per case and method:", "", markdown(summary.reset_index().fillna("")), "",
             "Every row at the base slice count (`converges`: error at 4x slices is lower):", "",
             markdown(base[cols].sort_values(["case", "method"])), ""]
    if len(failures):
        lines += ["Failures:", "", markdown(failures[cols]), ""]
    grid = _worst_grid(base, out)
    if grid:
        lines += [grid, "", "The worst cases by relative error (top) beside their references (bottom).", ""]
    return lines


def _worst_grid(base, out, count=6):
    from cloudbench.imageio import display_srgb
    from cloudbench.runner import reference_for
    from scenes import load_scene

    ok = base[(base["status"] == "ok") & np.isfinite(base["rel_l2"]) & (base["method"] != "reference")]
    worst = ok.sort_values("rel_l2", ascending=False).head(count)
    items = []
    for _, row in worst.iterrows():
        path = out / "renders" / row["cell_key"] / "radiance.npy"
        if path.exists():
            scene = load_scene(SCENE, json.loads(row["scene_overrides"]))
            items.append((f"{row['case']}\n{row['method']} ({row['rel_l2']:.2g})", np.load(path),
                          reference_for(scene).radiance, scene.exposure))
    if not items:
        return ""

    def draw(fig, ax):
        ax.remove()
        for i, (label, img, ref, exposure) in enumerate(items):
            for k, im in enumerate((img, ref)):
                a = fig.add_subplot(2, len(items), k * len(items) + i + 1)
                a.imshow(display_srgb(np.nan_to_num(np.clip(im, 0, None), posinf=1e3), exposure))
                a.set_title(label if k == 0 else "reference", fontsize=6)
                a.axis("off")

    return figure(out / "stability_worst.png", draw, size=(2.2 * len(items), 4.8))
