"""Sequences through the measuring protocol (cloudbench.method.render_sequence, docs/design.md §16): each frame's
scene reaches the method through `update`, which keeps what the change leaves valid and rebuilds the rest. The
expectation is the static render: every frame of a sequence must be the image a fresh render of that frame's
scene gives, bit for bit (the same GL work on the same inputs), whatever stayed from the frame before."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from cloudbench.errors import Refused
from cloudbench.method import render, render_sequence
from cloudbench.methods import gl, gl_method
from cloudbench.plugins import get_method
from cloudbench.scene import load_sequence
from cloudbench.scene.model import changes

CUMULUS = (Path(__file__).resolve().parents[1] / "scenes" / "cumulus.toml").read_text()
SMALL = CUMULUS.replace("resolution = [128, 128, 64]", "resolution = [32, 32, 16]").replace(
    "resolution = [512, 512]", "resolution = [24, 24]")


def _sequence(tmp_path: Path, keys0: str, keys1: str, frames: int = 3, name: str = "moving"):
    path = tmp_path / f"{name}.toml"
    path.write_text(f"{SMALL}\n[animation]\nframes = {frames}\n[[animation.key]]\nframe = 0\n{keys0}\n"
                    f"[[animation.key]]\nframe = {frames - 1}\n{keys1}\n")
    seq = load_sequence(path)
    return [seq.scene(i) for i in range(seq.frames)]


MOVING = ("camera.position = [0.3, -4.0, 0.45]\nsun.direction = [0.4, -0.3, 0.87]\nvolume.time = 0.0",
          "camera.position = [2.5, -3.0, 0.6]\nsun.direction = [-0.4, 0.3, 0.87]\nvolume.time = 0.3")
ORBIT = ("camera.position = [0.3, -4.0, 0.45]", "camera.position = [2.5, -3.0, 0.6]")

# every GL method, and each cache a frame can keep or rebuild: BR's shadow volume, the ray marcher's light volume,
# the diffusion solve (cold in every frame: a warm start, from the frame before's fluence, is another solve to the same
# tolerance, not the fresh render's bits: tests/test_multigrid_gl.py), the spread buffer's plan (svs with spreading
# octaves)
CONFIGS = [
    ("svs", {"slices": 32}),
    ("half_angle", {"slices": 32}),
    ("behrens_ratering", {"slices": 32, "light_slices": 32, "shadow_resolution": 64}),
    ("behrens_ratering", {"slices": 32, "light_slices": 32, "shadow_resolution": 64, "cache_shadow_volume": True}),
    ("raymarch", {"steps": 32}),
    ("raymarch", {"steps": 32, "shadow": "volume", "cache_shadow_volume": True}),
    ("raymarch", {"steps": 32, "skip": "occupancy", "skip_cell": 4}),
    ("raymarch", {"steps": 32, "shadow": "volume", "cache_shadow_volume": True, "skip": "occupancy", "skip_cell": 4}),
    ("svs", {"slices": 32, "scattering": "diffusion", "diffusion_cell": 4, "diffusion_warm_start": False}),
    ("svs", {"slices": 32, "scattering": "octaves", "octave_spread": 2.0}),
]


def _fresh(name, scenes, params):
    return [render(get_method(name), s, params, warmup=0, frames=1) for s in scenes]


def _assert_frames_equal(sequence, fresh):
    for i, (a, b) in enumerate(zip(sequence, fresh)):
        assert np.array_equal(a.radiance, b.radiance), f"frame {i}: radiance differs from a fresh render by " \
            f"{np.abs(a.radiance - b.radiance).max():.3g}"
        assert np.array_equal(a.transmittance, b.transmittance), f"frame {i}: transmittance differs"


@pytest.mark.parametrize("name,params", CONFIGS, ids=[f"{n}-{'-'.join(map(str, p.values()))}" for n, p in CONFIGS])
def test_every_frame_of_a_moving_sequence_is_its_fresh_render(tmp_path, name, params):
    """Camera, sun and the cumulus's time all move: every cache is rebuilt, and nothing the first frame's set-up
    derived from its scene (light frame, slice plans, uniforms, visible directions) survives stale."""
    scenes = _sequence(tmp_path, *MOVING)
    assert all(changes(a, b) == {"camera", "sun", "volume"} for a, b in zip(scenes, scenes[1:]))
    with gl.sharing():
        sequence = render_sequence(get_method(name), scenes, params, warmup=0, frames=1)
        _assert_frames_equal(sequence, _fresh(name, scenes, params))
    assert [r.timings["update_ms"] for r in sequence][0] == 0.0
    for r in sequence[1:]:
        assert r.timings["update_ms"] > 0
        assert r.stats["changed"] == "camera,sun,volume" and r.timings["upload_ms"] > 0
    if params.get("cache_shadow_volume"):  # the sun moved in every frame: a cached volume is rebuilt in each,
        # in its update (its time inside update_ms)
        assert all(r.stats["shadow_volume_builds"] == 1 and r.timings["shadow_volume_ms"] > 0 for r in sequence)
        assert all(r.timings["update_ms"] >= r.timings["shadow_volume_ms"] for r in sequence[1:])
    if params.get("scattering") == "diffusion":
        assert all(r.timings["diffusion_ms"] > 0 for r in sequence)


@pytest.mark.parametrize("name,params", [c for c in CONFIGS if "cache_shadow_volume" in c[1] or "scattering" in c[1]])
def test_a_camera_move_keeps_the_caches_and_still_renders_each_frame_fresh(tmp_path, name, params):
    scenes = _sequence(tmp_path, *ORBIT)
    with gl.sharing():
        sequence = render_sequence(get_method(name), scenes, params, warmup=0, frames=1)
        _assert_frames_equal(sequence, _fresh(name, scenes, params))
    for r in sequence[1:]:
        assert r.stats["changed"] == "camera" and r.timings["upload_ms"] is None
        assert r.timings.get("shadow_volume_ms") is None and r.timings["diffusion_ms"] is None  # nothing rebuilt
        assert r.stats.get("shadow_volume_builds", 0) == 0
        assert "occupancy" not in r.stats["passes"]  # the occupancy grid depends on the density alone
        assert r.stats.get("occupancy_ms") is None  # and a kept grid reports no build
    if params.get("skip") == "occupancy":
        assert "occupancy" in sequence[0].stats["passes"] and sequence[0].stats["occupancy_ms"] > 0


def test_an_occupancy_grid_kept_when_the_density_changed_is_caught_stale(tmp_path, monkeypatch):
    """The plant: the ray marcher's occupancy grid declared as depending on nothing is kept when the cloud
    evolves, its empty cells now where cloud is, and the frame after differs from its fresh render."""
    params = {"steps": 32, "skip": "occupancy", "skip_cell": 1}  # cells of one voxel: any change of support shows
    monkeypatch.setattr(get_method("raymarch"), "caches", {**get_method("raymarch").caches, "occupancy": ()})
    camera = "camera.position = [0.3, -4.0, 0.45]\n"
    scenes = _sequence(tmp_path, camera + "volume.time = 0.0", camera + "volume.time = 0.6")
    with gl.sharing():
        sequence = render_sequence(get_method("raymarch"), scenes, params, warmup=0, frames=1)
        fresh = _fresh("raymarch", scenes, params)
    assert np.array_equal(sequence[0].radiance, fresh[0].radiance)
    assert "occupancy" not in sequence[-1].stats["passes"]
    assert np.abs(sequence[-1].radiance - fresh[-1].radiance).max() > 1e-4


def test_a_cache_that_declares_no_dependency_is_caught_stale(tmp_path, monkeypatch):
    """The plant: BR's shadow volume declared as depending on nothing is kept when the sun moves, and the frame
    after differs from its fresh render; the equality above is what catches a wrong declaration."""
    name, params = CONFIGS[3]
    monkeypatch.setattr(get_method(name), "caches", {**gl_method.GLMethod.caches, "shadow_volume": ()})
    scenes = _sequence(tmp_path, *MOVING)
    with gl.sharing():
        sequence = render_sequence(get_method(name), scenes, params, warmup=0, frames=1)
        fresh = _fresh(name, scenes, params)
    assert np.array_equal(sequence[0].radiance, fresh[0].radiance)
    assert np.abs(sequence[1].radiance - fresh[1].radiance).max() > 1e-3
    assert sequence[1].stats["shadow_volume_builds"] == 0


def test_an_unchanged_frame_costs_no_update_and_a_density_upload_reuses_its_texture(tmp_path):
    scenes = _sequence(tmp_path, "volume.time = 0.0", "volume.time = 0.2")
    with gl.sharing():
        method = get_method("svs")(scenes[0], slices=16)
        method.setup()
        method.update(scenes[0])
        assert method.changed == frozenset() and method.upload_ms is None
        method.update(scenes[1])
        texture = method.volume
        assert method.changed == {"volume"} and not method.volume_shared
        method.update(scenes[2])  # same resolution: written into the same texture, not a new one each frame
        assert method.volume is texture
        method.close()


def test_a_frame_the_method_refuses_refuses_the_sequence_naming_the_frame(tmp_path):
    scenes = _sequence(tmp_path, *ORBIT)
    budget = {"slices": 32, "light_slices": 32, "memory_budget_mb": 1.0}
    with pytest.raises(Refused, match=r"exceed memory_budget_mb = 1 \(at frame 0\)"):
        render_sequence(get_method("behrens_ratering"), scenes, budget, warmup=0, frames=1)


def test_the_default_update_sets_up_anew(tmp_path):
    """A method with no update of its own (the quadrature reference, Mitsuba) pays a whole set-up per frame, and
    renders each frame as a fresh render does."""
    scenes = _sequence(tmp_path, *MOVING)
    params = {"step": 0.02, "error_estimate": False}
    sequence = render_sequence(get_method("reference"), scenes, params, warmup=0, frames=1)
    _assert_frames_equal(sequence, _fresh("reference", scenes, params))
    assert all(r.timings["setup_ms"] == 0.0 for r in sequence[1:])


# ---------------------------------------------------------------------------- the runner: rows per frame


def _cells(path: Path, methods=("svs",)):
    from cloudbench.runner import Cell

    return [Cell.make(str(path), m, {get_method(m).samples_param: 32}) for m in methods]


def test_the_runner_writes_a_row_per_frame_with_the_temporal_metrics(tmp_path):
    from cloudbench.metrics import rel_l2, temporal_errors
    from cloudbench.refcache import reference_for
    from cloudbench.runner import run_cells

    scenes = _sequence(tmp_path, *MOVING, frames=4)
    table = run_cells(_cells(tmp_path / "moving.toml"), tmp_path / "out", warmup=0, frames=1, progress=False,
                      image_dir=tmp_path / "out" / "renders", count=False)
    assert list(table["frame"]) == [0, 1, 2, 3] and set(table["sequence_frames"]) == {4}
    assert table["cell_key"].nunique() == 1
    key = table["cell_key"][0]
    images = [np.load(tmp_path / "out" / "renders" / key / f"frame_{i:04d}" / "radiance.npy") for i in range(4)]
    refs = [reference_for(s).radiance for s in scenes]
    expected = temporal_errors(images, refs)
    assert np.allclose(table["rel_l2"], [rel_l2(i, r) for i, r in zip(images, refs)], rtol=1e-6)
    assert np.isnan(table["frame_jump"][0]) and np.allclose(table["frame_jump"][1:], expected["frame_jump"][1:])
    assert np.allclose(table["temporal_error"], expected["temporal_error"]) and expected["temporal_error"] > 0
    assert set(table["largest_jump_frame"]) == {expected["largest_jump_frame"]}
    assert table["update_ms"][0] == 0.0 and (table["update_ms"][1:] > 0).all()
    assert np.allclose(table["frame_cost_ms"], table["update_ms"] + table["frame_ms"])  # one timed frame each


def test_a_sequence_cut_short_by_a_killed_run_is_rendered_again_whole(tmp_path):
    import json

    from cloudbench.runner import ResultTable, run_cells

    _sequence(tmp_path, *ORBIT)
    cells = _cells(tmp_path / "moving.toml")
    out = tmp_path / "out"
    run_cells(cells, out, warmup=0, frames=1, progress=False, count=False)
    rows = [json.loads(line) for line in ResultTable(out).frame.to_json(orient="records", lines=True).splitlines()]
    (out / "table.parquet").unlink()
    (out / "table.csv").unlink()
    (out / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows[:2]))  # frames 0 and 1 of 3
    assert ResultTable(out).done_keys() == set()
    table = run_cells(cells, out, warmup=0, frames=1, progress=False, count=False)
    assert list(table["frame"]) == [0, 1, 2]


def test_a_frame_rendered_twice_by_a_resumed_run_is_one_row(tmp_path):
    """A partial sequence's rows stay in the journal; the rerun appends the whole sequence and is killed before
    it writes the table: the next load has frames 0 and 1 twice. The cell is done, once, with the later rows."""
    import json

    from cloudbench.runner import ResultTable, run_cells

    _sequence(tmp_path, *ORBIT)
    out = tmp_path / "out"
    table = run_cells(_cells(tmp_path / "moving.toml"), out, warmup=0, frames=1, progress=False, count=False)
    rows = [json.loads(line) for line in table.to_json(orient="records", lines=True).splitlines()]
    for name in ("table.parquet", "table.csv"):
        (out / name).unlink()
    stale = [{**r, "frame_ms": -1.0} for r in rows[:2]]
    (out / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in stale + rows))
    reloaded = ResultTable(out)
    assert reloaded.done_keys() == {rows[0]["cell_key"]}
    assert list(reloaded.frame["frame"]) == [0, 1, 2] and (reloaded.frame["frame_ms"] > 0).all()


def test_a_static_scene_is_one_row_at_frame_0_and_dask_declines_sequences(tmp_path):
    from cloudbench.errors import ParameterError
    from cloudbench.executor import Executor, run_cells
    from cloudbench.runner import Cell

    static = run_cells([Cell.make("cumulus", "svs", {"slices": 16}, ("camera.resolution=[16,16]",
                                                                     "volume.resolution=[32,32,16]"))],
                       tmp_path / "static", warmup=0, frames=1, progress=False, count=False)
    assert list(static["frame"]) == [0] and list(static["sequence_frames"]) == [1]
    _sequence(tmp_path, *ORBIT)
    with pytest.raises(ParameterError, match="animated scene; sequences run on the local executor"):
        run_cells(_cells(tmp_path / "moving.toml"), tmp_path / "dask", executor=Executor("dask", workers=1),
                  progress=False)


# ---------------------------------------------------------------------------- evolving clouds through every method

EVOLVING = ("volume.time = 0.0", "volume.time = 0.7")


def _through_every_gl_method(scenes):
    """Every real-time GL method renders every frame: finite, non-negative, each frame's density uploaded, and the
    frames differ (the cloud moved); returns the sequences."""
    from cloudbench.plugins import method_names

    out = {}
    with gl.sharing():
        for name in method_names(builtin=True):
            cls = get_method(name)
            if cls.kind not in ("slice", "march"):
                continue
            params = {cls.samples_param: 32, **({"shadow_resolution": 64} if name == "behrens_ratering" else {})}
            frames = render_sequence(cls, scenes, params, warmup=0, frames=1)
            assert all(np.isfinite(r.radiance).all() and (r.radiance >= 0).all() for r in frames), name
            assert all(r.timings["upload_ms"] > 0 for r in frames[1:]), name
            assert all(not np.array_equal(a.radiance, b.radiance) for a, b in zip(frames, frames[1:])), name
            out[name] = frames
    assert {"svs", "half_angle", "behrens_ratering", "raymarch"} <= set(out)
    return out


def test_an_evolving_cumulus_of_8_frames_renders_through_every_gl_method(tmp_path):
    scenes = _sequence(tmp_path, *EVOLVING, frames=8)
    assert all(changes(a, b) == {"volume"} for a, b in zip(scenes, scenes[1:]))
    _through_every_gl_method(scenes)


def test_an_openvdb_sequence_of_8_frames_renders_through_every_gl_method(tmp_path):
    """The evolving cumulus written as cloud_0000.vdb .. cloud_0007.vdb (as Houdini and EmberGen export a
    sequence), read back by OpenVDB frame by frame: the same grids, and every GL method renders them."""
    from cloudbench.scene import vdb

    evolving = _sequence(tmp_path, *EVOLVING, frames=8, name="evolving")
    for i, scene in enumerate(evolving):
        vdb.write_vdb(tmp_path / f"cloud_{i:04d}.vdb", scene.density, scene.box_min, scene.box_max)
    volume = SMALL[SMALL.index("[volume]"):SMALL.index("[medium]")]
    files = SMALL.replace(volume, '[volume]\nfile = "cloud_{frame:04d}.vdb"\nbox_min = [-1.0, -1.0, -0.5]\n'
                                  'box_max = [1.0, 1.0, 0.5]\n\n')
    path = tmp_path / "files.toml"
    path.write_text(files + "\n[animation]\nframes = 8\n")
    seq = load_sequence(path)
    scenes = [seq.scene(i) for i in range(seq.frames)]
    for a, b in zip(scenes, evolving):  # the grid as written (float32 through OpenVDB), on the same box
        assert np.allclose(a.density, b.density, atol=1e-6) and np.allclose(a.box_min, b.box_min)
    _through_every_gl_method(scenes)


# ---------------------------------------------------------------------------- the animation experiment


def test_the_animation_sequences_cross_the_switch_sweep_the_sun_and_evolve_the_cloud():
    from cloudbench.experiments import animation

    seqs = {name: load_sequence("cumulus", ["volume.resolution=[16,16,8]", "camera.resolution=[8,8]", *over])
            for name, over in animation.sequences(True).items()}
    orbit = [seqs["orbit"].scene(i) for i in range(seqs["orbit"].frames)]
    v_dot_l = [float(s.camera.view_vector @ s.sun.direction) for s in orbit]
    assert v_dot_l[0] > 0 > v_dot_l[-1] and sum(a > 0 >= b for a, b in zip(v_dot_l, v_dot_l[1:])) == 1
    assert all(changes(a, b) == {"camera"} for a, b in zip(orbit, orbit[1:]))
    sweep = [seqs["sun_sweep"].scene(i) for i in range(seqs["sun_sweep"].frames)]
    elevation = [float(np.degrees(np.arcsin(s.sun.direction[2]))) for s in sweep]
    assert elevation[0] < 10 and elevation[-1] > 70 and np.all(np.diff(elevation) > 0)
    evolving = seqs["evolving"]
    assert all(changes(evolving.scene(i), evolving.scene(i + 1)) == {"volume"} for i in range(evolving.frames - 1))
    # the jump cut: the camera still, one jump into the cut's frame, still again; the far side seen after it
    cut = [seqs["cut"].scene(i) for i in range(seqs["cut"].frames)]
    moves = [i + 1 for i, (a, b) in enumerate(zip(cut, cut[1:])) if changes(a, b)]
    assert moves == [animation.cut_frame(True)] and changes(cut[0], cut[-1]) == {"camera"}
    assert float(cut[0].camera.forward @ cut[-1].camera.forward) < 0  # a view from the other side


def test_the_ghosting_table_is_the_mean_error_of_the_frames_from_the_cut_on():
    """`ghosting` on rows written here: frames 0-2 before the cut (quick: frame 3), 3-5 after, errors chosen so
    each column is a different mean."""
    from cloudbench.experiments import animation

    rows = [{"sequence": "cut", "variant": "m (amortised)", "method": "m", "frame": f, "rel_l2": e}
            for f, e in enumerate([0.01, 0.02, 0.03, 0.5, 0.3, 0.1])]
    rows += [{"sequence": "cut", "variant": "m", "method": "m", "frame": f, "rel_l2": 0.01} for f in range(6)]
    rows.append({"sequence": "orbit", "variant": "m", "method": "m", "frame": 3, "rel_l2": 9.0})  # not read
    table = animation.ghosting(pd.DataFrame(rows), quick=True).set_index("variant")
    g = table.loc["m (amortised)"]
    assert animation.cut_frame(True) == 3 and animation.GHOST_FRAMES == 4
    assert (g["before_cut_rel_l2"], g["cut_frame_rel_l2"], g["ghost_frames"]) == (pytest.approx(0.02), 0.5, 3)
    assert g["ghost_rel_l2"] == pytest.approx(0.3) and g["ghost_over_plain"] == pytest.approx(0.29)
    assert table.loc["m", "ghost_over_plain"] == 0.0


def test_the_amortisation_table_takes_median_costs_and_mean_errors_after_the_first_frame():
    """`amortisation` on rows written here: frame 0 (a full render for every variant) is left out, costs are
    medians (one slow frame does not move them), errors means, each over the frames after the first."""
    from cloudbench.experiments import animation

    full, quarter = animation.AMORTISED[0], animation.AMORTISED[1]
    rows = [{"sequence": "orbit", "variant": full, "frame": f, "frame_cost_ms": c, "rel_l2": 0.01,
             "temporal_error": 0.002} for f, c in enumerate([500.0, 40.0, 40.0, 40.0])]
    rows += [{"sequence": "orbit", "variant": quarter, "frame": f, "frame_cost_ms": c, "rel_l2": e,
              "temporal_error": 0.2} for f, c, e in zip(range(4), [500.0, 10.0, 400.0, 10.0], [0.01, 0.1, 0.2, 0.3])]
    rows.append({"sequence": "evolving", "variant": quarter, "frame": 1, "frame_cost_ms": 1.0, "rel_l2": 1.0,
                 "temporal_error": 1.0})  # no full marcher on this sequence: no row
    table = animation.amortisation(pd.DataFrame(rows))
    assert list(table["sequence"]) == ["orbit"] and list(table["variant"]) == [quarter]
    r = table.iloc[0]
    assert r["cost_ratio"] == pytest.approx(10.0 / 40.0) and r["mean_rel_l2"] == pytest.approx(0.2)
    assert (r["full_mean_rel_l2"], r["temporal_error"], r["full_temporal_error"]) == (0.01, 0.2, 0.002)


def test_the_diffusion_table_pairs_each_warm_series_with_its_cold_twin_after_the_first_frame(tmp_path):
    """`diffusion_table` on rows and renders written here: frame 0 (cold in both) is left out of the means; the
    images' difference and temporal error take the cold frames as the reference; the single-scattering tables
    (`realtime`) leave the diffusion rows out."""
    from cloudbench.experiments import animation

    rng = np.random.default_rng(0)
    cold_images = [rng.uniform(0.5, 1.0, (4, 4, 3)) for _ in range(3)]
    warm_images = [cold_images[0], cold_images[1] * 1.01, cold_images[2]]  # frame 1 1% brighter
    rows = []
    for warm, images, ms, work in ((True, warm_images, [900.0, 30.0, 50.0], [140.0, 60.0, 80.0]),
                                   (False, cold_images, [900.0, 100.0, 100.0], [140.0, 140.0, 140.0])):
        key = f"cell-{warm}"
        for f in range(3):
            folder = tmp_path / "renders" / key / f"frame_{f:04d}"
            folder.mkdir(parents=True)
            np.save(folder / "radiance.npy", images[f])
            rows.append({"sequence": "sun_sweep", "method": "svs", "variant": "svs + diffusion", "frame": f,
                         "cell_key": key, "param_scattering": "diffusion", "param_diffusion_warm_start": warm,
                         "diffusion_warm": warm and f > 0, "diffusion_converged": True, "diffusion_ms": ms[f],
                         "diffusion_sweep_equivalents": work[f], "update_ms": ms[f] + 5.0, "rel_l2": 0.5,
                         "stat_diffusion_levels_carried": warm and f == 2})
    rows.append({"sequence": "sun_sweep", "method": "svs", "variant": "svs", "frame": 0, "param_scattering": "single",
                 "rel_l2": 0.01})
    t = pd.DataFrame(rows)
    assert list(animation.realtime(t)["variant"]) == ["svs"]
    (r,) = animation.diffusion_table(t, tmp_path)
    assert (r["frames"], r["warm frames"], r["levels carried"]) == (3, 2, 1)
    assert r["ms, warm / cold"] == pytest.approx(40.0 / 100.0) and r["work, warm / cold"] == pytest.approx(0.5)
    assert r["warm update_ms"] == pytest.approx(45.0) and r["cold update_ms"] == pytest.approx(105.0)
    assert r["largest rel-L2, warm vs cold"] == pytest.approx(0.01)
    assert r["temporal error, warm vs cold"] > 0.005  # frame 1's step up and frame 2's back, against none


def test_the_popping_gates_orbit_switches_case_at_the_frame_it_gates():
    """The `*-switch-popping` gates (experiments/thresholds.toml) are the experiment's orbit 0.05 degrees a frame
    around v . l = 0 (`animation.switch_orbit`), and v . l changes sign once, into the frame their `at_frame`
    names: a gate of the switch's pop on frames that do not cross it, or cross it elsewhere, gates something else."""
    from cloudbench.check import load_thresholds
    from cloudbench.experiments import animation

    gates = [c for c in load_thresholds() if c["metric"] == "largest_jump"]
    assert {c["name"] for c in gates} == {"svs-switch-popping", "half-angle-switch-popping"}
    for case in gates:
        assert [o for o in case["overrides"] if o.startswith("animation.")] == animation.switch_orbit(), case["name"]
        seq = load_sequence(case["scene"], case["overrides"])
        v_dot_l = [float(seq.scene(i).camera.view_vector @ seq.scene(i).sun.direction) for i in range(seq.frames)]
        crossings = [i for i in range(1, seq.frames) if (v_dot_l[i - 1] > 0) != (v_dot_l[i] > 0)]
        assert crossings == [case["at_frame"]], (case["name"], v_dot_l)
        assert max(abs(x) for x in v_dot_l) < 0.01, "a small arc around the switch"


