"""Memory checks before large allocations (no drjit here; plain stdlib + arithmetic).

:func:`available_memory_bytes` reads ``MemAvailable`` from ``/proc/meminfo`` (the kernel's
estimate of what can be allocated without swapping) and falls back to
``os.sysconf('SC_AVPHYS_PAGES') * SC_PAGE_SIZE`` (free pages) elsewhere; it then takes the
smallest of that and the limits that apply to this process: the cgroup's ``memory.max`` (v2)
or ``memory.limit_in_bytes`` (v1) minus what the cgroup uses, and ``RLIMIT_AS`` (``ulimit -v``)
minus the address space already mapped (``VmSize``). :func:`check_memory`
compares a named list of planned allocations with it and raises an error that lists every
item, the total, what is available and how to fix it, *before* any long work starts.

The module is self-contained so that other packages (imaging, the CLI) can use it too.
"""
from __future__ import annotations

import os
import time
from typing import Optional, Sequence, Tuple

#: Fraction of the available memory a single render may plan to use.
DEFAULT_FRACTION = 0.8


class InsufficientMemoryError(MemoryError):
    """The planned allocations do not fit in the available memory."""


def _read_int(path: str) -> Optional[int]:
    try:
        with open(path) as fh:
            text = fh.read().strip()
    except OSError:
        return None
    if not text or text == "max":
        return None
    try:
        return int(text.split()[0])
    except ValueError:
        return None


def _cgroup_dirs(root: str = "/sys/fs/cgroup") -> list:
    """(version, folder) of this process's memory cgroup(s) from ``/proc/self/cgroup``."""
    out = []
    try:
        with open("/proc/self/cgroup") as fh:
            lines = fh.read().splitlines()
    except OSError:
        return out
    for line in lines:
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        _, controllers, rel = parts
        rel = rel.lstrip("/")
        if controllers == "":  # v2 unified hierarchy
            for base in (os.path.join(root, rel), root, os.path.join(root, "unified", rel)):
                if os.path.exists(os.path.join(base, "memory.max")):
                    out.append((2, base))
                    break
        elif "memory" in controllers.split(","):
            for base in (os.path.join(root, "memory", rel), os.path.join(root, "memory")):
                if os.path.exists(os.path.join(base, "memory.limit_in_bytes")):
                    out.append((1, base))
                    break
    return out


def cgroup_memory_left_bytes(root: str = "/sys/fs/cgroup") -> Optional[int]:
    """Bytes this process's cgroup may still allocate (limit minus usage), or None."""
    best = None
    for version, base in _cgroup_dirs(root):
        if version == 2:
            limit = _read_int(os.path.join(base, "memory.max"))
            used = _read_int(os.path.join(base, "memory.current"))
        else:
            limit = _read_int(os.path.join(base, "memory.limit_in_bytes"))
            used = _read_int(os.path.join(base, "memory.usage_in_bytes"))
            if limit is not None and limit >= 1 << 60:  # v1's "no limit"
                limit = None
        if limit is None:
            continue
        left = max(0, limit - (used or 0))
        best = left if best is None else min(best, left)
    return best


def rlimit_as_left_bytes() -> Optional[int]:
    """Address space left under ``RLIMIT_AS`` (``ulimit -v``), or None when unlimited."""
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    except (ImportError, OSError, ValueError):
        return None
    if soft in (resource.RLIM_INFINITY, -1) or soft < 0:
        return None
    used = 0
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmSize:"):
                    used = int(line.split()[1]) * 1024
                    break
    except (OSError, ValueError):
        pass
    return max(0, int(soft) - used)


def available_memory_bytes() -> Optional[int]:
    """Bytes that can be allocated now without swapping and within this process's cgroup and
    ``RLIMIT_AS`` limits, or None when unknown."""
    limits = [v for v in (_system_available_bytes(), cgroup_memory_left_bytes(),
                          rlimit_as_left_bytes()) if v is not None]
    return min(limits) if limits else None


