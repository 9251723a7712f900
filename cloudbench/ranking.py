"""The suite's answer (issue 36): from a table of trials (one row each, as the runner writes them, with the
search's `study`, `trial` and `needs_static` columns), each method's error-cost Pareto front per scene, its
cheapest configuration that reaches each error target, Dolan & Moré's performance profiles (2002) over the
scenes, a ranking per target and a verdict paragraph written from those tables alone.

Pure pandas: nothing here renders, loads a plug-in or knows a method. A method that never reaches a target is a
failure in every table (an infinite cost, an infinite ratio), never a missing row, and a scene no method reaches
stays in every profile's denominator."""

from __future__ import annotations

import math
import numbers
from pathlib import Path

import numpy as np
import pandas as pd

from cloudbench.errors import ParameterError
from cloudbench.report import figure, flawed_rows, invalid_rows, marker, pareto_rows

TARGETS = (0.05, 0.02, 0.01, 0.005)
SUNS = ("static", "moving")
# The ranking's key: the profile at these taus, compared in order (the first that differs decides)
RANK_TAUS = (1.0, 2.0, 4.0, 8.0, math.inf)
ERROR = "rel_l2"


# ---------------------------------------------------------------------------- rows


def _check(table: pd.DataFrame, cost: str, sun: str = "static", targets=()) -> None:
    for column in ("scene", "method", ERROR):
        if column not in table:
            raise ParameterError(f"the table has no {column!r} column; it has {', '.join(map(str, table.columns))}")
    if cost not in table:
        raise ParameterError(f"cost {cost!r} is not a column of the table (frame_ms or fetches_per_pixel?)")
    if sun not in SUNS:
        raise ParameterError(f"sun must be one of {', '.join(SUNS)}, not {sun!r}")
    for target in targets:
        if isinstance(target, bool) or not isinstance(target, numbers.Real) or not 0 < target < math.inf:
            raise ParameterError(f"target {target!r} is not an error above 0 (a fraction: 0.01 is 1%)")


def valid_rows(table: pd.DataFrame, cost: str = "frame_ms") -> pd.Series:
    """Per row, whether it is a result that can reach a target: rendered (status ok), with a finite error and a
    finite cost above zero (a zero cost has no ratio: a timer or counter that did not run), no invalid output
    (report.invalid_rows) and no problem its method reported with its image (report.flawed_rows). Every other row
    reaches no target, whatever its error column says."""
    ok = table["status"] == "ok" if "status" in table else pd.Series(True, index=table.index)
    costs = pd.to_numeric(table[cost], errors="coerce").to_numpy(float)
    finite = np.isfinite(pd.to_numeric(table[ERROR], errors="coerce").to_numpy(float)) & np.isfinite(costs) \
        & (costs > 0)
    return ok & finite & ~invalid_rows(table) & ~flawed_rows(table)


def needs_fixed_sun(table: pd.DataFrame) -> pd.Series:
    """Per row, whether its configuration is valid only for a sun that does not move: `needs_static` (the
    comma-joined scene parts the configuration requires fixed) names the sun. A table without the column needs
    nothing fixed."""
    if "needs_static" not in table:
        return pd.Series(False, index=table.index, dtype=bool)

    def parts(v):
        if _unset(v):
            return set()
        if not isinstance(v, str):
            raise ParameterError(f"needs_static {_plain(v)!r} is not a string of comma-joined scene parts")
        return {p.strip() for p in v.split(",")}

    return table["needs_static"].map(lambda v: "sun" in parts(v)).astype(bool)


def allowed_rows(table: pd.DataFrame, cost: str = "frame_ms", sun: str = "static") -> pd.DataFrame:
    """The rows that compete: valid ones (`valid_rows`), and with a moving sun only those whose configuration
    does not need the sun fixed (a cached light buffer is stale the moment the sun moves)."""
    _check(table, cost, sun)
    keep = valid_rows(table, cost)
    if sun == "moving":
        keep &= ~needs_fixed_sun(table)
    return table[keep]


def _order_key(v):
    """Trial and study ids sort as numbers where they are numbers, else as text: a deterministic tie-break."""
    try:
        return (0, float(v), "")
    except (TypeError, ValueError):
        return (1, 0.0, str(v))