def _mitsuba_rows(sequences, ratio=None, frames=4, **column):
    """Mitsuba's rows on `sequences`, each frame's rel-L2 its noise (no bias), or `ratio[(sequence, frame)]`
    times it; `column` sets one more column (name -> {(sequence, frame): value})."""
    import pandas as pd

    ratio = ratio or {}
    rows = [{"sequence": name, "status": "ok", "method": "mitsuba", "param_spp": 64, "frame": f,
             "sequence_frames": frames, "rel_l2": 0.1 * ratio.get((name, f), 1.0), "stat_noise_rel_l2": 0.1,
             "temporal_error": 0.1, **{k: v.get((name, f)) for k, v in column.items()}}
            for name in sequences for f in range(frames)]
    return pd.DataFrame(rows)


def test_the_animation_verdict_fails_where_mitsuba_and_the_quadrature_disagree_on_a_frame():
    import pandas as pd

    from cloudbench.experiments import animation

    seqs = ["orbit", "sun_sweep"]
    head = "mitsuba on the orbit sequence, against the quadrature that scores every frame: "

    def truth(table):
        return [line for line in animation.verdict(table) if line.startswith("mitsuba")]

    assert truth(_mitsuba_rows(seqs)) == []
    # one frame's ratio, among 24 (so the pooled bias stays under its bound: 0.23 and 0.25 noises)
    assert truth(_mitsuba_rows(seqs, {("orbit", 2): 1.49}, frames=24)) == []
    assert truth(_mitsuba_rows(seqs, {("orbit", 2): 1.6}, frames=24)) == [
        head + "frame 2: 1.60 times its own noise from the quadrature (at most 1.5)"]
    # a bias every frame lets through, pooled: at ratio 1.06 in every frame 0.35 noises, at 1.07 0.38 (the bound
    # 0.36, from the pooled estimate's scatter over seeds: experiments/animation.py)
    assert truth(_mitsuba_rows(seqs, {("orbit", f): 1.06 for f in range(4)})) == []
    assert truth(_mitsuba_rows(seqs, {("orbit", f): 1.07 for f in range(4)})) == [
        head + "a pooled bias of 0.0381 over its frames, 0.38 times its rms noise (at most 0.36)"]
    # an invalid frame (NaN error) or a frame with no noise estimate is a failure, not a frame skipped by max()
    assert truth(_mitsuba_rows(seqs, {("orbit", 1): float("nan")})) == [
        head + "frame 1: no ratio to judge it by (rel_l2 nan, noise 0.1)"]
    assert truth(_mitsuba_rows(seqs).drop(columns="stat_noise_rel_l2"))[0].startswith(
        head + "frame 0: no ratio to judge it by (rel_l2 0.1, noise nan); frame 1:")
    warned = _mitsuba_rows(seqs, stat_noise_warning={("orbit", 3): "heavy tail"})
    assert truth(warned) == [head + "frame 3: its noise estimate is not to be trusted"]
    assert truth(_mitsuba_rows(seqs).query("not (sequence == 'orbit' and frame == 3)")) == [
        head + "3 of its 4 frames rendered (frames 3 missing)"]
    twice = _mitsuba_rows(seqs)
    twice.loc[(twice["sequence"] == "orbit") & (twice["frame"] == 3), "frame"] = 2  # four rows, frame 2 twice
    assert truth(twice) == [head + "3 of its 4 frames rendered (frames 3 missing), 4 rows"]
    infinite = _mitsuba_rows(seqs)
    infinite.loc[(infinite["sequence"] == "orbit") & (infinite["frame"] == 0), "stat_noise_rel_l2"] = float("inf")
    assert truth(infinite) == [head + "frame 0: no ratio to judge it by (rel_l2 0.1, noise inf)"]
    # a sequence whose Mitsuba frames are missing (refused, or not rendered) fails, not passes by omission
    other = pd.DataFrame([{"sequence": "evolving", "status": "ok", "method": "svs", "frame": 0}])
    assert truth(pd.concat([_mitsuba_rows(seqs), other], ignore_index=True)) == [
        "mitsuba: no rendered frames on the evolving sequence to check the quadrature against"]
    refused = _mitsuba_rows(["evolving"]).assign(status="refused")
    assert truth(pd.concat([_mitsuba_rows(seqs), refused], ignore_index=True)) == [
        "mitsuba: no rendered frames on the evolving sequence to check the quadrature against"]
    # the pooled ratio and the bias it implies: rel-L2 sqrt(2) times the noise in every frame is a bias of
    # one noise
    a = animation.mitsuba_agreement(ok_rows_of(_mitsuba_rows(["orbit"], {("orbit", f): 2**0.5 for f in range(4)})))
    assert np.isclose(a[0]["pooled_ratio"], 2**0.5) and np.isclose(a[0]["bias_estimate"], 0.1)
    assert np.isclose(a[0]["bias_in_noises"], 1.0) and not a[0]["agrees"]


