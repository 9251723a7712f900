"""What every report shares (experiments and `sweep`): the rows to plot, figures, markdown tables, the
Pareto front, error against time, and the provenance and refusal footer."""

from __future__ import annotations

import math
import zlib
from pathlib import Path

import numpy as np
import pandas as pd

from cloudbench import plugins

MARKERS = "os^vDxP*<>hX"


def marker(series: str) -> str:
    """A plot marker for a series, the same in every figure."""
    return MARKERS[zlib.crc32(series.encode()) % len(MARKERS)]


def variant_label(row) -> str:
    """The series a row belongs to in plots: its method's `label` for the row's parameters."""
    params = {k[len("param_"):]: v for k, v in row.items() if k.startswith("param_") and not pd.isna(v)}
    return plugins.get_method(row["method"]).label(params)


def ok_rows(table: pd.DataFrame) -> pd.DataFrame:
    """The rendered rows (refused ones are not applicable), with a `variant` column for plots."""
    t = table[table["status"] == "ok"].copy() if "status" in table else table.copy()
    if len(t):
        t["variant"] = t.apply(variant_label, axis=1)
    return t


def refused_rows(table: pd.DataFrame) -> pd.DataFrame:
    return table[table["status"] == "refused"] if "status" in table else table.iloc[:0]


def refusal_summary(table: pd.DataFrame) -> list[str]:
    """Markdown lines counting the refused rows by method and declared reason (nothing if none)."""
    refused = refused_rows(table)
    if not len(refused):
        return []
    counts = refused.groupby(["refused_by", "refusal"]).size().rename("rows").reset_index()
    return [f"{len(refused)} of {len(table)} rows are refused (not applicable: the method declared before set-up "
            f"that it does not render the case):", "", markdown(counts), ""]


def expected(row) -> bool:
    """A refused row is expected when the cell said which declared reason its method would give (an
    `expected_refusal` label, alternatives joined by |) and the method itself refused for one of them."""
    reasons = row.get("expected_refusal")
    return isinstance(reasons, str) and row.get("refused_by") == row["method"] \
        and row.get("refusal") in reasons.split("|")


def refusal_problems(table: pd.DataFrame) -> list[str]:
    """What fails a run outright: nothing rendered, or a row that is neither rendered nor a refusal its
    cell expected."""
    if not len(ok_rows(table)):
        return [f"nothing rendered: none of the {len(table)} rows is ok"]
    bad = [r for _, r in table[table["status"] != "ok"].iterrows() if not expected(r)]
    return [f"{r['method']} on {r['scene']} {r['scene_overrides']}: status {r['status']} "
            f"({r.get('refused_by')} {r.get('refusal')}: {r.get('refusal_reason')}), which the cell does not expect"
            for r in bad]


# Invalid output (metrics.output_counts): a rendered row kept in the table with NaN errors, shown as a failure
INVALID = "NaN, Inf or negative pixels, or a transmittance outside [0, 1]"
# The columns that say what was wrong; a table from before `invalid_output` has only the first two (radiance)
COUNT_COLUMNS = ("nan_count", "negative_count", "transmittance_nan_count", "transmittance_negative_count",
                 "transmittance_above_one_count")


def n_rows(n: int) -> str:
    return f"{n} row{'s' * (n != 1)}"


def invalid_rows(table: pd.DataFrame) -> pd.Series:
    """Per row, whether it rendered invalid output: its `invalid_output` column, or for a row from before that
    column its radiance counts (its transmittance was not checked then). Refused rows rendered nothing."""
    flagged = pd.Series(False, index=table.index, dtype=bool)
    for column in COUNT_COLUMNS:
        if column in table:
            flagged |= pd.to_numeric(table[column], errors="coerce").fillna(0).to_numpy() > 0
    if "invalid_output" in table:
        stated = table["invalid_output"].notna()
        flagged[stated] = table.loc[stated, "invalid_output"].astype(bool)
    return flagged & (table["status"] == "ok") if "status" in table else flagged


