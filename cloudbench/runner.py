"""The one runner every experiment goes through: cells in, one row per cell out, in a resumable table.

An experiment is a list of cells (scene, overrides, method, parameters, repetition, extra label
columns). The runner renders each cell with the shared measuring protocol, compares it with its cached
reference (`refcache`), and appends one row to a tidy table: to its journal (one JSON line, synced)
after every cell, and the table itself (Parquet and CSV, each written atomically) once at the end, so an
interrupted run resumes where it stopped: a cell whose key is in the table or its journal (from the same
commit) is not run again. Each method's `session` is held around the whole run, so
renders of one method can share resources (a GL context, uploaded volumes) and a missing back end fails
before any work.

A row is "ok" or "refused"; refused only when the method declared, before set-up, that it does not
render the case (`Method.refuse`). Every other failure (no GL, an internal error, a bad setting) stops
the run with its message; the rows written before it stay and a rerun resumes after them.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import socket
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cloudbench import atomic, plugins, provenance
from cloudbench.errors import Refused
from cloudbench.method import render

if TYPE_CHECKING:  # pandas is imported where tables are made: a GPU machine renders cells without it
    import pandas as pd


@dataclass(frozen=True)
class Cell:
    scene: str
    method: str
    params: tuple = ()  # sorted (name, value) pairs
    overrides: tuple = ()  # scene overrides, dotted KEY=VALUE
    labels: tuple = ()  # extra (column, value) pairs for plots: v_dot_l, fov, ...
    repetition: int = 0
    reference: tuple = (plugins.DEFAULT_REFERENCE, ())  # (method, sorted params) the cell is scored against
    # k > 1: render k x k samples per pixel (the camera at k times the resolution, box-averaged down) before
    # scoring: a path tracer's pixel is a box-filtered area, a GL method's a point at its centre
    supersample: int = 1

    @staticmethod
    def make(scene, method, params=None, overrides=(), labels=None, repetition=0, reference=None, supersample=1):
        ref_method, ref_params = reference or (plugins.DEFAULT_REFERENCE, {})
        return Cell(scene, method, tuple(sorted((params or {}).items())), tuple(overrides),
                    tuple(sorted((labels or {}).items())), repetition,
                    (ref_method, tuple(sorted(ref_params.items()))), int(supersample))

    def key(self, scene_hash: str) -> str:
        # the labels too: two cells that render alike but are labelled apart (a case of the stability suite
        # that happens to equal another) are two rows, and a resumed run must not take one for the other
        parts = [scene_hash, self.method, self.params, self.repetition, self.reference, self.labels]
        if self.supersample != 1:
            parts.append(self.supersample)
        return hashlib.sha256(json.dumps(parts, default=str).encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------- result table


class ResultTable:
    """Rows appended one at a time to a journal, `rows.jsonl` (one JSON line each, flushed and synced: a
    row scored is a row kept, whatever stops the run after it), and the table written whole, atomically, by
    `write` (Parquet is the record, CSV a copy for people and diffs), which then empties the journal.
    Rewriting the table after every row made a run's cost grow with the square of its rows."""

    def __init__(self, folder: Path):
        self.folder = Path(folder)
        self.parquet, self.csv = self.folder / "table.parquet", self.folder / "table.csv"
        self.journal = self.folder / "rows.jsonl"
        self._appended = False
        self.frame = self._load()

    def _load(self) -> pd.DataFrame:
        import pandas as pd

        if self.parquet.exists():
            frame = pd.read_parquet(self.parquet)
        elif self.csv.exists():
            frame = pd.read_csv(self.csv)
        else:
            frame = pd.DataFrame()
        rows = self._journal_rows()
        if rows and "cell_key" in frame:  # a run killed inside `write` left rows both in the table and here
            written = set(frame["cell_key"])
            rows = [r for r in rows if r.get("cell_key") not in written]
        if rows:
            frame = pd.concat([frame, pd.DataFrame(rows)], ignore_index=True)
        return frame

    def _journal_rows(self) -> list[dict]:
        if not self.journal.exists():
            return []
        data = self.journal.read_bytes()
        data = data[: data.rfind(b"\n") + 1]  # a last line without its newline is one a killed run was writing
        return [json.loads(line) for line in data.decode().splitlines() if line.strip()]

    def _cut_torn_line(self) -> None:
        """Before this run's first append (only the writer does it; a reader must not cut a live writer's line):
        a torn last line is cut off, so the next row starts a line of its own instead of being lost with it."""
        if not self.journal.exists():
            return
        with open(self.journal, "r+b") as f:
            f.seek(0, os.SEEK_END)
            if f.tell() == 0:
                return
            f.seek(-1, os.SEEK_END)
            if f.read(1) != b"\n":
                f.seek(0)
                data = f.read()
                f.truncate(data.rfind(b"\n") + 1)

    def keys(self) -> set:
        return set(self.frame["cell_key"]) if "cell_key" in self.frame else set()

    def done_keys(self) -> set:
        """The cells the table holds whole: a static cell's one row; a sequence's row for every frame, or its
        refused row. A sequence that a killed run left with only some of its frames' rows is not done (its rows
        are dropped here, and the cell is rendered again)."""
        f = self.frame
        if "cell_key" not in f or not len(f):
            return set()
        if "sequence_frames" not in f:  # a table from before sequences: every row a static cell's
            return set(f["cell_key"])
        # a frame rendered twice (a partial sequence's rows left in the journal, then the whole sequence again
        # before a killed run could write the table): the later row, the whole sequence's
        f = f.assign(frame=f["frame"].fillna(0)).drop_duplicates(["cell_key", "frame"], keep="last")
        counted = f.assign(sequence_frames=f["sequence_frames"].fillna(1))
        whole = counted.groupby("cell_key").agg(rows=("frame", "nunique"), frames=("sequence_frames", "max"),
                                                refused=("status", lambda x: (x == "refused").any()))
        done = set(whole.index[(whole["rows"] >= whole["frames"]) | whole["refused"]])
        self.frame = f[f["cell_key"].isin(done)].reset_index(drop=True)
        return done

    def append(self, row: dict) -> None:
        self.append_rows([row])

    def append_rows(self, rows: list[dict]) -> None:
        """The rows of one cell (one, or a sequence's every frame), in one write and one sync."""
        self.folder.mkdir(parents=True, exist_ok=True)
        if not self._appended:
            self._cut_torn_line()
            self._appended = True
        with open(self.journal, "a") as f:
            f.write("".join(json.dumps(row, default=_json_value) + "\n" for row in rows))
            f.flush()
            os.fsync(f.fileno())
        import pandas as pd

        self.frame = pd.concat([self.frame, pd.DataFrame(rows)], ignore_index=True)

    def write(self) -> None:
        """The record, from the rows so far; none where no row was ever scored (a run that failed before its
        first row leaves no empty table that would read as a finished run of nothing)."""
        if not len(self.frame) and not self.parquet.exists():
            return
        self.folder.mkdir(parents=True, exist_ok=True)
        with atomic.atomic_path(self.parquet) as tmp:
            self.frame.to_parquet(tmp, index=False)
        self.journal.unlink(missing_ok=True)  # every journal row is in the record now (`_load` drops repeats)
        with atomic.atomic_path(self.csv) as tmp:
            self.frame.to_csv(tmp, index=False)


