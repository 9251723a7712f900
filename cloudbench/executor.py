"""Where cells run: one after another in this process (`local`, the default: nothing to install or start),
or on a Dask cluster (`dask`): a `LocalCluster` of N worker processes this command starts and stops, or
an existing cluster at a scheduler address.

On Dask a sweep runs in phases, so that no frame is timed while another task runs on its host:

1. the error part of every real-time cell, in parallel on any worker: one frame (the image) and, where the
   run asks for the cost columns (`count`), the counted cost. A method that refuses a cell refuses it here
   (an offline method's refusal is asked on the client), so no reference is made for a refused cell, as
   locally;
2. every reference the remaining cells need and the cache lacks, each once, as its own task; the client
   caches it (references travel through the scheduler: nodes share no folder), then scores every
   real-time cell against it and saves its images;
3. the timing part of every cell, after all of the above: warm-up and timed frames (and the fill-rate
   floor), one task at a time per host, under an OS file lock in the host's temporary folder that a
   dying process releases (a Dask lease would lapse during a long GL call, which holds the GIL). A path
   tracer's or quadrature's render is its own timing, so such cells run wholly in this phase. The client
   appends each row under the same lock, so its own work never overlaps a timing part on its host.

The client alone writes the table, as the local runner does: a row to its journal when its cell's timing
part arrives, the table at the end (also when a task failed), so an interrupted run resumes from both. Each
row says which host and worker rendered it and how its timing was taken (`host`, `worker`, `timing`,
`timing_start`, `timing_end`). Its frame times and every column that describes the machine (`renderer`,
`cpu`, `versions`, `host`, `worker`) come from the one render that was timed; the error part, whose image
the errors are of, may have run elsewhere, and says where in `error_worker`, `error_renderer` and
`error_cpu`. A task whose worker dies is run again by the scheduler; a row is appended only if its key is
not in the table, so none is lost or written twice. A real error in a task fails the run with its message;
so does a worker whose code (commit) or scene content differs from the client's.

Workers keep one GL context, their uploaded volumes and loaded scenes for their lifetime (one thread
each: a GL context belongs to one thread) and get cells in groups of one scene and method.
"""

from __future__ import annotations

import contextlib
import math
import socket
import time
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

from cloudbench import plugins, refcache, runner
from cloudbench.errors import CloudbenchError, ParameterError, Refused
from cloudbench.method import check_refusal

EXECUTORS = ("local", "dask")
DASK_TIMING = "dask: timing part alone on its host (host file lock, after every error part and reference)"
CHUNKS_PER_WORKER = 4  # a group of one scene and method is split so that every worker gets work
MACHINE_COLUMNS = ("cpu", "versions")  # provenance columns taken from the worker that timed a row


@dataclass(frozen=True)
class Executor:
    kind: str = "local"
    workers: int | None = None  # dask: start a LocalCluster of this many worker processes
    scheduler: str | None = None  # dask: or connect to this scheduler

    def __post_init__(self):
        if self.kind not in EXECUTORS:
            raise ParameterError(f"executor = {self.kind!r}: must be one of {', '.join(EXECUTORS)}")
        if self.kind == "local" and (self.workers is not None or self.scheduler is not None):
            raise ParameterError("--workers and --scheduler need --executor dask")
        if self.kind == "dask":
            if (self.workers is None) == (self.scheduler is None):
                raise ParameterError("--executor dask needs exactly one of --workers N (a local cluster) or "
                                     "--scheduler ADDRESS (an existing one)")
            if self.workers is not None and self.workers < 1:
                raise ParameterError(f"--workers = {self.workers}: at least 1")


LOCAL = Executor()


def run_cells(cells, out: Path, *, executor: Executor = LOCAL, progress: bool = True, on_phase=None, **kw
              ) -> pd.DataFrame:
    """`runner.run_cells` on the executor chosen: the same table, rows and resume."""
    if executor.kind == "local":
        return runner.run_cells(cells, out, progress=progress, **kw)
    return _run_dask(cells, Path(out), executor, progress=progress, on_phase=on_phase or (lambda name: None), **kw)


