"""The parameter search (cloudbench/search.py): declared knobs, define-by-run suggestions, trials as rows of the
runner's journal, failures, replay after a kill, and the suite's -m/--scene plumbing. Renders are faked
(`runner.evaluate`) with a synthetic error-cost law, so a search takes a fraction of a second; one real tiny run
goes through the CLI."""

from __future__ import annotations

import json
import math

import pandas as pd
import pytest

import cloudbench as cb
from cloudbench import executor, plugins, runner, search
from cloudbench.cli import main
from cloudbench.errors import ParameterError, Refused
from cloudbench.method import Param, Search
from cloudbench.search import Study, run_studies

SCENE = "homogeneous_box"
RES = ("camera.resolution=[8,8]",)


def _samples(params: dict) -> int:
    return int(params.get("slices") or params.get("steps") or 1)


def fake(refuse=lambda p: False, invalid=lambda p: False, flawed=lambda p: False, renders=None):
    """A `runner.evaluate` that renders nothing: error falls as samples^-2 plus a floor from the shadow
    resolution, cost grows with samples; deterministic in the parameters (a replay must be told the same)."""
    def evaluate(cell, scene=None, key=None, **kw):
        cls = plugins.get_method(cell.method)
        params = cls.resolve_params(dict(cell.params))
        if renders is not None:
            renders.append(cell)
        if refuse(params):
            row = runner.refused_row(cell, scene, key, Refused(cell.method, "memory_budget", "too big"))
            return row, None, None
        n = _samples(params)
        floor = 1e-3 * (1 + (params.get("shadow_resolution") or 0) % 7) + 1e-4 * params.get("precision", 32) % 3
        row = {**runner._identity(cell, scene, key, params), "status": "ok", "rel_l2": 4.0 / n**2 + floor,
               "frame_ms": 0.01 * n + 0.001 * (params.get("shadow_resolution") or 0),
               "fetches_per_pixel": 3.0 * n, "invalid_output": bool(invalid(params)),
               "problems": "solve stopped on its budget" if flawed(params) else "", **runner.provenance_columns()}
        return row, None, None
    return evaluate


def study(method="svs", **kw) -> Study:
    return Study(SCENE, method, RES, trials=kw.pop("trials", 8), batch=kw.pop("batch", 2), **kw)


def knob_values(table: pd.DataFrame, method: str) -> dict:
    rows = table[table["method"] == method]
    return {p.name: set(rows[f"param_{p.name}"]) for p in plugins.get_method(method).knobs()}


# ---------------------------------------------------------------------------- declarations


def test_every_real_time_method_declares_knobs_and_a_pinned_parameter_is_none():
    for name in ("svs", "half_angle", "behrens_ratering", "raymarch"):
        cls = plugins.get_method(name)
        knobs = {p.name for p in cls.knobs()}
        assert cls.samples_param in knobs, name
        search.check_knobs(cls)
    assert "ratio" in {p.name for p in plugins.get_method("svs").knobs()}
    assert "ratio" not in {p.name for p in plugins.get_method("half_angle").knobs()}

    class Pinned(plugins.get_method("svs")):  # a variant that pins a knob it keeps among its params
        fixed_params = {"ratio": 0.5}

    assert "ratio" in {p.name for p in Pinned.params} and "ratio" not in {p.name for p in Pinned.knobs()}
    raymarch = {p.name: p for p in plugins.get_method("raymarch").knobs()}
    assert raymarch["cache_shadow_volume"].static == ("sun",)
    assert "[searched: 16..1024 log]" in raymarch["steps"].describe()
    assert "[searched: 0 | 64 | 128 | 256]" in raymarch["shadow_resolution"].describe()
    assert "[searched: march | volume]" in raymarch["shadow"].describe()


