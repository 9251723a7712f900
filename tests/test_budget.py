"""What the harness leaves out and does once (issue 19): the occupied box, the grid-bounded shadow buffer, one
compiled program per variant per session, the counting frame only where asked and once per draw sequence,
strict uniform names, and a table appended to through its journal."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cloudbench import runner
from cloudbench.method import render
from cloudbench.metrics import rel_l2
from cloudbench.plugins import get_method
from cloudbench.runner import Cell, ResultTable, run_cells
from cloudbench.scene import load_scene

from .conftest import make_scene, trilinear_numpy

SMALL = ("camera.resolution=[24,24]",)


def _single_voxel(n=(16, 16, 8), at=(8, 8, 4)):
    density = np.zeros(n, np.float32)
    density[at] = 1.0
    return make_scene(density, box_min=(-1, -1, -0.5), box_max=(1, 1, 0.5), extinction=30.0, resolution=(24, 24),
                      position=(0.3, -3.0, 1.0))


# ---------------------------------------------------------------------------- occupied box


def test_occupied_box_holds_all_the_filtered_density_and_no_more():
    """The filter's support: the non-zero voxels' centres widened by one and a half cells; the numpy filter is
    zero just outside it and non-zero just inside."""
    scene = _single_voxel()
    lo, hi = scene.occupied_box
    h = scene.voxel_size
    centre = scene.box_min + (np.array([8, 8, 4]) + 0.5) * h
    assert np.allclose(lo, centre - 1.0 * h) and np.allclose(hi, centre + 1.0 * h)
    # sample a fine lattice over the box: all the density lies inside the occupied box
    axes = [np.linspace(scene.box_min[i], scene.box_max[i], 97) for i in range(3)]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    rho = trilinear_numpy(scene.density, scene.box_min, scene.box_max, pts)
    inside = np.all((pts > lo - 1e-9) & (pts < hi + 1e-9), axis=-1)
    assert rho[~inside].max() == 0.0 and rho[inside].max() > 0.5


def test_occupied_box_of_edge_and_empty_grids():
    full = make_scene(np.ones((4, 4, 4), np.float32))
    assert np.allclose(full.occupied_box[0], full.box_min) and np.allclose(full.occupied_box[1], full.box_max)
    assert make_scene(np.zeros((4, 4, 4), np.float32)).occupied_box is None


@pytest.mark.parametrize("method", ["svs", "behrens_ratering"])
def test_an_empty_volume_costs_a_clear(method):
    """Before, the empty 4^3 grid at 800 slices drew 455 million fragments a frame (issue 19)."""
    scene = make_scene(np.zeros((4, 4, 4), np.float32), resolution=(16, 16))
    r = render(get_method(method), scene, {"slices": 800}, warmup=0, frames=1)
    assert r.stats["draw_calls"] == 0 and r.stats["fragments"] == 0
    assert np.all(r.radiance == 0.0) and np.all(r.transmittance == 1.0)


def test_slices_over_the_occupied_box_are_finer_where_the_medium_is():
    """A single voxel in a wide box: 32 slices over the whole box put about three through the voxel; over the
    occupied box all 32, so the error against the quadrature falls by far more than half."""
    from cloudbench.methods.slice_method import GLSliceMethod
    from cloudbench.refcache import reference_for

    scene = _single_voxel()
    ref = reference_for(scene)
    occupied = render(get_method("svs"), scene, {"slices": 32}, warmup=0, frames=1)
    whole = GLSliceMethod.slice_box
    try:
        GLSliceMethod.slice_box = lambda self: (self.scene.box_min, self.scene.box_max)
        old = render(get_method("svs"), scene, {"slices": 32}, warmup=0, frames=1)
    finally:
        GLSliceMethod.slice_box = whole
    e_new, e_old = rel_l2(occupied.radiance, ref.radiance), rel_l2(old.radiance, ref.radiance)
    assert e_new < 0.25 * e_old, (e_new, e_old)


# ---------------------------------------------------------------------------- shadow buffer


def _shadow_res(scene, slices):
    cls = get_method("svs")
    return cls(scene, slices=slices).shadow_resolution()


def test_auto_shadow_buffer_is_bounded_by_the_grid_where_the_medium_fades_inside_the_box():
    """800 slices asked 2048^2 texels of every grid; a 16x16x8 grid's single voxel is resolved by far fewer.
    cumulus's 128x128x64 grid does not bind (measured: 1024 lost second order at 800 slices), and a medium
    that reaches the box faces keeps the slice rule (its edge is a jump)."""
    assert _shadow_res(_single_voxel(), 800) <= 256
    assert _shadow_res(load_scene("cumulus", list(SMALL)), 800) == 2048
    assert _shadow_res(make_scene(np.ones((4, 4, 4), np.float32)), 800) == 2048
    assert _shadow_res(load_scene("cumulus", list(SMALL)), 200) == 512


def test_a_medium_on_one_face_keeps_the_slice_rule_whatever_the_rounding():
    """box_min + 1.0 * (box_max - box_min) rounds below box_max for about a quarter of decimal boxes: a medium
    touching only the +x face (found in review: 128 texels at 800 slices) must still count as reaching it."""
    density = np.zeros((8, 8, 8), np.float32)
    density[2:, 2:6, 2:6] = 1.0
    scene = make_scene(density, box_min=(-2.0, -0.5, -0.5), box_max=(0.05, 0.5, 0.5))
    assert scene.occupied_box[1][0] == scene.box_max[0]
    assert _shadow_res(scene, 800) == 2048


# ---------------------------------------------------------------------------- programs and uniforms


def test_one_compiled_program_per_variant_per_session_and_no_state_carried_over():
    """Two renders of different scenes in one session share their programs; each image equals the image of a
    render outside the session (which compiles its own), so no uniform leaks from one render to the next."""
    from cloudbench.methods import gl

    lit = _single_voxel()
    unlit = load_scene("homogeneous_box", [*SMALL, "sun.irradiance=0.0"])
    alone = [render(get_method("svs"), s, {"slices": 16}, warmup=0, frames=1) for s in (lit, unlit)]
    with gl.sharing():
        shared = [render(get_method("svs"), s, {"slices": 16}, warmup=0, frames=1) for s in (lit, unlit, lit)]
        programs = len(gl.session_cache("programs"))
    assert programs == 2  # eye and light, compiled once for all three renders
    for a, b in zip(alone, shared):
        assert np.array_equal(a.radiance, b.radiance) and np.array_equal(a.transmittance, b.transmittance)
    assert np.array_equal(shared[0].radiance, shared[2].radiance)


def test_a_misspelt_uniform_is_an_error():
    from cloudbench.methods import gl

    ctx = gl.create_context()
    try:
        prog = gl.program(ctx, "slice.vert", "light.frag", {"INTEGRATION": 2})
        with pytest.raises(ValueError, match="u_light_intervall"):
            gl.set_uniforms(prog, u_light_intervall=0.1)
        gl.set_uniforms(prog, u_light_interval=0.1)  # declared: set
        gl.broadcast_uniforms(prog, u_eye=np.zeros(3))  # another shader's: a broadcast may name it
        with pytest.raises(ValueError, match="u_eyes"):
            gl.broadcast_uniforms(prog, u_eyes=np.zeros(3))
        prog.release()
    finally:
        ctx.release()


# ---------------------------------------------------------------------------- counting frame


def test_counting_frame_only_where_asked_and_once_per_draw_sequence(tmp_path, monkeypatch):
    frames = []
    original = get_method("svs").draw_frame

    def counted_draw(self):
        frames.append(self.variant)
        return original(self)

    monkeypatch.setattr(get_method("svs"), "draw_frame", counted_draw)
    cells = [Cell.make("homogeneous_box", "svs", {"slices": 8}, SMALL, repetition=k) for k in range(3)]
    plain = run_cells(cells, tmp_path / "plain", warmup=0, frames=1, progress=False, count=False)
    assert "count" not in frames and plain["texture_fetches"].isna().all()
    frames.clear()
    counted = run_cells(cells, tmp_path / "counted", warmup=0, frames=1, progress=False, count=True)
    assert frames.count("count") == 1  # three repetitions of one draw sequence: one counting frame
    assert counted["texture_fetches"].notna().all() and counted["texture_fetches"].nunique() == 1


# ---------------------------------------------------------------------------- table


def test_cells_labelled_apart_are_rows_apart():
    scene = load_scene("homogeneous_box", list(SMALL))
    a = Cell.make("homogeneous_box", "svs", {"slices": 8}, SMALL, labels={"case": "a"})
    b = Cell.make("homogeneous_box", "svs", {"slices": 8}, SMALL, labels={"case": "b"})
    assert a.key(scene.content_hash()) != b.key(scene.content_hash())


def test_rows_go_to_the_journal_and_survive_a_killed_run(tmp_path):
    """A run killed after two rows (no `write`) keeps both; the line it was writing is dropped, not misread."""
    table = ResultTable(tmp_path)
    table.append({"cell_key": "a", "rel_l2": 0.1, "status": "ok", "frames": np.int64(2)})
    table.append({"cell_key": "b", "rel_l2": float("nan"), "status": "ok", "frames": 1})
    assert not table.parquet.exists()  # appended, not rewritten
    with open(table.journal, "a") as f:
        f.write('{"cell_key": "c", "rel')
    again = ResultTable(tmp_path)
    assert again.keys() == {"a", "b"} and np.isnan(again.frame["rel_l2"].iloc[1])
    again.write()
    assert not again.journal.exists() and ResultTable(tmp_path).keys() == {"a", "b"}
    assert json.loads(json.dumps(runner._json_value(np.float32(0.5)))) == 0.5


def test_a_torn_line_is_cut_so_later_rows_are_kept(tmp_path):
    """A run killed mid-line, resumed and killed again: the second run's synced rows survive (before, they were
    appended onto the torn line and lost with it)."""
    table = ResultTable(tmp_path)
    table.append({"cell_key": "a", "status": "ok"})
    with open(table.journal, "a") as f:
        f.write('{"cell_key": "b", "st')
    resumed = ResultTable(tmp_path)
    resumed.append({"cell_key": "b", "status": "ok"})
    resumed.append({"cell_key": "c", "status": "ok"})
    assert ResultTable(tmp_path).keys() == {"a", "b", "c"}


def test_a_run_killed_inside_write_duplicates_no_row(tmp_path):
    """Killed after the Parquet was published but before the journal went: the rows are not counted twice."""
    table = ResultTable(tmp_path)
    for key in ("x", "y"):
        table.append({"cell_key": key, "status": "ok"})
    journal = table.journal.read_bytes()
    table.write()
    table.journal.write_bytes(journal)  # as if the kill came before the journal was removed
    again = ResultTable(tmp_path)
    assert list(again.frame["cell_key"]) == ["x", "y"]


def test_an_interrupted_run_keeps_its_rows_in_the_table(tmp_path, monkeypatch):
    """A cell that fails stops the run; the rows before it are in table.parquet, and a rerun resumes."""
    cells = [Cell.make("homogeneous_box", "svs", {"slices": n}, SMALL) for n in (4, 8)]
    original = runner.evaluate

    def fail_second(cell, *args, **kw):
        if dict(cell.params)["slices"] == 8:
            raise RuntimeError("planted")
        return original(cell, *args, **kw)

    monkeypatch.setattr(runner, "evaluate", fail_second)
    with pytest.raises(RuntimeError, match="planted"):
        run_cells(cells, tmp_path, warmup=0, frames=1, progress=False)
    import pandas as pd

    assert len(pd.read_parquet(tmp_path / "table.parquet")) == 1
    monkeypatch.setattr(runner, "evaluate", original)
    assert len(run_cells(cells, tmp_path, warmup=0, frames=1, progress=False)) == 2
