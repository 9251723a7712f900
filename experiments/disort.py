"""DISORT's test problem 3 (van de Hulst 1980, table 37; Stamnes et al.'s DISORT test suite), an external check of
multiple scattering with a forward-peaked phase (issue 34): a plane-parallel slab, Henyey-Greenstein g = 0.75,
albedo 1, a beam at mu0 = 1 of flux pi, no ground, optical depth 1 and 8. `TABLE` holds its intensities; the
values are DISORT's own 16-stream answer: at tau = 1, mu = 1 an independent Monte Carlo of the slab gives 0.0390,
1.4% below it (issue 34 says 1.3%, against the rounded 0.0395).

The scene (scenes/disort_slab.toml, `slab_scene`): the slab 1 thick and 40 wide (its sides 20 optical depths of
tau = 1 away), the sun at the zenith with irradiance pi (the beam's flux through a horizontal plane), a camera 20
away with a 0.5-degree field of view, near-orthographic, looking at the middle of a face (`overrides`).

The experiment: every real-time method, single scattering and grid diffusion at their defaults, on every value,
scored against Mitsuba multiple on the same scene; the report sets each beside the table. Mitsuba's own agreement
with the table is tests/test_references.py's (1% and three standard errors)."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from cloudbench.experiment import Experiment
from cloudbench.report import markdown, ok_rows
from cloudbench.runner import Cell

from .common import realtime_methods

G = 0.75
# (tau, mu): the intensity; mu > 0 upward at the top, mu < 0 diffuse downward at the bottom
TABLE = {(1.0, 0.1): 0.151159, (1.0, 0.5): 0.101103, (1.0, 1.0): 0.0395460,
         (1.0, -1.0): 3.05855, (1.0, -0.5): 0.266648, (1.0, -0.1): 0.213750,
         (8.0, 0.1): 0.379740, (8.0, 0.5): 0.519598, (8.0, 1.0): 0.493302,
         (8.0, -1.0): 0.669581, (8.0, -0.5): 0.422350, (8.0, -0.1): 0.236362}
# the value the table's own accuracy limits: an independent Monte Carlo is 1.4% below DISORT there
LOOSE = {(1.0, 1.0): 0.02}
SCENE = "disort_slab"  # scenes/disort_slab.toml: the slab at tau = 1, its camera above looking down
DISTANCE = 20.0  # the camera's distance from the face it looks at: with the scene's 0.5-degree view, near-orthographic


def overrides(tau: float, mu: float) -> list[str]:
    """The scene's overrides for one value: the optical depth, and a camera at mu looking at the middle of the top
    face (mu > 0: upward intensity) or of the bottom face (mu < 0: diffuse downward intensity; the sun is a
    directional light, a delta no camera ray hits, so a camera below sees only the diffuse light)."""
    face = np.array([0.0, 0.0, 1.0 if mu > 0 else 0.0])
    eye = face + DISTANCE * np.array([math.sqrt(1.0 - mu * mu), 0.0, mu])
    vector = lambda v: "[" + ",".join(f"{x:.9g}" for x in v) + "]"  # noqa: E731
    return [f"medium.extinction={tau:g}", f"camera.position={vector(eye)}", f"camera.look_at={vector(face)}"]


def slab_scene(tau: float, mu: float, g: float = G):
    from cloudbench.scene import load_scene

    return load_scene(SCENE, [*overrides(tau, mu), f"medium.hg_g={g:g}"])


def mitsuba_intensity(tau: float, mu: float, spp: int, g: float = G, seed: int = 0) -> tuple[float, float]:
    """Mitsuba multiple's intensity: (the mean radiance over the pixels, its standard error from their spread)."""
    from cloudbench.method import render
    from cloudbench.plugins import get_method

    r = render(get_method("mitsuba"), slab_scene(tau, mu, g), {"scattering": "multiple", "spp": spp, "seed": seed})
    values = r.radiance[..., 0].ravel().astype(np.float64)
    return float(values.mean()), float(values.std(ddof=1) / math.sqrt(values.size))


# quick (CI): both depths, a view from above and one from below, two methods; the full run every value and method
QUICK_VALUES = ((1.0, 0.5), (1.0, -0.5), (8.0, 0.5), (8.0, -0.5))
QUICK_METHODS = ("svs", "raymarch")
MODELS = ("single", "diffusion")  # `scattering` at each method's defaults


def reference(quick: bool) -> tuple[str, dict]:
    """Mitsuba multiple at 8x8: 4096 spp gives a standard error of 0.2-0.9% a value, 32768 about a third of it."""
    return "mitsuba", {"scattering": "multiple", "spp": 4096 if quick else 32768}


def cells(quick: bool) -> list[Cell]:
    values = QUICK_VALUES if quick else tuple(TABLE)
    methods = QUICK_METHODS if quick else realtime_methods()
    return [Cell.make(SCENE, method, {"scattering": model}, overrides(tau, mu), {"tau": tau, "mu": mu},
                      reference=reference(quick))
            for tau, mu in values for method in methods for model in MODELS]