@pytest.mark.parametrize("make, field", [
    (lambda: Param("mode", str, "a", "", search=Search(1, 2)), "lo < hi"),
    (lambda: Param("n", int, 4, "", lo=1, hi=8, search=Search(2, 16)), "must be <= 8"),
    (lambda: Param("n", int, 4, "", search=Search(0, 16, log=True)), "lo > 0"),
    (lambda: Param("n", int, 4, "", search=Search()), "no choices"),
    (lambda: Param("mode", str, "a", "", choices=("a", "b"), search=Search(choices=("a", "c"))), "'c'"),
])
def test_a_bad_search_declaration_is_one_error_naming_the_parameter(make, field):
    with pytest.raises(ParameterError, match="parameter (mode|n)") as exc:
        make()
    assert field in str(exc.value)


def test_a_static_part_that_is_not_a_scene_part_is_an_error():
    class Bad(plugins.get_method("svs")):
        params = (Param("cache", bool, False, "", search=Search(), static=("suns",)),)

    with pytest.raises(ParameterError, match="static = 'suns'"):
        search.check_knobs(Bad)


# ---------------------------------------------------------------------------- the search


def test_every_declared_knob_is_searched_and_a_mode_knob_only_under_its_mode(tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "evaluate", fake())
    table = run_studies([study("svs", trials=10), study("raymarch", trials=14)], tmp_path, progress=False)
    for method in ("svs", "raymarch"):  # a knob the search skipped would be one value (its default) in every row
        for name, values in knob_values(table, method).items():
            assert len(values) > 1, (method, name, values)
    rm = table[table["method"] == "raymarch"]
    march = rm[rm["param_shadow"] == "march"]
    assert len(march) and (march["param_shadow_resolution"] == 0).all()
    assert (~march["param_cache_shadow_volume"].astype(bool)).all()
    trials = table.attrs["trials"]
    under_march = [json.loads(p) for p in trials[trials["method"] == "raymarch"]["params"]]
    # define-by-run: a knob that does not apply is not asked (not merely left at its default)
    assert all("shadow_resolution" not in p for p in under_march if p["shadow"] == "march")
    assert any("shadow_resolution" in p for p in under_march if p["shadow"] == "volume")
    assert len(trials) == 24 and list(trials.groupby("study", sort=False).size()) == [10, 14]


def test_needs_static_names_the_parts_a_truthy_knob_needs_fixed(tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "evaluate", fake())
    table = run_studies([study("behrens_ratering", trials=10)], tmp_path, progress=False)
    cached = table["param_cache_shadow_volume"].astype(bool)
    assert cached.any() and (~cached).any()
    assert (table.loc[cached, "needs_static"] == "sun").all()
    assert (table.loc[~cached, "needs_static"] == "").all()
    assert set(table["study"]) == {"behrens_ratering@homogeneous_box camera.resolution=[8,8]"}
    assert sorted(table["trial"]) == sorted(set(table["trial"]))


def test_a_failed_trial_is_told_failed_with_its_reason_never_a_success(tmp_path, monkeypatch):
    res = "shadow_resolution"
    monkeypatch.setattr(runner, "evaluate", fake(refuse=lambda p: p[res] == 256,
                                                 invalid=lambda p: p[res] == 512 and p["slices"] < 200,
                                                 flawed=lambda p: p[res] == 512 and p["slices"] >= 200))
    table = run_studies([study("svs", trials=12)], tmp_path, progress=False, retime=True)  # as the suite runs it
    trials = table.attrs["trials"].set_index("trial")
    rows = table.set_index("trial")
    assert set(trials["state"]) <= {"complete", "fail"}
    asked = trials[trials["state"] != "repeat"]
    assert (asked["sampler_state"] == asked["state"]).all()  # the sampler learns nothing from a failed trial
    for n, r in rows.iterrows():
        t = trials.loc[n]
        if r[f"param_{res}"] == 256:
            assert t["state"] == "fail" and t["failure"].startswith("refused (memory_budget)"), t
        elif r[f"param_{res}"] == 512:
            why = "invalid output" if r["param_slices"] < 200 else "method problems: solve stopped"
            assert t["state"] == "fail" and t["failure"].startswith(why), t
        else:
            assert t["state"] == "complete" and t["failure"] == "" and t["rel_l2"] == r["rel_l2"], t
    assert set(rows[f"param_{res}"]) == {0, 256, 512, 1024}
    assert {"invalid output", "method problems"} <= {why.split(" (")[0].split(":")[0] for why in trials["failure"]}
    # the same judgement from the table alone (the report's and the verdict's)
    told = search.outcomes(table).set_index("trial")
    assert (told["state"] == trials.loc[told.index, "state"]).all()
    # a searched configuration that fails is a failed trial, not a failed run
    from cloudbench.experiment import problems
    from cloudbench.experiments import suite

    assert problems(suite.EXPERIMENT, table) == []
    # the report's winners are trials told a success (a flawed image has an error, and is not one)
    from cloudbench import ranking

    best = ranking.cheapest(suite.trials(table), ranking.TARGETS)
    won = set(best.loc[best["reached"], "trial"])
    assert won and won <= set(trials.index[trials["state"] == "complete"])