@contextlib.contextmanager
def _client(executor: Executor):
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:
        raise CloudbenchError(f"--executor dask needs dask[distributed] ({exc})") from None
    if executor.scheduler is not None:
        with Client(executor.scheduler, timeout="30s") as client:
            yield client
        return
    import logging

    # worker processes on loopback only, no dashboard, one thread each (a GL context belongs to one thread)
    with LocalCluster(n_workers=executor.workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None, silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        yield client


def _run_dask(cells, out, executor, *, progress=True, **kw):
    table, pending = runner.pending_cells(cells, out)
    animated = [c for c, scene, _ in pending if isinstance(scene, runner.Frames)]
    if animated:  # a sequence's frames share one method instance (its caches): one task, not yet written
        raise ParameterError(f"executor dask: cell {animated[0].scene!r} ({animated[0].method}) is an animated "
                             f"scene; sequences run on the local executor (--executor local)")
    try:
        if pending:
            _run_pending(table, pending, out, executor, progress=progress, **kw)
    finally:  # as the local runner: the rows appended to the journal (this run's, or an interrupted one's)
        if table.journal.exists():  # become the table, also when a task failed
            table.write()
    return table.frame


def _run_pending(table, pending, out, executor, *, warmup=None, frames=None, progress=True, image_dir=None,
                 floor_frames=0, count=True, on_phase):
    from distributed import as_completed

    from cloudbench import provenance

    commit = provenance.commit()
    bar = runner.progress_bar(len(pending), enabled=progress, desc=out.name)

    def append(row):
        if row["cell_key"] not in table.keys():
            table.append(row)
        bar.update(1)

    with _client(executor) as client:
        info = client.scheduler_info()["workers"]
        workers = max(1, len(info))
        # where workers name a GPU resource (dask worker --resources GPU=1), real-time cells go only there
        gl = {"resources": {"GPU": 1}} if any("GPU" in w.get("resources", {}) for w in info.values()) else {}

        def submit(items, part, **kw):
            return [client.submit(render_group, [(c, s.content_hash()) for c, s, _ in group], part, commit,
                                  {"warmup": warmup, "frames": frames, "floor_frames": floor_frames,
                                   "count": count}, pure=False,
                                  **({} if plugins.get_method(group[0][0].method).offline else gl), **kw)
                    for group in _groups(items, workers)]

        on_phase("error")
        parts, later = {}, []
        futures = submit([item for item in pending if not plugins.get_method(item[0].method).offline], "error")
        for future in as_completed(futures):
            for part in future.result():
                parts[part["key"]] = part
        del future, futures  # nothing of phase 1 is left for the scheduler to re-run during the timing phase
        for cell, scene, key in pending:
            part = parts.get(key)
            refused = part.get("refused") if part else _offline_refusal(cell, scene)
            if refused is not None:
                append(runner.refused_row(cell, scene, key, refused))
            else:
                later.append((cell, scene, key))
        on_phase("reference")
        refs = _references(client, later)
        rows, timed = {}, []
        for cell, scene, key in later:
            ref = refs[_reference_key(cell, scene)]
            if isinstance(ref, Refused):
                append(runner.refused_row(cell, scene, key, ref))
                continue
            timed.append((cell, scene, key))
            if key in parts:  # scored now, before any timing part runs
                rows[key] = _scored(cell, scene, key, parts[key], ref, image_dir)
        on_phase("timing")
        where = {key: (cell, scene) for cell, scene, key in timed}
        for future in as_completed(submit(timed, "timing")):
            with host_lock():  # the client's own work waits for, and holds off, timing parts on its host
                for item in future.result():
                    cell, scene = where[item["key"]]
                    if "refused" in item:
                        append(runner.refused_row(cell, scene, item["key"], item["refused"]))
                        continue
                    # an offline method's timing part is its render, scored here
                    row = rows.get(item["key"]) or _scored(cell, scene, item["key"], item,
                                                           refs[_reference_key(cell, scene)], image_dir)
                    append(_timed(row, item))
    bar.close()


def _scored(cell, scene, key, part: dict, ref, image_dir) -> dict:
    """The runner's row of a cell's error part against its reference (its images saved where asked), with
    where that part rendered: the errors are of its image, which `_timed` does not replace."""
    row = runner.score(cell, scene, key, part["result"], ref)
    row.update(error_worker=part["worker"], error_renderer=row["renderer"], error_cpu=part["machine"]["cpu"])
    if image_dir is not None:
        runner.save_images(Path(image_dir) / key, scene, part["result"])
    return row


def _timed(row: dict, item: dict) -> dict:
    """A scored row completed by its cell's timing part: the frame times and, from the same render, every
    column that describes the machine (renderer, cpu, versions, host, worker), so that a time is never
    reported against the hardware of another render."""
    result = item["result"]
    return {**row, **runner.timing_columns(result.timings, result.stats.get("columns", ())),
            "renderer": result.stats.get("renderer", ""), **item["machine"],
            **runner.where_rendered(DASK_TIMING, item["worker"], item["start"], item["end"], item["host"])}


def _offline_refusal(cell, scene) -> Refused | None:
    """An offline method's refusal, asked here before its reference is made (it needs no GL or back end), by the
    protocol's own check (an undeclared reason fails the run, as it does locally)."""
    try:
        check_refusal(plugins.get_method(cell.method)(scene, **dict(cell.params)))
    except Refused as refused:
        return refused
    return None


@contextlib.contextmanager
def host_lock():
    """One timing part at a time on this host: an exclusive lock on a file in the host's temporary folder,
    which the OS releases when its holder exits, however it dies."""
    import fcntl
    import tempfile

    with open(Path(tempfile.gettempdir()) / "cloudbench-timing.lock", "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _reference_key(cell, scene) -> tuple:
    return (scene.content_hash(), cell.reference)


def _references(client, pending) -> dict:
    """Every reference the cells need, from the cache or rendered once on a worker and cached here; a
    refused one is kept as its Refused."""
    refs, tasks = {}, {}
    for cell, scene, _ in pending:
        k = _reference_key(cell, scene)
        if k in refs or k in tasks:
            continue
        method, params = cell.reference[0], dict(cell.reference[1])
        cached = refcache.lookup(scene, method, params)
        if cached is not None:
            refs[k] = cached
        else:
            tasks[k] = (cell, scene, client.submit(render_reference, cell.scene, cell.overrides, scene.content_hash(),
                                                   method, params, pure=False))
    for k, (cell, scene, future) in tasks.items():
        outcome = future.result()
        if not isinstance(outcome, Refused):
            refcache.store(scene, cell.reference[0], dict(cell.reference[1]), outcome)
        refs[k] = outcome
    return refs


def _groups(items, workers: int) -> list[list]:
    """Cells of one scene and method together (a worker reuses its upload), each group cut into chunks so
    that there are about CHUNKS_PER_WORKER tasks per worker."""
    size = max(1, math.ceil(len(items) / (CHUNKS_PER_WORKER * workers)))
    groups, current, last = [], [], None
    for item in items:
        group_key = (item[1].content_hash(), item[0].method)
        if current and (group_key != last or len(current) >= size):
            groups.append(current)
            current = []
        current.append(item)
        last = group_key
    return groups + ([current] if current else [])


# ---------------------------------------------------------------------------- on a worker

_WORKER: dict = {}


def _worker_state() -> dict:
    """What a worker process keeps between tasks: the sessions it entered (a GL context, uploaded volumes)
    and the scenes it loaded."""
    if not _WORKER:
        _WORKER.update(stack=contextlib.ExitStack(), sessions=set(), scenes={})
    return _WORKER


def _enter(method: str) -> None:
    state = _worker_state()
    if method not in state["sessions"]:
        state["stack"].enter_context(plugins.get_method(method).session())
        state["sessions"].add(method)


def _scene(name: str, overrides: tuple, content_hash: str):
    """The scene, loaded once per worker; loaded again if its files changed, and an error if it still
    differs from the client's (the nodes do not share the same scene files)."""
    from cloudbench.scene import load_scene

    scenes = _worker_state()["scenes"]
    scene = scenes.get((name, overrides))
    if scene is None or scene.content_hash() != content_hash:
        if len(scenes) >= 16:
            scenes.pop(next(iter(scenes)))
        scene = scenes[name, overrides] = load_scene(name, list(overrides))
        if scene.content_hash() != content_hash:
            raise CloudbenchError(f"scene {name!r} {list(overrides)} on worker {_whoami()[1]} has content hash "
                                  f"{scene.content_hash()}, the client's {content_hash}: the nodes must have the "
                                  f"same scene and volume files")
    return scene


def _whoami() -> tuple[str, str]:
    try:
        from distributed import get_worker

        worker = get_worker()
        if worker.state.nthreads != 1:
            raise CloudbenchError(f"dask worker {worker.address} has {worker.state.nthreads} threads: start workers "
                                  f"with --nthreads 1 (a GL context belongs to one thread)")
        return socket.gethostname(), worker.address
    except ValueError:  # not on a worker (called directly)
        return socket.gethostname(), "local"


def render_reference(scene_name: str, overrides: tuple, content_hash: str, method: str, params: dict):
    """A reference task: one reference image (or the Refused of its method)."""
    _enter(method)
    try:
        return plugins.get_method(method).reference(_scene(scene_name, overrides, content_hash), params)
    except Refused as refused:
        return refused


def render_group(cells: list, part: str, commit: str, timing: dict) -> list[dict]:
    """For (cell, scene content hash) pairs of one scene and method: the error part (`error`: one frame,
    the counted cost where `timing["count"]`) or the timing part (`timing`: the protocol's frames, under
    the host lock)."""
    from cloudbench import provenance

    host, worker = _whoami()
    # the runner's provenance columns that describe this machine rather than the code (the client's own
    # would name the client's CPU on a row timed here)
    machine = {k: v for k, v in runner.provenance_columns().items() if k in MACHINE_COLUMNS}
    if provenance.commit() != commit:
        raise CloudbenchError(f"worker {worker} on {host} runs cloudbench at commit {provenance.commit()}, the "
                              f"client at {commit}: every node needs the same code")
    for method in {c.method for c, _ in cells}:
        _enter(method)
    out = []
    with host_lock() if part == "timing" else contextlib.nullcontext():
        for cell, content_hash in cells:
            scene = _scene(cell.scene, cell.overrides, content_hash)
            item = {"key": cell.key(content_hash), "host": host, "worker": worker, "machine": machine,
                    "start": time.time()}
            offline = plugins.get_method(cell.method).offline
            try:
                if part == "error":
                    item["result"] = runner.render_cell(cell, scene, warmup=0, frames=1, count=timing["count"])
                else:
                    item["result"] = runner.render_cell(cell, scene, warmup=timing["warmup"], frames=timing["frames"],
                                                        floor_frames=timing["floor_frames"],
                                                        count=offline and timing["count"])
            except Refused as refused:
                item["refused"] = refused
            item["end"] = time.time()
            out.append(item)
    return out
