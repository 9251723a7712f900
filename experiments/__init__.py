"""Experiments: each module is a short declaration over the shared runner.

A module defines
    TITLE                          one line
    cells(quick) -> list[Cell]     the grid; `quick` sizes it for CI on 2 cores
    report(table, out, quick)      figures into `out`, returns the markdown lines of report.md
and optionally TIMING = {"quick": (warmup, frames), "full": (warmup, frames)} and SAVE_IMAGES = True.
`run_experiment` does the rest: resumable table, reference cache, progress, report.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from cloudbench.errors import ParameterError
from cloudbench.provenance import ROOT

EXPERIMENTS = {name: f"experiments.{name}" for name in
               ("fig4", "error_vs_time", "angle_ratio", "sun_angle", "interval", "shadow_memory", "stability")}
DEFAULT_TIMING = {"quick": (1, 2), "full": (2, 7)}


def get_experiment(name: str):
    if name not in EXPERIMENTS:
        raise ParameterError(f"experiment {name!r}: unknown (available: {', '.join(EXPERIMENTS)})")
    return importlib.import_module(EXPERIMENTS[name])


def output_dir(name: str, quick: bool, output: str | None = None) -> Path:
    # quick runs go beside the committed full results, never over them
    return Path(output) if output else ROOT / "results" / (f"{name}-quick" if quick else name)


def run_experiment(name: str, quick: bool = False, output: str | None = None, progress: bool = True) -> Path:
    from cloudbench.runner import run_cells

    module = get_experiment(name)
    out = output_dir(name, quick, output)
    warmup, frames = getattr(module, "TIMING", DEFAULT_TIMING)["quick" if quick else "full"]
    image_dir = out / "renders" if getattr(module, "SAVE_IMAGES", False) else None
    table = run_cells(module.cells(quick), out, warmup=warmup, frames=frames, progress=progress,
                      image_dir=image_dir)
    write_report(name, table, out, quick)
    return out


def write_report(name: str, table, out: Path, quick: bool) -> Path:
    from cloudbench.runner import atomic_text

    module = get_experiment(name)
    lines = [f"# {name}: {module.TITLE}", ""]
    if quick:
        lines += ["*Quick (CI-sized) run: small images, few cells; numbers are for checking the pipeline, "
                  "not for quoting.*", ""]
    lines += module.report(table, out, quick)
    renderers = sorted(set(table.get("renderer", []).dropna())) if "renderer" in table else []
    commits = sorted(set(table["commit"].dropna())) if "commit" in table else []
    lines += ["", "---", f"Rows: {len(table)}. Commit(s): {', '.join(commits)}. "
              f"Renderer(s): {'; '.join(r for r in renderers if r)}. CPU: "
              f"{', '.join(sorted(set(table['cpu'].dropna()))) if 'cpu' in table else '?'}.", ""]
    with atomic_text(out / "report.md") as f:
        f.write("\n".join(lines))
    return out / "report.md"


def main(name: str, quick: bool, output: str | None) -> int:
    import pandas as pd

    out = run_experiment(name, quick, output)
    print(f"wrote {out / 'report.md'}")
    verdict = getattr(get_experiment(name), "verdict", None)
    if verdict is not None:
        problems = verdict(pd.read_parquet(out / "table.parquet"))
        for line in problems:
            print(f"{name}: FAIL {line}")
        return 1 if problems else 0
    return 0
