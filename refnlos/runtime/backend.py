"""The one place that chooses the Dr.Jit backend and finds a working LLVM.

Dr.Jit 1.5 aborts on LLVM <= 16 (``LLVM ERROR: Cannot select ... fminimum`` on dr.minimum /
dr.maximum / dr.clip; REFERENCE §7). Before drjit is imported we look for libLLVM >= 17 and point
Dr.Jit at it through ``DRJIT_LIBLLVM_PATH``; if none exists we fail with one message that says how
to fix it.

Backend choice: ``llvm`` (CPU, default) or ``cuda``, from the ``backend=`` argument of the public
functions or the ``REFNLOS_BACKEND`` environment variable. Kernels are written once against the
array types returned by :func:`types`.

Only the LLVM backend needs a CPU libLLVM: :func:`configure` requires one for ``llvm`` and merely
points Dr.Jit at one (if present) for ``cuda``, so a GPU machine without libLLVM >= 17 can render
with ``--backend cuda``. :func:`gpu_memory` reports the free and total memory of the CUDA device
(through ``nvidia-smi``) for the memory checks of :mod:`refnlos.runtime.resources`.
"""
from __future__ import annotations

import contextlib
import glob
import os
import re
import shutil
import subprocess
import sys
from types import SimpleNamespace
from typing import Optional, Tuple

import numpy as np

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


def configure(backend: Optional[str] = None) -> Optional[str]:
    """Prepare the environment for ``backend`` before drjit is imported.

    ``llvm`` needs libLLVM >= 17: returns its path or raises :class:`BackendError` (see
    :func:`configure_llvm`). ``cuda`` needs no CPU LLVM: a usable one is still configured when
    there is one (so a later LLVM use works), else None is returned and nothing is raised.
    """
    if resolve_backend(backend) == "llvm":
        return configure_llvm()
    try:
        return configure_llvm()
    except BackendError:
        return None


_dr = None


def drjit(backend: Optional[str] = None):
    """Import and return the ``drjit`` module, configuring LLVM first when ``backend`` (default:
    ``$REFNLOS_BACKEND`` or llvm) is the LLVM backend (:func:`configure`)."""
    global _dr
    if _dr is None:
        configure(backend)
        import drjit as dr  # noqa: E402  (must come after configure)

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
    dr = drjit(name)
    if name == "cuda":
        if not dr.has_backend(dr.JitBackend.CUDA):
            raise BackendError("backend 'cuda' requested but Dr.Jit found no CUDA device; use "
                               "--backend llvm (or unset REFNLOS_BACKEND)")
        import drjit.cuda as m
    else:
        configure_llvm()  # raises when Dr.Jit was started for CUDA on a machine without LLVM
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
    """Set the number of CPU worker threads of the LLVM backend (None: leave Dr.Jit's default).
    Process-wide and lasting; a render's ``threads=`` uses :func:`threads_for` instead."""
    if n is not None:
        drjit().set_thread_count(int(n))


@contextlib.contextmanager
def threads_for(n: Optional[int]):
    """Run the ``with`` block on ``n`` CPU worker threads of the LLVM backend and restore the
    previous count after it (None: leave it as it is). A render with ``threads=1`` then leaves
    the next render on Dr.Jit's default pool (~25 µs per change)."""
    if n is None:
        yield
        return
    dr = drjit()
    old = int(dr.thread_count())
    if old != int(n):
        dr.set_thread_count(int(n))
    try:
        yield
    finally:
        if int(dr.thread_count()) != old:
            dr.set_thread_count(old)


# -- GPU memory -------------------------------------------------------------------------------
_NVIDIA_SMI_QUERY = ("--query-gpu=index,memory.free,memory.total",
                     "--format=csv,noheader,nounits")


def _run_nvidia_smi() -> Optional[str]:
    """stdout of ``nvidia-smi`` listing ``index, free MiB, total MiB`` per GPU, or None."""
    exe = shutil.which("nvidia-smi")
    if exe is None:
        return None
    try:
        r = subprocess.run([exe, *_NVIDIA_SMI_QUERY], capture_output=True, text=True,
                           timeout=20)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout if r.returncode == 0 else None