def _by_cost(g: pd.DataFrame, cost: str) -> pd.DataFrame:
    """Cheapest first; at equal cost the more accurate, then the lower study and trial id."""
    keys = pd.DataFrame({"cost": pd.to_numeric(g[cost]).to_numpy(float), "error": g[ERROR].to_numpy(float)})
    for c in ("study", "trial"):
        if c in g:
            k = [_order_key(v) for v in g[c]]
            keys[c + "_kind"], keys[c + "_number"], keys[c + "_text"] = zip(*k) if k else ((), (), ())
    order = keys.sort_values(list(keys.columns), kind="stable").index.to_numpy()
    return g.iloc[order]


def _plain(v):
    """A parameter value as plain Python: whole floats (a column of counts padded with NaN) as ints."""
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and v.is_integer():
        return int(v)
    return v


def _unset(v) -> bool:
    """A parameter the row's method does not have: NaN or None in a column another method's rows fill."""
    return v is None or (pd.api.types.is_scalar(v) and not isinstance(v, (str, bool, np.bool_)) and pd.isna(v))


def configuration(row) -> dict:
    """The row's own parameters: its `param_*` values that are set (another method's columns are NaN), by
    name."""
    return {k[len("param_"):]: _plain(v) for k, v in sorted(row.items()) if k.startswith("param_") and not _unset(v)}


