"""The one place that chooses the Dr.Jit backend and finds a working LLVM.

Dr.Jit 1.5 aborts on LLVM <= 16 (``LLVM ERROR: Cannot select ... fminimum`` on dr.minimum /
dr.maximum / dr.clip; REFERENCE §7). Before drjit is imported we look for libLLVM >= 17 and point
Dr.Jit at it through ``DRJIT_LIBLLVM_PATH``; if none exists we fail with one message that says how
to fix it.

Backend choice: ``llvm`` (CPU, default) or ``cuda``, from the ``backend=`` argument of the public
functions or the ``REFNLOS_BACKEND`` environment variable. Kernels are written once against the
array types returned by :func:`types`.
"""
from __future__ import annotations

import glob
import os
import re
import sys
from types import SimpleNamespace
from typing import Optional

MIN_LLVM_MAJOR = 17
_SEARCH_GLOBS = (
    "/usr/lib/x86_64-linux-gnu/libLLVM.so.*",
    "/usr/lib/x86_64-linux-gnu/libLLVM-*.so*",
    "/usr/lib/aarch64-linux-gnu/libLLVM.so.*",
    "/usr/lib/aarch64-linux-gnu/libLLVM-*.so*",
    "/usr/lib/llvm-*/lib/libLLVM.so*",
    "/usr/lib/llvm-*/lib/libLLVM-*.so*",
    "/usr/lib64/libLLVM*.so*",
    "/usr/local/lib/libLLVM*.so*",
    "/opt/homebrew/opt/llvm/lib/libLLVM.dylib",
    "/usr/local/opt/llvm/lib/libLLVM.dylib",
)

LLVM_HELP = (
    "refnlos needs LLVM >= {min} for Dr.Jit's CPU backend (Dr.Jit 1.5 aborts on LLVM <= 16).\n"
    "Fix: on Debian/Ubuntu run `sudo apt-get install libllvm19` (any libLLVM >= 17 works), or set\n"
    "DRJIT_LIBLLVM_PATH to the path of a libLLVM.so of version >= {min}. {detail}"
)


class BackendError(RuntimeError):
    """No usable Dr.Jit backend (missing LLVM, CUDA requested without a GPU, ...)."""


def _llvm_major(path: str) -> Optional[int]:
    m = re.search(r"libLLVM[-.]?(?:so\.)?(\d+)", os.path.basename(path))
    if m:
        return int(m.group(1))
    m = re.search(r"llvm-(\d+)", path)
    return int(m.group(1)) if m else None


def find_libllvm(min_major: int = MIN_LLVM_MAJOR) -> Optional[str]:
    """Path of the newest libLLVM with major version >= ``min_major`` on this machine, or None."""
    best = None
    for pattern in _SEARCH_GLOBS:
        for path in glob.glob(pattern):
            major = _llvm_major(path)
            if major is None or major < min_major or not os.path.isfile(path):
                continue
            if best is None or major > best[0]:
                best = (major, path)
    return best[1] if best else None


def configure_llvm() -> str:
    """Make sure ``DRJIT_LIBLLVM_PATH`` names a usable libLLVM before drjit is imported.

    Returns the path used. Raises :class:`BackendError` with install instructions otherwise.
    A user-set ``DRJIT_LIBLLVM_PATH`` is respected when it exists and is new enough.
    """
    current = os.environ.get("DRJIT_LIBLLVM_PATH")
    if current:
        major = _llvm_major(current)
        if not os.path.isfile(current):
            raise BackendError(LLVM_HELP.format(
                min=MIN_LLVM_MAJOR, detail=f"(DRJIT_LIBLLVM_PATH={current!r} does not exist.)"))
        if major is not None and major < MIN_LLVM_MAJOR:
            raise BackendError(LLVM_HELP.format(
                min=MIN_LLVM_MAJOR,
                detail=f"(DRJIT_LIBLLVM_PATH={current!r} is LLVM {major}.)"))
        return current
    path = find_libllvm()
    if path is None:
        raise BackendError(LLVM_HELP.format(min=MIN_LLVM_MAJOR,
                                            detail="(No libLLVM >= 17 was found.)"))
    if "drjit" in sys.modules:
        # Too late to redirect Dr.Jit; it may already have picked a system LLVM.
        return path
    os.environ["DRJIT_LIBLLVM_PATH"] = path
    return path


_dr = None


def drjit():
    """Import and return the ``drjit`` module, configuring LLVM first."""
    global _dr
    if _dr is None:
        configure_llvm()
        import drjit as dr  # noqa: E402  (must come after configure_llvm)

        _dr = dr
    return _dr


def resolve_backend(backend: Optional[str] = None) -> str:
    """``backend`` or ``$REFNLOS_BACKEND`` or ``"llvm"``; validated."""
    from ..options import Backend

    name = backend or os.environ.get("REFNLOS_BACKEND") or "llvm"
    canonical = Backend.lookup(name)
    if canonical is None:
        raise BackendError(f"backend: {name!r} is not one of "
                           f"{', '.join(repr(v) for v in Backend.values())} "
                           "(set with --backend or REFNLOS_BACKEND)")
    return canonical


_TYPES = {}


def types(backend: Optional[str] = None) -> SimpleNamespace:
    """The Dr.Jit array types of a backend: ``Float``, ``UInt32``, ``Int32``, ``Bool``,
    ``Array2f``, ``Array2i``, ``Float64``, ``PCG32``, ``TensorXf`` ... and ``name``, ``dr``.
    """
    name = resolve_backend(backend)
    if name in _TYPES:
        return _TYPES[name]
    dr = drjit()
    if name == "cuda":
        if not dr.has_backend(dr.JitBackend.CUDA):
            raise BackendError("backend 'cuda' requested but Dr.Jit found no CUDA device; use "
                               "--backend llvm (or unset REFNLOS_BACKEND)")
        import drjit.cuda as m
    else:
        if not dr.has_backend(dr.JitBackend.LLVM):
            raise BackendError(LLVM_HELP.format(min=MIN_LLVM_MAJOR,
                                                detail="(Dr.Jit could not load LLVM.)"))
        import drjit.llvm as m
    ns = SimpleNamespace(
        name=name, dr=dr, Float=m.Float, Float64=m.Float64, UInt32=m.UInt32, Int32=m.Int32,
        UInt64=m.UInt64, Bool=m.Bool, Array2f=m.Array2f, Array2i=m.Array2i, Array2u=m.Array2u,
        Array3f=m.Array3f, Array4f=m.Array4f, PCG32=m.PCG32, TensorXf=m.TensorXf, TensorXf64=m.TensorXf64,
        Complex2f=getattr(m, "Complex2f", None), Loop=getattr(m, "Loop", None),
    )
    _TYPES[name] = ns
    return ns


def set_threads(n: Optional[int]) -> None:
    """Set the number of CPU worker threads of the LLVM backend (None: leave Dr.Jit's default)."""
    if n is not None:
        drjit().set_thread_count(int(n))
