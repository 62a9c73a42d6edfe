"""Real FFTs for the imaging filters: SciPy's pocketfft, without ``import scipy.fft``.

``import scipy.fft`` costs ~0.2 s of a fresh process (SciPy 1.17 imports ``scipy.special``
and its array-API wrappers along with it), about a tenth of a ``refnlos run`` of the fig6
Bunny. The transforms themselves are SciPy's compiled pocketfft extension,
``scipy/fft/_pocketfft/pypocketfft``: this module loads that extension by its file and calls
it as ``scipy.fft.rfft`` / ``irfft`` / ``next_fast_len`` do, so the results are the same bit for
bit (tests/imaging/test_fft.py). Where the extension is not found or does not have the
expected functions (another SciPy layout), every call goes to ``scipy.fft``.
"""
from __future__ import annotations

import importlib.util
import os
import threading
from typing import Optional

import numpy as np

_LOCK = threading.Lock()
_EXT = None          # the loaded extension, False when unavailable, None before the first try


def _extension():
    global _EXT
    if _EXT is None:
        with _LOCK:
            if _EXT is None:
                _EXT = _load() or False
    return _EXT or None


def _load():
    spec = importlib.util.find_spec("scipy")
    if spec is None or not spec.submodule_search_locations:
        return None
    folder = os.path.join(list(spec.submodule_search_locations)[0], "fft", "_pocketfft")
    try:
        names = [f for f in os.listdir(folder) if f.startswith("pypocketfft.")]
    except OSError:
        return None
    for name in names:
        try:
            s = importlib.util.spec_from_file_location("pypocketfft", os.path.join(folder, name))
            if s is None or s.loader is None:
                continue
            m = importlib.util.module_from_spec(s)
            s.loader.exec_module(m)
        except Exception:   # noqa: BLE001 - any failure: use scipy.fft
            continue
        if all(hasattr(m, f) for f in ("r2c", "c2r", "good_size")):
            return m
    return None


def _workers(workers: Optional[int]) -> int:
    if workers is None:
        return 1
    if workers < 0:
        return max(1, (os.cpu_count() or 1) + 1 + int(workers))
    return max(1, int(workers))


def next_fast_len(n: int, real: bool = False) -> int:
    """``scipy.fft.next_fast_len(n, real)``."""
    m = _extension()
    if m is None:
        import scipy.fft
        return scipy.fft.next_fast_len(n, real=real)
    return int(m.good_size(int(n), bool(real)))


def _padded(x: np.ndarray, n: int, axis: int) -> np.ndarray:
    """``x`` cut or zero-padded to length ``n`` along ``axis`` (as scipy.fft does)."""
    size = x.shape[axis]
    if size == n:
        return x
    if size > n:
        sl = [slice(None)] * x.ndim
        sl[axis] = slice(0, n)
        return x[tuple(sl)]
    shape = list(x.shape)
    shape[axis] = n
    out = np.zeros(shape, x.dtype)
    sl = [slice(None)] * x.ndim
    sl[axis] = slice(0, size)
    out[tuple(sl)] = x
    return out


def rfft(x: np.ndarray, n: int, axis: int = -1, workers: Optional[int] = None) -> np.ndarray:
    """``scipy.fft.rfft(x, n, axis=axis, workers=workers)`` for real float32 / float64 ``x``."""
    m = _extension()
    x = np.asarray(x)
    if m is None or x.dtype not in (np.float32, np.float64):
        import scipy.fft
        return scipy.fft.rfft(x, n, axis=axis, workers=workers)
    axis = axis % x.ndim
    return m.r2c(_padded(x, int(n), axis), (axis,), True, 0, None, _workers(workers))


def irfft(X: np.ndarray, n: int, axis: int = -1, workers: Optional[int] = None) -> np.ndarray:
    """``scipy.fft.irfft(X, n, axis=axis, workers=workers)`` (norm "backward") for complex64 /
    complex128 ``X``."""
    m = _extension()
    X = np.asarray(X)
    if m is None or X.dtype not in (np.complex64, np.complex128):
        import scipy.fft
        return scipy.fft.irfft(X, n, axis=axis, workers=workers)
    axis = axis % X.ndim
    n = int(n)
    return m.c2r(_padded(X, n // 2 + 1, axis), (axis,), n, False, 2, None, _workers(workers))
