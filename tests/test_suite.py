"""The suite experiment (experiments/suite.py, docs/design.md §17): per-frame twins of the configurations that need
the sun fixed, and its report and site page from a search's table (renders faked: tests/test_search.py's law)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pandas as pd
import pytest

from cloudbench import runner
from cloudbench.errors import ParameterError
from cloudbench.experiment import Selection, run_experiment
from cloudbench.search import run_studies

from .test_search import RES, SCENE, fake, study


def test_a_configuration_that_needs_the_sun_fixed_is_rendered_again_at_its_per_frame_price(tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "evaluate", fake())
    table = run_studies([study("behrens_ratering", trials=10)], tmp_path / "t", progress=False, changing=("sun",))
    searched = table[~table["study"].str.endswith("[per frame]")]
    twins = table[table["study"].str.endswith("[per frame]")]
    cached = searched[searched["param_cache_shadow_volume"].astype(bool)]
    assert len(cached) and len(twins) == len(cached)  # one twin per cached trial, none for the others
    assert (twins["needs_static"] == "").all() and not twins["param_cache_shadow_volume"].astype(bool).any()
    knobs = ["param_slices", "param_light_slices", "param_shadow_resolution", "param_precision"]
    for _, twin in twins.iterrows():  # the same configuration but the cache
        trial = cached[cached["trial"] == twin["twin_of"]].iloc[0]
        assert [twin[k] for k in knobs] == [trial[k] for k in knobs]
    # the trials the search told are its own: a twin is no trial of the study
    assert set(table.attrs["trials"]["study"]) == set(searched["study"])
    # without a changing part, no twin
    again = run_studies([study("behrens_ratering", trials=10)], tmp_path / "u", progress=False)
    assert not again["study"].str.endswith("[per frame]").any()


def _faked_quick_suite(monkeypatch, tmp_path, trials: int):
    """The quick suite on the test scene at RES with renders faked, `trials` each, and a user's scene file (a copy
    of the test scene under another name): its path."""
    from cloudbench import plugins
    from cloudbench.experiments import suite

    monkeypatch.setattr(runner, "evaluate", fake())
    monkeypatch.setattr(suite, "QUICK_SCENES", (SCENE,))
    monkeypatch.setattr(suite, "SIZE", {"quick": (trials, 2)})
    monkeypatch.setattr(suite, "resolution", lambda quick: RES[0])
    mine = tmp_path / "my_cloud.toml"
    mine.write_text((plugins.scene_dir() / f"{SCENE}.toml").read_text())
    return mine


def test_the_report_and_page_rank_a_named_method_on_a_named_scene_file(tmp_path, monkeypatch):
    """The report's tables hold every method asked for on every scene (a user's scene file too), its profiles are
    drawn, the site page shows them, and the page passes the browser checks every page passes."""
    from cloudbench import plugins
    from cloudbench.site import build_site

    from .test_site import _check_in_browser

    mine = _faked_quick_suite(monkeypatch, tmp_path, 4)
    out = tmp_path / "suite-quick"
    run_experiment(plugins.get_experiment("suite"), "suite", quick=True, output=str(out), progress=False,
                   selection=Selection(("svs", "behrens_ratering"), (str(mine),)))
    table = pd.read_parquet(out / "table.parquet")
    assert set(table["scene"]) == {SCENE, "my_cloud"} and set(table["method"]) == {"svs", "behrens_ratering"}
    text = (out / "report.md").read_text()
    assert "**Verdict**" in text and "Over 2 scenes" in text
    for scene in (SCENE, "my_cloud"):
        for sun in ("static", "moving"):
            assert f"**{scene}** ({sun} sun, by frame_ms)" in text
    assert text.count("| behrens_ratering |") >= 2 * 4  # a row per target in each sun's ranking by frame time
    for png in ("profile_static_010.png", "profile_moving_020.png"):
        assert (out / png).stat().st_size > 1000
    root = tmp_path / "site"
    monkeypatch.chdir(tmp_path)  # the page's relative links are the site's own
    build_site({"suite": out}, root, quick=True)
    page = (root / "suite" / "index.html").read_text()
    assert "my_cloud" in page and "profile_static_010.png" in page
    assert page.count("data-root-id=") == 2  # frame time (the fake rows count no fetches), one plot per scene
    assert json.dumps("behrens_ratering")[1:-1] in page
    # each method's own front over its trials on each scene's figure, no per-variant one (a variant is a few trials)
    assert page.count('method_front') == 2 * 2 and 'variant_front' not in page
    _check_in_browser(root)


def test_a_method_never_run_on_a_scene_fails_the_verdict_not_ranked_as_failing(tmp_path, monkeypatch):
    """Two selections into one folder: behrens_ratering never ran on the user's scene. The verdict names the hole
    and the report says so, rather than ranking it as failing there; an empty table fails too."""
    from cloudbench import plugins
    from cloudbench.experiments import suite

    mine = _faked_quick_suite(monkeypatch, tmp_path, 2)
    out, exp = tmp_path / "suite-quick", plugins.get_experiment("suite")
    run_experiment(exp, "suite", quick=True, output=str(out), progress=False,
                   selection=Selection(("svs", "behrens_ratering")))
    table = pd.read_parquet(out / "table.parquet")
    assert suite.verdict(table) == []
    run_experiment(exp, "suite", quick=True, output=str(out), progress=False,
                   selection=Selection(("svs",), (str(mine),)))
    table = pd.read_parquet(out / "table.parquet")
    # the searches' record: every trial asked (a repeat too: it has no row), of both runs' studies
    told = pd.read_csv(out / "trials.csv")
    assert told.groupby("study").size().to_dict() == {s: 2 for s in set(suite.searched(suite.trials(table))["study"])}
    assert set(told["state"]) <= {"complete", "fail", "repeat"} and len(told) == 2 * 3
    assert [p for p in suite.verdict(table) if "no trial on" in p] == [
        "behrens_ratering has no trial on my_cloud: a run of another selection into this folder? (-o keeps one apart)"]
    assert "**Incomplete:** no trial of behrens_ratering on my_cloud" in (out / "report.md").read_text()
    assert suite.verdict(table.iloc[:0]) == ["no trial in the table: nothing was searched"]


def test_the_headline_names_no_winner_where_nobody_reaches_and_twins_rank_only_with_a_moving_sun():
    from cloudbench.experiments import suite

    def row(method, error, cost, twin=None):
        return {"scene": "s", "method": method, "rel_l2": error, "frame_ms": cost, "status": "ok", "study": method,
                "trial": 0, "needs_static": "sun" if method == "B" and twin is None else "", "twin_of": twin}

    t = pd.DataFrame([row("A", 0.03, 10.0), row("B", 0.04, 5.0)])
    assert suite.headline(t).startswith("No method reaches 1% on any scene with a static sun")
    # B's cached trial reaches 1% at 5 ms; its twin, the same image at the per-frame price, at 1 ms (noise)
    t = pd.DataFrame([row("A", 0.005, 10.0), row("B", 0.005, 5.0), row("B", 0.005, 1.0, twin=0)])
    assert suite.headline(t).startswith("To reach 1% with a static sun, B is cheapest on 1 of 1 scenes")
    static = suite.ranked(t, "static")
    assert len(static) == 2 and static["twin_of"].isna().all()  # the twin never prices a static sun
    assert len(suite.ranked(t, "moving")) == 3


def test_every_winner_is_re_timed_after_the_searches_and_ranked_at_that_timing(tmp_path, monkeypatch):
    """The faked suite with re-timings that cost three times the search's timing: every configuration the tables
    name cheapest (static and moving sun, every target) is re-timed RETIME_REPETITIONS times, beside as many other
    trials as controls, the tables cost each winner at the median of its re-timings, and the search's own trials
    are the same as without re-timing."""
    from cloudbench import plugins, ranking, search
    from cloudbench.experiments import suite

    _faked_quick_suite(monkeypatch, tmp_path, 6)
    law = runner.evaluate

    def slower_again(cell, scene=None, key=None, **kw):
        row, image, reference = law(cell, scene, key, **kw)
        if cell.repetition:
            row = {**row, "frame_ms": 3.0 * row["frame_ms"]}
        return row, image, reference

    monkeypatch.setattr(runner, "evaluate", slower_again)
    declared = plugins.get_experiment("suite").retime
    assert declared["full"] == (search.RETIME_REPETITIONS, search.RETIME_CONTROLS) and min(declared["quick"]) >= 1
    # two re-timings (the sweeps' order shows) and a cap below the winners' count (the cap shows)
    out, exp = tmp_path / "suite-quick", dataclasses.replace(plugins.get_experiment("suite"), retime={"quick": (2, 3)})
    selection = Selection(("svs", "behrens_ratering"))
    run_experiment(exp, "suite", quick=True, output=str(out), progress=False, selection=selection)
    t = suite.trials(pd.read_parquet(out / "table.parquet"))
    again = t[ranking.retimes(t)]
    repetitions, cap = exp.retime["quick"]
    winners = set()
    for sun in ranking.SUNS:
        c = ranking.cheapest(suite.ranked(t, sun), ranking.TARGETS, "frame_ms", sun)
        reached = c[c["reached"]]
        assert len(reached) and (reached["retimed"] == repetitions).all(), sun
        assert np.allclose(reached["cost"], 3.0 * reached["search_cost"]), sun
        winners |= set(reached["cell_key"])
    kinds = again.groupby("retime_kind")["retime_of"].agg(set).to_dict()
    assert kinds["winner"] == winners  # as many controls (fewer than the cap here), none a winner
    assert len(winners) > cap and len(kinds["control"]) == cap
    assert not kinds["control"] & winners and kinds["control"] <= set(t["cell_key"])
    assert again.groupby(["retime_of", "retime_kind"]).size().eq(repetitions).all()
    # in sweeps: within each scene and method (the runner's groups), in the order rendered, every configuration's
    # first re-timing comes before any one's second, so a configuration's re-timings are apart
    for _, g in again.groupby(["scene", "method"], sort=False):
        reps = list(g["repetition"])
        assert reps == sorted(reps) and len(set(reps)) == repetitions
    assert not ranking.retimes(suite.searched(t)).any()
    # the report says what happened, from the rows: the ratios of each kind (3, the fake's), and nothing claimed or
    # a verdict passed where the winners were never re-timed
    summary = suite.retime_summary(t).set_index("kind")
    assert summary["median_ratio"].tolist() == [3.0, 3.0] and summary.loc["winner", "configurations"] == len(winners)
    assert suite.verdict(t) == []
    bare = t[~ranking.retimes(t)]
    assert suite.retiming(bare)[0].startswith("No configuration was re-timed")
    assert any(p.startswith("winner not re-timed") for p in suite.verdict(bare))
    # the search itself is the same with or without: re-timing comes after it, and tells it nothing
    plain = run_experiment(dataclasses.replace(exp, retime={}), "suite", quick=True, output=str(tmp_path / "p"),
                           progress=False, selection=selection)
    p = suite.trials(pd.read_parquet(plain / "table.parquet"))
    assert not ranking.retimes(p).any()
    key = ["study", "trial", "rel_l2", "frame_ms"]
    assert suite.searched(t)[key].sort_values(key).reset_index(drop=True).equals(
        p[p["twin_of"].isna()][key].sort_values(key).reset_index(drop=True))


def _variant(monkeypatch, name: str, **attrs):
    """A variant of svs registered under `name` for the test, as a plug-in's entry point would register it."""
    from cloudbench import plugins

    cls = type(name, (plugins.get_method("svs"),), {"name": name, **attrs})
    real = plugins.get_method
    monkeypatch.setattr(plugins, "get_method", lambda n: cls if n == name else real(n))
    return cls