def _json_value(value):
    """numpy scalars as Python numbers; anything else JSON lacks as its text."""
    return value.item() if isinstance(value, np.generic) else str(value)


# ---------------------------------------------------------------------------- running


def _identity(cell: Cell, scene, key: str, params: dict, frame: int = 0, frames: int = 1) -> dict:
    """The columns every row has, rendered or refused: what the cell is and where it came from (`frame` of
    `sequence_frames`: a static scene is a sequence of one frame; a refused sequence is one row, at frame 0;
    `frames` is the timed frames' count)."""
    return {"scene": scene.name, "method": cell.method, "repetition": cell.repetition, "cell_key": key,
            "frame": frame, "sequence_frames": frames,
            "scene_overrides": json.dumps(list(cell.overrides)), **{f"param_{k}": v for k, v in params.items()},
            **dict(cell.labels), "reference_method": cell.reference[0],
            "reference_params": json.dumps(dict(cell.reference[1]), sort_keys=True), "supersample": cell.supersample}


# The cost that does not depend on the rasteriser (docs/design.md §11), per frame, where a method reports it
COST_STATS = ("draw_calls", "dispatches", "target_switches", "fragments", "texture_fetches", "texture_fetches_3d",
              "texture_fetches_2d", "fetches_per_pixel")
