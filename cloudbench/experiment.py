"""Experiments: a declaration (`Experiment`) over the shared runner, and running one into its folder.

An experiment module in the `experiments/` plug-in folder defines `EXPERIMENT = Experiment(...)` and has
one entry in that folder's `REGISTRY`. The runner does the rest: resumable table, reference cache,
progress, the report, and the verdict when the experiment has one. An experiment may declare parameter
searches (`studies`, cloudbench/search.py) beside or instead of its cells; only such an experiment takes the
user's selection of methods and scenes (`Selection`: `cloudbench run NAME -m METHOD --scene PATH`).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from cloudbench import atomic, plugins, report
from cloudbench.errors import CloudbenchError, ParameterError
from cloudbench.executor import LOCAL, Executor, run_cells

DEFAULT_TIMING = {"quick": (1, 2), "full": (2, 7)}  # (warm-up frames, timed frames) of real-time methods


@dataclass(frozen=True)
class Selection:
    """The methods (registered names) and scenes (names in scenes/ or paths to scene files) a user names for
    one run of an experiment that takes them (`Experiment.studies`); empty: the experiment's own."""

    methods: tuple[str, ...] = ()
    scenes: tuple[str, ...] = ()

    def __bool__(self) -> bool:
        return bool(self.methods or self.scenes)

    def check(self) -> None:
        """Every method registered and every scene loading, before any work: one error naming the first that
        is not."""
        from cloudbench.runner import load_frames

        known = plugins.method_names()
        for name in self.methods:
            if name not in known:
                raise ParameterError(f"-m/--method {name!r}: unknown method (registered: {', '.join(known)})")
        for scene in self.scenes:
            try:
                load_frames(scene)
            except CloudbenchError as exc:
                raise ParameterError(f"--scene {scene!r}: does not load: {exc}") from None


@dataclass(frozen=True)
class Experiment:
    title: str  # one line
    # cells(quick) -> list[Cell]; `quick` sizes the grid for CI on 2 cores; None: the experiment only searches
    cells: Callable[[bool], list] | None
    report: Callable[[pd.DataFrame, Path, bool], list[str]]  # (table, folder, quick) -> markdown lines; called
    # only when some row rendered (report.ok_rows selects them)
    timing: dict = field(default_factory=lambda: dict(DEFAULT_TIMING))
    save_images: bool = False  # keep every render under renders/ (for image grids)
    floor_frames: int = 0  # > 0: slice methods also time this many frames of their fill-rate floor
    # whether the report reads the cost columns (texture fetches, fragments counted): only then does every GL
    # row run its counting frame, an untimed frame of instrumented shaders that costs about three frames
    cost: bool = False
    # verdict(table) -> problems: a non-empty list fails `cloudbench run` (a suite with an assertion)
    verdict: Callable[[pd.DataFrame], list[str]] | None = None
    # headline(table) -> the one-line finding on the results site's index (default: the most accurate row
    # and the Pareto front of error against frame time, cloudbench/site.py)
    headline: Callable[[pd.DataFrame], str] | None = None
    # studies(quick, selection) -> list[search.Study]: parameter searches run after the cells (cloudbench/search.py);
    # only an experiment with studies takes a user's selection of methods and scenes
    studies: Callable[[bool, Selection], list] | None = None
    # scene parts the experiment's rankings let change every frame (a moving sun): each searched configuration that
    # needs one of them fixed (`Param.static`) is also rendered without that setting (`search.twin_cell`)
    changing: tuple[str, ...] = ()
    # after the searches, render each configuration a ranking names cheapest again, beside controls, and cost it at
    # the median of those timings (`search.winners`: the least of many noisy timings is biased low): "quick" and
    # "full" -> (repetitions, most controls); empty: no re-timing
    retime: dict = field(default_factory=dict)
    # whose own error-cost fronts the site draws on each case's figure: each "variant" (a series), or each "method"
    # (a search's trials, every one a configuration of its method)
    front_by: str = "variant"
    # blocks of text the documentation embeds (`<!-- generated: NAME.BLOCK -->`, cloudbench/docfigures.py): BLOCK ->
    # a function of the committed table giving the markdown (the suite's verdict paragraph, in the README)
    docs: dict[str, Callable[[pd.DataFrame], str]] = field(default_factory=dict)