def test_a_search_that_finds_nothing_fails_the_suite_verdict(tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "evaluate", fake(refuse=lambda p: True))
    from cloudbench.experiments import suite

    table = run_studies([study("svs", trials=2)], tmp_path, progress=False, retime=True)
    assert [line.split(":")[0] for line in suite.verdict(table)] == [f"study {study('svs').name}"]


def test_a_killed_search_resumes_by_replay_without_rendering_again(tmp_path, monkeypatch):
    studies = [study("svs", trials=6), study("raymarch", trials=6)]
    monkeypatch.setattr(runner, "evaluate", fake())
    whole = run_studies(studies, tmp_path / "whole", progress=False).attrs["trials"]

    renders = []
    evaluate = fake(renders=renders)

    def dies_in_round_3(cell, *a, **kw):
        if len(renders) == 8:  # two rounds of two studies of two trials each, then the kill
            raise KeyboardInterrupt
        return evaluate(cell, *a, **kw)

    monkeypatch.setattr(runner, "evaluate", dies_in_round_3)
    with pytest.raises(KeyboardInterrupt):
        run_studies(studies, tmp_path / "cut", progress=False)
    assert len(pd.read_parquet(tmp_path / "cut" / "table.parquet")) == 8
    cols = ["study", "trial", "params", "state", "rel_l2", "cost"]
    told = pd.read_csv(tmp_path / "cut" / "trials.csv")  # the record of the two rounds told before the kill
    expected = whole.sort_values(["study", "trial"]).groupby("study").head(4)[cols].reset_index(drop=True)
    pd.testing.assert_frame_equal(told.sort_values(["study", "trial"])[cols].reset_index(drop=True), expected)

    renders.clear()
    monkeypatch.setattr(runner, "evaluate", evaluate)
    resumed = run_studies(studies, tmp_path / "cut", progress=False)
    assert {dict(c.labels)["trial"] for c in renders} <= {4, 5}  # only the last round's trials render
    pd.testing.assert_frame_equal(resumed.attrs["trials"][cols], whole[cols])
    again = []
    monkeypatch.setattr(runner, "evaluate", fake(renders=again))
    run_studies(studies, tmp_path / "cut", progress=False)
    assert again == []  # a finished search renders nothing
    finished = pd.read_csv(tmp_path / "cut" / "trials.csv")
    pd.testing.assert_frame_equal(finished[cols], whole.sort_values(["study", "trial"], ignore_index=True)[cols])

    # a replay of the finished search killed in its second round leaves the whole record, not its first round's
    calls, run_cells = [], search.executors.run_cells

    def killed_in_round_2(*a, **kw):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return run_cells(*a, **kw)

    monkeypatch.setattr(search.executors, "run_cells", killed_in_round_2)
    with pytest.raises(KeyboardInterrupt):
        run_studies(studies, tmp_path / "cut", progress=False)
    pd.testing.assert_frame_equal(pd.read_csv(tmp_path / "cut" / "trials.csv"), finished)


