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
