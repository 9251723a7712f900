"""Invalid output is loud (docs/design.md §5.4): NaN, Inf or negative pixels, or a view transmittance outside
[0, 1], fail `render`; `run` and `sweep` keep such rows, flagged in `invalid_output`, and fail unless the cell
expects them; plots show them as failures, and Pareto fronts and time-to-error leave them out and say so."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from cloudbench import plugins, report
from cloudbench.cli import main
from cloudbench.metrics import TRANSMITTANCE_ROUNDING, compare, describe_counts, output_counts

from .conftest import make_scene

# svs with the paper's Riemann sum and linear attenuation at a per-slice optical thickness far above 1: the
# composited weights alternate in sign and overflow (docs/design.md §6), at any image size
BROKEN = ["-p", "attenuation=linear", "-p", "integration=riemann", "-s", "medium.extinction=3000",
          "-s", "camera.resolution=[16,16]"]


def test_output_counts_name_each_kind():
    radiance = np.zeros((2, 3, 3), np.float32)
    radiance[0, 0, 0], radiance[0, 1, 1], radiance[1, 0, 2] = np.nan, np.inf, -1e-3
    transmittance = np.full((2, 3), 0.5, np.float32)
    transmittance[0, 0] = 1 + TRANSMITTANCE_ROUNDING / 4  # float rounding: still valid
    transmittance[0, 1], transmittance[1, 1], transmittance[1, 2] = 1 + 1e-3, -1e-3, np.nan
    counts = output_counts(radiance, transmittance)
    assert counts == {"nan_count": 2, "inf_count": 1, "negative_count": 1, "transmittance_nan_count": 1,
                      "transmittance_inf_count": 0, "transmittance_negative_count": 1,
                      "transmittance_above_one_count": 1, "invalid_output": True}
    assert describe_counts(counts) == ("radiance 1 NaN, 1 Inf, 1 negative values; "
                                       "transmittance 1 NaN, 0 Inf, 1 negative, 1 above 1")
    rounded = np.array([[1 + TRANSMITTANCE_ROUNDING / 4, -TRANSMITTANCE_ROUNDING / 4]])
    assert not output_counts(np.zeros((1, 2, 3)), rounded)["invalid_output"]


def test_a_transmittance_above_one_is_invalid_and_unscored():
    """Radiance alone fine, the view transmittance beyond 1: the row is flagged and gets no error."""
    scene = make_scene(resolution=(4, 4))
    ref_radiance, ref_transmittance = np.full((4, 4, 3), 0.2), np.full((4, 4), 0.5)
    good = compare(scene, ref_radiance * 1.1, ref_transmittance, ref_radiance, ref_transmittance)
    assert not good["invalid_output"] and good["rel_l2"] == pytest.approx(0.1)
    transmittance = ref_transmittance.copy()
    transmittance[1, 2] = 1.5
    row = compare(scene, ref_radiance * 1.1, transmittance, ref_radiance, ref_transmittance)
    assert row["invalid_output"] and row["transmittance_above_one_count"] == 1
    assert math.isnan(row["rel_l2"]) and math.isnan(row["transmittance_mae"]) and math.isnan(row["flip_cloud"])


def test_render_of_invalid_output_fails_naming_the_counts_and_keeps_the_files(tmp_path, capsys):
    out = tmp_path / "nan"
    assert main(["render", "homogeneous_box", "-m", "svs", *BROKEN, "-o", str(out)]) == 1
    err = capsys.readouterr().err.strip()
    record = json.loads((out / "render.json").read_text())
    assert record["invalid_output"] and record["nan_count"] + record["negative_count"] > 0
    assert len(err.splitlines()) == 1 and "invalid output" in err and describe_counts(record) in err, err
    assert sorted(p.name for p in out.iterdir()) == ["preview.png", "radiance.exr", "render.json",
                                                    "transmittance.exr"]


def test_a_valid_render_says_so_in_render_json(tmp_path):
    out = tmp_path / "ok"
    assert main(["render", "homogeneous_box", "-m", "svs", "-s", "camera.resolution=[16,16]", "-o", str(out)]) == 0
    record = json.loads((out / "render.json").read_text())
    assert record["invalid_output"] is False and record["inf_count"] == 0


def test_sweep_keeps_and_flags_invalid_rows_and_fails(tmp_path, capsys):
    out = tmp_path / "sweep"
    assert main(["sweep", "homogeneous_box", "-m", "svs", "-p", "slices=8,16", *BROKEN, "-o", str(out)]) == 1
    table = pd.read_parquet(out / "table.parquet")
    assert len(table) == 2 and (table["status"] == "ok").all() and table["invalid_output"].all()
    err = capsys.readouterr().err
    assert err.count("cloudbench: sweep: FAIL svs (slices=") == 2, err
    text = (out / "report.md").read_text()
    assert "**Invalid output** in 2 of 2 rows" in text
    assert "![error_vs_time](error_vs_time.png)" in text  # a plot of nothing but failures is still drawn


def _table() -> pd.DataFrame:
    """Three scored svs rows and one with invalid output, the cheapest (so a front that took it would show)."""
    base = {"scene": "slab", "scene_overrides": "[]", "method": "svs", "status": "ok", "commit": "c0ffee",
            "nan_count": 0, "inf_count": 0, "negative_count": 0, "invalid_output": False}
    rows = [{**base, "param_slices": n, "cell_key": f"key{n}", "rel_l2": e, "frame_ms": ms, "texture_fetches": f}
            for n, e, ms, f in ((16, 0.1, 2.0, 1e5), (32, 0.05, 4.0, 2e5), (64, 0.04, 8.0, 4e5))]
    rows.append({**base, "param_slices": 8, "cell_key": "key8", "rel_l2": math.nan, "frame_ms": 1.0,
                 "texture_fetches": 5e4, "nan_count": 12, "inf_count": 3, "negative_count": 2,
                 "invalid_output": True})
    return report.ok_rows(pd.DataFrame(rows))


def test_invalid_problems_fail_unless_the_cell_expects_them():
    t = _table()
    assert report.invalid_problems(t) == ["svs (slices=8) on slab []: invalid output, radiance 9 NaN, 3 Inf, "
                                          "2 negative values; transmittance 0 NaN, 0 Inf, 0 negative, 0 above 1, "
                                          "which the cell does not expect"]
    assert report.invalid_problems(t.assign(expected_invalid=True)) == []
    assert report.invalid_problems(t.assign(default_config=False)) == []  # the stability suite's variants
    assert len(report.invalid_problems(t.assign(default_config=True, expected_invalid=False))) == 1
    # a table from before the column: its radiance counts say it
    assert len(report.invalid_problems(t.drop(columns=["invalid_output", "inf_count"]))) == 1
    refused = t.assign(status="refused")  # nothing rendered, nothing invalid
    assert report.invalid_rows(refused).sum() == 0


def test_fronts_and_time_to_error_leave_invalid_rows_out_and_say_so(tmp_path, monkeypatch):
    t = _table()
    assert list(report.pareto_rows(t)["cell_key"]) == ["key16", "key32", "key64"]
    assert "1 row with invalid output" in report.invalid_note(t, "the front")
    reach = report.time_to_reach(t, targets=(0.05,))
    assert reach.to_dict("records") == [{"method": "svs", "ms to rel_l2 <= 0.05": 4.0,
                                         "rows left out: invalid output": 1}]
    assert "**Invalid output** in 1 of 4 rows (0 of them expected by their cell)" in "\n".join(report.footer(t))
    drawn = {}

    def figure(path, draw, size=None):  # draw into a figure kept for the test instead of a file
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots()
        draw(fig, ax)
        drawn["ax"] = ax
        return ""

    monkeypatch.setattr(report, "figure", figure)
    report.error_vs_time_plot(t, tmp_path / "p.png", "test")
    ax = drawn["ax"]
    labels = ax.get_legend_handles_labels()[1]
    assert "Pareto front (1 row with invalid output left out)" in labels
    assert "invalid output: 1 row, no error (drawn at top)" in labels
    failed = [c for c in ax.collections if c.get_label().startswith("invalid output")][0]
    assert failed.get_offsets()[:, 0].tolist() == [1.0]  # at the row's frame time
    assert ax.get_xlim()[0] < 1.0  # and inside the axes


def test_site_shows_invalid_rows_as_failures(tmp_path):
    from cloudbench.site import build_site

    folder = tmp_path / "fig4"
    folder.mkdir()
    _table().drop(columns=["variant"]).to_parquet(folder / "table.parquet", index=False)
    root = tmp_path / "site"
    build_site({"fig4": folder}, root, quick=True)
    text = (root / "fig4" / "index.html").read_text()
    assert text.count('"name":"failed"') == 2  # a scatter of failures in each plot (frame time, fetches)
    assert "invalid output (1 row)" in text and "Pareto front (1 invalid left out)" in text
    assert "1 row with invalid output" in text and "the red crosses" in text
    assert "<th>invalid_output</th>" in text
    assert "1 row with invalid output" in (root / "index.html").read_text()  # the headline says it too


def _experiment_main(monkeypatch, tmp_path, cells) -> int:
    """`cloudbench run` of an experiment of these cells, into a folder of its own."""
    from cloudbench import experiment

    exp = experiment.Experiment(title="invalid output", cells=lambda quick: cells,
                                report=lambda table, out, quick: [], timing={"quick": (0, 1), "full": (0, 1)})
    real = plugins.get_experiment
    monkeypatch.setattr(plugins, "get_experiment", lambda name: exp if name == "invalid_test" else real(name))
    from cloudbench import cli

    return cli.main(["run", "invalid_test", "--quick", "-o", str(tmp_path / "run")])


def test_run_fails_on_invalid_output_the_cell_does_not_expect(monkeypatch, tmp_path, capsys):
    """Three broken cells, two of which expect it (as the stability suite's paper formulations do), and a sound
    one: the run fails on the one that does not, and names it."""
    from cloudbench.runner import Cell

    overrides = ["medium.extinction=3000", "camera.resolution=[16,16]"]
    broken = {"attenuation": "linear", "integration": "riemann"}
    cells = [Cell.make("homogeneous_box", "svs", {**broken, "slices": 8}, overrides),
             Cell.make("homogeneous_box", "svs", {**broken, "slices": 12}, overrides, {"expected_invalid": True}),
             Cell.make("homogeneous_box", "svs", {**broken, "slices": 16}, overrides, {"default_config": False}),
             Cell.make("homogeneous_box", "svs", {}, ["camera.resolution=[16,16]"])]
    assert _experiment_main(monkeypatch, tmp_path, cells) == 1
    table = pd.read_parquet(tmp_path / "run" / "table.parquet")
    assert table["invalid_output"].tolist().count(True) == 3
    fails = [line for line in capsys.readouterr().out.splitlines() if "FAIL" in line]
    assert len(fails) == 1 and "svs (slices=8, " in fails[0] and "invalid output" in fails[0], fails
