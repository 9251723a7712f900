"""The tutorial's executor (examples/execute_notebook.py, which CI runs on examples/tutorial.py through .ci/docs):
an executed copy with its outputs where every cell runs, a failure and nothing written where one raises; and the
results site's index linking the tutorial and the API reference once they are there."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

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