def ok_rows_of(table):
    from cloudbench.report import ok_rows

    return ok_rows(table)


@pytest.fixture(scope="module")
def sun_sweep_mitsuba(tmp_path_factory):
    """The animation experiment's Mitsuba cell on the sun sweep (32x32, 64 spp, quick volume), rendered once with
    its frames saved: (the cell, its rows, the folder of its frames). Both tests below score these same frames."""
    from cloudbench.experiments import animation
    from cloudbench.report import ok_rows
    from cloudbench.runner import run_cells

    out = tmp_path_factory.mktemp("sun-sweep-mitsuba")
    cell = next(c for c in animation.cells(True) if c.method == "mitsuba" and dict(c.labels)["sequence"] == "sun_sweep")
    rows = ok_rows(run_cells([cell], out / "run", progress=False, image_dir=out / "renders"))
    (key,) = set(rows["cell_key"])
    return cell, rows.sort_values("frame").reset_index(drop=True), out / "renders" / key


def _frames(folder, n):
    return [np.load(folder / f"frame_{i:04d}" / "radiance.npy") for i in range(n)]


@pytest.mark.mitsuba
@pytest.mark.xdist_group("sun_sweep_mitsuba")  # one worker, one render of the fixture
def test_mitsuba_agrees_with_the_box_filtered_quadrature_on_every_frame_and_not_with_the_pixel_centres(
        sun_sweep_mitsuba):
    """Scored against the pixel-centre quadrature instead (the plant: the GL cells' reference), the box filter's
    16% difference from pixel centres shows: every frame is 1.59 to 1.85 times its noise from it and fails, and the
    pooled bias estimate comes out 0.14 (measured), which is how the check would catch a reference that is not the
    image Mitsuba renders. Against the box filter the pooled ratio was 0.98 (bias estimate 0)."""
    from cloudbench.experiments import animation
    from cloudbench.experiments.common import quadrature
    from cloudbench.metrics import rel_l2
    from cloudbench.refcache import reference_for
    from cloudbench.runner import load_frames

    cell, rows, folder = sun_sweep_mitsuba
    scenes = load_frames(cell.scene, cell.overrides)
    # the planted reference scores the same frames: each frame's image against the pixel-centre quadrature of that
    # frame
    against_centres = [rel_l2(image, reference_for(scene, *quadrature(True)).radiance)
                       for image, scene in zip(_frames(folder, len(scenes)), scenes)]
    planted = rows.assign(rel_l2=against_centres)
    good, bad = animation.mitsuba_agreement(rows), animation.mitsuba_agreement(planted)
    assert [a["frames"] for a in good] == [animation.frames(True)] and good[0]["agrees"], good
    assert good[0]["bias_estimate"] < 0.05, good
    assert not bad[0]["agrees"] and bad[0]["largest_ratio"] > 1.5 and 0.1 < bad[0]["bias_estimate"] < 0.2, bad


