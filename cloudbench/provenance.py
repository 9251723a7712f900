"""What every result records about where it came from: commit, versions, CPU, date; and the identity of a
piece of code by its content (`code_hash`), which caches key on."""

from __future__ import annotations

import ast
import datetime
import functools
import hashlib
import importlib.metadata
import importlib.util
import platform
import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path

# The source checkout, when the package runs from one (an editable install); an installed copy has none.
ROOT = Path(__file__).resolve().parent.parent
_PACKAGES = ("cloudbench", "numpy", "moderngl", "mitsuba", "drjit", "colour-science", "pandas")


@functools.lru_cache(maxsize=1)
def commit() -> str:
    """The checkout's commit; with uncommitted changes `<sha>-dirty-<hash of the changes>`. A package that does
    not run from its own checkout (a copy in site-packages must not report the commit of a repository it happens
    to sit inside) is identified by its version and a hash of its installed files instead, so that resuming
    a table still means resuming only rows this very code made."""
    try:
        top = _git("rev-parse", "--show-toplevel").strip()
        if not top or Path(top).resolve() != ROOT:
            return _installed_identity()
        sha = _git("rev-parse", "--short=12", "HEAD").strip() or "unknown"
        changes = _tree_changes()
        # Two different uncommitted edits are two different codes: a plain "-dirty" let a table resumed, or a
        # fit cached, under one edit pass for the other's.
        return sha + (f"-dirty-{hashlib.sha256(changes).hexdigest()[:12]}" if changes else "")
    except (OSError, subprocess.SubprocessError):
        return _installed_identity()


# results/ is output, not code: the committed full runs rewrite their own tables, and a run after another must
# not call the code it measures modified
_NOT_CODE = ":(exclude)results"
_CODE_FOLDERS = ("cloudbench", "methods", "scenes", "experiments", "gpu", "pyproject.toml")


def _git(*args: str, text: bool = True):
    out = subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True, text=text, timeout=30)
    return out.stdout


def _tree_changes() -> bytes:
    """Every uncommitted change outside results/, as bytes (empty: none): the diff of tracked files against
    HEAD (staged or not, binary files included) and each untracked file git does not ignore in the code and
    scene folders (`_CODE_FOLDERS`), by path and content. Untracked files count because a new module in
    methods/ or experiments/ (a plug-in the registry names) or a new scene changes what runs; ignored ones
    (.venv, caches, renders) do not."""
    diff = _git("diff", "HEAD", "--binary", "--no-color", "--no-ext-diff", "--", ".", _NOT_CODE, text=False)
    # untracked files only where code and scenes live: a render written with -o out/ inside the checkout is output,
    # and counting it made every run change the identity that a resumed table is matched against
    listed = _git("ls-files", "--others", "--exclude-standard", "-z", "--", *_CODE_FOLDERS, text=False)
    out = [diff]
    for name in sorted(n for n in listed.split(b"\0") if n):
        path = ROOT / name.decode(errors="surrogateescape")
        try:
            content = path.read_bytes()
        except OSError:  # removed since git listed it, or not a file
            continue
        out += [b"\0untracked\0", name, b"\0", hashlib.sha256(content).digest()]
    return b"".join(out) if any(out) else b""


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


# ---------------------------------------------------------------------------- code identity by content

_PACKAGE = __name__.partition(".")[0]  # "cloudbench": plug-ins are installed under it too (cloudbench.methods)


@functools.cache
def _read(path: Path) -> bytes:
    """A file's bytes, read once per process: the identity of the code this process runs is taken when it is
    first asked for, not again after an edit made while it runs (the edit is not the code running)."""
    return Path(path).read_bytes()


@functools.cache
def _imports(path: Path) -> tuple[tuple[str, ...], ...]:
    """The import statements of a module file, as (module, *names): every one, also those inside functions
    (modules imported lazily)."""
    out = []
    for node in ast.walk(ast.parse(_read(path))):
        if isinstance(node, ast.Import):
            out += [(alias.name,) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            out.append(("." * node.level + (node.module or ""), *(alias.name for alias in node.names)))
    return tuple(out)


def _module_file(name: str) -> Path | None:
    """The source file of module `name` (the one loaded, where it is), or None if it is no module of ours."""
    module = sys.modules.get(name)
    origin = getattr(module, "__file__", None)
    if module is None:
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError):  # a name imported from a module (a function), not a submodule
            return None
        origin = spec.origin if spec is not None and spec.has_location else None
    return Path(origin) if origin and origin.endswith(".py") else None


def _local_imports(name: str, path: Path) -> set[str]:
    """The modules of this package that module `name` (at `path`) imports: `from X import a` names X and,
    where a is a submodule, X.a."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for base, *names in _imports(path):
        try:
            base = importlib.util.resolve_name(base, package) if base.startswith(".") else base
        except (ImportError, ValueError):
            continue
        out.update([base, *(f"{base}.{n}" for n in names)])
    return {n for n in out if n == _PACKAGE or n.startswith(_PACKAGE + ".")}


def code_files(modules: Iterable[str], transitive: bool = True) -> dict[str, Path]:
    """Module name -> source file of `modules` and, with `transitive`, of every module of this package they
    import, directly or through each other (third-party code is identified by its version, `versions`)."""
    found: dict[str, Path] = {}
    todo = list(modules)
    while todo:
        name = todo.pop()
        if name in found:
            continue
        path = _module_file(name)
        if path is None:
            continue
        found[name] = path
        if transitive:
            todo += sorted(_local_imports(name, path) - set(found))
    return dict(sorted(found.items()))


def code_hash(modules: Iterable[str], transitive: bool = True, files: Iterable[tuple[str, Path]] = ()) -> str:
    """A hash of the code of `modules` (see `code_files`) and of further `files` (label, path), by module name
    or label and content, so the same code installed elsewhere (another checkout, site-packages) hashes alike.
    Caches key on it instead of a hand-bumped version: an edit, even to a comment, is a new key."""
    digest = hashlib.sha256()
    entries = [(name, _read(path)) for name, path in code_files(modules, transitive).items()]
    entries += sorted((label, _read(Path(path))) for label, path in files)
    for label, data in entries:
        digest.update(label.encode() + b"\0" + hashlib.sha256(data).digest())
    return digest.hexdigest()[:20]