def intensities(table: pd.DataFrame, quick: bool) -> tuple[pd.DataFrame, list[str]]:
    """One row a value: DISORT's, the quadrature's exact single scattering and Mitsuba's (the references' means
    over their pixels; Mitsuba's standard error from their spread), and each series' image mean (the row's
    mean_ratio x Mitsuba's mean), all as intensities; and the lines naming what a full table would have but this
    one lacks (a failed or refused cell)."""
    from cloudbench.refcache import reference_for

    t = ok_rows(table)
    t["series"] = t["method"] + " " + t["param_scattering"]
    wanted = {(dict(c.labels)["tau"], dict(c.labels)["mu"], f"{c.method} {dict(c.params)['scattering']}")
              for c in cells(quick)}
    missing = sorted(wanted - set(zip(t["tau"], t["mu"], t["series"])))
    twice = t.groupby(["tau", "mu", "series"]).size()
    if (twice > 1).any():
        raise ValueError(f"disort: more than one row for {twice[twice > 1].index.tolist()}")
    ref_method, ref_params = reference(quick)
    rows = []
    for (tau, mu), g in t.groupby(["tau", "mu"], sort=False):
        scene = slab_scene(tau, mu)
        values = reference_for(scene, ref_method, ref_params).radiance[..., 0].ravel().astype(np.float64)
        single = reference_for(scene, "reference", {"error_estimate": False}).radiance[..., 0].mean()
        mitsuba = float(values.mean())
        row = {"tau": tau, "mu": mu, "DISORT": TABLE[(tau, mu)], "exact single": float(single), "mitsuba": mitsuba,
               "mitsuba_se": float(values.std(ddof=1) / math.sqrt(values.size))}
        for _, r in g.iterrows():
            row[r["series"]] = r["mean_ratio"] * mitsuba
        rows.append(row)
    lines = [f"missing: {method_model} at tau = {tau:g}, mu = {mu:g}" for tau, mu, method_model in missing]
    return pd.DataFrame(rows).sort_values(["tau", "mu"], ascending=[True, False]), lines


def report(table, out, quick):
    df, missing = intensities(table, quick)
    methods = sorted({c.method for c in cells(quick)})
    values = df[["tau", "mu", "DISORT"]].copy()
    values["exact single / DISORT"] = df["exact single"] / df["DISORT"]
    values["mitsuba - DISORT"] = df["mitsuba"] / df["DISORT"] - 1.0
    values["mitsuba_se"] = df["mitsuba_se"] / df["DISORT"]
    single, model = df[["tau", "mu"]].copy(), df[["tau", "mu"]].copy()
    for m in methods:
        if f"{m} single" in df:
            single[m] = df[f"{m} single"] / df["exact single"] - 1.0
        if f"{m} single" in df and f"{m} diffusion" in df:
            # the light model's own error: the method's single scattering replaced by the exact one
            model[m] = (df[f"{m} diffusion"] - df[f"{m} single"] + df["exact single"]) / df["DISORT"] - 1.0
    ref_params = reference(quick)[1]
    lines = ["DISORT's test problem 3 (van de Hulst 1980, table 37): a plane-parallel slab, HG g = 0.75, albedo 1, "
             "a beam at mu0 = 1 of flux pi, no ground; upward intensity at the top (mu > 0) and diffuse downward "
             "intensity at the bottom (mu < 0), near-orthographic cameras at 8x8 (experiments/disort.py). The "
             "table's value, the share of it single scattering holds (the quadrature's exact single scattering), "
             f"and Mitsuba multiple's relative difference from it ({ref_params['spp']} spp, `mitsuba_se` its "
             "standard error):", "", markdown(values, floatfmt=".4f"), "",
             "Each real-time method's single scattering at its defaults against the exact: its own sampling's "
             "error (a slice method's slices span the 40-wide slab's extent along the slicing axis, so few cross "
             "its thickness where the view is oblique):", "", markdown(single, floatfmt=".4f"), "",
             "Grid diffusion (the P1 field of docs/design.md §14.3) at the defaults, the light model's own error: "
             "each method's image (its mean_ratio against Mitsuba's image, times Mitsuba's mean) with its single "
             "scattering replaced by the exact, against DISORT's value:", "", markdown(model, floatfmt=".4f"), ""]
    errors = model.drop(columns=["tau", "mu"]).abs()
    if errors.size and errors.notna().all().all():
        lines += [f"Grid diffusion's light model is off DISORT by {errors.min().min():.1%} to {errors.max().max():.1%} "
                  "over the values and methods. DISORT's 16 streams are not exact either: at tau = 1, mu = 1 an "
                  "independent Monte Carlo is 1.4% below it.", ""]
    if missing:
        lines += ["Not rendered (so not in the tables above):", "", *[f"- {line}" for line in missing], ""]
    return lines


EXPERIMENT = Experiment(
    title="DISORT's slab: Mitsuba and the real-time multiple-scattering models against a published table",
    cells=cells,
    report=report,
)
