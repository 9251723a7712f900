"""The suite (docs/design.md §17): every real-time method, built-in or plug-in, at its best settings on a declared
set of standard scenes, ranked over them. Each (scene, method) is a seeded search over the method's declared
tuning knobs (cloudbench/search.py) for its error-cost Pareto set against the quadrature; the report turns the
trials into the answer (cloudbench/ranking.py): each method's cheapest configuration that reaches each error
target on each scene, Dolan & Moré performance profiles with a static and a moving sun, and a verdict paragraph
written from those tables. `cloudbench run suite -m NAME --scene PATH` ranks the methods named instead of every
registered one, with the scene files named beside the suite's own."""

from __future__ import annotations

import math

import pandas as pd

from cloudbench import plugins, ranking, search
from cloudbench.experiment import Experiment, Selection
from cloudbench.report import markdown
from cloudbench.search import Study, at_bounds, outcomes

from .common import REALTIME_KINDS, reference_for, resolution

# The standard scenes, in the order the suite reports them: each a scene file in scenes/ whose `description` says
# in one line what it stresses (tests/test_suite_scenes.py checks each is what its name claims).
SCENES = (
    "suite_frontlit",  # the base case: the figure-4 cumulus, sun behind the viewer
    "suite_backlit",  # sun ahead
    "suite_switch",  # 3 degrees from the SVS case switch
    "suite_vdb",  # the shipped OpenVDB file
    "suite_stratus",  # a thin wide layer
    "suite_dense",  # extinction x10
    "suite_wispy",  # extinction x0.1
    "suite_widefield",  # fov 95, close to the cloud
    "suite_large",  # 256x256x128
    "suite_hg",  # Henyey-Greenstein g = 0.8
)
# CI's three: the base case, and two where the slice methods miss 5% at their defaults (measured at 64x64: svs
# 0.204 on the deck, 0.058 dense), so the search has something to find
QUICK_SCENES = ("suite_frontlit", "suite_stratus", "suite_dense")
SEED = 0
# (trials per (scene, method), trials asked per round): quick checks the pipeline (a ranking of three trials is no
# finding, as its report's banner says); full is what the committed ranking rests on
SIZE = {"quick": (4, 2), "full": (30, 6)}  # quick at (3, 3), all three random, took twice (4, 2)'s CI time
COST = "frame_ms"  # what ranks: this machine's median frame time; fetches per pixel are shown beside it
COSTS = {"frame_ms": "ms", "fetches_per_pixel": "fetches/px"}
PROFILE_TARGETS = (0.02, 0.01)  # the targets whose profiles are drawn (every target has its ranking table)


def methods(selection: Selection) -> list[str]:
    """The methods named, else every registered real-time method (entry-point plug-ins too)."""
    if selection.methods:
        return list(selection.methods)
    return [m for m in plugins.method_names() if plugins.get_method(m).kind in REALTIME_KINDS]


def studies(quick: bool, selection: Selection) -> list[Study]:
    trials, batch = SIZE["quick" if quick else "full"]
    scenes = [*(QUICK_SCENES if quick else SCENES), *selection.scenes]
    res = (resolution(quick),)
    return [Study(scene, method, res, reference_for(method, quick), trials=trials, seed=SEED, batch=batch,
                  objective=COST) for scene in scenes for method in methods(selection)]


def trials(table: pd.DataFrame) -> pd.DataFrame:
    """The rows of searches (and their per-frame twins): what the suite ranks."""
    return table[table["study"].notna()] if "study" in table else table.iloc[:0]


def static_rows(t: pd.DataFrame) -> pd.DataFrame:
    """The static-sun ranking's rows: the search's own trials and their winners' re-timings, without the
    per-frame twins (a twin is the same image as its trial at a price a static sun never pays, so it could win
    there only by timing noise)."""
    return t[t["twin_of"].isna()] if "twin_of" in t else t