def test_a_method_that_models_multiple_scattering_is_scored_against_mitsuba_multiple(tmp_path, monkeypatch):
    """A variant pinning svs's octaves (multiple scattering) is searched against Mitsuba's multiple scattering,
    svs itself against the quadrature: the study's reference, and every trial row's."""
    from cloudbench.experiments import common, suite

    octaves = _variant(monkeypatch, "svs_octaves", fixed_params={"scattering": "octaves"})
    assert octaves.transport(octaves.resolve_params({})) == "multiple"
    # one octave is the single-scattering term alone; Kniss's indirect term scattering nothing adds no order
    svs = plugins_svs()
    assert svs.transport(svs.resolve_params({"scattering": "octaves", "octaves": 1})) == "single"
    assert svs.transport(svs.resolve_params({"scattering": "kniss", "indirect_scattering": 0.0})) == "single"
    assert svs.transport(svs.resolve_params({"scattering": "diffusion"})) == "multiple"
    studies = {s.method: s for s in suite.studies(True, Selection(("svs", "svs_octaves")))}
    assert studies["svs"].reference == common.quadrature(True)
    method, params = studies["svs_octaves"].reference
    assert (method, params["scattering"]) == ("mitsuba", "multiple") and params == common.mitsuba_multiple(True)[1]
    monkeypatch.setattr(runner, "evaluate", fake())
    table = run_studies([study("svs_octaves", trials=4, reference=studies["svs_octaves"].reference),
                         study("svs", trials=4, reference=studies["svs"].reference)], tmp_path, progress=False)
    refs = table.groupby("method")["reference_method"].agg(set).to_dict()
    assert refs == {"svs_octaves": {"mitsuba"}, "svs": {"reference"}}
    assert table[table["method"] == "svs_octaves"]["reference_params"].str.contains('"multiple"').all()
    (line, _) = suite.references(suite.trials(table))
    assert line.startswith("References: svs against reference {") and ", svs_octaves against mitsuba {" in line


