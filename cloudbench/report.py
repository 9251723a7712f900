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
    """Draw into a new figure, save it as PNG, return the markdown that shows it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=size)
    draw(fig, ax)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return f"![{path.stem}]({path.name})"


def markdown(df: pd.DataFrame, floatfmt=".4g") -> str:
    return df.to_markdown(index=False, floatfmt=floatfmt)


def error_vs_time_plot(t: pd.DataFrame, path: Path, title: str, error="rel_l2", time="frame_ms",
                       xlabel: str | None = None) -> str:
    """Log-log error against median frame time (or another cost), one series per variant, the Pareto front
    marked."""
    t = t[t[time].notna()]

    def draw(fig, ax):
        for variant, g in t.groupby("variant"):
            g = g.sort_values(time)
            ax.loglog(g[time], g[error], marker=marker(variant), label=variant, alpha=0.85)
        front = t[pareto_front(t[time].to_numpy(), t[error].to_numpy())].sort_values(time)
        ax.loglog(front[time], front[error], "k--", lw=1.0, label="Pareto front")
        ax.set_xlabel(xlabel or ("median frame time [ms]" if time == "frame_ms" else time))
        ax.set_ylabel("relative L2 error" if error == "rel_l2" else error)
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        if crowded:  # beside the axes, where it hides no point
            ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        else:
            ax.legend(fontsize=8)

    crowded = t["variant"].nunique() > 10
    return figure(path, draw, size=(10.0, 5.2) if crowded else (6.4, 4.4))


def time_to_reach(t: pd.DataFrame, targets=(0.05, 0.02, 0.01), error="rel_l2", cost="frame_ms",
                  unit="ms") -> pd.DataFrame:
    """Per variant, the least cost (median frame time, or another cost column) among rows whose error is at
    or below each target."""
    rows = []
    for variant, g in t.groupby("variant"):
        row = {"method": variant}
        for target in targets:
            hit = g[(g[error] <= target) & g[cost].notna()]
            row[f"{unit} to {error} <= {target:g}"] = float(hit[cost].min()) if len(hit) else math.nan
        rows.append(row)
    return pd.DataFrame(rows)


def pareto_rows(t: pd.DataFrame, cost="frame_ms", error="rel_l2") -> pd.DataFrame:
    """The rows on the (cost, error) Pareto front, cheapest first."""
    t = t[t[cost].notna() & t[error].notna()]
    return t[pareto_front(t[cost].to_numpy(), t[error].to_numpy())].sort_values(cost)


def footer(table: pd.DataFrame) -> list[str]:
    """Provenance of every row: commits, renderers, CPUs."""
    def values(column):
        return sorted(set(table[column].dropna())) if column in table else []

    renderers = "; ".join(r for r in values("renderer") if r)
    warned = [w for w in values("reference_warning") if w]
    warning = ([f"**Reference noise not to be trusted** ({len(warned)} distinct): " + " | ".join(warned), ""]
               if warned else [])
    return ["", "---", *warning, f"Rows: {len(table)}. Commit(s): {', '.join(values('commit'))}. "
            f"Renderer(s): {renderers}. CPU: {', '.join(values('cpu')) or '?'}.", ""]
