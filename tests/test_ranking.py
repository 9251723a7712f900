"""The suite's answer (cloudbench.ranking, issue 36 item 4) on tables written in a few lines, every expectation
worked out by hand beside it: the cheapest configuration that reaches a target and its parameters, failures kept
as failures (a method that never reaches, a scene nobody reaches), the moving-sun rule, invalid rows, ties, the
profiles, the ranking and the verdict paragraph."""

from __future__ import annotations

import math
import re

import numpy as np
import pandas as pd
import pytest

from cloudbench import ranking
from cloudbench.errors import ParameterError


def trial(scene, method, cost, error, n, status="ok", needs_static="", fetches=None, **params):
    """One row as the search writes it; `fetches` defaults to ten times the frame time."""
    return {"scene": scene, "method": method, "status": status, "rel_l2": error, "frame_ms": cost,
            "fetches_per_pixel": 10.0 * cost if fetches is None else fetches, "study": f"{scene}/{method}",
            "trial": n, "needs_static": needs_static, **{f"param_{k}": v for k, v in params.items()}}


def table(*rows) -> pd.DataFrame:
    return pd.DataFrame(list(rows))


def one(c: pd.DataFrame, **where) -> pd.Series:
    hit = c
    for k, v in where.items():
        hit = hit[hit[k] == v]
    assert len(hit) == 1, where
    return hit.iloc[0]


# ---------------------------------------------------------------------------- cheapest


def test_the_cheapest_trial_that_reaches_wins_with_its_own_configuration():
    """At 1%, A's trials reaching it cost 20 (slices 128), 30 and 50 (the most accurate, slices 512): 20 wins,
    with its own parameters; the constant precision is in `params` but not in `config` (no knob), and B's steps
    column (NaN on A's rows) in neither. By fetches, the 30 ms trial is cheapest (150 fetches against 400)."""
    t = table(trial("s", "A", 10, 0.04, 0, slices=64, ratio=0.5, precision=32),
              trial("s", "A", 50, 0.001, 1, slices=512, ratio=0.3, precision=32),
              trial("s", "A", 30, 0.008, 2, fetches=150.0, slices=256, ratio=0.3, precision=32),
              trial("s", "A", 20, 0.009, 3, slices=128, ratio=0.5, precision=32),
              trial("s", "B", 5, 0.5, 0, steps=8))
    win = one(ranking.cheapest(t, targets=(0.01,)), method="A")
    assert win["reached"] and (win["cost"], win["rel_l2"], win["trial"], win["study"]) == (20.0, 0.009, 3, "s/A")
    assert win["params"] == {"precision": 32, "ratio": 0.5, "slices": 128}
    assert win["config"] == "ratio=0.5, slices=128"
    by_fetches = one(ranking.cheapest(t, targets=(0.01,), cost="fetches_per_pixel"), method="A")
    assert (by_fetches["cost"], by_fetches["trial"], by_fetches["config"]) == (150.0, 2, "ratio=0.3, slices=256")


def test_a_method_that_never_reaches_a_target_has_a_row_saying_so():
    """B's best is 3%: at 5% it reaches (cost 8), at 1% its row stays, unreached, at an infinite cost, with its
    best error; C, with no row on s2, is unreached there too, not left out. C's one trial has no knob (nothing
    differs between its trials): its config names every parameter it set."""
    t = table(trial("s1", "A", 10, 0.004, 0), trial("s1", "B", 8, 0.03, 0), trial("s1", "B", 12, 0.04, 1),
              trial("s1", "C", 9, 0.004, 0, steps=64, jitter="none"), trial("s2", "A", 10, 0.004, 0))
    c = ranking.cheapest(t, targets=(0.05, 0.01))
    assert len(c) == 2 * 3 * 2
    assert one(c, scene="s1", method="B", target=0.05)["cost"] == 8.0
    miss = one(c, scene="s1", method="B", target=0.01)
    assert not miss["reached"] and miss["cost"] == math.inf and miss["best_rel_l2"] == 0.03 and miss["config"] == ""
    assert miss["why"] == "best rel_l2 0.03 in 2 trials"
    assert one(c, scene="s1", method="C", target=0.05)["config"] == "jitter=none, steps=64"
    absent = one(c, scene="s2", method="C", target=0.05)
    assert not absent["reached"] and absent["why"] == "no trial" and math.isnan(absent["best_rel_l2"])