def test_a_knob_that_changes_the_light_transport_is_one_error_before_any_render(tmp_path, monkeypatch):
    """A study is scored against one reference: a method that searches its scattering mode would score its
    octave trials against the single-scattering quadrature. The search stops at the first such trial, naming
    it, with nothing rendered."""
    from cloudbench.method import Param, Search

    svs = plugins_svs()
    searched = tuple(Param(p.name, p.type, p.default, p.help, choices=p.choices, search=Search(choices=p.choices))
                     if p.name == "scattering" else p for p in svs.params)
    _variant(monkeypatch, "svs_any_scattering", params=searched)
    renders = []
    monkeypatch.setattr(runner, "evaluate", fake(renders=renders))
    with pytest.raises(ParameterError, match=r"study svs_any_scattering@.*models multiple scattering, the method "
                                             r"at its defaults single"):
        run_studies([study("svs_any_scattering", trials=12, batch=12)], tmp_path, progress=False)
    assert renders == []


def plugins_svs():
    from cloudbench import plugins

    return plugins.get_method("svs")


def test_a_best_configuration_cell_flags_a_knob_at_its_searched_bound():
    from cloudbench.experiments import suite

    row = pd.Series({"reached": True, "cost": 12.5, "config": "slices=1024", "method": "svs",
                     "params": {"slices": 1024, "ratio": 0.4}})
    assert suite._cell(row, "ms") == "12.5 ms (slices=1024) [at bound: slices=1024]"
    inside = pd.Series({**row.to_dict(), "params": {"slices": 600, "ratio": 0.4}})
    assert suite._cell(inside, "ms") == "12.5 ms (slices=1024)"


def test_a_methods_front_on_the_page_leaves_out_the_per_frame_twins():
    """A twin prices its trial for a moving sun (here cheaper, by timing noise): it is drawn, but the method's own
    front is over the trials it searched."""
    from cloudbench import site

    rows = pd.DataFrame([{"method": "m", "variant": "m", "scene": "s", "scene_overrides": "[]", "rel_l2": e,
                          "frame_ms": c, "twin_of": w, "commit": "x", "renderer": "r", "case": ""}
                         for e, c, w in ((0.1, 10.0, None), (0.01, 40.0, None), (0.1, 2.0, 0))])
    p = site._case_figure(rows, rows.iloc[:0], "frame_ms", "ms", "t", ["m"], {"m": ["m"]}, [], small=True,
                          front_by="method")
    (front,) = [r for r in p.renderers if r.name == "method_front"]
    assert sorted(front.data_source.data["x"]) == [10.0, 40.0]
