"""Process environment the heavy back ends need, set before they are imported."""

from __future__ import annotations

import glob
import os

# Dr.Jit 1.5's LLVM backend miscompiles with Debian 12's default LLVM 15 ("Cannot select ... fminimum");
# Debian's libllvm19 works. Newest first, so a machine with a newer LLVM uses it.
_LLVM_CANDIDATES = ("/usr/lib/x86_64-linux-gnu/libLLVM-19.so", "/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1",
                    "/usr/lib/aarch64-linux-gnu/libLLVM-19.so", "/usr/lib/llvm-19/lib/libLLVM-19.so")


def configure_llvm() -> str | None:
    """Point DRJIT_LIBLLVM_PATH at LLVM 19 unless the user already set it. Returns the path in force."""
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return os.environ["DRJIT_LIBLLVM_PATH"]
    for path in _LLVM_CANDIDATES + tuple(sorted(glob.glob("/usr/lib/*/libLLVM-19*.so*"))):
        if os.path.exists(path):
            os.environ["DRJIT_LIBLLVM_PATH"] = path
            return path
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