def searched(t: pd.DataFrame) -> pd.DataFrame:
    """The search's own trials: neither the per-frame twins nor the winners' re-timings."""
    t = static_rows(t)
    return t[~ranking.retimes(t)]


def holes(t: pd.DataFrame) -> list[tuple[str, str]]:
    """(scene, method) pairs of the table's scenes and methods with no trial: a method never run on a scene would
    count as failing it (runs of different selections into one folder); the verdict fails on them."""
    have = set(zip(t["scene"], t["method"]))
    return [(s, m) for s in sorted(t["scene"].unique()) for m in sorted(t["method"].unique()) if (s, m) not in have]


def ranked(t: pd.DataFrame, sun: str) -> pd.DataFrame:
    """The rows a ranking with this sun compares: with a static sun the searched trials, with a moving one every
    row (the twins price the configurations that need the sun fixed; ranking leaves those out)."""
    return static_rows(t) if sun == "static" else t


def _cell(c: pd.Series, unit: str) -> str:
    if c["reached"]:
        bounds = at_bounds(plugins.get_method(c["method"]), c["params"])
        return f"{c['cost']:.4g} {unit} ({c['config']})" + (f" [at bound: {', '.join(bounds)}]" if bounds else "")
    best = c[f"best_{ranking.ERROR}"]
    return "never" + (f" (best {100 * best:.2g}%)" if not math.isnan(best) else f" ({c['why']})")


def best_configurations(t: pd.DataFrame, cost: str, sun: str) -> list[str]:
    """Per scene, a table of each method's cheapest configuration reaching each target."""
    c = ranking.cheapest(ranked(t, sun), ranking.TARGETS, cost, sun)
    lines = []
    for scene, g in c.groupby("scene", sort=False):
        rows = []
        for method, m in g.groupby("method", sort=True):
            row = {"method": method}
            for _, r in m.sort_values("target", ascending=False).iterrows():
                row[f"to {ranking.percent(r['target'])}"] = _cell(r, COSTS[cost])
            rows.append(row)
        lines += [f"**{scene}** ({sun} sun, by {cost}):", "", markdown(pd.DataFrame(rows)), ""]
    return lines


def rankings(t: pd.DataFrame, cost: str, sun: str) -> str:
    frames = []
    for target in ranking.TARGETS:
        r = ranking.ranking(ranked(t, sun), target, cost, sun)
        r.insert(0, "to", ranking.percent(target))
        frames.append(r[["to", "rank", "method", "fastest_scenes", "reached_scenes", "scenes", "within_2x"]])
    return markdown(pd.concat(frames, ignore_index=True))


def report(table, out, quick):
    t = trials(table)
    lines = ["Each (scene, method) is a seeded search over the method's tuning knobs (`cloudbench methods` lists them "
             "as [searched: ...]) minimising relative L2 error against its reference and the median frame time, "
             f"{SIZE['quick' if quick else 'full'][0]} trials each. A configuration that needs the sun fixed (a cached "
             "shadow volume) is also rendered without it, at its per-frame price: the moving-sun ranking compares "
             "those. Frame time on this machine's rasteriser ranks; texture fetches per pixel, which do not depend on "
             "it, rank below as well.", "", *retiming(t),
             *references(t), "**Verdict** (written from the tables below):", "", verdict_text(t), ""]
    missing = holes(t)
    if missing:
        lines[-1:-1] = ["**Incomplete:** no trial of " + "; ".join(f"{m} on {s}" for s, m in missing) + ": those "
                        "count as failures below (runs of different selections in one folder; `-o` keeps one apart).",
                        ""]
    for cost in COSTS:
        if cost not in t or t[cost].isna().all():
            continue
        for sun in ranking.SUNS:
            lines += [f"### Ranking by {cost}, {sun} sun", "",
                      "Per target: the rank by performance profile (fraction of scenes where the method is the "
                      "cheapest, then within 2x, 4x, 8x of it, then reached at all; a method that never reaches "
                      "counts as failing there), with its counts of scenes.", "", rankings(t, cost, sun), ""]
            if cost == COST:
                for target in PROFILE_TARGETS:
                    profile = ranking.performance_profile(ranked(t, sun), target, cost, sun)
                    lines += [ranking.profile_plot(profile, out / f"profile_{sun}_{int(target * 1000):03d}.png"), ""]
    lines += ["### Cheapest configuration to each target", "",
              "A cell is the method's cheapest trial at or below the target: its cost and the knobs that vary between "
              "the method's trials (an automatic setting with what it resolved to); `never`: no trial reached it (the "
              "best error is given). `[at bound: ...]`: a knob at an end of its searched range, where the range and "
              "not the method may have decided. Where its trial was re-timed the cost is the re-timings' median while "
              "the choice was made on the search's timing, so a stricter target's cell can show less.", ""]
    for sun in ranking.SUNS:
        lines += best_configurations(t, COST, sun)
    lines += ["Every trial the searches asked, as each was told (a repeated configuration, with no row of its own, "
              "counts toward its budget), is in `trials.csv` beside this report.", ""]
    told = outcomes(searched(t))
    failed = told[told["state"] == "fail"]
    if len(failed):
        lines += [f"{len(failed)} of {len(told)} trials failed (the sampler learned nothing from them):", "",
                  markdown(failed.groupby(["study", "failure"]).size().reset_index(name="trials")), ""]
    return lines