def test_invalid_refused_and_flawed_rows_never_win_or_make_a_front():
    """The three cheapest rows carry stale errors below every target but are invalid output, a method's problem
    and a refusal: the 40 ms trial wins and alone makes the front; D, with only such rows, reaches nothing and
    says why."""
    bad = [dict(trial("s", m, 1, 0.001, 0), invalid_output=True) for m in ("A", "D")]
    bad += [dict(trial("s", m, 2, 0.001, 1), problems="solve did not converge") for m in ("A", "D")]
    bad += [trial("s", m, 3, 0.001, 2, status="refused") for m in ("A", "D")]
    t = pd.DataFrame([*bad, trial("s", "A", 40, 0.009, 3)])
    c = ranking.cheapest(t, targets=(0.01,))
    assert (one(c, method="A")["cost"], one(c, method="A")["trial"]) == (40.0, 3)
    d = one(c, method="D")
    assert not d["reached"] and d["why"] == "no valid trial (1 refused, 1 invalid output, 1 with a problem)"
    front = ranking.pareto(t)
    assert list(front["method"]) == ["A"] and list(front["trial"]) == [3]


def test_a_moving_sun_leaves_out_configurations_that_need_the_sun_fixed():
    """Static: the 10 ms trial (needs the sun fixed) wins. Moving: it and the 12 ms one ("volume, sun") are out;
    the 15 ms one needs only the volume fixed and wins. The front follows the same rule."""
    t = table(trial("s", "A", 10, 0.008, 0, needs_static="sun", cache=True),
              trial("s", "A", 12, 0.007, 1, needs_static="volume, sun", cache=True),
              trial("s", "A", 15, 0.009, 2, needs_static="volume", cache=False),
              trial("s", "A", 25, 0.009, 3, cache=False))
    static = one(ranking.cheapest(t, targets=(0.01,), sun="static"), method="A")
    moving = one(ranking.cheapest(t, targets=(0.01,), sun="moving"), method="A")
    assert (static["cost"], static["config"]) == (10.0, "cache=True")
    assert (moving["cost"], moving["trial"], moving["config"]) == (15.0, 2, "cache=False")
    assert list(ranking.pareto(t, sun="moving")["trial"]) == [2]
    only_fixed = t[t["needs_static"].str.contains("sun")]
    assert one(ranking.cheapest(only_fixed, (0.01,), sun="moving"), method="A")["why"] == \
        "no valid trial (2 needing a fixed sun)"


def test_ties_within_a_method_and_between_methods():
    """Within A at 20 ms: the more accurate trial (0.006) wins; at equal cost and error the lower trial id, 2
    before 10 as numbers (not as text), whatever the row order. Between methods: A and B both cost 20 on s1,
    so both are cheapest there (rho(1) = 1/2 each, a tie counted for each)."""
    t = table(trial("s1", "A", 20, 0.009, 7), trial("s1", "A", 20, 0.006, 9), trial("s1", "B", 20, 0.009, 1),
              trial("s2", "A", 30, 0.002, 10), trial("s2", "A", 30, 0.002, 2), trial("s2", "B", 10, 0.002, 0))
    c = ranking.cheapest(t, targets=(0.01,))
    assert one(c, scene="s1", method="A")["trial"] == 9
    assert one(c, scene="s2", method="A")["trial"] == 2
    assert ranking.fastest(t, 0.01).to_dict() == {"A": 0.5, "B": 1.0}
    r = ranking.ratios(t, 0.01)
    assert r.loc["s1"].to_dict() == {"A": 1.0, "B": 1.0} and r.loc["s2"].to_dict() == {"A": 3.0, "B": 1.0}


# ---------------------------------------------------------------------------- fronts


def test_pareto_front_per_scene_and_method():
    """A on s1: 10/5%, 20/2% and 40/1% are the front; 15/6% is dominated, 20/3% loses to 20/2% at equal cost
    (listed first on purpose), and the invalid 5/0.1% is never on it. A on s2 and B on s1 are fronts of their
    own: B's 12/4% is not dominated by A's rows."""
    t = table(trial("s1", "A", 10, 0.05, 0), trial("s1", "A", 20, 0.03, 1), trial("s1", "A", 20, 0.02, 2),
              trial("s1", "A", 15, 0.06, 3), trial("s1", "A", 40, 0.01, 4),
              dict(trial("s1", "A", 5, 0.001, 5), invalid_output=True),
              trial("s2", "A", 50, 0.3, 0), trial("s1", "B", 12, 0.04, 0))
    front = ranking.pareto(t)
    got = {k: list(g["trial"]) for k, g in front.groupby(["scene", "method"])}
    assert got == {("s1", "A"): [0, 2, 4], ("s1", "B"): [0], ("s2", "A"): [0]}


