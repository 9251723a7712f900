"""Where cells run: one after another in this process (`local`, the default: nothing to install or start),
or on a Dask cluster (`dask`): a `LocalCluster` of N worker processes this command starts and stops, or
an existing cluster at a scheduler address.

On Dask a sweep runs in three phases, so that no frame is timed while another task runs on its host:

0. every reference the cells need and the cache lacks, each once, as its own task; the client caches it
   (references travel through the scheduler: nodes share no folder);
1. the error part of every real-time cell, in parallel on any worker: one frame (the image) and the
   counted cost; the client scores it against its cached reference;
2. the timing part of every cell, after phase 1 has finished everywhere: warm-up and timed frames (and
   the fill-rate floor), one task at a time per host (a Dask semaphore named after the host). A path
   tracer's or quadrature's render is its own timing, so such cells run wholly in this phase.

The client alone writes the table, a row when its cell's timing part arrives, atomically, as the local
runner does, so an interrupted run resumes from the table. Each row says which host and worker rendered
it and how its timing was taken (`host`, `worker`, `timing`, `timing_start`, `timing_end`). A task
whose worker dies is run again by the scheduler; a row is appended only if its key is not in the table,
so none is lost or written twice. A real error in a task fails the run with its message.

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

EXECUTORS = ("local", "dask")
DASK_TIMING = "dask: timing part alone on its host (per-host semaphore, after every error part had finished)"
CHUNKS_PER_WORKER = 4  # a group of one scene and method is split so that every worker gets work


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

    import dask

    # Worker processes on loopback only, no dashboard, one thread each (a GL context belongs to one thread).
    # A killed worker's timing semaphore is released after the lease timeout: seconds, not the default 30.
    with dask.config.set(LEASES), LocalCluster(
            n_workers=executor.workers, threads_per_worker=1, processes=True, host="127.0.0.1",
            dashboard_address=None, silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        yield client


LEASES = {"distributed.scheduler.locks.lease-timeout": "5s",
          "distributed.scheduler.locks.lease-validation-interval": "1s"}


def _run_dask(cells, out, executor, *, warmup=None, frames=None, progress=True, image_dir=None, floor_frames=0,
              on_phase):
    from distributed import as_completed

    table, pending = runner.pending_cells(cells, out)
    if not pending:
        return table.frame
    with _client(executor) as client:
        info = client.scheduler_info()["workers"]
        workers = max(1, len(info))
        # where workers name a GPU resource (dask worker --resources GPU=1), real-time cells go only there
        gl = {"resources": {"GPU": 1}} if any("GPU" in w.get("resources", {}) for w in info.values()) else {}
        refs = _references(client, pending)
        on_phase("error")
        parts = {}
        realtime = [item for item in pending if not plugins.get_method(item[0].method).offline]
        futures = [client.submit(render_group, [c for c, _, _ in group], "error", pure=False, **gl)
                   for group in _groups(realtime, workers)]
        for future in as_completed(futures):
            for item in future.result():
                parts[item["key"]] = item
        bar = runner.progress_bar(len(pending), enabled=progress, desc=out.name)
        timed = []
        for cell, scene, key in pending:
            ref = refs.get(runner_ref_key(cell, scene))
            error = parts.get(key)
            problem = ref if isinstance(ref, Refused) else error.get("refused") if error else None
            if problem is not None:  # refused before any timing: the row is final now
                if key not in table.keys():
                    table.append(runner.refused_row(cell, scene, key, problem))
                bar.update(1)
            else:
                timed.append((cell, scene, key))
        on_phase("timing")
        timing = {"warmup": warmup, "frames": frames, "floor_frames": floor_frames}
        futures = [client.submit(render_group, [c for c, _, _ in group], "timing", timing, pure=False,
                                 **({} if plugins.get_method(group[0][0].method).offline else gl))
                   for group in _groups(timed, workers)]
        where = {key: (cell, scene) for cell, scene, key in timed}
        for future in as_completed(futures):
            for item in future.result():
                cell, scene = where[item["key"]]
                if item["key"] in table.keys():
                    continue
                if "refused" in item:
                    table.append(runner.refused_row(cell, scene, item["key"], item["refused"]))
                else:
                    result = _merged(parts.get(item["key"]), item)
                    row = runner.score(cell, scene, item["key"], result, refs[runner_ref_key(cell, scene)])
                    row.update(runner.where_rendered(DASK_TIMING, item["worker"], item["start"], item["end"],
                                                     item["host"]))
                    row["error_worker"] = parts[item["key"]]["worker"] if item["key"] in parts else item["worker"]
                    table.append(row)
                    if image_dir is not None:
                        runner.save_images(Path(image_dir) / item["key"], scene, result)
                bar.update(1)
        bar.close()
    return table.frame


def runner_ref_key(cell, scene) -> tuple:
    return (scene.content_hash(), cell.reference)


def _references(client, pending) -> dict:
    """Phase 0: every reference the cells need, from the cache or rendered once on a worker and cached here;
    a refused one is kept as its Refused."""
    from cloudbench.scene import load_scene

    refs, tasks = {}, {}
    for cell, scene, _ in pending:
        k = runner_ref_key(cell, scene)
        if k in refs or k in tasks:
            continue
        method, params = cell.reference[0], dict(cell.reference[1])
        cached = refcache.lookup(scene, method, params)
        if cached is not None:
            refs[k] = cached
        else:
            tasks[k] = (cell, client.submit(render_reference, cell.scene, cell.overrides, method, params, pure=False))
    for k, (cell, future) in tasks.items():
        outcome = future.result()
        if isinstance(outcome, Refused):
            refs[k] = outcome
            continue
        scene = load_scene(cell.scene, list(cell.overrides))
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


def _merged(error: dict | None, timing: dict):
    """The image and counted cost of the error part with the timings of the timing part (an offline method's
    timing part is its render: it has both)."""
    import dataclasses

    if error is None:
        return timing["result"]
    return dataclasses.replace(error["result"], timings=timing["result"].timings)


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


def _scene(name: str, overrides: tuple):
    from cloudbench.scene import load_scene

    scenes = _worker_state()["scenes"]
    if (name, overrides) not in scenes:
        if len(scenes) >= 16:
            scenes.pop(next(iter(scenes)))
        scenes[name, overrides] = load_scene(name, list(overrides))
    return scenes[name, overrides]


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


def render_reference(scene_name: str, overrides: tuple, method: str, params: dict):
    """Phase 0 task: one reference image (or the Refused of its method)."""
    _enter(method)
    try:
        return plugins.get_method(method).reference(_scene(scene_name, overrides), params)
    except Refused as refused:
        return refused


def render_group(cells: list, part: str, timing: dict | None = None) -> list[dict]:
    """Phase 1 (`error`: one frame and the counted cost) or phase 2 (`timing`: the protocol's frames, alone
    on this host) for cells of one scene and method."""
    host, worker = _whoami()
    for method in {c.method for c in cells}:
        _enter(method)
    if part == "timing":
        from distributed import Semaphore

        lock = Semaphore(max_leases=1, name=f"cloudbench-timing-{host}")
    else:
        lock = contextlib.nullcontext()
    out = []
    with lock:
        for cell in cells:
            scene = _scene(cell.scene, cell.overrides)
            item = {"key": cell.key(scene.content_hash()), "host": host, "worker": worker, "start": time.time()}
            offline = plugins.get_method(cell.method).offline
            try:
                if part == "error":
                    result = runner.render_cell(cell, scene, warmup=0, frames=1, count=True)
                else:
                    result = runner.render_cell(cell, scene, warmup=timing["warmup"], frames=timing["frames"],
                                                floor_frames=timing["floor_frames"], count=offline)
                item["result"] = result
            except Refused as refused:
                item["refused"] = refused
            item["end"] = time.time()
            out.append(item)
    return out
