"""Atomic writes, in one place: a reader sees the old file or the new one, never a part of either, and an
interrupted writer leaves nothing behind but a hidden temporary name it removes on the way out."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import tempfile
import threading
from pathlib import Path


def _temporary(path: Path) -> Path:
    # the thread too: two threads of one process (a Dask worker with several) writing one file must not share it
    return path.with_name(f".{path.name}.{os.getpid()}-{threading.get_native_id()}.tmp{path.suffix}")


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path beside `path`; on success it replaces `path` (os.replace is atomic)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temporary(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes(path: str | os.PathLike, payload: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(payload)


@contextlib.contextmanager
def open_text(path: str | os.PathLike):
    """A text file (a report) written atomically: `with open_text(p) as f: f.write(...)`."""
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        yield f


def ensure_writable(folder: str | os.PathLike) -> None:
    """Make `folder` (and its parents) and check that a file can be written there: one clear error before any
    work whose results would go there."""
    from cloudbench.errors import CloudbenchError

    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f".write-probe.{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise CloudbenchError(f"output folder {str(folder)!r}: not writable ({exc.strerror})") from None


class AtomicDir:
    """Write files into a folder so that either all of them appear or none changes: each file is written
    under a hidden temporary name and renamed into place only when every file succeeded."""

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        self.pending: list[tuple[Path, Path]] = []
        self.made: list[Path] = []  # sub-folders this write created, removed again if it fails

    def path(self, name: str) -> Path:
        """The temporary path to write `name` (which may name a sub-folder: "frame_0000/radiance.exr") at."""
        final = self.folder / name
        for sub in reversed(Path(name).parents[:-1]):  # "a/b/f" -> a, a/b
            folder = self.folder / sub
            if not folder.exists():
                folder.mkdir()
                self.made.append(folder)
        self.pending.append((_temporary(final), final))
        return self.pending[-1][0]

    def __enter__(self):
        ensure_writable(self.folder)
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            for tmp, final in self.pending:
                os.replace(tmp, final)
        for tmp, _ in self.pending:
            tmp.unlink(missing_ok=True)
        if exc_type is not None:
            for folder in reversed(self.made):
                with contextlib.suppress(OSError):
                    folder.rmdir()
        return False


# `_temporary`'s names, ".NAME.PID-TID.tmp[.SUFFIX]" (".NAME.PID.tmp" before the thread joined them): what an
# interrupted write leaves beside the file it wrote
_TEMPORARY = re.compile(r"\.(?P<name>.+)\.\d+(?:-\d+)?\.tmp(\.[^.]*)?")


def _first_foreign(folder: Path, owned, prefix: str = "") -> str | None:
    """The first entry under `folder` (a path relative to it) that `owned` does not claim, or None. `owned(rel)`
    says what a write makes at `rel`: "folder", a file (any other true value), or nothing; an entry of the other
    kind is not the write's (a file the user named like a frame folder, a folder named like a render's file). A
    link is never claimed (a write makes none, and replacing the folder would drop whatever it points at from
    view), and a claimed sub-folder is searched too: a frame folder holding a file of the user's is the user's."""
    for entry in sorted(os.scandir(folder), key=lambda e: e.name):
        rel = prefix + entry.name
        temporary = _TEMPORARY.fullmatch(entry.name)
        made = owned(rel) or (temporary is not None and owned(prefix + temporary["name"]))
        if not made or entry.is_symlink() or entry.is_dir() != (made == "folder"):
            return rel
        if entry.is_dir():
            inner = _first_foreign(Path(entry.path), owned, rel + "/")
            if inner is not None:
                return inner
    return None


def check_replaceable(folder: str | os.PathLike, owned) -> Path:
    """Before any work whose results replace `folder` whole (`replace_dir`): the folder, resolved (so that "." and
    ".." are folders with names), must not be the working directory or hold it; its parent must be writable; and
    an existing folder may hold only what `owned(relative_path)` says such a write makes, of the kind it says
    (`_first_foreign`), and `_temporary` names
    of those (an interrupted write's leftovers), at every depth, since everything in it is deleted. Anything
    else, hidden names included (.git), is refused. Returns the resolved folder."""
    from cloudbench.errors import CloudbenchError

    given = str(folder)
    folder = Path(folder).resolve()
    cwd = Path.cwd().resolve()
    if folder == cwd or folder in cwd.parents:
        raise CloudbenchError(f"output folder {given!r} ({folder}) is the working directory or holds it: the "
                              f"folder is replaced whole, so give one of its own (e.g. -o out)")
    if folder.exists() and not folder.is_dir():
        raise CloudbenchError(f"output folder {given!r}: not writable (a file is there)")
    if folder.is_dir():
        foreign = _first_foreign(folder, owned)
        if foreign is not None:
            raise CloudbenchError(f"output folder {given!r} holds {foreign!r}, which this write does not make: "
                                  f"the folder is replaced whole, so give another folder (nothing was changed)")
    ensure_writable(folder.parent)
    return folder


def replace_dir(build, folder: str | os.PathLike, owned) -> Path:
    """Write a folder whole: `build(tmp)` fills a fresh hidden sibling, which then takes `folder`'s place (an old
    folder moved aside, then removed). A reader finds the old folder or the new one, never a mix (for a moment
    between the two renames, neither), and a failed build leaves the old folder as it was. An old folder holding
    anything `owned` does not claim is refused before any work (`check_replaceable`)."""
    folder = check_replaceable(folder, owned)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    old = None
    try:
        build(tmp)
        if folder.exists():
            # checked again: what appeared there while `build` ran is the user's too (refused, nothing removed)
            check_replaceable(folder, owned)
            old = folder.with_name(f".{folder.name}.old-{os.getpid()}")
            os.rename(folder, old)
        try:
            os.rename(tmp, folder)
        except OSError:
            if old is not None:  # put the old folder back: nothing is lost by a failed swap
                os.rename(old, folder)
                old = None
            raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    return folder


def publish_dir(build, folder: str | os.PathLike) -> bool:
    """Fill a fresh temporary folder with `build(tmp)` and rename it to `folder` in one step (a cache entry
    that readers see whole or not at all). Returns False when another writer published `folder` first."""
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=folder.parent))
    try:
        build(tmp)
        try:
            os.rename(tmp, folder)
            return True
        except OSError:
            return False
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