@pytest.mark.mitsuba
@pytest.mark.xdist_group("sun_sweep_mitsuba")  # one worker, one render of the fixture
def test_mitsuba_biased_by_five_per_cent_fails_the_pooled_bias_and_no_frame(sun_sweep_mitsuba):
    """The same frames 5% too bright, scored against the frames' own box-filtered references: every frame stays
    within 1.5 times its noise (the per-frame bound lets a bias of 0.11 through), and the pooled bias gate catches
    it (0.50 noises against at most 0.36; largest per-frame ratio 1.30, measured). The noise estimate is relative
    (the image against quarter-spp renders of its own, all 5% too bright), so only rel-L2 moves: these are the
    rows a Mitsuba that rendered 5% too bright would give."""
    from cloudbench.experiments import animation
    from cloudbench.metrics import rel_l2
    from cloudbench.refcache import reference_for
    from cloudbench.runner import load_frames

    cell, rows, folder = sun_sweep_mitsuba
    scenes = load_frames(cell.scene, cell.overrides)
    method, params = cell.reference[0], dict(cell.reference[1])

    def scored(scale):
        return [rel_l2(scale * image, reference_for(scene, method, params).radiance)
                for image, scene in zip(_frames(folder, len(scenes)), scenes)]

    assert np.allclose(scored(1.0), rows["rel_l2"], rtol=1e-5, atol=0)  # the replay scores as the run did
    a = animation.mitsuba_agreement(rows.assign(rel_l2=scored(1.05)))
    assert [x["frames"] for x in a] == [animation.frames(True)], a
    assert not a[0]["agrees"] and a[0]["largest_ratio"] < animation.MITSUBA_AGREEMENT, a
    assert a[0]["problems"].startswith("a pooled bias of ") and ";" not in a[0]["problems"], a


