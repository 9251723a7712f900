"""Atomic writes, in one place: a reader sees the old file or the new one, never a part of either, and an
interrupted writer leaves nothing behind but a hidden temporary name it removes on the way out."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path


def _temporary(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp{path.suffix}")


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


def check_replaceable(folder: str | os.PathLike, owned) -> None:
    """Before any work whose results replace `folder` whole (`replace_dir`): the folder's parent must be writable,
    and an existing folder may hold only entries that `owned(name)` says such a write makes (hidden names too: an
    interrupted write's leftovers), since everything in it is replaced."""
    from cloudbench.errors import CloudbenchError

    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise CloudbenchError(f"output folder {str(folder)!r}: not writable (a file is there)")
    if folder.is_dir():
        foreign = sorted(p.name for p in folder.iterdir() if not (p.name.startswith(".") or owned(p.name)))
        if foreign:
            more = f" and {len(foreign) - 1} more" if len(foreign) > 1 else ""
            raise CloudbenchError(f"output folder {str(folder)!r} holds {foreign[0]!r}{more}, which this write does "
                                  f"not make: the folder is replaced whole, so give another folder")
    ensure_writable(folder.parent)


def replace_dir(build, folder: str | os.PathLike, owned) -> Path:
    """Write a folder whole: `build(tmp)` fills a fresh hidden sibling, which then takes `folder`'s place (an old
    folder moved aside, then removed). A reader finds the old folder or the new one, never a mix (for a moment
    between the two renames, neither), and a failed build leaves the old folder as it was. An old folder holding
    anything `owned` does not claim is refused before any work (`check_replaceable`)."""
    folder = Path(folder)
    check_replaceable(folder, owned)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", dir=folder.parent))
    old = None
    try:
        build(tmp)
        if folder.exists():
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