def output_dir(name: str, quick: bool, output: str | None = None) -> Path:
    """results/NAME under the working directory; quick runs go beside the full results, never over them."""
    return Path(output) if output else Path("results") / (f"{name}-quick" if quick else name)


def run_experiment(exp: Experiment, name: str, quick: bool = False, output: str | None = None,
                   progress: bool = True, executor: Executor = LOCAL, selection: Selection | None = None) -> Path:
    """Run experiment `exp` (looked up once, by the caller) into its folder; `name` names the folder and report.
    `selection`: the methods and scenes the user names, for an experiment with `studies` (any other refuses
    one). Runs with different selections may share a folder: rows are keyed by cell (a trial's by its study,
    number and parameters), so a study run before is not rendered again, and the table and report hold them all."""
    selection = selection or Selection()
    if selection and exp.studies is None:
        raise ParameterError(f"experiment {name!r} takes no selection of methods or scenes (-m/--method, --scene; "
                             f"methods=, scenes=): it runs its own cells")
    selection.check()
    out = output_dir(name, quick, output)
    warmup, frames = exp.timing["quick" if quick else "full"]
    start = time.time()
    common = {"warmup": warmup, "frames": frames, "progress": progress,
              "image_dir": out / "renders" if exp.save_images else None, "floor_frames": exp.floor_frames,
              "count": exp.cost, "executor": executor}
    table = run_cells(exp.cells(quick), out, **common) if exp.cells is not None else None
    if exp.studies is not None:
        from cloudbench.search import run_studies

        table = run_studies(exp.studies(quick, selection), out, changing=exp.changing,
                            retime=exp.retime.get("quick" if quick else "full", False),
                            **common)
    if table is None:
        raise ParameterError(f"experiment {name!r} declares neither cells nor studies")
    write_harness(out, table, start, time.time())
    write_report(exp, name, table, out, quick)
    return out


GAP_S = 300.0  # rows of one run follow each other: a pause this long between two of them is a stop and a resume


def _timed_s(rows: pd.DataFrame) -> float:
    if "frame_ms" not in rows:
        return 0.0
    frames = pd.to_numeric(rows["frames"], errors="coerce") if "frames" in rows else 0.0
    return float((pd.to_numeric(rows["frame_ms"], errors="coerce") * frames).sum()) / 1e3


def write_harness(out: Path, table: pd.DataFrame, start: float, end: float) -> None:
    """harness.json: the wall time of the runs that made the table and how much of it went into timed frames
    (the rows rendered: frames x median frame time). The rest is the harness's own work (set-up, references,
    scoring, counting frames, images): the share says whether a run measures methods or mostly itself.

    A resumed run adds itself to the runs recorded before it whose rows the table still holds (`runs`), so the
    totals are the whole table's. Rows that no recorded run covers (a run killed before it wrote this file)
    are grouped into runs by their pauses and timed by their own spans, marked `inferred`: a lower bound."""
    if "timing_start" not in table:
        return
    begun = pd.to_numeric(table["timing_start"], errors="coerce")
    ended = pd.to_numeric(table["timing_end"], errors="coerce") if "timing_end" in table else begun
    mine = begun >= start - 1.0
    if not mine.any():  # a resumed run that rendered nothing keeps the figures of the runs that did
        return
    path = out / "harness.json"
    runs = json.loads(path.read_text()).get("runs", []) if path.exists() else []
    covered = pd.Series(False, index=table.index) | mine
    kept = []
    for run in runs:
        inside = (begun >= run["start"] - 1.0) & (begun <= run["end"]) & ~mine
        if inside.any() and not run.get("inferred"):  # counted by the rows it still has (others were replaced)
            kept.append({**run, "rows_rendered": int(inside.sum()),
                         "timed_frames_s": round(_timed_s(table[inside]), 2)})
            covered |= inside
    # selected before `assign`: pandas 3 gives an empty frame assigned a full column that column's rows
    uncovered = ~covered & begun.notna()
    loose = table[uncovered].assign(_b=begun[uncovered], _e=ended[uncovered]).sort_values("_b")
    if uncovered.any():
        # a new inferred run after a pause, or where a recorded run (this one too) lies between two rows
        starts = sorted(r["start"] for r in kept) + [start]
        before = loose["_e"].cummax().shift()
        between = [any(b < t <= a for t in starts) for b, a in zip(before.fillna(-math.inf), loose["_b"])]
        group = ((loose["_b"] - before).gt(GAP_S) | pd.Series(between, index=loose.index)).cumsum()
        for _, rows in loose.groupby(group):
            first, last = float(rows["_b"].min()), float(rows["_e"].max())
            kept.append({"start": first, "end": last, "wall_s": round(last - first, 2),
                         "timed_frames_s": round(_timed_s(rows), 2), "rows_rendered": int(len(rows)),
                         "inferred": "from its rows' timings: not recorded by its run (killed before the end?)"})
    kept.append({"start": start, "end": end, "wall_s": round(end - start, 2),
                 "timed_frames_s": round(_timed_s(table[mine]), 2), "rows_rendered": int(mine.sum())})
    kept.sort(key=lambda r: r["start"])
    wall, timed = sum(r["wall_s"] for r in kept), sum(r["timed_frames_s"] for r in kept)
    info = {"wall_s": round(wall, 2), "timed_frames_s": round(timed, 2),
            "rows_rendered": sum(r["rows_rendered"] for r in kept),
            "timed_share": round(timed / wall, 4) if wall > 0 else None, "runs": kept}
    with atomic.open_text(path) as f:
        f.write(json.dumps(info, indent=1))


