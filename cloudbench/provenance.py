"""What every result records about where it came from: commit, versions, CPU, date."""

from __future__ import annotations

import datetime
import functools
import hashlib
import importlib.metadata
import platform
import subprocess
from pathlib import Path

# The source checkout, when the package runs from one (an editable install); an installed copy has none.
ROOT = Path(__file__).resolve().parent.parent
_PACKAGES = ("cloudbench", "numpy", "moderngl", "mitsuba", "drjit", "colour-science", "pandas")


@functools.lru_cache(maxsize=1)
def commit() -> str:
    """The checkout's commit (with -dirty for uncommitted changes to tracked files). A package that does not
    run from its own checkout (a copy in site-packages must not report the commit of a repository it happens
    to sit inside) is identified by its version and a hash of its installed files instead, so that resuming
    a table still means resuming only rows this very code made."""
    try:
        top = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--show-toplevel"], capture_output=True,
                             text=True, timeout=10).stdout.strip()
        if not top or Path(top).resolve() != ROOT:
            return _installed_identity()
        out = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                             text=True, timeout=10)
        sha = out.stdout.strip() or "unknown"
        # results/ is output, not code: the committed full runs rewrite their own tables, and a run after
        # another must not call the code it measures modified
        dirty = subprocess.run(["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no", "--", ".",
                                ":(exclude)results"], capture_output=True, text=True, timeout=10).stdout.strip()
        return sha + ("-dirty" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return _installed_identity()


def _installed_identity() -> str:
    package = Path(__file__).resolve().parent
    digest = hashlib.sha256()
    for path in sorted(p for p in package.rglob("*") if p.is_file() and "__pycache__" not in p.parts):
        digest.update(str(path.relative_to(package)).encode())
        digest.update(path.read_bytes())
    return f"installed-{versions()['cloudbench']}-{digest.hexdigest()[:12]}"


@functools.lru_cache(maxsize=1)
def versions() -> dict:
    out = {"python": platform.python_version()}
    for name in _PACKAGES:
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    return out


@functools.lru_cache(maxsize=1)
def cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def now() -> str:
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