def test_a_re_timed_winner_is_costed_at_its_re_timing_and_is_no_candidate_itself():
    """A wins 1% on s at 10 ms in the search, B at 12 ms; re-timed, A's 10 ms is 16 and 18 (median 17): B is then
    the cheaper, by A's independent timing, not by the low draw that chose it. A's re-timing rows are no trials:
    one at 1 ms does not win, and the count of A's trials stays 2. The choice stays on the search costs: A's 0.5%
    winner re-timed at 1 ms does not become its 1% winner (that would select on the re-timings' noise)."""
    def keyed(row, key):
        return {**row, "cell_key": key}

    t = table(keyed(trial("s", "A", 10, 0.009, 0, slices=64), "a0"),
              keyed(trial("s", "A", 40, 0.004, 1, slices=512), "a1"),
              keyed(trial("s", "B", 12, 0.008, 0, steps=64), "b0"),
              {**trial("s", "A", 16, 0.009, 0, slices=64), "retime_of": "a0"},
              {**trial("s", "A", 18, 0.009, 0, slices=64), "retime_of": "a0"},
              {**trial("s", "A", 1, 0.004, 1, slices=512), "retime_of": "a1"})
    c = ranking.cheapest(t, targets=(0.01, 0.005))
    a, b = one(c, method="A", target=0.01), one(c, method="B", target=0.01)
    assert (a["cost"], a["search_cost"], a["retimed"], a["trial"], a["cell_key"], a["trials"]) == (
        17.0, 10.0, 2, 0, "a0", 2)
    assert (b["cost"], b["search_cost"], b["retimed"]) == (12.0, 12.0, 0)
    assert (one(c, method="A", target=0.005)["cost"], one(c, method="A", target=0.005)["trial"]) == (1.0, 1)
    assert list(ranking.ranking(t, 0.01)["method"]) == ["B", "A"]
    assert set(ranking.pareto(t)["frame_ms"]) == {10, 40, 12}  # the front is the search's, never a re-timing


# ---------------------------------------------------------------------------- profiles and ranking


def _three_scenes():
    """At 1%: A costs 10, 40, 30 on s1, s2, s3; B 20, 10 and never on s3 (best 5%).
    r: s1 A 1, B 2; s2 A 4, B 1; s3 A 1, B inf."""
    return table(trial("s1", "A", 10, 0.008, 0), trial("s1", "B", 20, 0.009, 0),
                 trial("s2", "A", 40, 0.004, 0), trial("s2", "B", 10, 0.01, 0),
                 trial("s3", "A", 30, 0.002, 0), trial("s3", "B", 5, 0.05, 0))


def test_a_profile_counts_a_method_that_never_reaches_as_failing():
    """rho_A: 2/3 at 1 and 2, 1 at 4. rho_B: 1/3 at 1, 2/3 at 2, 4 and inf: s3, which B never reaches, stays in
    its denominator. The default taus are 1, every finite ratio (2, 4) and inf."""
    p = ranking.performance_profile(_three_scenes(), 0.01)
    got = {(m, tau): f for m, tau, f in p[["method", "tau", "fraction"]].itertuples(index=False)}
    third = 1 / 3
    assert got == pytest.approx({("A", 1.0): 2 * third, ("A", 2.0): 2 * third, ("A", 4.0): 1.0, ("A", math.inf): 1.0,
                                 ("B", 1.0): third, ("B", 2.0): 2 * third, ("B", 4.0): 2 * third,
                                 ("B", math.inf): 2 * third})
    assert ranking.reaches(_three_scenes(), 0.01).to_dict() == pytest.approx({"A": 1.0, "B": 2 * third})
    assert set(p["target"]) == {0.01} and set(p["sun"]) == {"static"}


def test_a_scene_no_method_reaches_stays_in_every_denominator():
    """On s4 both methods reach only 5%: at 1% every ratio there is inf and rho_A(inf) = 3/4, not 1. It stays a
    scene both fail, in the profile and in the ranking's counts."""
    t = pd.concat([_three_scenes(), table(trial("s4", "A", 10, 0.05, 0), trial("s4", "B", 10, 0.04, 0))])
    r = ranking.ratios(t, 0.01)
    assert list(r.index) == ["s1", "s2", "s3", "s4"] and np.isinf(r.loc["s4"]).all()
    assert ranking.reaches(t, 0.01).to_dict() == pytest.approx({"A": 0.75, "B": 0.5})
    rank = ranking.ranking(t, 0.01).set_index("method")
    assert rank.loc["A", "scenes"] == 4 and rank.loc["A", "reached_scenes"] == 3
    # at 5% s4 is reached by both, at equal cost: a tie on it
    assert ranking.ratios(t, 0.05).loc["s4"].to_dict() == {"A": 1.0, "B": 1.0}


