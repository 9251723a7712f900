"""The tutorial's executor (examples/execute_notebook.py, which CI runs on examples/tutorial.py through .ci/docs):
an executed copy with its outputs where every cell runs, a failure and nothing written where one raises; and the
results site's index linking the tutorial and the API reference once they are there."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXECUTE = ROOT / "examples" / "execute_notebook.py"
TUTORIAL = ROOT / "examples" / "tutorial.py"


def _execute(source: Path, out: Path):
    return subprocess.run([sys.executable, str(EXECUTE), str(source), str(out)], capture_output=True, text=True,
                          timeout=600, cwd=source.parent)


def test_a_planted_error_in_the_tutorial_fails_and_writes_nothing(tmp_path):
    """The tutorial itself, with one cell that raises planted after its first code cell, the imports (so the
    test does not pay for the renders after it)."""
    text = TUTORIAL.read_text()
    imports = text.index("# %%\n")  # the first code cell ("# %% [markdown]" cells do not match)
    after = text.index("# %%", imports + 5)
    planted = text[:after] + '# %%\nraise RuntimeError("planted in the tutorial")\n\n' + text[after:]
    source = tmp_path / "tutorial.py"
    source.write_text(planted)
    done = _execute(source, tmp_path / "site")
    assert done.returncode == 1
    assert "planted in the tutorial" in done.stderr and "nothing written" in done.stderr
    assert not (tmp_path / "site").exists() or not any((tmp_path / "site").iterdir())


def test_a_notebook_that_runs_is_written_with_its_outputs(tmp_path):
    source = tmp_path / "small.py"
    source.write_text("# %% [markdown]\n# A small notebook\n\n# %%\nimport cloudbench as cb\n"
                      "print('methods:', len(cb.methods()))\n")
    done = _execute(source, tmp_path / "site")
    assert done.returncode == 0, done.stderr
    html = (tmp_path / "site" / "small.html").read_text()
    assert "methods: " in html and (tmp_path / "site" / "small.ipynb").exists()


def test_the_site_index_links_the_tutorial_and_the_api_reference_where_they_are(tmp_path):
    from cloudbench.site import build_site

    root = tmp_path / "site"
    build_site({}, root, quick=True)
    assert "tutorial.html" not in (root / "index.html").read_text()  # no link to a page that is not there
    (root / "api").mkdir()
    (root / "tutorial.html").write_text("<html></html>")
    (root / "api" / "index.html").write_text("<html></html>")
    build_site({}, root, quick=True)
    index = (root / "index.html").read_text()
    assert 'href="tutorial.html"' in index and 'href="api/index.html"' in index


def test_every_override_with_brackets_in_the_docs_and_the_help_is_quoted():
    """`-s camera.resolution=[128,128]` unquoted is an error in zsh ("no matches found") and a glob in bash: every
    shown command quotes it. Planted: one unquoted example in README.md is caught by name and line."""
    import re

    from cloudbench.cli import build_parser

    unquoted = re.compile(r"-[sp]\s+[A-Za-z_][\w.]*=[^\s\"']*[\[{*?]")  # help text wraps: \s+
    texts = {p.relative_to(ROOT): p.read_text() for p in [ROOT / "README.md", *(ROOT / "docs").rglob("*.md"),
                                                          *(ROOT / "examples").rglob("*.py"),
                                                          *(ROOT / ".ci").glob("*")] if p.is_file()}
    texts["cloudbench render --help"] = build_parser()._subparsers._group_actions[0].choices["render"].format_help()
    found = [f"{name}:{text[:m.start()].count(chr(10)) + 1}: {m.group()}" for name, text in texts.items()
             for m in unquoted.finditer(text)]
    assert not found, found


def test_the_tutorial_shows_the_images_as_preview_png_does(monkeypatch):
    """The tutorial's figure, run with renders stood in by images bright at the top: each panel is the display
    transform of preview.png (`imageio.preview`), row 0 at the top as preview.png has it. Before, the tutorial
    drew with origin="lower" (the cloud upside down) and a gamma of its own."""
    from types import SimpleNamespace

    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import cloudbench as cb
    from cloudbench.imageio import display_srgb, preview

    exposure = cb.load_scene("cumulus", ["camera.resolution=[64,64]"]).exposure
    top = np.zeros((64, 64, 3), np.float32)
    top[:8] = 0.3 * 2.0**-exposure  # the top rows bright: upside down is not the same image; below the clip,
    top[:4] = 0.02 * 2.0**-exposure  # in two levels, where sRGB and a gamma of 2.2 differ
    images = {"svs": top, "behrens_ratering": 0.8 * top}
    transmittance = np.ones((64, 64), np.float32)

    def render(scene, method, **params):
        return SimpleNamespace(radiance=images[method], transmittance=transmittance, timings={"frame_ms": 1.0},
                               stats={"memory_bytes": 0})

    monkeypatch.setattr(cb, "render", render)
    monkeypatch.setattr(cb, "compare", lambda r, ref: {"rel_l2": 0.1, "delta_e_mean": 1.0})
    monkeypatch.setattr(plt, "show", lambda: None)
    text = TUTORIAL.read_text()
    figure = text.index("ax.imshow")
    namespace: dict = {}
    for cell in text[:text.index("# %%", figure)].split("# %%")[1:]:
        if not cell.startswith(" [markdown]"):
            exec(compile(cell, str(TUTORIAL), "exec"), namespace)
    scene = namespace["scene"]
    expected = [preview(scene, images["svs"], transmittance), preview(scene, images["behrens_ratering"], transmittance),
                display_srgb(np.abs(images["svs"] - images["behrens_ratering"]), scene.exposure)]
    axes = plt.gcf().axes
    assert len(axes) == 3
    for ax, want in zip(axes, expected):
        (shown,) = ax.get_images()
        assert shown.origin == "upper", ax.get_title()
        assert np.allclose(np.asarray(shown.get_array()), want), ax.get_title()
    plt.close("all")


# The documentation's figures against the committed tables (cloudbench/docfigures.py, `report --check-docs`).

def _git(root, *args) -> str:
    return subprocess.run(["git", "-c", "user.name=toy", "-c", "user.email=toy@example.org", *args], cwd=root,
                          check=True, capture_output=True, text=True).stdout.strip()


def _toy(tmp_path, text: str, files: dict | None = None):
    """A git repository of one committed experiment, `toy` (rel_l2 0.001093 for method a, 0.25 for b), with
    `files` ({path: text}) committed beside it, and one checked doc; `{head}` in the text is the commit."""
    import pandas as pd

    from cloudbench import docfigures

    (tmp_path / "results" / "toy").mkdir(parents=True)
    pd.DataFrame({"method": ["a", "b"], "rel_l2": [0.001093, 0.25], "frame_ms": [12.4, 30.0],
                  "commit": "0123456789ab", "date": "2026-12-22", "cpu": "toy"}).to_parquet(
        tmp_path / "results" / "toy" / "table.parquet")
    for name, content in (files or {}).items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(content)
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "add", ".")
    _git(tmp_path, "commit", "-q", "-m", "toy")
    text = text.replace("{head}", _git(tmp_path, "rev-parse", "HEAD")[:7])
    (tmp_path / "doc.md").write_text(f"{docfigures._CHECK_START}\n{text}\n{docfigures._CHECK_END}\n")
    return docfigures.check(tmp_path, ["doc.md"])


def test_the_docs_figures_agree_with_the_committed_tables():
    from cloudbench import docfigures
    from cloudbench.experiment import doc_blocks

    assert docfigures.check(ROOT, blocks=doc_blocks()) == []
    readme = (ROOT / "README.md").read_text()
    assert readme.count("<!-- fig ") > 100  # the results section is tagged, not skipped
    assert readme.index(docfigures._CHECK_START) < readme.index("## Quick start") and readme.rstrip().endswith(
        docfigures._CHECK_END) and readme.count(docfigures._CHECK_START) == 1  # the README is checked whole
    design = (ROOT / "docs" / "design.md").read_text()  # the design document is checked whole
    assert design.index(docfigures._CHECK_START) < design.index("## 1. ") and design.rstrip().endswith(
        docfigures._CHECK_END) and design.count(docfigures._CHECK_START + "\n") == 1  # (§8.6 quotes it)


def test_a_tagged_figure_edited_by_hand_in_the_readme_fails(tmp_path):
    from cloudbench import docfigures
    from cloudbench.experiment import doc_blocks

    text = (ROOT / "README.md").read_text()
    tag = '0.0069<!-- fig animation: one(largest_jump, method="svs", sequence="orbit") -->'
    assert tag in text
    planted = text.replace(tag, tag.replace("0.0069", "0.0079"))
    problems = docfigures.check_text(planted, "README.md", docfigures.Tables(ROOT), ROOT, doc_blocks())
    line = planted[:planted.index("0.0079<!--")].count("\n") + 1
    assert [str(p) for p in problems] == [f"README.md:{line}: 0.0079 written, the table (results/animation) says "
                                          "0.00694362"]


def test_the_cli_names_the_file_line_and_both_values(tmp_path):
    # a clone (sharing the objects): the check reads the tables git tracks and the commits the tags name
    _git(tmp_path, "clone", "-q", "--shared", str(ROOT), "repo")
    repo = tmp_path / "repo"
    (repo / "docs" / "design.md").write_text((ROOT / "docs" / "design.md").read_text())
    readme = (ROOT / "README.md").read_text()
    (repo / "README.md").write_text(readme.replace("0.65%<!-- fig fig4:", "0.75%<!-- fig fig4:"))
    done = subprocess.run([sys.executable, "-m", "cloudbench.cli", "report", "--check-docs"], capture_output=True,
                          text=True, cwd=repo, timeout=120)
    assert done.returncode == 1, done.stdout + done.stderr
    assert "README.md:" in done.stderr and "0.75% written, the table (results/fig4) says 0.654" in done.stderr


def test_an_untagged_result_in_a_checked_region_fails(tmp_path):
    problems = _toy(tmp_path, "SVS is at 0.42% now, in 31 ms a frame (64x64, 200 slices, 4096 spp, 2026-12-22).")
    assert [p.message.split(":")[0] for p in problems] == ["0.42", "31"]
    assert all(p.line == 2 for p in problems)


def test_checking_docs_that_are_not_there_is_one_clear_error(tmp_path):
    from cloudbench import docfigures
    from cloudbench.errors import CloudbenchError

    with pytest.raises(CloudbenchError, match="README.md: not found under .* the repository's root"):
        docfigures.check(tmp_path)


def test_a_span_tag_covers_its_own_sentence_only(tmp_path):
    """A `measured` tag accounts for the numbers of its sentence; a figure copied into the sentence before it is
    still a figure with no source."""
    assert _toy(tmp_path, "Timings vary by 25 to 50% between runs<!-- measured {head} -->.") == []
    (bad,) = _toy(tmp_path / "x", "SVS runs at 4.2 fps here. Timings vary by 25 to 50%<!-- measured {head} -->.")
    assert bad.message.startswith("4.2: a number in a checked region with no figure tag")


def test_markers_and_tags_quoted_in_code_are_text(tmp_path):
    """The docs that describe the syntax quote it: `<!-- fig EXPERIMENT: ... -->` in code is no tag, and a quoted
    `<!-- figures: end -->` does not end the checked region."""
    problems = _toy(tmp_path, "Write `<!-- fig EXPERIMENT: EXPRESSION -->`, `<!-- probe docs/probes/NAME.py COMMIT -->`"
                    " or `<!-- figures: end -->`, and 0.42 is still checked.")
    assert [p.message.split(":")[0] for p in problems] == ["0.42"]


def test_a_number_outside_a_checked_region_is_not_read(tmp_path):
    from cloudbench import docfigures

    (tmp_path / "results").mkdir()
    (tmp_path / "doc.md").write_text("SVS is at 0.42% now.\n")
    assert docfigures.check(tmp_path, ["doc.md"]) == []


def test_a_figure_is_compared_at_the_precision_written(tmp_path):
    from cloudbench.docfigures import agrees

    assert agrees("0.00109", 0.001093) and not agrees("0.00119", 0.001093)
    assert agrees("0.109", 0.001093, percent=True) and not agrees("0.12", 0.001093, percent=True)
    assert agrees("12", 12.4) and not agrees("12.0", 12.4) and not agrees("1.2", float("nan"))
    assert _toy(tmp_path, '0.00109<!-- fig toy: one(rel_l2, method="a") -->') == []
    (bad,) = _toy(tmp_path / "x", 'at 0.00119<!-- fig toy: one(rel_l2, method="a") --> rel-L2')
    assert bad.message == "0.00119 written, the table (results/toy) says 0.001093"
    assert _toy(tmp_path / "y", '0.109%<!-- fig toy: one(rel_l2, method="a") -->, 2.4x<!-- fig toy: '
                "one(frame_ms, method='b') / one(frame_ms, method='a') -->, 12 ms<!-- fig toy: min(frame_ms) -->") == []


def test_a_tag_that_selects_nothing_or_too_much_or_reaches_outside_its_grammar_fails(tmp_path):
    problems = _toy(tmp_path, '1<!-- fig toy: one(rel_l2) --> 2<!-- fig toy: one(rel_l2, method="c") --> '
                    '3<!-- fig toy: __import__("os").getpid() --> 4<!-- fig nothing: count() -->')
    messages = [p.message for p in problems]
    assert "holds 2 values, not one" in messages[0] and "no row where {'method': 'c'}" in messages[1]
    assert "is not part of the tag grammar" in messages[2] and "'nothing' has no committed table" in messages[3]


def test_probe_and_measured_tags_name_a_file_and_a_commit(tmp_path):
    problems = _toy(tmp_path, "303.1 ms<!-- probe docs/probes/none.py {head} --> 4.2x<!-- measured soon -->"
                    " 0.7%<!-- measured {head} -->")
    assert [p.message for p in problems] == ["probe tag names 'docs/probes/none.py', which is not a file",
                                             "measured tag '<!-- measured soon -->': want the commit it was "
                                             "measured at (a hash)"]


def test_a_stale_generated_block_fails_and_write_docs_brings_it_current(tmp_path):
    from cloudbench import docfigures

    assert _toy(tmp_path, "<!-- generated: runs -->\n| stale |\n<!-- end generated -->") != []
    assert docfigures.write(tmp_path, ["doc.md"]) == ["doc.md"]
    assert docfigures.check(tmp_path, ["doc.md"]) == []
    assert "| [toy](results/toy/report.md) | 0123456 | 2026-12-22 | toy | 2 | not recorded |" in (
        tmp_path / "doc.md").read_text()


def test_only_the_tables_git_tracks_are_read(tmp_path):
    """CI's quick runs write results/*-quick/ (gitignored) before the docs stage: the runs block and the tags read
    the committed tables only, and a tag naming an untracked one fails."""
    import pandas as pd

    from cloudbench import docfigures
    from cloudbench.errors import CloudbenchError

    bare, tmp_path = tmp_path / "bare", tmp_path / "repo"
    _toy(tmp_path, "")
    (tmp_path / "results" / "x-quick").mkdir()
    pd.DataFrame({"method": ["a"], "rel_l2": [0.5], "commit": "fedcba987654", "date": "2026-12-23",
                  "cpu": "quick"}).to_parquet(tmp_path / "results" / "x-quick" / "table.parquet")
    (tmp_path / "results" / "x-quick" / "harness.json").write_text('{"wall_s": 5.0}')
    runs = docfigures._runs(tmp_path)
    assert "toy" in runs and "x-quick" not in runs
    (tmp_path / "doc.md").write_text(f"{docfigures._CHECK_START}\n<!-- generated: runs -->\n{runs}\n"
                                     f"<!-- end generated -->\n0.5<!-- fig x-quick: one(rel_l2) -->\n\n"
                                     f"5<!-- fig x-quick: harness(wall_s) -->\n{docfigures._CHECK_END}\n")
    problems = docfigures.check(tmp_path, ["doc.md"])
    assert [p.line for p in problems] == [7, 9]
    assert all("x-quick" in p.message and "no committed table" in p.message for p in problems)
    bare.mkdir()  # not a git checkout: one clear error
    with pytest.raises(CloudbenchError, match="git ls-files .* from a git checkout"):
        docfigures._runs(bare)


def test_a_number_glued_to_its_unit_is_one_number(tmp_path):
    """4.1x was read as 4 (then taken for a version's) and 12.5ms not at all: both are results to tag; a
    dimension, a hash and a setting stay no result."""
    problems = _toy(tmp_path, "SVS is 9.87x faster than BR. A frame costs 12.5ms, 3.7% of it in 64x64 and "
                    "128x128x64 (8-bit, 3-D, 200 slices, 4096spp, 8c7098f).")
    assert [p.message.split(":")[0] for p in problems] == ["9.87", "12.5", "3.7"]
    assert _toy(tmp_path / "x", 'SVS is 2.4x<!-- fig toy: one(frame_ms, method="b") / one(frame_ms, method="a") '
                "--> faster.") == []
    assert _toy(tmp_path / "y", "The 95th percentile at 05130ed, 4x slices, Dr.Jit 1.5, version 10.0.") == []
    (bad,) = _toy(tmp_path / "z", "A ratio of 1 : 3 or 1:3 or 1/3, where a label's colon (64x64x32: 0.33 s) is none.")
    assert bad.message.startswith("0.33: a number")


def test_a_code_span_may_wrap_a_line(tmp_path):
    """Read a line at a time, the backticks of a wrapped span paired across the prose between two spans."""
    (bad,) = _toy(tmp_path, "Run (`cloudbench render\n--frame K` at 4.5 fps, `seed`) and `f = 3.5`.")
    assert bad.message.startswith("4.5: a number") and bad.line == 3


def test_a_list_items_indented_paragraph_is_prose(tmp_path):
    """Markdown reads an indented paragraph after a list item as the item's; an indented block after prose and a
    fenced block stay code."""
    tagged = _toy(tmp_path, '1. An item.\n\n    SVS is within 9.99%<!-- fig toy: one(rel_l2, method="a") -->.')
    assert [p.message for p in tagged] == ["9.99% written, the table (results/toy) says 0.1093%"]
    for i, item in enumerate(["1.", "-", "*", "+"]):
        (bad,) = _toy(tmp_path / str(i), f"{item} An item.\n\n    SVS is within 9.99% here.\n")
        assert bad.message.startswith("9.99: a number") and bad.line == 4
    assert _toy(tmp_path / "code", "Prose.\n\n    f = 3.5 * 7.25\n\n```\n- 4.5\n\n    8.5\n```\n") == []


def test_a_span_tag_names_a_commit_of_the_repository(tmp_path):
    (bad, probe) = _toy(tmp_path, "4.2x<!-- measured deadbee --> and 3.1%<!-- probe doc.md 0badc0de -->.")
    assert bad.line == 2 and bad.message == "measured tag '<!-- measured deadbee -->': deadbee is no commit here"
    assert probe.message == "probe tag '<!-- probe doc.md 0badc0de -->': 0badc0de is no commit here"


def test_a_shallow_clone_checks_every_figure_but_says_the_commits_are_unverified(tmp_path, capsys):
    """A clone with --depth 1 lacks the commits the tags name: it cannot tell a real one from a made-up one, so it
    says so once, and still checks every figure against its table (a wrong one fails there as anywhere)."""
    from cloudbench import docfigures

    full = tmp_path / "full"
    full.mkdir()
    assert _toy(full, "x") == []
    first = _git(full, "rev-parse", "HEAD")[:7]
    (full / "later.txt").write_text("a second commit, so that the first is not in a clone of depth 1")
    _git(full, "add", ".")
    _git(full, "commit", "-q", "-m", "later")
    shallow = tmp_path / "shallow"
    _git(tmp_path, "clone", "-q", "--depth", "1", full.as_uri(), str(shallow))
    doc = shallow / "doc.md"
    good = f"4.2x<!-- measured {first} --> and 0.1093%<!-- fig toy: one(rel_l2, method=\"a\") -->."
    doc.write_text(f"{docfigures._CHECK_START}\n{good}\n{docfigures._CHECK_END}\n")
    assert docfigures.check(shallow, ["doc.md"]) == []
    assert "1 commits the measured and probe tags name are not in its history" in capsys.readouterr().err
    doc.write_text(doc.read_text().replace("0.1093%", "0.1193%"))
    (problem,) = docfigures.check(shallow, ["doc.md"])
    assert "0.1193% written" in problem.message


def test_const_and_threshold_tags_read_the_code_and_the_thresholds(tmp_path):
    files = {"experiments/x.py": "import math\n\nBIAS = 0.36  # a comment\nNAMED: float = 1 / 3\n",
             "experiments/thresholds.toml": '[[check]]\nname = "gate"\nmax = 0.0050  # measured 0.0033\n'}
    good = ("a bias of 0.36<!-- const experiments/x.py:BIAS -->, a third, 0.333<!-- const experiments/x.py:NAMED -->"
            ", at most 0.0050<!-- threshold gate -->")
    assert _toy(tmp_path, good, files) == []
    bad = _toy(tmp_path / "x", "0.37<!-- const experiments/x.py:BIAS --> 0.0060<!-- threshold gate --> "
               "1.5<!-- const experiments/x.py:NONE --> 2.5<!-- threshold none --> 3.5<!-- const nofile.py:A -->",
               files)
    assert [p.message for p in bad] == [
        "0.37 written, experiments/x.py:BIAS says 0.36",
        "0.0060 written, the threshold 'gate' (experiments/thresholds.toml) says 0.005",
        "const tag '<!-- const experiments/x.py:NONE -->': experiments/x.py has no top-level NONE = <number>",
        "threshold tag '<!-- threshold none -->': experiments/thresholds.toml has no case 'none' with a max",
        "const tag '<!-- const nofile.py:A -->': nofile.py is not a file"]


def test_every_bad_tag_is_one_problem_naming_its_line(tmp_path):
    """Before, harness(nope) raised KeyError and report() on a cell holding a unit ValueError, out of the check."""
    files = {"results/toy/harness.json": '{"wall_s": 12.0}',
             "results/toy/report.md": "| method | ms |\n|:--|--:|\n| a | 12 ms |\n\n---\nRows: 2. "
                                      "Commit(s): 0123456789ab. Renderer(s): toy. CPU: toy.\n"}
    problems = _toy(tmp_path, "12<!-- fig toy: harness(nope) -->\n\n12<!-- fig toy: report(ms, method=\"a\") -->\n"
                    "\n12<!-- fig toy: min(rel_l2, method__gt=\"x\") -->", files)
    assert [p.line for p in problems] == [2, 4, 6]
    assert "harness(nope)" in problems[0].message and "'nope'" in problems[0].message
    assert "report(ms" in problems[1].message and "'12 ms'" in problems[1].message
    assert "min(rel_l2" in problems[2].message


def test_a_report_read_by_a_tag_agrees_with_its_table(tmp_path):
    """The footer's rows and commits tie report.md to table.parquet; a report left from another run fails."""
    report = ("| method | rel_l2 |\n|:--|--:|\n| a | 0.0011 |\n\n---\nRows: {rows}. Commit(s): {commits}. "
              "Renderer(s): toy. CPU: toy.\n")
    tag = '0.0011<!-- fig toy: report(rel_l2, method="a") -->'
    good = {"results/toy/report.md": report.format(rows=2, commits="0123456789ab")}
    assert _toy(tmp_path, tag, good) == []
    for i, (rows, commits) in enumerate([(3, "0123456789ab"), (2, "0123456789ab, fedcba987654"), (2, "abc")]):
        (bad,) = _toy(tmp_path / str(i), tag, {"results/toy/report.md": report.format(rows=rows, commits=commits)})
        assert "results/toy/report.md" in bad.message and "table.parquet" in bad.message, bad.message
    (bad,) = _toy(tmp_path / "none", tag, {"results/toy/report.md": "| method | rel_l2 |\n|:--|--:|\n| a | 0.0011 |\n"})
    assert "no footer" in bad.message


def _suite_table(cost_b: float):
    import pandas as pd

    rows = [("s1", "A", 0.004, 10.0), ("s1", "B", 0.004, cost_b), ("s2", "A", 0.03, 5.0), ("s2", "B", 0.008, 8.0)]
    return pd.DataFrame([{"scene": s, "method": m, "rel_l2": e, "frame_ms": c, "status": "ok", "study": f"{m}@{s}",
                          "trial": 0, "needs_static": "", "commit": "0123456789ab", "date": "2026-12-23",
                          "cpu": "toy"} for s, m, e, c in rows])


def test_an_experiments_generated_block_is_its_committed_tables_and_fails_when_they_change(tmp_path):
    """`<!-- generated: suite.verdict -->`: the suite's verdict paragraph, written from its committed table (the
    README's answer); a hand edit, or a table that changed under it, fails the check; no committed table fails."""
    from cloudbench import docfigures, ranking
    from cloudbench.errors import CloudbenchError
    from cloudbench.experiment import doc_blocks

    blocks = doc_blocks()
    assert "suite.verdict" in blocks
    (tmp_path / "results" / "suite").mkdir(parents=True)
    _suite_table(20.0).to_parquet(tmp_path / "results" / "suite" / "table.parquet")
    text = "<!-- generated: suite.verdict -->\nTo reach 1%, B is cheapest everywhere.\n<!-- end generated -->"
    (tmp_path / "doc.md").write_text(f"{docfigures._CHECK_START}\n{text}\n{docfigures._CHECK_END}\n")
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "add", "doc.md")
    _git(tmp_path, "commit", "-q", "-m", "the doc alone")
    with pytest.raises(CloudbenchError, match="is not committed"):  # a table on disk is no committed table
        docfigures.check(tmp_path, ["doc.md"], blocks)
    _git(tmp_path, "add", ".")
    _git(tmp_path, "commit", "-q", "-m", "suite")
    assert [p.message for p in docfigures.check(tmp_path, ["doc.md"], blocks)] == [
        "generated block 'suite.verdict' is stale against the committed tables: run cloudbench report --write-docs"]
    assert docfigures.write(tmp_path, ["doc.md"], blocks) == ["doc.md"]
    assert docfigures.check(tmp_path, ["doc.md"], blocks) == []
    written = (tmp_path / "doc.md").read_text()
    assert ranking.verdict(_suite_table(20.0), "frame_ms") in written and "A is cheapest on 1 of 2 scenes" in written
    _suite_table(5.0).to_parquet(tmp_path / "results" / "suite" / "table.parquet")  # B now cheapest on s1 too
    _git(tmp_path, "commit", "-qam", "B faster")
    assert len(docfigures.check(tmp_path, ["doc.md"], blocks)) == 1
    (tmp_path / "doc.md").write_text(written.replace("suite.verdict", "suite.nothing"))
    assert "unknown generator 'suite.nothing'" in docfigures.check(tmp_path, ["doc.md"], blocks)[0].message
