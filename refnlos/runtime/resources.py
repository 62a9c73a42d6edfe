"""Memory checks before large allocations (no drjit here; plain stdlib + arithmetic).

:func:`available_memory_bytes` reads ``MemAvailable`` from ``/proc/meminfo`` (the kernel's
estimate of what can be allocated without swapping) and falls back to
``os.sysconf('SC_AVPHYS_PAGES') * SC_PAGE_SIZE`` (free pages) elsewhere. :func:`check_memory`
compares a named list of planned allocations with it and raises an error that lists every
item, the total, what is available and how to fix it, *before* any long work starts.

The module is self-contained so that other packages (imaging, the CLI) can use it too.
"""
from __future__ import annotations

import os
from typing import Optional, Sequence, Tuple

#: Fraction of the available memory a single render may plan to use.
DEFAULT_FRACTION = 0.8


class InsufficientMemoryError(MemoryError):
    """The planned allocations do not fit in the available memory."""


def available_memory_bytes() -> Optional[int]:
    """Bytes that can be allocated now without swapping, or None when unknown."""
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
    avail = available_device_memory_bytes(device) if available is None else int(available)
    if avail is None:
        return total
    if total > fraction * avail:
        parts = ", ".join(f"{label} {format_bytes(b)}" for label, b in items)
        raise error(
            f"{what}: needs {format_bytes(total)} ({parts}) but only {format_bytes(avail)} of "
            f"{'GPU ' if device == 'cuda' else ''}memory is available (limit {fraction:.0%} of "
            f"it). {fix}".rstrip())
    return total
