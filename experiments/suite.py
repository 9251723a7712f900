"""The suite (issue 36): every real-time method, built-in or plug-in, at its best settings on a set of scenes. Each
(scene, method) is a search over the method's declared tuning knobs (cloudbench/search.py) for its error-cost
Pareto set, against the quadrature. `cloudbench run suite -m NAME --scene PATH` runs the methods named instead of
every registered one, and adds the scene files named beside the suite's own."""

from __future__ import annotations

import pandas as pd

from cloudbench import plugins
from cloudbench.experiment import Experiment, Selection
from cloudbench.report import markdown, ok_rows, pareto_rows
from cloudbench.search import Study, outcomes

from .common import QUADRATURE, REALTIME_KINDS, resolution

# TODO(lead): the suite's scene files (issue 36 item 1, from the scenes helper) replace this placeholder
SCENES = ("cumulus", "cumulus_vdb")
SEED = 0
# (scenes, trials per (scene, method), trials asked per round) of each size
SIZE = {"quick": (2, 4, 2), "full": (len(SCENES), 30, 6)}


def methods(selection: Selection) -> list[str]:
    """The methods named, else every registered real-time method (entry-point plug-ins too)."""
    if selection.methods:
        return list(selection.methods)
    return [m for m in plugins.method_names() if plugins.get_method(m).kind in REALTIME_KINDS]


def studies(quick: bool, selection: Selection) -> list[Study]:
    n_scenes, trials, batch = SIZE["quick" if quick else "full"]
    scenes = [*SCENES[:n_scenes], *selection.scenes]
    res = (resolution(quick),)
    return [Study(scene, method, res, QUADRATURE, trials=trials, seed=SEED, batch=batch)
            for scene in scenes for method in methods(selection)]


def _knob_columns(t: pd.DataFrame) -> list[str]:
    names = {p.name for m in t["method"].unique() for p in plugins.get_method(m).knobs()}
    return [f"param_{n}" for n in sorted(names) if f"param_{n}" in t]


def report(table, out, quick):
    told = outcomes(table)
    t = ok_rows(table)
    t = t[t["study"].notna()] if "study" in t else t.iloc[:0]
    # a front of the trials told a success: an image with invalid output or a method's problems is a failed trial
    complete = set(map(tuple, told.loc[told["state"] == "complete", ["study", "trial"]].to_numpy()))
    t = t[[(s, int(n)) in complete for s, n in zip(t["study"], t["trial"])]]
    lines = ["Each (scene, method) is a search over the method's tuning knobs (`cloudbench methods` lists them as "
             "[searched: ...]) minimising relative L2 error against the quadrature and the median frame time; "
             "below, each search's Pareto set (no other trial of it is both faster and more accurate).", ""]
    for study, g in t.groupby("study", sort=False):
        front = pareto_rows(g, "frame_ms")
        cols = ["trial", "rel_l2", "frame_ms", "fetches_per_pixel", "needs_static", *_knob_columns(g)]
        failed = told[(told["study"] == study) & (told["state"] == "fail")]
        lines += [f"### {study}", "", markdown(front[[c for c in cols if c in front]]), ""]
        if len(failed):
            lines += [f"{len(failed)} failed trials: " + "; ".join(f"{r.trial}: {r.failure}"
                                                                  for r in failed.itertuples()), ""]
    return lines


def verdict(table) -> list[str]:
    """A search that found no configuration fails the run (its trials all refused, invalid or flawed)."""
    told = outcomes(table)
    return [f"study {s}: no trial rendered a valid image ({len(g)} failed: {g['failure'].iloc[0]})"
            for s, g in told.groupby("study") if not (g["state"] == "complete").any()]


EXPERIMENT = Experiment(
    title="every method at its searched best settings, per scene: error-cost Pareto sets",
    cells=None,
    studies=studies,
    report=report,
    verdict=verdict,
    cost=True,
)