def test_the_animation_verdict_fails_a_cached_variant_that_kept_its_cache_when_the_sun_moved():
    import pandas as pd

    from cloudbench.experiments import animation
    from cloudbench.report import ok_rows

    def rows(builds, methods=("behrens_ratering", "raymarch")):
        out = []
        for method in methods:
            common = {"sequence": "sun_sweep", "status": "ok", "method": method, "frame_ms_spread": 0.0,
                      **({"param_shadow": "volume"} if method == "raymarch" else {})}
            for f in range(4):
                out.append({**common, "param_cache_shadow_volume": True, "frame": f, "frame_cost_ms": 300.0,
                            "frame_ms": 15.0, "stat_shadow_volume_builds": builds})
                out.append({**common, "param_cache_shadow_volume": False, "frame": f, "frame_cost_ms": 310.0,
                            "frame_ms": 300.0, "stat_shadow_volume_builds": 1})
        return pd.concat([pd.DataFrame(out), _mitsuba_rows(["sun_sweep"])], ignore_index=True)

    assert animation.verdict(rows(1)) == []
    assert [p["paid"] for p in animation.cache_payment(ok_rows(rows(1)))] == [True, True]
    assert animation.verdict(rows(0)) == [
        f"{v}: rebuilt its cache in 0 of the sun sweep's 3 frames whose sun moved"
        for v in ("behrens_ratering (cached)", "raymarch (volume, cached)")]
    # a pair with no rows (refused, or relabelled) is a failure, not a pass by omission
    assert animation.verdict(rows(1, ("behrens_ratering",))) == [
        "raymarch (volume, cached) or raymarch (volume): no rows on the sun sweep to compare"]


