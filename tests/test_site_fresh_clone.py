"""`cloudbench report --html` on a fresh clone: no renders, no reference cache, only what git tracks. It must
leave every file under results/ as it is (docs/design.md §8.5): the site keeps what it cannot rebuild on
this machine, such as fig4's row images, whose renders are never committed.

The clone is of the working tree as it would be committed (the files git tracks or would track, as they
are now), so the test checks the code being written against the results it would be committed with."""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def _fresh_clone(dest: Path) -> Path:
    """Copy what a clone of the working tree would hold: tracked files and untracked ones git does not ignore
    (renders, caches and the venv stay behind, as in a clone)."""
    listed = subprocess.run(["git", "-C", str(REPO), "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                            capture_output=True, check=True).stdout.decode().split("\0")
    for rel in filter(None, listed):
        src = REPO / rel
        if src.is_file():  # a tracked file deleted in the working tree is not in the would-be commit
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)
    # The venv's editable install maps the plug-in packages (cloudbench.methods, ...) to this checkout's folders.
    # Links inside the copy's package put the copy's own folders first on the import path.
    doc = tomllib.loads((dest / "pyproject.toml").read_text())
    for package, folder in doc["tool"]["setuptools"]["package-dir"].items():
        (dest / Path(*package.split("."))).symlink_to(dest / folder, target_is_directory=True)
    return dest


def _snapshot(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.committed
def test_report_html_on_a_fresh_clone_changes_no_result(tmp_path):
    if not (REPO / ".git").exists():
        pytest.skip("not a git checkout: nothing says which files a clone would have")
    clone = _fresh_clone(tmp_path / "clone")
    assert not list(clone.glob("results/*/renders")), "a clone has no renders"
    env = {**os.environ, "PYTHONPATH": str(clone), "CLOUDBENCH_CACHE": str(tmp_path / "empty-cache")}
    where = subprocess.run([sys.executable, "-c", "import cloudbench, cloudbench.experiments as e, cloudbench.site "
                            "as s; print(cloudbench.__file__, e.__file__, s.__file__)"], cwd=clone, env=env,
                           capture_output=True, text=True, check=True).stdout.split()
    assert all(Path(f).is_relative_to(clone) for f in where), f"the copy's code must run, not the checkout's: {where}"
    before = _snapshot(clone / "results")
    assert any(k.startswith("site/") for k in before), "results/site/ is committed"
    done = subprocess.run([sys.executable, "-m", "cloudbench.cli", "report", "--html"], cwd=clone, env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    after = _snapshot(clone / "results")
    deleted = sorted(set(before) - set(after))
    added = sorted(set(after) - set(before))
    changed = sorted(k for k in set(before) & set(after) if before[k] != after[k])
    assert not (deleted or added or changed), (
        f"report --html on a fresh clone changed results/: {len(deleted)} deleted {deleted[:5]}, "
        f"{len(added)} added {added[:5]}, {len(changed)} rewritten {changed[:5]} (if the site's code changed on "
        f"purpose, rebuild the committed site with `cloudbench report --html` and commit it with the code)")
