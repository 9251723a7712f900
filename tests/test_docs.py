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