def test_out_of_a_session_with_repeated_and_counting_frames_every_frame_is_still_its_fresh_render(tmp_path):
    """No session: the render owns its context, programs and density texture; two timed frames after a warm-up,
    and the counting frame after every frame's timed ones."""
    scenes = _sequence(tmp_path, *MOVING)
    for name, params in (CONFIGS[0], CONFIGS[3], CONFIGS[6]):
        sequence = render_sequence(get_method(name), scenes, params, warmup=1, frames=2, count=True)
        _assert_frames_equal(sequence, _fresh(name, scenes, params))
        assert all(r.stats["texture_fetches"] > 0 for r in sequence)


def test_a_frame_that_changes_nothing_reports_no_rebuild(tmp_path):
    """The last keyframe at frame 1 of 3: frame 2 holds frame 1's scene, so a cached volume is neither rebuilt
    nor reported as rebuilt, and no density is uploaded."""
    scenes = _sequence(tmp_path, *MOVING, frames=2) + [None]
    scenes[2] = scenes[1]
    with gl.sharing():
        sequence = render_sequence(get_method(CONFIGS[3][0]), scenes, CONFIGS[3][1], warmup=0, frames=1)
    assert sequence[1].stats["shadow_volume_builds"] == 1 and sequence[1].timings["shadow_volume_ms"] > 0
    last = sequence[2]
    assert last.stats["changed"] == "" and last.timings["upload_ms"] is None
    assert last.stats["shadow_volume_builds"] == 0 and last.timings["shadow_volume_ms"] is None
    assert np.array_equal(last.radiance, sequence[1].radiance)


