"""The Dask executor (cloudbench/executor.py) on a LocalCluster of two worker processes, loopback only:
the same rows as the local executor, timing parts that never overlap on a host, a row's renderer and CPU
from the render that timed it, a killed worker that loses and duplicates nothing, resume from the table,
and a real error that fails the run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import distributed  # a dependency (pyproject): a missing one fails this module, never skips it
import pandas as pd
import pytest

from cloudbench import refcache
from cloudbench.errors import CloudbenchError, ParameterError
from cloudbench.executor import DASK_TIMING, Executor, run_cells
from cloudbench.runner import Cell

from .conftest import cache_entries

# one worker runs them all, with the module's one cluster; `dask`: test.sh leaves them out, CI runs them in its Dask
# stage (.ci/run), `bash test.sh -m dask` here
pytestmark = [pytest.mark.xdist_group("dask"), pytest.mark.dask]

SMALL = ("camera.resolution=[24,24]",)
ERRORS = ["rel_l2", "rmse", "psnr", "delta_e_mean", "flip", "transmittance_mae", "texture_fetches", "fragments"]


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    monkeypatch.setattr(refcache, "CACHE_DIR", tmp_path / "cache")
    return tmp_path / "cache"


@pytest.fixture(scope="module")
def cluster():
    import logging

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None, silence_logs=logging.ERROR) as c:
        yield c


def _cells(n_slices=(8, 16, 32, 64), methods=("svs", "behrens_ratering")):
    return [Cell.make("homogeneous_box", m, {"slices": n}, SMALL) for m in methods for n in n_slices]


def _dask(cluster):
    return Executor("dask", scheduler=cluster.scheduler_address)


def _no_overlap(table):
    for _, rows in table.groupby("host"):
        spans = rows.sort_values("timing_start")[["timing_start", "timing_end"]].to_numpy()
        assert (spans[1:, 0] >= spans[:-1, 1]).all(), spans


def test_dask_rows_equal_local_rows_and_timings_do_not_overlap(tmp_path, cache, cluster):
    cells = _cells() + [Cell.make("homogeneous_box", "reference", {}, SMALL)]  # an offline method too
    # the local rows are compared on their errors only, which no frame count changes
    local = run_cells(cells, tmp_path / "local", warmup=0, frames=1, progress=False)
    dask = run_cells(cells, tmp_path / "dask", warmup=0, frames=2, progress=False, executor=_dask(cluster))
    a, b = local.sort_values("cell_key").reset_index(drop=True), dask.sort_values("cell_key").reset_index(drop=True)
    assert list(a["cell_key"]) == list(b["cell_key"]) and len(b) == len(cells)
    for column in ERRORS:  # deterministic methods: bit for bit
        assert (a[column].fillna(-1).to_numpy() == b[column].fillna(-1).to_numpy()).all(), column
    assert set(b["worker"]) <= set(cluster.scheduler_info["workers"]) and len(set(b["error_worker"])) == 2
    assert set(b["timing"]) == {DASK_TIMING} and set(a["worker"]) == {"local"}
    assert b["frame_ms"].notna().all() and (b.loc[b["method"] != "reference", "frames"] == 2).all()
    _no_overlap(b)


# Run on each worker (client.run(exec, ...)): every render names itself in its `renderer` (the worker's pid
# and when it ran) and the worker's CPU is named by its pid, so a row shows which render each column is from.
STAMP_RENDERS = """
import dataclasses, os, time
from cloudbench import provenance, runner
if not hasattr(runner, "_test_saved"):
    runner._test_saved = render_cell, cpu = runner.render_cell, provenance.cpu
    def stamped(*args, **kw):
        result = render_cell(*args, **kw)
        return dataclasses.replace(result, stats={**result.stats, "renderer": f"{os.getpid()} {time.time()!r}"})
    runner.render_cell = stamped
    provenance.cpu = lambda: f"cpu of {os.getpid()}"
"""
UNSTAMP_RENDERS = """
from cloudbench import provenance, runner
if hasattr(runner, "_test_saved"):
    runner.render_cell, provenance.cpu = runner._test_saved
    del runner._test_saved