def _system_available_bytes() -> Optional[int]:
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    parts = line.split()
                    unit = parts[2].lower() if len(parts) > 2 else "kb"
                    scale = {"kb": 1024, "mb": 1 << 20, "gb": 1 << 30}.get(unit, 1)
                    return int(parts[1]) * scale
    except OSError:
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def available_device_memory_bytes(device: str = "host") -> Optional[int]:
    """Bytes that can be allocated now on ``device``: ``host`` (or ``llvm``: the CPU backend
    uses host memory) → :func:`available_memory_bytes`; ``cuda`` → the GPU's free memory
    (:func:`refnlos.runtime.backend.gpu_memory`); None when unknown."""
    if device in ("host", "llvm"):
        return available_memory_bytes()
    if device == "cuda":
        from .backend import gpu_memory

        m = gpu_memory()
        return None if m is None else m[0]
    raise ValueError(f"device: {device!r} is not one of 'host', 'llvm', 'cuda'")


def format_bytes(n: float) -> str:
    """``1536`` → ``'1.5 KiB'``."""
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} TiB"  # pragma: no cover


#: A reading of the available memory is reused for this long (seconds) by
#: :func:`check_memory` for plans below :data:`RECENT_SHARE` of it: reading the limits costs
#: ~0.5 ms (five files under /proc and /sys), the most of a warm millisecond render.
RECENT_S = 1.0
#: Largest share of a recent reading that a plan may need for the reading to be reused.
RECENT_SHARE = 1.0 / 16.0
_recent: "dict" = {}


def _available(device: str, total: int) -> Optional[int]:
    """:func:`available_device_memory_bytes` of ``device``, or its reading of less than
    :data:`RECENT_S` ago when ``total`` is far below it (:data:`RECENT_SHARE`). The check is a
    guard against plans that cannot fit, not a reservation (what other processes use can
    change between any reading and the allocation); a plan of a sixteenth of what was free a
    second ago is not the one it is there to stop."""
    now = time.monotonic()
    hit = _recent.get(device)
    if hit is not None and now - hit[0] < RECENT_S and hit[1] is not None and \
            total <= RECENT_SHARE * hit[1]:
        return hit[1]
    avail = available_device_memory_bytes(device)
    _recent[device] = (now, avail)
    return avail


def check_memory(items: Sequence[Tuple[str, int]], *, what: str = "render",
                 fix: str = "", available: Optional[int] = None,
                 fraction: float = DEFAULT_FRACTION, error=InsufficientMemoryError,
                 device: str = "host") -> int:
    """Raise ``error`` when the planned allocations ``items`` exceed ``fraction`` of the
    available memory.

    Parameters
    ----------
    items : sequence of (label, bytes)
        The large allocations (e.g. ``("H accumulator (float64)", 8 * n)``).
    what : str
        What is being allocated (first words of the message).
    fix : str
        How to reduce the need (appended to the message).
    available : int, optional
        Available bytes (default :func:`available_device_memory_bytes` of ``device``;
        unknown → no check).
    fraction : float
        Usable share of ``available``.
    error : exception class
        Raised with the message (default :class:`InsufficientMemoryError`).
    device : str
        Where the items live: ``host`` (CPU memory; also the LLVM backend's arrays) or
        ``cuda`` (GPU memory). The same rule applies to both.

    Returns
    -------
    int
        The total planned bytes.
    """
    total = int(sum(int(b) for _, b in items))
    avail = _available(device, total) if available is None else int(available)
    if avail is None:
        return total
    if total > fraction * avail:
        parts = ", ".join(f"{label} {format_bytes(b)}" for label, b in items)
        raise error(
            f"{what}: needs {format_bytes(total)} ({parts}) but only {format_bytes(avail)} of "
            f"{'GPU ' if device == 'cuda' else ''}memory is available (limit {fraction:.0%} of "
            f"it). {fix}".rstrip())
    return total


#: glibc, for malloc_trim (None: not looked up yet; False: not available)
_LIBC = None


def return_memory() -> None:
    """Give freed memory back to the system after a render ended or was refused: Python's
    cycles collected, Dr.Jit's allocation cache flushed and glibc's free heap trimmed
    (``malloc_trim``; large NumPy arrays are unmapped when freed anyway)."""
    import ctypes
    import gc

    global _LIBC
    gc.collect()
    try:
        from .backend import drjit

        dr = drjit()
        flush = getattr(dr, "flush_malloc_cache", None)
        if flush is not None:
            flush()
    except Exception:  # noqa: BLE001 - best effort
        pass
    if _LIBC is None:
        try:
            _LIBC = ctypes.CDLL("libc.so.6")
            _LIBC.malloc_trim.argtypes = [ctypes.c_size_t]
        except (OSError, AttributeError):
            _LIBC = False
    if _LIBC:
        _LIBC.malloc_trim(0)