COST_TIMINGS = ("floor_frame_ms", "fill_rate_floor_ratio")
# what the protocol itself adds to a method's stats (cloudbench.method.Method.stats): not stat_NAME columns
_PROTOCOL_STATS = ("renderer", "case", "memory_bytes", "columns", "problems")


def score(cell: Cell, scene, key: str, result, ref, frame: int = 0, frames: int = 1) -> dict:
    """The row of a rendered cell (or of one frame of a sequence): identity, errors against `ref`, timings, cost,
    stats, the method's own columns (`Method.columns`, stored as they are), what it found wrong with its image
    (`problems`: one line each, joined; empty when none), provenance."""
    from cloudbench.metrics import compare

    row = {**_identity(cell, scene, key, result.params, frame, frames), "status": "ok"}
    row.update(compare(scene, result.radiance, result.transmittance, ref.radiance, ref.transmittance))
    s = result.stats
    row.update({"reference_noise": ref.noise, "reference_warning": ref.stats.get("noise_warning", ""),
                "memory_bytes": s["memory_bytes"], "passes": ",".join(s["passes"]),
                "slice_case": s.get("case"), "renderer": s.get("renderer", ""),
                "problems": PROBLEM_SEPARATOR.join(s.get("problems", ()))})
    row.update(timing_columns(result.timings, s.get("columns", ())))
    row.update({k: s.get(k) for k in COST_STATS})
    own = method_columns(s, s.get("columns", ()))
    row.update(own)
    # whatever else the method reports as a number or a word (order check, steps, noise, ...): stat_NAME
    named = (*_PROTOCOL_STATS, *COST_STATS, *own)
    row.update({f"stat_{k}": v for k, v in s.items() if k not in named and isinstance(v, (bool, int, float, str))})
    row.update(provenance_columns())
    return row


PROBLEM_SEPARATOR = "; "  # a row's `problems`: the method's lines, joined


def method_columns(stats: dict, names) -> dict:
    """The method's own columns that are stats (what describes its image), by the names it declares."""
    return {k: stats.get(k) for k in names if k in stats}


def timing_columns(t: dict, names=()) -> dict:
    """The row's columns that come from the timed frames (the Dask executor takes them from a second render),
    with the method's own columns (`names`, `Method.columns`) that are timings."""
    return {"frame_ms": t["frame_ms"], "frame_ms_spread": t["frame_ms_spread"], "setup_ms": t["setup_ms"],
            "frames": t["frames"], "cpu_ms": t.get("cpu_ms"), "gpu_ms": t.get("gpu_ms"),
            "gpu_timer": t.get("gpu_timer"),
            **{k: t.get(k) for k in COST_TIMINGS},
            # a frame of a sequence after its first: its update (a changed density's upload in it) and their sum
            **{k: t[k] for k in ("update_ms", "upload_ms", "frame_cost_ms") if k in t},
            **{k: t.get(k) for k in names if k in t}}


def refused_row(cell: Cell, scene, key: str, refused: Refused, frames: int = 1) -> dict:
    params = plugins.get_method(cell.method).resolve_params(dict(cell.params))
    return {**_identity(cell, scene, key, params, 0, frames), "status": "refused", "refused_by": refused.method,
            "refusal": refused.reason, "refusal_reason": refused.message, **provenance_columns()}


def provenance_columns() -> dict:
    """Where a row came from: commit, package versions, CPU, date (of the process that calls it)."""
    return {"commit": provenance.commit(), "versions": json.dumps(provenance.versions()), "cpu": provenance.cpu(),
            "date": provenance.now()}


@contextlib.contextmanager
def sessions(cells: list[Cell]):
    """Hold the session of every method the cells use, as renderer or as reference, for the whole block."""
    names = dict.fromkeys(name for c in cells for name in (c.method, c.reference[0]))
    with contextlib.ExitStack() as stack:
        for name in names:
            stack.enter_context(plugins.get_method(name).session())
        yield