def retime_summary(t: pd.DataFrame) -> pd.DataFrame:
    """Per kind of re-timing (winner, control): configurations, re-timings, and the median over configurations of
    (median re-timing) / (search timing). Winners above the controls is the winner's curse: selection on noisy
    timings, beyond whatever moved the machine between the search and the re-timing (which moves both)."""
    again = t[ranking.retimes(t)] if len(t) else t
    if not len(again) or "retime_kind" not in again:
        return pd.DataFrame(columns=["kind", "configurations", "retimings", "median_ratio", "median_spread"])
    first = t[~ranking.retimes(t)].drop_duplicates("cell_key").set_index("cell_key")["frame_ms"]
    rows = []
    for kind, g in again.groupby("retime_kind", sort=True):
        medians = g.groupby("retime_of")["frame_ms"].median()
        ratios = medians / first.reindex(medians.index).to_numpy()
        spread = _retime_spreads(g)
        rows.append({"kind": kind, "configurations": len(medians), "retimings": len(g),
                     "median_ratio": float(ratios.median()), "median_spread": float(spread.median())})
    return pd.DataFrame(rows)


def retiming(t: pd.DataFrame) -> list[str]:
    """What the report says of the re-timing, from the rows: nothing claimed that did not happen."""
    summary = retime_summary(t)
    if not len(summary):
        return ["No configuration was re-timed: each is costed at its search timing.", ""]
    times = int(t.loc[ranking.retimes(t), "repetition"].max())
    counts = summary.set_index("kind")["configurations"]
    return [f"Each of the {int(counts.get('winner', 0))} configurations named cheapest to a target was rendered "
            f"{times} more time{'s' * (times != 1)} after every search, in shuffled sweeps beside "
            f"{int(counts.get('control', 0))} other trials as controls, and is costed at the median of those timings "
            "(the least of many noisy timings is biased low). Their ratios to the search's timing (a winner's above "
            "the controls' is that bias), and the median spread of one configuration's re-timings (largest less "
            "least, over their median):", "", markdown(summary), ""] + _spread_sentence(t)


def _retime_spreads(again: pd.DataFrame) -> pd.Series:
    """Per re-timed configuration (`retime_of`) with two re-timings or more: their largest less least, over their
    median."""
    return again.groupby("retime_of")["frame_ms"].agg(lambda v: (v.max() - v.min()) / v.median()
                                                      if len(v) > 1 else float("nan")).dropna()