def _text(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def configuration_text(params: dict, knobs=None, resolved=None) -> str:
    """"slices=256, ratio=0.3": a configuration a reader can type back; only the `knobs` where given. A value
    in `resolved` (what an automatic setting came to) follows its parameter: "shadow_resolution=0 (resolved 512)"."""
    resolved = resolved or {}
    return ", ".join(f"{k}={_text(v)}" + (f" (resolved {_text(resolved[k])})" if k in resolved else "")
                     for k, v in params.items() if knobs is None or k in knobs)


def resolved_values(row, params: dict) -> dict:
    """What the row's automatic settings came to: a `stat_NAME` column beside parameter NAME is the value the
    method used (svs's shadow_resolution = 0 is auto, its stat the texels it chose); only those that differ."""
    out = {}
    for k, v in params.items():
        used = row.get(f"stat_{k}")
        if used is not None and not _unset(used) and _plain(used) != v:
            out[k] = _plain(used)
    return out


def knobs(table: pd.DataFrame, method) -> set:
    """The parameters that differ between the method's rows in the table: the ones a search turned, and the
    ones a winning configuration has to name (the rest are the same in every trial)."""
    mine = table[table["method"] == method]
    columns = [c for c in mine.columns if c.startswith("param_")]
    return {c[len("param_"):] for c in columns
            if len({repr(_plain(v)) for v in mine[c] if not _unset(v)}) > 1}


# ---------------------------------------------------------------------------- fronts and cheapest


def pareto(table: pd.DataFrame, cost: str = "frame_ms", sun: str = "static") -> pd.DataFrame:
    """Per (scene, method), the trials on the (cost, rel_l2) Pareto front, cheapest first; never an invalid
    row (`valid_rows`), and with a moving sun never one that needs the sun fixed. At equal cost only the more
    accurate trial is on the front."""
    table = table.reset_index(drop=True)
    t = allowed_rows(table[~retimes(table)], cost, sun)
    fronts = [pareto_rows(_by_cost(g, cost), cost=cost, error=ERROR)
              for _, g in t.groupby(["scene", "method"], sort=True)]
    return pd.concat(fronts) if fronts else t.iloc[:0]


def _left_out(table: pd.DataFrame, cost: str, sun: str) -> str:
    """Why a (scene, method) has no competing trial, counted by reason."""
    if not len(table):
        return "no trial"
    ok = table["status"] == "ok" if "status" in table else pd.Series(True, index=table.index)
    counts = [("refused", int((~ok).sum())), ("invalid output", int((invalid_rows(table) & ok).sum())),
              ("with a problem", int((flawed_rows(table) & ok & ~invalid_rows(table)).sum()))]
    valid = valid_rows(table, cost)
    counts.append((f"without {ERROR} or {cost}", int((ok & ~valid & ~invalid_rows(table) & ~flawed_rows(table)).sum())))
    if sun == "moving":
        counts.append(("needing a fixed sun", int((valid & needs_fixed_sun(table)).sum())))
    return "no valid trial (" + ", ".join(f"{n} {why}" for why, n in counts if n) + ")"


RETIME = "retime_of"  # a row that re-measures the row of this cell key: no candidate of its own


def retimes(table: pd.DataFrame) -> pd.Series:
    """Per row, whether it is a re-measurement of another row (`retime_of` set): the trial it re-times is the
    candidate, this row only its cost measured again."""
    if RETIME not in table:
        return pd.Series(False, index=table.index, dtype=bool)
    return table[RETIME].map(lambda v: not _unset(v)).astype(bool)


def _retimed_costs(table: pd.DataFrame, cost: str) -> dict:
    """cell key -> the valid re-measured costs of that row, from the `retime_of` rows."""
    again = table[retimes(table)]
    again = again[valid_rows(again, cost)] if len(again) else again
    out: dict = {}
    for key, value in zip(again[RETIME], again[cost]) if len(again) else ():
        out.setdefault(str(key), []).append(float(value))
    return out


def cheapest(table: pd.DataFrame, targets=TARGETS, cost: str = "frame_ms", sun: str = "static") -> pd.DataFrame:
    """Per scene x target x method, the cheapest competing trial (`allowed_rows`) whose rel_l2 is at or below the
    target, with its cost, error, study and trial (the row's index where the table has no `trial`) and its
    configuration: `params`, every parameter it set, and `config`, as text, the ones that differ between the
    method's trials (`knobs`; all of them where none differs). At equal cost the more accurate trial wins, then
    the lower study and trial id.
    Every method that has a row anywhere in the table gets a row on every scene at every target: one that never
    reaches the target has `reached` False and an infinite cost, `best_rel_l2` its lowest error there (NaN when
    it has no competing trial) and `why` says which.
    A winner re-measured after the search (rows `retime_of` its cell key, `retimes`) is costed at the median of
    those measurements, `search_cost` keeping the one it was chosen on: the least of many noisy timings is biased
    low (the winner's curse), independent timings of the configuration chosen are not. The choice itself stays on
    the search costs, so each target's cost is its own winner's re-timing: a stricter target's winner may re-time
    below a looser one's (choosing by the re-timings would select on their noise again). `retimed` counts them."""
    targets = tuple(targets)
    _check(table, cost, sun, targets)
    table = table.reset_index(drop=True)  # a table concatenated from several may repeat index labels
    again = _retimed_costs(table, cost)
    table = table[~retimes(table)].reset_index(drop=True)
    # one sort, then groups that keep its order: each group's first row at or below a target is its cheapest
    allowed = _by_cost(allowed_rows(table, cost, sun), cost)
    groups = dict(list(allowed.groupby(["scene", "method"], sort=False)))
    every = dict(list(table.groupby(["scene", "method"], sort=False)))
    scenes, methods = sorted(table["scene"].unique(), key=str), sorted(table["method"].unique(), key=str)
    turned = {method: knobs(table, method) for method in methods}
    rows = []
    for scene in scenes:
        for method in methods:
            g = groups.get((scene, method), allowed.iloc[:0])
            errors = g[ERROR].to_numpy(float)
            best = float(errors.min()) if len(g) else math.nan
            for target in targets:
                at = np.flatnonzero(errors <= target)
                row = {"scene": scene, "target": float(target), "method": method, "sun": sun, "cost_column": cost,
                       "reached": bool(len(at)), "cost": math.inf, ERROR: math.nan, "study": None, "trial": None,
                       "config": "", "params": {}, f"best_{ERROR}": best, "trials": len(g), "why": "",
                       "search_cost": math.inf, "retimed": 0, "resolved": {}, "cell_key": None}
                if len(at):
                    win = g.iloc[at[0]]
                    params = configuration(win)
                    # what an automatic setting came to, for the knobs the config shows (another stat_NAME, as a
                    # path tracer's seed, is no resolution of anything a reader chose)
                    shown = {k: v for k, v in params.items() if not turned[method] or k in turned[method]}
                    study, trial = _plain(win.get("study")), _plain(win.get("trial", win.name))
                    key = win.get("cell_key")
                    timings = again.get(str(key), []) if not _unset(key) else []
                    row.update({"cost": float(np.median(timings)) if timings else float(win[cost]),
                                "search_cost": float(win[cost]), "retimed": len(timings), ERROR: float(win[ERROR]),
                                "params": params, "resolved": resolved_values(win, shown),
                                "config": configuration_text(params, turned[method] or None,
                                                             resolved_values(win, shown)),
                                "study": study, "trial": trial, "cell_key": None if _unset(key) else key})
                elif len(g):
                    row["why"] = f"best {ERROR} {best:.3g} in {len(g)} trial{'s' * (len(g) != 1)}"
                else:
                    row["why"] = _left_out(every.get((scene, method), table.iloc[:0]), cost, sun)
                rows.append(row)
    out = pd.DataFrame(rows)
    for column in ("study", "trial", "cell_key"):  # ids as given (ints or text), never floats padded with NaN
        out[column] = pd.Series([row[column] for row in rows], index=out.index, dtype=object)
    return out


# ---------------------------------------------------------------------------- performance profiles


def _ratios(c: pd.DataFrame) -> pd.DataFrame:
    """`ratios` from a `cheapest` table of one target."""
    bad = c[c["reached"] & ~(c["cost"] > 0)]
    if len(bad):  # the ratio needs a positive cost; a zero one would make every other method infinitely worse
        r = bad.iloc[0]
        raise ParameterError(f"cost {r['cost_column']} is {r['cost']:g} for {r['method']} on {r['scene']} "
                             f"(trial {r['trial']}): a performance ratio needs costs above 0")
    costs = c.pivot(index="scene", columns="method", values="cost")
    best = costs.min(axis=1)
    return costs.div(best.where(np.isfinite(best)), axis=0).fillna(math.inf)


def ratios(table: pd.DataFrame, target: float, cost: str = "frame_ms", sun: str = "static") -> pd.DataFrame:
    """Dolan & Moré's performance ratios, scenes x methods: r = cost / (the least cost of any method on the
    scene), the costs being each method's cheapest reaching the target (`cheapest`); r = inf where the method
    never reaches it, and on a scene no method reaches, r = inf for every method (it stays a problem all of them
    fail, not a scene left out)."""
    return _ratios(cheapest(table, (target,), cost, sun))


def _fraction(r: pd.Series, tau: float) -> float:
    """rho(tau): the fraction of scenes with r <= tau; at tau = inf, those the method reaches at all."""
    r = r.to_numpy(float)
    return float((np.isfinite(r) & (r <= tau)).mean()) if len(r) else math.nan


def performance_profile(table: pd.DataFrame, target: float, cost: str = "frame_ms", sun: str = "static",
                        taus=None) -> pd.DataFrame:
    """rho_s(tau) for every method s, tidy: one row per (method, tau) with `fraction` (of all the table's
    scenes) and the target, cost and sun it was computed for. Without `taus`, at 1, every distinct finite
    ratio (where the step function changes) and inf."""
    r = ratios(table, target, cost, sun)
    if taus is None:
        finite = r.to_numpy(float)[np.isfinite(r.to_numpy(float))]
        taus = sorted({1.0, *finite.tolist(), math.inf})
    taus = [float(t) for t in taus]
    for tau in taus:
        if not tau >= 1.0:
            raise ParameterError(f"tau {tau!r} is below 1: a ratio to the best is never below 1")
    rows = [{"method": m, "tau": tau, "fraction": _fraction(r[m], tau), "target": float(target), "cost_column": cost,
             "sun": sun} for m in r.columns for tau in taus]
    return pd.DataFrame(rows, columns=["method", "tau", "fraction", "target", "cost_column", "sun"])


def fastest(table: pd.DataFrame, target: float, cost: str = "frame_ms", sun: str = "static") -> pd.Series:
    """rho_s(1) per method: the fraction of scenes where it is the cheapest to reach the target (a tie counts
    for each method in it)."""
    r = ratios(table, target, cost, sun)
    return pd.Series({m: _fraction(r[m], 1.0) for m in r.columns}, name="fastest")


def reaches(table: pd.DataFrame, target: float, cost: str = "frame_ms", sun: str = "static") -> pd.Series:
    """rho_s(inf) per method: the fraction of scenes where it reaches the target at all."""
    r = ratios(table, target, cost, sun)
    return pd.Series({m: _fraction(r[m], math.inf) for m in r.columns}, name="reaches")


def _tau_name(tau: float) -> str:
    return "fastest" if tau == 1.0 else "reaches" if tau == math.inf else f"within_{tau:g}x"


def _ranking(r: pd.DataFrame, taus) -> pd.DataFrame:
    taus = tuple(float(t) for t in taus)
    rows = []
    for m in r.columns:
        row = {"method": m, "scenes": len(r), "fastest_scenes": int((r[m] == 1.0).sum()),
               "reached_scenes": int(np.isfinite(r[m].to_numpy(float)).sum())}
        row.update({_tau_name(tau): _fraction(r[m], tau) for tau in taus})
        row["key"] = tuple(-_fraction(r[m], tau) for tau in taus)
        rows.append(row)
    rows.sort(key=lambda row: (row["key"], str(row["method"])))
    for i, row in enumerate(rows):
        row["rank"] = rows[i - 1]["rank"] if i and row["key"] == rows[i - 1]["key"] else i + 1
    out = pd.DataFrame(rows).drop(columns="key")
    out.insert(0, "rank", out.pop("rank"))
    return out


def ranking(table: pd.DataFrame, target: float, cost: str = "frame_ms", sun: str = "static",
            taus=RANK_TAUS) -> pd.DataFrame:
    """Methods ranked at one target: by rho(1), the fraction of scenes where a method is the cheapest; a tie by
    rho(2), then rho(4), rho(8) and rho(inf), the fraction it reaches at all (`taus`, compared in that order, the
    first that differs deciding). Methods equal at every tau share a rank (1, 1, 3) and are listed by name.
    Columns: rank, target, method, scenes, fastest_scenes, reached_scenes, rho at each tau (`fastest`,
    `within_2x`, ..., `reaches`), cost_column, sun."""
    out = _ranking(ratios(table, target, cost, sun), taus)
    out.insert(1, "target", float(target))
    out["cost_column"], out["sun"] = cost, sun
    return out


# ---------------------------------------------------------------------------- the verdict


def percent(x: float) -> str:
    """A target as a percentage: 0.005 as "0.5%"."""
    return f"{100 * x:g}%"


def _error_text(x: float) -> str:
    """An error reached, to two figures: 0.0132 as "1.3%"."""
    return f"{100 * x:.2g}%" if x < 1.0 else f"{100 * x:.0f}%"


def _names(methods) -> str:
    methods = [str(m) for m in methods]
    return methods[0] if len(methods) == 1 else ", ".join(methods[:-1]) + " and " + methods[-1]


def _leaders(rank: pd.DataFrame, within: float) -> str:
    """Who ranks first, and on how many scenes it is cheapest and within `within` of the cheapest."""
    top = rank[rank["rank"] == 1]
    n, k = int(top["scenes"].iloc[0]), int(top["fastest_scenes"].iloc[0])
    if not top["reached_scenes"].iloc[0]:
        return "no method reaches it on any scene"
    near = int(round(float(top[_tau_name(within)].iloc[0]) * n))
    each = " each" if len(top) > 1 else ""
    verb = "are" if len(top) > 1 else "is"
    # another method cheapest on as many scenes ranks below only on the profile's larger factors: a tie there
    tied = rank[(rank["rank"] != 1) & (rank["fastest_scenes"] == k)] if k else rank.iloc[:0]
    also = (f", tied there with {_names(tied['method'])}, and {'rank' if each else 'ranks'} first on the "
            "profile's larger factors") if len(tied) else ""
    return (f"{_names(top['method'])} {verb}{each} cheapest on {k} of {n} scenes{also} "
            f"({'each ' if each else ''}within {within:g}x of the cheapest on {near})")


def _failures(c: pd.DataFrame) -> tuple[dict, dict]:
    """From a `cheapest` table: per scene the loosest target no method reaches, and per (method, scene) the
    loosest target the method misses that another method reaches, with the method's best error there."""
    nobody, missed = {}, {}
    for (scene, target), g in c.groupby(["scene", "target"], sort=False):
        if not g["reached"].any():
            nobody[scene] = max(nobody.get(scene, 0.0), target)
            continue
        for _, r in g[~g["reached"]].iterrows():
            key = (r["method"], scene)
            if target > missed.get(key, (0.0, None))[0]:
                missed[key] = (target, r[f"best_{ERROR}"])
    return nobody, missed


def _missed_text(missed: dict, method) -> str:
    parts = []
    for (m, scene), (target, best) in sorted(missed.items(), key=lambda kv: (str(kv[0][1]), kv[1][0])):
        if m == method:
            how = f"best {_error_text(best)}" if np.isfinite(best) else "no valid trial"
            parts.append(f"{percent(target)} on {scene} ({how})")
    return parts[0] if len(parts) == 1 else ", ".join(parts[:-1]) + " or " + parts[-1]


def verdict(table: pd.DataFrame, cost: str = "frame_ms", targets=TARGETS, within: float = 2.0,
            static: pd.DataFrame | None = None) -> str:
    """A paragraph of markdown saying which method to use for what, written only from `ranking` and `cheapest`
    (static and moving sun) of this table: per target who is cheapest on most scenes and on how many it is
    within `within`x of the cheapest; the scenes where no method reaches a target; and each method's misses, the
    loosest target it never reaches on a scene where another method does. Deterministic: scenes and methods in
    name order, targets loosest first. `static`: the rows of the static-sun sentences where they are not all of
    `table`'s (the suite leaves out the per-frame twins there)."""
    _check(table, cost, "static", tuple(targets))
    targets = sorted((float(t) for t in targets), reverse=True)
    if not within > 1.0:
        raise ParameterError(f"within {within!r} is not a factor above 1")
    taus = tuple(sorted({*RANK_TAUS, float(within)}))
    n = table["scene"].nunique()
    sentences = [f"Over {n} scene{'s' * (n != 1)}, ranked by {cost} of each method's cheapest configuration that "
                 f"reaches each {ERROR} target (Dolan and Moré's profiles; a method that never reaches a target "
                 f"counts as failing it)."]
    cheap = {sun: cheapest(table if static is None or sun != "static" else static, targets, cost, sun)
             for sun in SUNS}
    for target in targets:
        static, moving = (_leaders(_ranking(_ratios(c[c["target"] == target]), taus), within)
                          for c in (cheap["static"], cheap["moving"]))
        tail = "; the same with a moving sun" if moving == static else f"; with a moving sun, {moving}"
        sentences.append(f"To reach {percent(target)} with a static sun, {static}{tail}.")
    (nobody, missed), (nobody_moving, missed_moving) = _failures(cheap["static"]), _failures(cheap["moving"])
    if nobody:
        sentences.append("No method reaches " + _names(f"{percent(t)} on {s}" for s, t in
                                                      sorted(nobody.items(), key=lambda kv: str(kv[0]))) + ".")
    only_static = {s: t for s, t in nobody_moving.items() if t != nobody.get(s)}
    if only_static:
        sentences.append("With a moving sun, none reaches " + _names(
            f"{percent(t)} on {s}" for s, t in sorted(only_static.items(), key=lambda kv: str(kv[0]))) + ".")
    for method in sorted({m for m, _ in missed}, key=str):
        sentences.append(f"{method} never reaches {_missed_text(missed, method)}.")
    moving_only = {k: v for k, v in missed_moving.items() if missed.get(k, (None,))[0] != v[0]}
    for method in sorted({m for m, _ in moving_only}, key=str):
        sentences.append(f"With a moving sun, {method} never reaches {_missed_text(moving_only, method)}.")
    return " ".join(sentences)


# ---------------------------------------------------------------------------- the plot


def _draw_profile(ax, profile: pd.DataFrame) -> None:
    """One step line per method (every method, a flat line at 0 for one that never reaches), on a log tau axis
    from 1 to past the largest finite tau; rho(inf) is the line's level at the right edge."""
    finite = profile["tau"][np.isfinite(profile["tau"])]
    right = max(2.0, float(finite.max()) * 1.5) if len(finite) else 2.0
    for method, g in profile.groupby("method", sort=True):
        g = g.sort_values("tau")
        tau = np.minimum(g["tau"].to_numpy(float), right)
        tau, fraction = np.append(tau, right), np.append(g["fraction"].to_numpy(float), g["fraction"].iloc[-1])
        ax.step(tau, fraction, where="post", marker=marker(str(method)), markevery=[0], label=str(method))
    ax.set_xscale("log")
    ax.set_xlim(1.0, right)
    ax.set_ylim(-0.03, 1.03)
    ax.set_xlabel("tau: cost within this factor of the cheapest")
    ax.set_ylabel("fraction of scenes")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")


def profile_plot(profile: pd.DataFrame, path: Path, title: str | None = None) -> str:
    """A performance profile (`performance_profile`) as a PNG; returns the markdown that shows it."""
    if title is None:
        first = profile.iloc[0] if len(profile) else {}
        title = (f"{ERROR} <= {percent(first['target'])}, {first['sun']} sun, by {first['cost_column']}"
                 if len(profile) else "performance profile")

    def draw(fig, ax):
        _draw_profile(ax, profile)
        ax.set_title(title)

    return figure(Path(path), draw)