def pending_cells(cells: list[Cell], out: Path) -> tuple[ResultTable, list]:
    """The table in `out` (rows of other commits dropped) and the cells it lacks, as (cell, scene, key),
    grouped by scene then method so each group uploads its volume once."""
    table = ResultTable(out)
    if "commit" in table.frame and len(table.frame):
        # Resume only what this code rendered: rows from another commit (a committed full run, an older
        # checkout) describe other code, so they are dropped and their cells rendered again.
        stale = table.frame["commit"] != provenance.commit()
        if stale.any():
            print(f"{out.name}: {int(stale.sum())} rows from other commits "
                  f"({', '.join(sorted(set(table.frame.loc[stale, 'commit'])))}) are replaced by this run")
            table.frame = table.frame[~stale].reset_index(drop=True)
    done = table.done_keys()
    scenes: dict = {}

    def scene_of(cell):
        k = (cell.scene, cell.overrides)
        if k not in scenes:
            scenes[k] = load_frames(cell.scene, list(cell.overrides))
        return scenes[k]

    pending = [(c, scene_of(c)) for c in cells]
    pending = [(c, s, c.key(s.content_hash())) for c, s in pending]
    pending = [(c, s, k) for c, s, k in pending if k not in done]
    pending.sort(key=lambda item: (item[1].content_hash(), item[0].method))
    return table, pending


class Frames(tuple):
    """The scenes of an animated scene file's frames (a static file loads as its one Scene instead): what the
    runner renders as one cell of per-frame rows. Its content hash covers every frame."""

    @property
    def name(self) -> str:
        return self[0].name

    def content_hash(self) -> str:
        return hashlib.sha256(" ".join(s.content_hash() for s in self).encode()).hexdigest()[:16]


def load_frames(name, overrides=()):
    """A scene file's Scene, or its Frames where it is animated with more than one frame."""
    from cloudbench.scene import load_sequence

    seq = load_sequence(name, list(overrides))
    if seq.frames == 1:
        return seq.scene(0)
    return Frames(seq.scene(i) for i in range(seq.frames))


def run_cells(cells: list[Cell], out: Path, *, warmup: int | None = None, frames: int | None = None,
              progress: bool = True, image_dir: Path | None = None, floor_frames: int = 0,
              count: bool = True) -> pd.DataFrame:
    """Run every cell not yet in out/table.parquet, one after another in this process; returns the full
    table. `count`: run the counting frame, for the cost columns (experiments that report none skip it)."""
    table, pending = pending_cells(cells, out)
    if not pending:
        if table.journal.exists():
            table.write()
        return table.frame
    bar = progress_bar(len(pending), enabled=progress, desc=out.name)
    try:
        with sessions([c for c, _, _ in pending]):
            for cell, scene, key in pending:
                t0 = time.time()
                if isinstance(scene, Frames):
                    rows, results = evaluate_sequence(cell, scene, key, warmup=warmup, frames=frames, count=count)
                else:
                    row, result, _ = evaluate(cell, scene, key, warmup=warmup, frames=frames,
                                              floor_frames=floor_frames, count=count)
                    rows, results = [row], [result]
                where = where_rendered(LOCAL_TIMING, "local", t0, time.time())
                table.append_rows([{**row, **where} for row in rows])
                if image_dir is not None:
                    for i, result in enumerate(results):
                        if result is not None:
                            folder = Path(image_dir) / key
                            save_images(folder / f"frame_{i:04d}" if isinstance(scene, Frames) else folder,
                                        scene[i] if isinstance(scene, Frames) else scene, result)
                bar.update(1)
    finally:  # the rows scored so far become the table, also when a cell failed
        table.write()
        bar.close()
    return table.frame


LOCAL_TIMING = "local: one cell at a time, error and timing in one render"


def where_rendered(timing: str, worker: str, start: float, end: float, host: str | None = None) -> dict:
    """The row's columns saying where and how its frames were timed (start and end: UTC epoch seconds)."""
    return {"host": host or socket.gethostname(), "worker": worker, "timing": timing, "timing_start": start,
            "timing_end": end}


def evaluate(cell: Cell, scene=None, key: str | None = None, *, warmup=None, frames=None, floor_frames=0,
             count: bool = True):
    """Render one cell and score it against its (cached) reference: (row, result, reference). A declared
    refusal, of the method or of its reference, gives a "refused" row (result and reference None); any
    other error propagates."""
    from cloudbench.refcache import reference_for
    from cloudbench.scene import load_scene

    scene = scene if scene is not None else load_scene(cell.scene, list(cell.overrides))
    key = key or cell.key(scene.content_hash())
    ref_method, ref_params = cell.reference
    try:
        result = render_cell(cell, scene, warmup=warmup, frames=frames, floor_frames=floor_frames, count=count)
        ref = reference_for(scene, ref_method, dict(ref_params))
    except Refused as refused:
        return refused_row(cell, scene, key, refused), None, None
    return score(cell, scene, key, result, ref), result, ref