def test_a_configuration_asked_again_is_told_its_first_values_and_counts_toward_the_budget(tmp_path, monkeypatch):
    renders = []
    monkeypatch.setattr(runner, "evaluate", fake(renders=renders))
    monkeypatch.setattr(search, "suggest", lambda trial, cls: {"slices": trial.suggest_int("slices", 30, 31)})
    table = run_studies([study("svs", trials=6)], tmp_path, progress=False)
    trials = table.attrs["trials"]
    assert len(trials) == 6 and len(renders) == len(table) == trials["params"].nunique() <= 2
    repeats = trials[trials["state"] == "repeat"]
    assert len(repeats) == 6 - len(renders)
    first = trials.set_index("trial")
    for _, r in repeats.iterrows():
        assert r["same_as"] < r["trial"] and r["rel_l2"] == first.loc[r["same_as"], "rel_l2"]


def test_the_cost_objective_is_the_one_told(tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "evaluate", fake())
    trials = run_studies([study("svs", trials=2, objective="fetches_per_pixel")], tmp_path,
                         progress=False).attrs["trials"]
    assert (trials["cost"] == [3.0 * json.loads(p)["slices"] for p in trials["params"]]).all()
    with pytest.raises(ParameterError, match="count"):
        run_studies([study("svs", objective="fetches_per_pixel")], tmp_path, progress=False, count=False)
    with pytest.raises(ParameterError, match="objective = 'ms'"):
        study("svs", objective="ms")


def test_a_cost_of_zero_is_a_failed_trial_not_the_cheapest(tmp_path, monkeypatch):
    """A timer or counter that did not run gives 0: no ratio to the cheapest exists, so it is no success."""
    evaluate = fake()

    def zero_cost(cell, scene=None, key=None, **kw):
        row, result, extra = evaluate(cell, scene, key, **kw)
        return {**row, "frame_ms": 0.0}, result, extra
    monkeypatch.setattr(runner, "evaluate", zero_cost)
    trials = run_studies([study("svs", trials=2)], tmp_path, progress=False).attrs["trials"]
    assert set(trials["state"]) == {"fail"} and trials["failure"].str.startswith("frame_ms = 0").all()


def test_every_round_goes_to_the_executors_run_cells(tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "evaluate", fake())
    calls = []
    original = executor.run_cells

    def spy(cells, out, **kw):
        calls.append((len(cells), kw["executor"]))
        return original(cells, out, **kw)

    monkeypatch.setattr(executor, "run_cells", spy)
    marker = executor.Executor()
    run_studies([study("svs", trials=5, batch=2)], tmp_path, executor=marker, progress=False)
    assert [n for n, _ in calls] == [2, 2, 1] and all(e is marker for _, e in calls)


# ---------------------------------------------------------------------------- any method, any scene


