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

def _toy(tmp_path, text: str):
    """A repository of one experiment, `toy` (rel_l2 0.001093 for method a, 0.25 for b), and one checked doc."""
    import pandas as pd

    from cloudbench import docfigures

    (tmp_path / "results" / "toy").mkdir(parents=True)
    pd.DataFrame({"method": ["a", "b"], "rel_l2": [0.001093, 0.25], "frame_ms": [12.4, 30.0],
                  "commit": "0123456789ab", "date": "2026-12-22", "cpu": "toy"}).to_parquet(
        tmp_path / "results" / "toy" / "table.parquet")
    (tmp_path / "doc.md").write_text(f"{docfigures._CHECK_START}\n{text}\n{docfigures._CHECK_END}\n")
    return docfigures.check(tmp_path, ["doc.md"])


def test_the_docs_figures_agree_with_the_committed_tables():
    from cloudbench import docfigures

    assert docfigures.check(ROOT) == []
    assert (ROOT / "README.md").read_text().count("<!-- fig ") > 100  # the results section is tagged, not skipped
    design = (ROOT / "docs" / "design.md").read_text()  # the design document is checked whole
    assert design.index(docfigures._CHECK_START) < design.index("## 1. ") and design.rstrip().endswith(
        docfigures._CHECK_END) and design.count(docfigures._CHECK_START + "\n") == 1  # (§8.6 quotes it)


def test_a_tagged_figure_edited_by_hand_in_the_readme_fails(tmp_path):
    from cloudbench import docfigures

    text = (ROOT / "README.md").read_text()
    tag = '0.0069<!-- fig animation: max(largest_jump, method="svs", sequence="orbit") -->'
    assert tag in text
    planted = text.replace(tag, tag.replace("0.0069", "0.0079"))
    problems = docfigures.check_text(planted, "README.md", docfigures.Tables(ROOT), ROOT)
    line = planted[:planted.index("0.0079<!--")].count("\n") + 1
    assert [str(p) for p in problems] == [f"README.md:{line}: 0.0079 written, the table (results/animation) says "
                                          "0.00694367"]


def test_the_cli_names_the_file_line_and_both_values(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "results").symlink_to(ROOT / "results")
    (tmp_path / "docs" / "design.md").write_text((ROOT / "docs" / "design.md").read_text())
    readme = (ROOT / "README.md").read_text()
    (tmp_path / "README.md").write_text(readme.replace("0.65%<!-- fig fig4:", "0.75%<!-- fig fig4:"))
    done = subprocess.run([sys.executable, "-m", "cloudbench.cli", "report", "--check-docs"], capture_output=True,
                          text=True, cwd=tmp_path, timeout=120)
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
    assert _toy(tmp_path, "Timings vary by 25 to 50% between runs<!-- measured 8c7098f -->.") == []
    (bad,) = _toy(tmp_path / "x", "SVS runs at 4.2 fps here. Timings vary by 25 to 50%<!-- measured 8c7098f -->.")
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
    problems = _toy(tmp_path, "303.1 ms<!-- probe docs/probes/none.py e30699c --> 4.2x<!-- measured soon -->"
                    " 0.7%<!-- measured 3284e4e -->")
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