"""


def test_a_row_names_the_machine_of_the_render_that_timed_it(tmp_path, cache, cluster):
    """A row's frame time is the timing part's, so its renderer and cpu must be too (they came from the error
    part's render and the client); the error part's are kept as error_renderer and error_cpu."""
    client = distributed.Client(cluster)
    pids = client.run(os.getpid)  # worker address -> pid
    client.run(exec, STAMP_RENDERS, {})
    try:
        cells = _cells(n_slices=(8, 16)) + [Cell.make("homogeneous_box", "reference", {}, SMALL)]
        table = run_cells(cells, tmp_path / "t", warmup=0, frames=1, progress=False, executor=_dask(cluster))
    finally:
        client.run(exec, UNSTAMP_RENDERS, {})
        client.close()
    assert len(table) == len(cells) and (table["status"] == "ok").all()
    for row in table.itertuples():
        pid, when = row.renderer.split()
        assert int(pid) == pids[row.worker] and row.timing_start <= float(when) <= row.timing_end, row
        assert row.cpu == f"cpu of {pids[row.worker]}", row
        error_pid, error_when = row.error_renderer.split()
        assert int(error_pid) == pids[row.error_worker] and row.error_cpu == f"cpu of {error_pid}", row
        if row.method == "reference":  # an offline method: one render, scored and timed
            assert row.error_renderer == row.renderer
        else:  # the error part ran before every timing part
            assert float(error_when) < row.timing_start, row


def _processing_counts(dask_scheduler):
    """Per task key, how often the scheduler sent it to a worker (a task re-run after its worker died: 2)."""
    counts = {}
    for entry in dask_scheduler.transition_log:
        if entry[2] == "processing":
            counts[entry[0]] = counts.get(entry[0], 0) + 1
    return counts


def test_a_killed_worker_loses_and_duplicates_no_row(tmp_path, cache, cluster):
    """SIGKILL the worker that is running a timing part: the scheduler runs that task again elsewhere, and
    every cell still has exactly one row."""
    cells = _cells()  # 8 cells (16 until issue 35's time budget): the kill needs one timing task in flight
    client = distributed.Client(cluster)
    pids = client.run(os.getpid)  # worker address -> pid
    killed = []

    def kill_when_timing(phase):
        if phase != "timing":
            return

        def kill():
            deadline = time.time() + 30
            while time.time() < deadline and not killed:
                busy = [w for w, keys in client.processing().items() if any("render_group" in str(k) for k in keys)]
                if busy:
                    time.sleep(0.05)  # into the task
                    os.kill(pids[busy[0]], signal.SIGKILL)
                    killed.append(busy[0])
                time.sleep(0.01)
        threading.Thread(target=kill, daemon=True).start()

    table = run_cells(cells, tmp_path / "dask", warmup=1, frames=3, progress=False, executor=_dask(cluster),
                      on_phase=kill_when_timing)
    rerun = [k for k, n in client.run_on_scheduler(_processing_counts).items() if "render_group" in str(k) and n > 1]
    client.close()
    assert killed and rerun  # a worker died holding a task, and that task ran again
    assert len(table) == len(cells) and table["cell_key"].is_unique
    stored = pd.read_parquet(tmp_path / "dask" / "table.parquet")
    assert sorted(stored["cell_key"]) == sorted(table["cell_key"]) and (stored["status"] == "ok").all()
    _no_overlap(stored)
    local = run_cells(cells, tmp_path / "local", warmup=0, frames=1, progress=False)
    merged = local.merge(stored, on="cell_key", suffixes=("_local", "_dask"))
    assert (merged["rel_l2_local"] == merged["rel_l2_dask"]).all()


def test_dask_resumes_from_the_table(tmp_path, cache, cluster):
    cells = _cells()
    first = run_cells(cells[:3], tmp_path / "t", warmup=0, frames=1, progress=False)
    table = run_cells(cells, tmp_path / "t", warmup=0, frames=1, progress=False, executor=_dask(cluster))
    assert len(table) == len(cells) and table["cell_key"].is_unique
    kept = table.set_index("cell_key").loc[first["cell_key"], "timing_start"]
    assert (kept.to_numpy() == first["timing_start"].to_numpy()).all()  # not rendered again


def test_a_real_error_on_a_worker_fails_the_run(tmp_path, cache, monkeypatch):
    """No GL on the workers (an EGL device that does not exist): the run stops with that message."""
    import logging

    monkeypatch.setenv("CLOUDBENCH_EGL_DEVICE", "97")  # inherited by the worker processes
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None, silence_logs=logging.ERROR) as c:
        with pytest.raises(CloudbenchError, match="EGL"):
            run_cells(_cells(n_slices=(8,), methods=("svs",)), tmp_path / "t", warmup=0, frames=1, progress=False,
                      executor=Executor("dask", scheduler=c.scheduler_address))
    assert not (tmp_path / "t" / "table.parquet").exists()


def test_a_refused_cell_is_refused_by_its_method_and_gets_no_reference(tmp_path, cache, cluster):
    """As locally: the method's refusal, and no reference rendered for a cell that nothing else needs."""
    lonely = ("camera.resolution=[20,20]",)  # a scene no other cell uses
    cells = [Cell.make("homogeneous_box", "behrens_ratering", {"memory_budget_mb": 0.01}, lonely),
             Cell.make("homogeneous_box", "mitsuba", {}, ("camera.resolution=[20,20]", "camera.position=[0.1,0.1,0.1]"),
                       ),
             *_cells(n_slices=(8,), methods=("svs",))]
    table = run_cells(cells, tmp_path / "t", warmup=0, frames=1, progress=False, executor=_dask(cluster))
    refused = table[table["status"] == "refused"].set_index("method")
    assert refused.loc["behrens_ratering", "refusal"] == "memory_budget"
    assert refused.loc["mitsuba", "refusal"] == "camera_in_medium"
    assert len(cache_entries(cache)) == 1  # only the svs cell's reference


def test_dask_runs_the_counting_frame_only_where_the_run_asks(tmp_path, cache, cluster):
    """`count` (an experiment's `cost`) reaches the error parts: without it no GL row has counted fetches, as
    locally; the table is written at the end, as locally (its rows first go to the journal)."""
    cells = _cells(n_slices=(8,))
    for count in (False, True):
        out = tmp_path / f"count-{count}"
        run_cells(cells, out, warmup=0, frames=1, progress=False, count=count, executor=_dask(cluster))
        stored = pd.read_parquet(out / "table.parquet")
        counted = stored["texture_fetches"].notna()
        assert len(stored) == len(cells) and (counted.all() if count else not counted.any()), stored


def test_a_worker_on_other_code_fails_the_run(tmp_path, cache, cluster, monkeypatch):
    from cloudbench import provenance

    monkeypatch.setattr(provenance, "commit", lambda: "0123456789ab")  # the client's, not the workers'
    with pytest.raises(CloudbenchError, match="same code"):
        run_cells(_cells(n_slices=(8,), methods=("svs",)), tmp_path / "t", warmup=0, frames=1, progress=False,
                  executor=_dask(cluster))


def test_executor_arguments_are_checked():
    for bad in (dict(kind="ray"), dict(kind="local", workers=2), dict(kind="dask"),
                dict(kind="dask", workers=2, scheduler="tcp://x:1"), dict(kind="dask", workers=0)):
        with pytest.raises(ParameterError):
            Executor(**bad)


def test_the_local_executor_starts_no_dask(tmp_path):
    code = ("import sys; from cloudbench.executor import run_cells; from cloudbench.runner import Cell; "
            f"run_cells([Cell.make('homogeneous_box', 'svs', {{'slices': 8}}, {list(SMALL)!r})], "
            f"__import__('pathlib').Path({str(tmp_path / 't')!r}), warmup=0, frames=1, progress=False); "
            "print('distributed' in sys.modules, 'dask' in sys.modules)")
    env = {**os.environ, "CLOUDBENCH_CACHE": str(tmp_path / "cache")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
    assert out.stdout.split() == ["False", "False"], out.stdout + out.stderr


def test_a_methods_own_columns_come_from_the_render_they_describe():
    """A method's own columns (`Method.columns`): its timings from the timing part (the render that was timed), its
    stats from the error part (the image scored); the executor names none of them."""
    import numpy as np

    from cloudbench.executor import _timed
    from cloudbench.method import RenderResult

    def result(build_ms, residual):
        timings = {"setup_ms": 1.0, "frame_ms": 2.0, "frame_ms_spread": 0.0, "frames": 1, "build_ms": build_ms}
        return RenderResult(np.zeros((1, 1, 3), np.float32), np.ones((1, 1), np.float32), timings,
                            {"passes": [], "memory_bytes": 0, "columns": ["build_ms", "residual"],
                             "residual": residual, "renderer": "timed"}, {})

    row = {"build_ms": 5.0, "residual": 0.25, "renderer": "error part"}  # as runner.score made it, from the error part
    item = {"result": result(7.0, 0.5), "machine": {}, "worker": "w", "start": 0.0, "end": 1.0, "host": "h"}
    timed = _timed(row, item)
    assert timed["build_ms"] == 7.0 and timed["residual"] == 0.25 and timed["renderer"] == "timed"


def test_a_search_runs_its_rounds_on_dask_and_resumes_locally_from_its_rows(tmp_path, cluster, monkeypatch):
    """The search's trials are cells on the executor given: on Dask the rows name their workers, and a local run of
    the same study afterwards asks the same trials and finds every row (nothing rendered again)."""
    from cloudbench import plugins
    from cloudbench.method import Param, Search
    from cloudbench.search import Study, run_studies

    # the knobs are the client's (it asks the trials); narrowed so the workers' renders are cheap
    monkeypatch.setattr(plugins.get_method("svs"), "knobs", classmethod(lambda cls: (
        Param("slices", int, 200, "", lo=1, hi=16384, search=Search(8, 32, log=True)),)))
    studies = [Study("homogeneous_box", "svs", SMALL, trials=2, batch=2)]  # one round: two cells
    on_dask = run_studies(studies, tmp_path / "t", executor=_dask(cluster), warmup=0, frames=1, progress=False)
    assert set(on_dask["worker"]) <= set(cluster.scheduler_info["workers"]) and len(on_dask) == 2
    again = run_studies(studies, tmp_path / "t", warmup=0, frames=1, progress=False)
    assert set(again["timing_start"]) == set(on_dask["timing_start"])
    cols = ["trial", "params", "state", "rel_l2"]
    pd.testing.assert_frame_equal(again.attrs["trials"][cols], on_dask.attrs["trials"][cols])