def test_a_selection_for_an_experiment_without_studies_is_one_error_exit_2(tmp_path, capsys, monkeypatch):
    import cloudbench.experiment

    monkeypatch.setattr(cloudbench.experiment, "run_cells", lambda *a, **k: pytest.fail("ran its cells"))
    assert main(["run", "fig4", "--quick", "-m", "svs", "-o", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert "experiment 'fig4'" in err and "-m/--method" in err and err.count("\n") == 1
    with pytest.raises(ParameterError, match="experiment 'fig4'"):
        cb.run("fig4", quick=True, out=tmp_path / "b", scenes=["cumulus"])
    assert not any(tmp_path.iterdir())


def test_an_unknown_method_or_a_scene_that_does_not_load_is_named(tmp_path, capsys):
    assert main(["run", "suite", "--quick", "-m", "svss", "-o", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert "'svss'" in err and "svs, half_angle" in err
    bad = tmp_path / "bad.toml"
    bad.write_text("[volume]\nresolution = 3\n")
    assert main(["run", "suite", "--quick", "--scene", str(bad), "-o", str(tmp_path / "b")]) == 2
    assert f"--scene {str(bad)!r}" in capsys.readouterr().err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_the_suite_runs_a_named_method_on_a_named_scene_file_through_the_cli(tmp_path, monkeypatch, capsys):
    """One real search: svs on a scene file outside the repository, 2 trials at 32x32 (its knobs narrowed so
    that the renders are cheap)."""
    from cloudbench.experiments import suite

    scene = tmp_path / "my_box.toml"
    scene.write_text((plugins.scene_dir() / f"{SCENE}.toml").read_text())
    svs = plugins.get_method("svs")
    monkeypatch.setattr(suite, "QUICK_SCENES", ())
    monkeypatch.setattr(suite, "SIZE", {"quick": (2, 2)})
    monkeypatch.setattr(suite, "resolution", lambda quick: "camera.resolution=[32,32]")
    monkeypatch.setattr(svs, "knobs", classmethod(lambda cls: (
        Param("slices", int, 200, "", lo=1, hi=16384, search=Search(8, 24, log=True)),)))
    out = tmp_path / "suite"
    assert main(["run", "suite", "--quick", "-m", "svs", "--scene", str(scene), "-o", str(out)]) == 0, \
        capsys.readouterr()
    table = pd.read_parquet(out / "table.parquet")
    assert set(table["method"]) == {"svs"} and set(table["scene"]) == {"my_box"}
    assert len(table) == table["param_slices"].nunique() <= 2 and (table["status"] == "ok").all()
    assert table["rel_l2"].map(math.isfinite).all() and table["reference_method"].eq("reference").all()
    text = (out / "report.md").read_text()
    assert "**my_box** (static sun, by frame_ms)" in text and "| svs " in text


def test_the_suite_takes_every_registered_real_time_method_plug_ins_too(tmp_path):
    from tests.test_plugins import EMISSION, cloudbench, fake_distribution

    site = fake_distribution(tmp_path / "site", "cloudbench-emission", EMISSION)
    code = ("from cloudbench.experiments import suite; from cloudbench.experiment import Selection; "
            "from cloudbench import plugins; ms = suite.methods(Selection()); "
            "print(ms, [p.name for p in plugins.get_method('emission').knobs()], suite.methods(Selection(('svs',))))")
    done = cloudbench(site, code=code)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == ("['svs', 'half_angle', 'behrens_ratering', 'raymarch', 'emission'] "
                                   "['steps', 'precision'] ['svs']")


def test_optuna_is_imported_only_by_a_search():
    import subprocess
    import sys

    code = ("import sys; import cloudbench.search, cloudbench.experiment, cloudbench.cli, cloudbench.api; "
            "from cloudbench.experiments import suite; from cloudbench import plugins; "
            "[plugins.get_method(m).knobs() for m in plugins.method_names()]; print('optuna' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0 and done.stdout.strip() == "False", done.stderr


def test_a_winner_at_an_end_of_its_searched_range_is_flagged():
    """svs searches slices over 16..1024 and ratio over 0..1: a configuration at 1024 slices or ratio 0 sits at a
    bound (the range may have decided, not the method); one inside both, or at a choice knob's last value (a
    shadow buffer of 1024), does not."""
    svs = plugins.get_method("svs")
    assert search.at_bounds(svs, {"slices": 1024, "ratio": 0.4, "shadow_resolution": 1024}) == ["slices=1024"]
    assert search.at_bounds(svs, {"slices": 300, "ratio": 0.0}) == ["ratio=0"]
    assert search.at_bounds(svs, {"slices": 16, "ratio": 1.0}) == ["slices=16", "ratio=1"]
    assert search.at_bounds(svs, {"slices": 900, "ratio": 0.3, "shadow_resolution": 1024}) == []
    # near is at: a sampled float never lands on the end (2% of the range; slices on its log scale, 16..1024)
    assert search.at_bounds(svs, {"slices": 1000, "ratio": 0.9995}) == ["slices=1000", "ratio=0.9995"]
    assert search.at_bounds(svs, {"slices": 17, "ratio": 0.05}) == ["slices=17"]