def invalid_expected(row) -> bool:
    """A cell expects invalid output when it says so (`expected_invalid` true) or is not a method's default
    configuration (`default_config` false: the stability suite's paper formulations and precision variants)."""
    default, expected_invalid = row.get("default_config"), row.get("expected_invalid")
    return bool((default is not None and not pd.isna(default) and not bool(default))
                or (expected_invalid is not None and not pd.isna(expected_invalid) and bool(expected_invalid)))


def invalid_problems(table: pd.DataFrame) -> list[str]:
    """What fails a run besides its refusals: one line per row with invalid output that its cell does not
    expect (`invalid_expected`)."""
    from cloudbench.metrics import describe_counts

    lines = []
    for _, r in table[invalid_rows(table)].iterrows():
        if invalid_expected(r):
            continue
        case = r.get("case") if isinstance(r.get("case"), str) else f"{r.get('scene')} {r.get('scene_overrides', '')}"
        lines.append(f"{_method_text(r)} on {case}: invalid output, {describe_counts(r)}, which the cell does not "
                     f"expect")
    return lines


def flawed_rows(table: pd.DataFrame) -> pd.Series:
    """Per row, whether its method said its image is not what it claims (`Method.problems`, the row's
    `problems`: one line each, joined; empty or missing where none)."""
    if "problems" not in table:
        return pd.Series(False, index=table.index, dtype=bool)
    flawed = table["problems"].map(lambda v: isinstance(v, str) and bool(v.strip()))
    return flawed & (table["status"] == "ok") if "status" in table else flawed


def method_problems(table: pd.DataFrame) -> list[str]:
    """What fails a run besides refusals and invalid output: one line per row whose method reports a problem
    with its image (an unconverged solve), unless its cell says it expects one (`expected_problems` true)."""
    lines = []
    for _, r in table[flawed_rows(table)].iterrows():
        flag = r.get("expected_problems")
        if flag is not None and not pd.isna(flag) and bool(flag):
            continue
        case = r.get("case") if isinstance(r.get("case"), str) else f"{r.get('scene')} {r.get('scene_overrides', '')}"
        lines.append(f"{_method_text(r)} on {case}: {r['problems']}")
    return lines


def row_problems(table: pd.DataFrame) -> list[str]:
    """Every row a run or sweep must not pass silently: invalid output, and a method's own problems."""
    return [*invalid_problems(table), *method_problems(table)]


def _method_text(r) -> str:
    """The row's method and the parameters in which it differs from the method's defaults."""
    defaults = plugins.get_method(r["method"]).resolve_params({})
    params = ", ".join(f"{k[len('param_'):]}={v}" for k, v in r.items() if k.startswith("param_")
                       and not pd.isna(v) and defaults.get(k[len("param_"):]) != v)
    return f"{r['method']} ({params})" if params else r["method"]


def invalid_note(t: pd.DataFrame, what: str) -> str:
    """A sentence saying how many rows `what` (a front, a time-to-error table) leaves out for invalid output
    and why; empty when none."""
    n = int(invalid_rows(t).sum())
    return f"{n_rows(n)} with invalid output ({INVALID}) left out of {what}: they have no error." if n else ""


def pareto_front(times: np.ndarray, errors: np.ndarray) -> np.ndarray:
    """Mask of points not dominated in (time, error): nothing else is both faster and more accurate."""
    order = np.argsort(times, kind="stable")
    mask = np.zeros(len(times), bool)
    best = math.inf
    for i in order:
        if errors[i] < best:
            mask[i] = True
            best = errors[i]
    return mask