def parse_nvidia_smi(text: str, device: Optional[int] = None) -> Optional[Tuple[int, int]]:
    """(free, total) bytes of GPU ``device`` from ``nvidia-smi`` CSV output (MiB values).

    ``device`` defaults to the first entry of ``$CUDA_VISIBLE_DEVICES`` (the GPU Dr.Jit uses as
    device 0), else GPU 0. Returns None when the device is not listed or the text is malformed.
    """
    if device is None:
        first = os.environ.get("CUDA_VISIBLE_DEVICES", "0").split(",")[0].strip()
        device = int(first) if first.isdigit() else 0
    for line in (text or "").strip().splitlines():
        parts = [p.strip() for p in line.split(",")]
        if len(parts) != 3 or not all(p.isdigit() for p in parts):
            continue
        if int(parts[0]) == device:
            return int(parts[1]) << 20, int(parts[2]) << 20
    return None


def gpu_memory(device: Optional[int] = None) -> Optional[Tuple[int, int]]:
    """(free, total) bytes of the CUDA device, or None when unknown (no ``nvidia-smi``).

    When this process already runs Dr.Jit, its allocation cache is released first
    (``dr.flush_malloc_cache``) so that memory it holds but does not use counts as free.
    """
    if _dr is not None and hasattr(_dr, "flush_malloc_cache"):
        try:
            _dr.flush_malloc_cache()
        except Exception:  # pragma: no cover - best effort
            pass
    text = _run_nvidia_smi()
    return None if text is None else parse_nvidia_smi(text, device)


def aligned_array(a, dtype, alignment: int = 64) -> np.ndarray:
    """A C-contiguous, flattened copy of ``a`` as ``dtype`` whose buffer starts on an
    ``alignment``-byte boundary.

    Dr.Jit's LLVM backend wraps a NumPy buffer without copying and annotates the kernel's loads
    from it with the buffer's actual alignment (``align 1`` or ``align 32``), so the IR — and the
    kernel-cache key — of the same code would depend on where NumPy's allocator put an input
    array: a lane-indexed input made from NumPy recompiled the kernel on every new geometry.
    Inputs copied through this function always give the same IR."""
    a = np.asarray(a, dtype=dtype).ravel()
    item = a.dtype.itemsize
    buf = np.empty(a.size + alignment // item + 1, a.dtype)
    off = (-buf.ctypes.data % alignment) // item
    out = buf[off:off + a.size]
    out[...] = a
    return out


def syntax(f):
    """``drjit.syntax(f)`` (the AST rewrite of Python control flow into Dr.Jit loops and
    conditionals), with the rewritten code object kept on disk beside the set-up cache
    (:func:`refnlos.runtime.disk_cache.cache_dir`, subfolder ``syntax``).

    The rewrite re-reads, parses, transforms and compiles the function's source at every
    import (~0.1 s for the tracer's eight kernels, each process). The file is keyed by a
    SHA-1 of the function's own code object (its source, file and line numbers), the Dr.Jit
    version and the Python version, so any edit or upgrade misses; a missing or unreadable
    file, or a cache that is off, only costs the rewrite. The function is rebuilt as
    ``drjit.syntax`` builds it (the module's globals and the defaults)."""
    import hashlib
    import marshal
    import types as _types

    dr = drjit()
    folder = None
    try:
        from .disk_cache import cache_dir

        d = cache_dir()
        if d is not None:
            h = hashlib.sha1(marshal.dumps(f.__code__))
            h.update(f"{dr.__version__} {sys.version}".encode())
            folder = d / "syntax"
            path = folder / f"{f.__name__}-{h.hexdigest()}.marshal"
            code = marshal.loads(path.read_bytes())
            if isinstance(code, _types.CodeType) and code.co_name == f.__name__:
                g = _types.FunctionType(code, f.__globals__)
                g.__defaults__ = f.__defaults__
                return g
    except (OSError, ValueError, EOFError, TypeError):
        pass
    g = dr.syntax(f)
    if folder is not None:
        try:
            folder.mkdir(parents=True, exist_ok=True)
            tmp = folder / f".{path.name}.{os.getpid()}.tmp"
            tmp.write_bytes(marshal.dumps(g.__code__))
            os.replace(tmp, path)
        except OSError:
            pass
    return g