def evaluate_sequence(cell: Cell, scenes: Frames, key: str, *, warmup=None, frames=None, count: bool = False):
    """Render a sequence cell (docs/design.md §16) through `render_sequence`, score each frame against its own
    (cached) reference, and add the sequence's temporal metrics to every row: (rows, results). Each frame's
    row has its rel-L2 and its jump (the change from the frame before that the reference does not have, over
    the reference frame: `frame_jump`, NaN at frame 0); every row the sequence's `temporal_error`,
    `largest_jump` and `largest_jump_frame`. A refusal of any frame is one refused row."""
    from cloudbench.method import render_sequence
    from cloudbench.metrics import temporal_errors
    from cloudbench.refcache import reference_for

    cls = plugins.get_method(cell.method)
    if cls.offline:
        warmup = frames = None
    n = len(scenes)
    try:
        results = render_sequence(cls, supersampled_frames(scenes, cell), dict(cell.params), warmup=warmup,
                                  frames=frames, count=count)
        refs = [reference_for(scene, cell.reference[0], dict(cell.reference[1])) for scene in scenes]
    except Refused as refused:
        return [refused_row(cell, scenes[0], key, refused, n)], [None] * n
    if cell.supersample > 1:
        results = [dataclasses.replace(r, radiance=box_down(r.radiance, cell.supersample),
                                       transmittance=box_down(r.transmittance, cell.supersample)) for r in results]
    temporal = temporal_errors([r.radiance for r in results], [ref.radiance for ref in refs])
    summary = {k: temporal[k] for k in ("temporal_error", "largest_jump", "largest_jump_frame")}
    rows = [{**score(cell, scene, key, result, ref, i, n), "frame_jump": temporal["frame_jump"][i], **summary}
            for i, (scene, result, ref) in enumerate(zip(scenes, results, refs))]
    return rows, results


def supersampled_frames(scenes: Frames, cell: Cell) -> list:
    """The scenes a sequence cell renders: its frames, or with supersampling the same at k times the resolution."""
    if cell.supersample == 1:
        return list(scenes)
    from cloudbench.scene import load_sequence

    k, cam = cell.supersample, scenes[0].camera
    seq = load_sequence(cell.scene, [*cell.overrides, f"camera.resolution=[{k * cam.width},{k * cam.height}]"])
    return [seq.scene(i) for i in range(seq.frames)]


def render_cell(cell: Cell, scene, *, warmup=None, frames=None, floor_frames=0, count=True):
    """The cell's render through the measuring protocol (supersampled where the cell asks); raises Refused."""
    cls = plugins.get_method(cell.method)
    if cls.offline:  # experiment timing settings are for the real-time methods
        warmup = frames = None
    result = render(cls, supersampled(scene, cell), dict(cell.params), warmup=warmup, frames=frames,
                    floor_frames=floor_frames, count=count)
    if cell.supersample > 1:
        result = dataclasses.replace(result, radiance=box_down(result.radiance, cell.supersample),
                                     transmittance=box_down(result.transmittance, cell.supersample))
    return result


def supersampled(scene, cell: Cell):
    """The scene a cell renders: `scene`, or with supersampling the same at k times its resolution."""
    from cloudbench.scene import load_scene

    if cell.supersample == 1:
        return scene
    k, cam = cell.supersample, scene.camera
    return load_scene(cell.scene, [*cell.overrides, f"camera.resolution=[{k * cam.width},{k * cam.height}]"])


def box_down(image: np.ndarray, k: int) -> np.ndarray:
    """The mean of each k x k block: (h k, w k, ...) -> (h, w, ...)."""
    h, w = image.shape[0] // k, image.shape[1] // k
    return image.reshape(h, k, w, k, *image.shape[2:]).mean(axis=(1, 3), dtype=np.float64).astype(image.dtype)


def save_images(folder: Path, scene, result) -> None:
    from cloudbench import imageio

    with atomic.AtomicDir(folder) as target:
        np.save(target.path("radiance.npy"), result.radiance)
        np.save(target.path("transmittance.npy"), result.transmittance)
        imageio.write_png(target.path("preview.png"), imageio.preview(scene, result.radiance, result.transmittance))


class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


def progress_bar(total: int, enabled: bool, desc: str):
    if not enabled or total == 0:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="cell", disable=None)  # None: no bar when not on a terminal (CI logs)