def figure(path: Path, draw, size=(6.4, 4.4)) -> str:
    """Draw into a new figure, save it as PNG, return the markdown that shows it. A bare Figure, not pyplot: a
    library must not switch the caller's backend (a notebook's inline plots) or keep figures open in it."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=size)
    ax = fig.subplots()
    draw(fig, ax)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return f"![{path.stem}]({path.name})"


def markdown(df: pd.DataFrame, floatfmt=".4g") -> str:
    return df.to_markdown(index=False, floatfmt=floatfmt)


def error_vs_time_plot(t: pd.DataFrame, path: Path, title: str, error="rel_l2", time="frame_ms",
                       xlabel: str | None = None) -> str:
    """Log-log error against median frame time (or another cost), one series per variant, the Pareto front
    marked. Rows with invalid output have no error: they are drawn as failures along the top of the axes and
    left out of the front, and the legend says how many."""
    t = t[t[time].notna()]
    bad = invalid_rows(t)
    failed, t = t[bad], t[~bad]

    def draw(fig, ax):
        for variant, g in t.groupby("variant"):
            g = g.sort_values(time)
            ax.loglog(g[time], g[error], marker=marker(variant), label=variant, alpha=0.85)
        front = t[pareto_front(t[time].to_numpy(), t[error].to_numpy())].sort_values(time)
        left_out = f" ({n_rows(len(failed))} with invalid output left out)" if len(failed) else ""
        ax.loglog(front[time], front[error], "k--", lw=1.0, label="Pareto front" + left_out)
        if len(failed):  # x at the row's cost, y in axes units: at the top whatever the errors' range
            ax.scatter(failed[time], np.full(len(failed), 0.97), transform=ax.get_xaxis_transform(), marker="X",
                       color="red", zorder=3, label=f"invalid output: {n_rows(len(failed))}, no error (drawn at top)")
            # a transform other than the data's is left out of autoscaling: widen the x range to the rows' costs
            ax.update_datalim(np.column_stack([failed[time].to_numpy(float), np.ones(len(failed))]), updatey=False)
            ax.autoscale_view()
        ax.set_xlabel(xlabel or ("median frame time [ms]" if time == "frame_ms" else time))
        ax.set_ylabel("relative L2 error" if error == "rel_l2" else error)
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        if crowded:  # beside the axes, where it hides no point
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        else:
            ax.legend(fontsize=8)

    crowded = t["variant"].nunique() + bool(len(failed)) > 10
    return figure(path, draw, size=(10.0, 5.2) if crowded else (6.4, 4.4))


def time_to_reach(t: pd.DataFrame, targets=(0.05, 0.02, 0.01), error="rel_l2", cost="frame_ms",
                  unit="ms") -> pd.DataFrame:
    """Per variant, the least cost (median frame time, or another cost column) among rows whose error is at
    or below each target. Rows with invalid output have no error and reach no target: where there are any, a
    column counts them per variant, so that a blank is not read as "too slow"."""
    bad = invalid_rows(t)
    rows = []
    for variant, g in t.groupby("variant"):
        row = {"method": variant}
        for target in targets:
            hit = g[(g[error] <= target) & g[cost].notna() & ~bad[g.index]]
            row[f"{unit} to {error} <= {target:g}"] = float(hit[cost].min()) if len(hit) else math.nan
        if bad.any():
            row["rows left out: invalid output"] = int(bad[g.index].sum())
        rows.append(row)
    return pd.DataFrame(rows)


def pareto_rows(t: pd.DataFrame, cost="frame_ms", error="rel_l2") -> pd.DataFrame:
    """The rows on the (cost, error) Pareto front, cheapest first; never a row with invalid output
    (`invalid_note` says how many were left out)."""
    t = t[t[cost].notna() & t[error].notna() & ~invalid_rows(t)]
    return t[pareto_front(t[cost].to_numpy(), t[error].to_numpy())].sort_values(cost)


def footer(table: pd.DataFrame) -> list[str]:
    """Provenance of every row: commits, renderers, CPUs."""
    def values(column):
        return sorted(set(table[column].dropna())) if column in table else []

    renderers = "; ".join(r for r in values("renderer") if r)
    warned = [w for w in values("reference_warning") if w]
    warning = ([f"**Reference noise not to be trusted** ({len(warned)} distinct): " + " | ".join(warned), ""]
               if warned else [])
    bad = invalid_rows(table)
    expected_bad = int(sum(invalid_expected(r) for _, r in table[bad].iterrows()))
    invalid = ([f"**Invalid output** in {int(bad.sum())} of {n_rows(len(table))} ({expected_bad} of them expected by "
                f"their cell): {INVALID}. They stay in the table with NaN errors, are drawn as failures, and are "
                f"left out of Pareto fronts and time-to-error.", ""] if bad.any() else [])
    return ["", "---", *warning, *invalid, f"Rows: {len(table)}. Commit(s): {', '.join(values('commit'))}. "
            f"Renderer(s): {renderers}. CPU: {', '.join(values('cpu')) or '?'}.", ""]
