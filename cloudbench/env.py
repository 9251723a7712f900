"""Process environment the heavy back ends need, set before they are imported."""

from __future__ import annotations

import glob
import os
import re

from cloudbench.errors import EnvironmentError_

# Dr.Jit 1.5's LLVM backend miscompiles with Debian 12's default LLVM 15 ("Cannot select ... fminimum");
# Debian's libllvm19 works. Newest first, so a machine with a newer LLVM uses it.
_LLVM_CANDIDATES = ("/usr/lib/x86_64-linux-gnu/libLLVM-19.so", "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1",
                    "/usr/lib/aarch64-linux-gnu/libLLVM-19.so", "/usr/lib/llvm-19/lib/libLLVM-19.so")


def _system_llvm_libraries() -> list[str]:
    return sorted(glob.glob("/usr/lib/*/libLLVM-*.so*") + glob.glob("/usr/lib/llvm-*/lib/libLLVM*.so*"))


def _llvm_major(path: str) -> int | None:
    found = re.search(r"libLLVM[-.](?:so\.)?(\d+)", os.path.basename(path)) or re.search(r"llvm-(\d+)", path)
    return int(found.group(1)) if found else None


def configure_llvm() -> str | None:
    """Point DRJIT_LIBLLVM_PATH at LLVM 19 unless the user already set it. Returns the path in force.

    Where the machine has only an LLVM older than 16 (Debian 12 without libllvm19), Dr.Jit would load it and
    abort the whole process at the first kernel it compiles ("Cannot select ... fminimum"), a crash with no
    message and no row; that is refused here, by name, before Dr.Jit is imported."""
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return os.environ["DRJIT_LIBLLVM_PATH"]
    system = _system_llvm_libraries()
    for path in _LLVM_CANDIDATES + tuple(p for p in system if _llvm_major(p) == 19):
        if os.path.exists(path):
            os.environ["DRJIT_LIBLLVM_PATH"] = path
            return path
    majors = {m for m in map(_llvm_major, system) if m is not None}
    newer = sorted((p for p in system if (_llvm_major(p) or 0) >= 16), key=_llvm_major)
    if newer:  # a newer LLVM than 19 (or 16-18): Dr.Jit works with those
        os.environ["DRJIT_LIBLLVM_PATH"] = newer[-1]
        return newer[-1]
    if majors:
        raise EnvironmentError_(
            f"Dr.Jit's LLVM backend: this machine has only LLVM {', '.join(map(str, sorted(majors)))}, with which "
            f"Dr.Jit 1.5 aborts the process (\"Cannot select ... fminimum\"); install LLVM 19 (Debian: apt-get "
            f"install libllvm19; setup.sh does) or set DRJIT_LIBLLVM_PATH to a libLLVM of version 16 or newer")
    return None


def import_drjit():
    """Import drjit with the LLVM library configured; the one entry point for Dr.Jit in the project."""
    configure_llvm()
    import drjit

    return drjit


def import_mitsuba():
    configure_llvm()
    import mitsuba

    return mitsuba