def test_the_ranking_orders_by_rho_at_1_then_the_larger_taus_and_shares_a_rank_on_a_tie():
    """_three_scenes at 1% with C, a copy of A under another name: A and C are cheapest on s1 and s3 (2/3), B
    on s2 (1/3). A and C tie at every tau: both rank 1, listed by name; B is third. E (15 on s1: r 1.5) and F
    (45, 50, 100: r 4.5, 5, 3.3) are cheapest nowhere; E is within 2x on one scene, F on none though F reaches
    all three: rho(2) decides before rho(inf), E fourth, F fifth."""
    t = _three_scenes()
    t = pd.concat([t, t[t["method"] == "A"].assign(method="C"),
                   table(trial("s1", "E", 15, 0.005, 0), trial("s1", "F", 45, 0.005, 0),
                         trial("s2", "F", 50, 0.005, 0), trial("s3", "F", 100, 0.005, 0))])
    rank = ranking.ranking(t, 0.01)
    assert list(zip(rank["method"], rank["rank"])) == [("A", 1), ("C", 1), ("B", 3), ("E", 4), ("F", 5)]
    e, f = rank.set_index("method").loc["E"], rank.set_index("method").loc["F"]
    assert (e["within_2x"], e["reaches"]) == pytest.approx((1 / 3, 1 / 3))
    assert (f["within_2x"], f["reaches"]) == pytest.approx((0.0, 1.0))


# ---------------------------------------------------------------------------- the verdict


def _verdict_table(b_on_s1=15.0):
    """A: 10 on s1, 30 on s2, on s3 10 with the sun fixed or 50 without. B: b_on_s1 on s1, 20 on s2 at 1.5%
    (reaches 2%, never 1%), 40 on s3."""
    return table(trial("s1", "A", 10, 0.008, 0), trial("s2", "A", 30, 0.008, 0),
                 trial("s3", "A", 10, 0.008, 0, needs_static="sun"), trial("s3", "A", 50, 0.008, 1),
                 trial("s1", "B", b_on_s1, 0.008, 0), trial("s2", "B", 20, 0.015, 0), trial("s3", "B", 40, 0.008, 0))


INTRO = ("Over 3 scenes, ranked by frame_ms of each method's cheapest configuration that reaches each rel_l2 target "
         "(Dolan and Moré's profiles; a method that never reaches a target counts as failing it).")


def test_the_verdict_is_written_from_the_tables():
    """By hand. 2% static: r s1 A 1 B 1.5, s2 B 1 A 1.5, s3 A 1 B 4: A cheapest on 2, within 2x on 3. 2% moving
    (A's s3 is 50): s3 B 1 A 1.25: B cheapest on 2 (s2, s3), within 2x on 3. 1% static: B never reaches s2, so A
    is cheapest on all 3; moving: B wins s3, A cheapest on 2, within 2x on 3. B's miss: 1% on s2, best 1.5%.
    Then B costs 5 on s1: at 2% static B is cheapest on s1 and s2, within 2x on those 2 (4x on s3)."""
    v = ranking.verdict(_verdict_table(), targets=(0.01, 0.02))
    assert v == " ".join([
        INTRO,
        "To reach 2% with a static sun, A is cheapest on 2 of 3 scenes (within 2x of the cheapest on 3); with a "
        "moving sun, B is cheapest on 2 of 3 scenes (within 2x of the cheapest on 3).",
        "To reach 1% with a static sun, A is cheapest on 3 of 3 scenes (within 2x of the cheapest on 3); with a "
        "moving sun, A is cheapest on 2 of 3 scenes (within 2x of the cheapest on 3).",
        "B never reaches 1% on s2 (best 1.5%)."])
    # A cheapest on s1 (10 against 15), B on s2 (20 against 100): a tie on scenes won, B within 2x on both
    tie = table(trial("s1", "A", 10, 0.008, 0), trial("s1", "B", 15, 0.008, 0),
                trial("s2", "A", 100, 0.008, 0), trial("s2", "B", 20, 0.008, 0))
    assert ("To reach 1% with a static sun, B is cheapest on 1 of 2 scenes, tied there with A, and ranks first on "
            "the profile's larger factors (within 2x of the cheapest on 2)") in ranking.verdict(tie, targets=(0.01,))
    changed = ranking.verdict(_verdict_table(b_on_s1=5.0), targets=(0.01, 0.02))
    assert "To reach 2% with a static sun, B is cheapest on 2 of 3 scenes (within 2x of the cheapest on 2);" in changed
    assert ranking.verdict(_verdict_table(), targets=(0.01, 0.02)) == v  # deterministic