def _spread_sentence(t: pd.DataFrame) -> list[str]:
    """How far two timings of one configuration fall apart, over every re-timed one: the noise a ranking's
    counts of cheapest scenes sit in."""
    spread = _retime_spreads(t[ranking.retimes(t)])
    if not len(spread):
        return []
    return [f"Re-timings of one configuration differ by {100 * float(spread.median()):.0f}% at the median here "
            f"({100 * float(spread.quantile(0.9)):.0f}% at the 90th percentile, over {len(spread)} configurations): "
            "on a scene whose cheapest methods are closer than that, who is cheapest is a tie in all but name.", ""]


def references(t: pd.DataFrame) -> list[str]:
    """What each method's trials were scored against, from its rows (the quadrature for a method that models
    single scattering, Mitsuba's multiple scattering for one that models every order: `common.reference_for`)."""
    if "reference_method" not in t or not len(t):
        return []
    params = t["reference_params"] if "reference_params" in t else pd.Series("", index=t.index)
    used = (t["reference_method"].astype(str) + " " + params.fillna("").astype(str)).groupby(t["method"]).agg(
        lambda v: "; ".join(sorted(set(v))))
    return ["References: " + ", ".join(f"{m} against {r.strip()}" for m, r in used.items()) + ".", ""]


def verdict_text(t: pd.DataFrame) -> str:
    """The verdict paragraph: the static-sun sentences from the searched trials, the moving-sun ones with the
    per-frame twins too (`ranked`)."""
    return ranking.verdict(t, COST, static=static_rows(t))


def verdict(table) -> list[str]:
    """What fails the run: no trial at all; a (scene, method) of the table with no trial (it would be ranked as
    failing there); a winner with no valid re-timing (its cost would be the low search draw the others no longer
    have); a search that found no configuration (its trials all refused, invalid or flawed)."""
    t = trials(table)
    if not len(t):
        return ["no trial in the table: nothing was searched"]
    told = outcomes(searched(t))
    scored = ranking.ERROR in t and COST in t  # a table of refusals alone has neither
    unretimed = sorted({f"{r['method']} on {r['scene']} ({r['sun']} sun, trial {r['trial']})"
                        for sun in ranking.SUNS if scored
                        for _, r in ranking.cheapest(ranked(t, sun), ranking.TARGETS, COST, sun).iterrows()
                        if r["reached"] and not r["retimed"]})
    return [*(f"{m} has no trial on {s}: a run of another selection into this folder? (-o keeps one apart)"
              for s, m in holes(t)),
            *(f"winner not re-timed, costed at its search timing: {w}" for w in unretimed),
            *(f"study {s}: no trial rendered a valid image ({len(g)} failed: {g['failure'].iloc[0]})"
              for s, g in told.groupby("study") if not (g["state"] == "complete").any())]


def headline(table) -> str:
    t = searched(trials(table))
    if not len(t):
        return "no trials."
    r = ranking.ranking(static_rows(trials(table)), 0.01, COST, "static")
    first = r[(r["rank"] == 1) & (r["fastest_scenes"] > 0)]
    size = f"({t['method'].nunique()} methods, {t['scene'].nunique()} scenes, {len(t)} trials)"
    if not len(first):
        return f"No method reaches 1% on any scene with a static sun {size}."
    return (f"To reach 1% with a static sun, {', '.join(first['method'])} "
            f"{'is' if len(first) == 1 else 'are'} cheapest on {int(first['fastest_scenes'].iloc[0])} of "
            f"{int(first['scenes'].iloc[0])} scenes {size}.")


EXPERIMENT = Experiment(
    title="every method at its searched best settings on the standard scenes, ranked by performance profiles",
    cells=None,
    studies=studies,
    changing=("sun",),
    # quick: one re-timing and a few controls (CI checks the stage, at a third of what 2 and 40 would add to it)
    retime={"quick": (1, 8), "full": (search.RETIME_REPETITIONS, search.RETIME_CONTROLS)},
    front_by="method",
    report=report,
    verdict=verdict,
    headline=headline,
    cost=True,
    timing={"quick": (1, 2), "full": (1, 5)},
    docs={"verdict": lambda table: verdict_text(trials(table))},
)