# ---------------------------------------------------------------------------- render of an animated scene


def test_cloudbench_render_of_an_animated_scene_writes_every_frame_as_its_sequence_renders_it(tmp_path, capsys):
    """`cloudbench render` of an animated file renders the sequence (each frame's update timed in it), every
    frame into OUT/frame_NNNN, each the fresh render of its frame's scene; `--frame K` renders frame K alone."""
    from cloudbench.cli import main
    from cloudbench.imageio import read_exr

    scenes = _sequence(tmp_path, *MOVING)
    path, out = str(tmp_path / "moving.toml"), tmp_path / "out"
    args = ["-m", "svs", "-p", "slices=32", "--warmup", "0", "--frames", "1"]
    assert main(["render", path, *args, "-o", str(out)]) == 0
    assert "3 frames" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["frame_0000", "frame_0001", "frame_0002"]
    fresh = _fresh("svs", scenes, {"slices": 32})
    for i, f in enumerate(fresh):
        folder = out / f"frame_{i:04d}"
        assert sorted(p.name for p in folder.iterdir()) == ["preview.png", "radiance.exr", "render.json",
                                                           "transmittance.exr"]
        assert np.array_equal(read_exr(folder / "radiance.exr"), f.radiance), i
        timings = __import__("json").loads((folder / "render.json").read_text())["timings"]
        assert (timings["update_ms"] == 0) == (i == 0) and timings["frame_cost_ms"] >= timings["update_ms"]
    one = tmp_path / "one"
    assert main(["render", path, *args, "--frame", "1", "-o", str(one)]) == 0
    assert np.array_equal(read_exr(one / "radiance.exr"), fresh[1].radiance)
    assert __import__("json").loads((one / "render.json").read_text())["frame"] == 1
    bad = tmp_path / "bad"
    assert main(["render", path, *args, "--frame", "3", "-o", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert "frame 3 is not an integer in [0, 2]" in err and len(err.splitlines()) == 1 and not bad.exists()


def test_the_api_renders_an_animated_file_by_frame_or_as_a_sequence_never_its_first_frame_unasked(tmp_path):
    import cloudbench as cb

    scenes = _sequence(tmp_path, *MOVING)
    path = tmp_path / "moving.toml"
    with pytest.raises(cb.CloudbenchError, match=r"is animated \(3 frames\): give one with frame = 0 \.\. 2"):
        cb.render(path, "svs", slices=32)
    with pytest.raises(cb.CloudbenchError, match=r"frame = 1 with a Scene"):
        cb.render(scenes[0], "svs", frame=1, slices=32)
    # the scene object of an animated file is one frame, named: its first alone is not the animation either
    with pytest.raises(cb.CloudbenchError, match=r"is animated \(3 frames\): give one with frame = 0 \.\. 2"):
        cb.load_scene(path)
    fresh = _fresh("svs", scenes, {"slices": 32})
    two = cb.render(path, "svs", frame=2, slices=32, warmup=0, timed_frames=1)
    assert np.array_equal(two.radiance, fresh[2].radiance) and two.frame == 2 and two.scene.frame == 2
    loaded = cb.render(cb.load_scene(path, frame=2), "svs", slices=32, warmup=0, timed_frames=1)
    assert np.array_equal(loaded.radiance, fresh[2].radiance) and loaded.frame == 2
    wide = cb.render(path, "svs", frame=2, overrides=["camera.fov=50"], slices=32, warmup=0, timed_frames=1)
    assert wide.scene.camera.fov == 50 and wide.scene.content_hash() != scenes[2].content_hash()
    with pytest.raises(cb.CloudbenchError, match=r"overrides = \['camera.fov=50'\] with a Scene"):
        cb.render(scenes[2], "svs", overrides=["camera.fov=50"], slices=32)
    renders = cb.render_sequence(path, "svs", slices=32, warmup=0, timed_frames=1)
    assert [r.scene.content_hash() for r in renders] == [s.content_hash() for s in scenes]
    assert all(np.array_equal(r.radiance, f.radiance) for r, f in zip(renders, fresh))
    saved = cb.save_sequence(renders, tmp_path / "saved")
    assert sorted(p.name for p in saved.iterdir()) == ["frame_0000", "frame_0001", "frame_0002"]


def test_a_failed_write_leaves_no_sub_folder_it_made_and_keeps_the_ones_there(tmp_path):
    from cloudbench import atomic

    target = tmp_path / "out"
    (target / "kept").mkdir(parents=True)
    with pytest.raises(RuntimeError), atomic.AtomicDir(target) as d:
        d.path("frame_0000/radiance.exr").write_bytes(b"x")
        d.path("a/b/radiance.exr").write_bytes(b"x")
        d.path("kept/radiance.exr").write_bytes(b"x")
        raise RuntimeError("the second frame's write failed")
    assert [p.name for p in target.iterdir()] == ["kept"] and list((target / "kept").iterdir()) == []


def test_a_render_folder_is_replaced_whole_and_a_failed_sequence_leaves_the_old_one(tmp_path, monkeypatch, capsys):
    """The sequence's frames, and nothing of an earlier render there (a longer sequence's last frames, a static
    render's files); a render that fails in its second frame changes nothing; a folder holding something a
    render does not write is refused before any work."""
    import json

    from cloudbench.cli import main
    from cloudbench.methods.gl_method import GLMethod

    _sequence(tmp_path, *MOVING, frames=3)
    _sequence(tmp_path, *MOVING, frames=2, name="short")
    path, out = str(tmp_path / "moving.toml"), tmp_path / "out"
    args = ["-m", "svs", "-p", "slices=16", "--warmup", "0", "--frames", "1", "-o", str(out)]
    assert main(["render", path, *args]) == 0
    assert main(["render", str(tmp_path / "short.toml"), *args]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["frame_0000", "frame_0001"]
    assert [json.loads((out / f"frame_{i:04d}" / "render.json").read_text())["frame"] for i in (0, 1)] == [0, 1]
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    calls = []

    def failing(self, scene):
        calls.append(scene)
        raise RuntimeError("planted: the second frame's update fails")

    monkeypatch.setattr(GLMethod, "update", failing)
    with pytest.raises(RuntimeError, match="planted"):
        main(["render", path, *args])
    assert calls and {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []  # no temporary left
    monkeypatch.undo()
    (out / "notes.txt").write_text("mine")
    assert main(["render", path, *args]) == 2
    assert "holds 'notes.txt'" in capsys.readouterr().err and (out / "notes.txt").exists()


def test_export_of_an_animated_scene_needs_its_frame(tmp_path, capsys):
    from cloudbench.cli import main

    _sequence(tmp_path, *MOVING, frames=3)
    path = str(tmp_path / "moving.toml")
    assert main(["export", path, "--format", "vdb", "-o", str(tmp_path / "x")]) == 2
    assert "is animated (3 frames): export one with --frame 0 .. 2" in capsys.readouterr().err
    assert main(["export", path, "--format", "vdb", "--frame", "2", "-o", str(tmp_path / "x")]) == 0