def test_the_verdict_names_scenes_no_method_reaches_and_says_when_the_sun_changes_nothing():
    """No needs_static column: every target says "the same with a moving sun". At 1%, r s1 A 1 B 2, s2 A 2 B 1:
    A and B tie at every tau (each cheapest on 1, within 2x on 2). On s2 the best is 0.8%: nobody reaches 0.5%
    there; at 0.5% A is cheapest on s1, the one scene reached."""
    t = table(trial("s1", "A", 10, 0.004, 0), trial("s1", "B", 20, 0.004, 0),
              trial("s2", "A", 20, 0.008, 0), trial("s2", "B", 10, 0.009, 0)).drop(columns="needs_static")
    v = ranking.verdict(t, targets=(0.01, 0.005))
    assert v == " ".join([
        INTRO.replace("3 scenes", "2 scenes"),
        "To reach 1% with a static sun, A and B are each cheapest on 1 of 2 scenes (each within 2x of the cheapest "
        "on 2); the same with a moving sun.",
        "To reach 0.5% with a static sun, A is cheapest on 1 of 2 scenes (within 2x of the cheapest on 1); the same "
        "with a moving sun.",
        "No method reaches 0.5% on s2."])


# ---------------------------------------------------------------------------- bad input and the plot


@pytest.mark.parametrize("call, message", [
    (lambda t: ranking.cheapest(t, sun="sometimes"), "sun must be one of static, moving, not 'sometimes'"),
    (lambda t: ranking.cheapest(t, cost="ms"), "cost 'ms' is not a column"),
    (lambda t: ranking.cheapest(t, targets=(0.01, 0)), "target 0 is not an error above 0"),
    (lambda t: ranking.cheapest(t.assign(needs_static=1), sun="moving"), "needs_static 1 is not a string"),
    (lambda t: ranking.performance_profile(t, 0.01, taus=(0.5, 1)), "tau 0.5 is below 1"),
])
def test_bad_input_is_one_error_naming_the_field_and_value(call, message):
    with pytest.raises(ParameterError, match=re.escape(message)):
        call(_three_scenes())


def test_the_profile_plot_draws_every_method_including_one_that_never_reaches(tmp_path):
    """G never reaches 1% anywhere: its line is drawn, flat at 0; B's ends at rho_B(inf) = 2/3."""
    from matplotlib.figure import Figure

    t = pd.concat([_three_scenes(), table(trial("s1", "G", 1, 0.5, 0))])
    profile = ranking.performance_profile(t, 0.01)
    ax = Figure().subplots()
    ranking._draw_profile(ax, profile)
    lines = {line.get_label(): line.get_ydata() for line in ax.get_lines()}
    assert sorted(lines) == ["A", "B", "G"]
    assert np.all(lines["G"] == 0.0) and lines["B"][-1] == pytest.approx(2 / 3)
    assert ranking.profile_plot(profile, tmp_path / "profile.png") == "![profile](profile.png)"
    assert (tmp_path / "profile.png").stat().st_size > 1000


def test_a_cost_of_zero_reaches_nothing():
    """A timer or counter that did not run gives 0: such a row is no result (it would have no ratio to the
    cheapest), so it never wins and never makes a profile."""
    t = pd.DataFrame({"scene": ["s1", "s1"], "method": ["A", "B"], "rel_l2": [0.001, 0.001],
                      "frame_ms": [0.0, 4.0], "status": "ok", "trial": [0, 1]})
    assert list(ranking.valid_rows(t)) == [False, True]
    c = ranking.cheapest(t, (0.01,))
    assert c.set_index("method").loc["A", "reached"] == False  # noqa: E712 (a numpy bool)
    assert ranking.fastest(t, 0.01).to_dict() == {"A": 0.0, "B": 1.0}


def test_an_automatic_setting_is_shown_with_what_it_resolved_to():
    """svs's shadow_resolution = 0 is auto; the row's stat_shadow_resolution is what it chose (512): the winning
    configuration says both, and a stat equal to its parameter adds nothing."""
    t = table({**trial("s", "A", 10, 0.009, 0, slices=64, shadow_resolution=0), "stat_shadow_resolution": 512},
              {**trial("s", "A", 20, 0.004, 1, slices=128, shadow_resolution=256), "stat_shadow_resolution": 256})
    c = ranking.cheapest(t, targets=(0.01, 0.005))
    assert one(c, target=0.01)["config"] == "shadow_resolution=0 (resolved 512), slices=64"
    assert one(c, target=0.01)["resolved"] == {"shadow_resolution": 512}
    assert one(c, target=0.005)["config"] == "shadow_resolution=256, slices=128"
