"""What the experiment scripts share: sizes, sun placement, plots and tables."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd

SLICE_METHODS = ("svs", "half_angle", "behrens_ratering")
MARKERS = {"svs": "o", "half_angle": "s", "behrens_ratering": "^", "behrens_ratering (cached)": "v",
           "mitsuba": "D", "reference": "x"}


def resolution(quick: bool, full: int = 256, small: int = 64) -> str:
    n = small if quick else full
    return f"camera.resolution=[{n},{n}]"


def sun_at_angle(scene_name: str, angle_deg: float, overrides=()) -> str:
    """Override placing the sun at `angle_deg` between v (toward the eye) and l (toward the sun), tilted
    upward from the view axis: 0 = sun behind the viewer, 180 = sun straight ahead, 90 = the case switch."""
    from scenes import load_scene

    v = load_scene(scene_name, list(overrides)).camera.view_vector
    up = np.array([0.0, 0.0, 1.0]) - v[2] * v
    up /= np.linalg.norm(up)
    a = math.radians(angle_deg)
    l = math.cos(a) * v + math.sin(a) * up
    return f"sun.direction=[{l[0]:.9f},{l[1]:.9f},{l[2]:.9f}]"


def variant_label(row) -> str:
    """Method name as plots show it: the cached Behrens-Ratering is its own curve."""
    if row["method"] == "behrens_ratering" and bool(row.get("param_cache_shadow_volume", False)):
        return "behrens_ratering (cached)"
    return row["method"]


def ok_rows(table: pd.DataFrame) -> pd.DataFrame:
    t = table[table["status"] == "ok"].copy() if "status" in table else table.copy()
    if len(t):
        t["variant"] = t.apply(variant_label, axis=1)
    return t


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


def error_vs_time_plot(t: pd.DataFrame, path: Path, title: str, error="rel_l2", time="frame_ms") -> str:
    """Log-log error against median frame time, one series per variant, the Pareto front marked."""
    from cloudbench.runner import pareto_front

    def draw(fig, ax):
        for variant, g in t.groupby("variant"):
            g = g.sort_values(time)
            ax.loglog(g[time], g[error], marker=MARKERS.get(variant, "o"), label=variant, alpha=0.85)
        front = t[pareto_front(t[time].to_numpy(), t[error].to_numpy())].sort_values(time)
        ax.loglog(front[time], front[error], "k--", lw=1.0, label="Pareto front")
        ax.set_xlabel("median frame time [ms]" if time == "frame_ms" else time)
        ax.set_ylabel("relative L2 error" if error == "rel_l2" else error)
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)

    return figure(path, draw)


def time_to_reach(t: pd.DataFrame, targets=(0.05, 0.02, 0.01), error="rel_l2") -> pd.DataFrame:
    """Per variant, the least median frame time among rows whose error is at or below each target."""
    rows = []
    for variant, g in t.groupby("variant"):
        row = {"method": variant}
        for target in targets:
            hit = g[g[error] <= target]
            row[f"ms to {error} <= {target:g}"] = float(hit["frame_ms"].min()) if len(hit) else math.nan
        rows.append(row)
    return pd.DataFrame(rows)