def harness_line(out: Path) -> list[str]:
    """The report footer's line on the harness's share of the runs that made the table."""
    path = out / "harness.json"
    if not path.exists():
        return []
    h = json.loads(path.read_text())
    share, runs = h.get("timed_share"), h.get("runs", [])
    inferred = sum(bool(r.get("inferred")) for r in runs)
    over = (f" over {len(runs)} runs (a run and its resumptions"
            + (f"; {inferred} of them timed from their rows only, a lower bound" if inferred else "") + ")") \
        if len(runs) > 1 else ""
    return [f"harness: {h['wall_s']:.0f} s wall{over} for {h['rows_rendered']} rows rendered, "
            f"{h['timed_frames_s']:.0f} s of it in timed frames ({'n/a' if share is None else f'{100 * share:.0f}%'}); "
            f"the rest is set-up, references, scoring and writing.", ""]


def write_report(exp: Experiment, name: str, table: pd.DataFrame, out: Path, quick: bool) -> Path:
    lines = [f"# {name}: {exp.title}", ""]
    if quick:
        lines += ["*Quick (CI-sized) run: small images, few cells; numbers are for checking the pipeline, "
                  "not for quoting.*", ""]
    rendered = report.ok_rows(table)
    if len(rendered):
        lines += exp.report(table, out, quick)
    else:
        lines += [f"No row was rendered ({len(table)} rows, none ok), so there is nothing to plot.", ""]
    lines += report.refusal_summary(table) + report.footer(table) + harness_line(out)
    with atomic.open_text(out / "report.md") as f:
        f.write("\n".join(lines))
    return out / "report.md"


def site_dir(quick: bool) -> Path:
    return Path("results") / ("site-quick" if quick else "site")


def write_site(quick: bool, only: list[str] | None = None) -> Path:
    """The results site over every experiment's stored table in its default folder (cloudbench/site.py): the
    pages of `only` (default all) rebuilt, and the index."""
    from cloudbench.site import build_site

    folders = {name: output_dir(name, quick) for name in plugins.experiment_names()}
    return build_site(folders, site_dir(quick), quick, only)


def doc_blocks() -> dict:
    """Every registered experiment's documentation blocks (`Experiment.docs`), as `EXPERIMENT.BLOCK` -> a function
    of its table: what `<!-- generated: EXPERIMENT.BLOCK -->` in the docs is checked against (docfigures)."""
    return {f"{name}.{block}": make for name in plugins.experiment_names()
            for block, make in plugins.get_experiment(name).docs.items()}


def problems(exp: Experiment, table: pd.DataFrame) -> list[str]:
    """What fails a run: its verdict (an experiment's own covers refusals), else any refusal its cells did not
    expect; invalid output (NaN, Inf, negative, transmittance out of [0, 1]) that the cell does not expect; and
    any row whose method says its image is not what it claims (`Method.problems`: an unconverged solve), which no
    verdict of an experiment's own can pass."""
    found = exp.verdict(table) if exp.verdict is not None else report.refusal_problems(table)
    return [*found, *report.row_problems(table)]
