"""A small on-disk cache of set-up results that depend only on the geometry (shared by processes).

A fresh process (a ``refnlos`` command, a Dask worker) pays for set-up that an earlier process
already computed for the same geometry: the direction cells of the connect estimator
(:mod:`refnlos.transport.direction_cells`, ~0.5 s for the Bunny on 2 cores), its shadow
intervals (:func:`refnlos.transport.tracer.build_occluder_intervals`), the bounce-3
quadrature H (:mod:`refnlos.transport.deterministic`, ~0.85 s for the Bunny with 128 SPADs)
and the colour tables of the images (:func:`refnlos.io.images.colorize`).
Those results are stored here as ``.npz`` files, keyed by

- the caller's content key (a SHA-1 of the exact inputs: segment records, SPADs, bins, ...),
- the kind of result, and
- the **engine fingerprint**: the refnlos version and a SHA-1 of the source of the code that
  computes the results (``refnlos/transport``, ``refnlos/materials``, ``refnlos/runtime``), so
  an edited engine never reads a result of the old one.

Folder: ``$REFNLOS_SETUP_CACHE_DIR``, else ``$XDG_CACHE_HOME/refnlos/setup``, else
``~/.cache/refnlos/setup``; ``REFNLOS_SETUP_CACHE_DIR=off`` (or ``0``, ``none``, empty) turns
the cache off. Files are written under a unique temporary name and renamed into place (atomic:
concurrent processes and interruptions never leave a partial file); an unreadable file is
removed and counts as a miss; when the folder grows over ``$REFNLOS_SETUP_CACHE_MAX_MB``
(default 512 MB) the least recently used files are removed. A folder that cannot be written
only costs the speed (one warning per process).
"""
from __future__ import annotations

import functools
import hashlib
import os
import uuid
import warnings
from pathlib import Path
from typing import Dict, Optional

import numpy as np

#: Environment variable naming the folder (or "off").
ENV_DIR = "REFNLOS_SETUP_CACHE_DIR"
#: Environment variable with the size limit in MB.
ENV_MAX_MB = "REFNLOS_SETUP_CACHE_MAX_MB"
DEFAULT_MAX_MB = 512
#: The source folders whose code computes cached results (relative to the package).
ENGINE_SOURCES = ("transport", "materials", "runtime")
#: Hits, misses and writes of this process (diagnostics; tests read them).
stats = {"hits": 0, "misses": 0, "writes": 0}
_warned = []


def cache_dir() -> Optional[Path]:
    """The cache folder, or None when the cache is off."""
    env = os.environ.get(ENV_DIR)
    if env is not None:
        if env.strip().lower() in ("", "0", "off", "none", "false"):
            return None
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "refnlos" / "setup"


def source_fingerprint(folders) -> str:
    """SHA-1 of every ``.py`` file under the package ``folders`` (names relative to the
    package; relative path and bytes, in sorted order): the key part that changes whenever
    the code computing a cached result does."""
    root = Path(__file__).resolve().parents[1]
    h = hashlib.sha1()
    for sub in folders:
        for p in sorted((root / sub).rglob("*.py")):
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def package_stamp(name: str) -> Optional[str]:
    """``"<name> <version>"`` of an installed package, read from the version file next to its
    ``__init__.py`` (setuptools-scm's ``_version.py``: matplotlib) or its ``__version__`` when
    it is imported already, without importing it or :mod:`importlib.metadata` (together
    ~50 ms of a fresh ``refnlos run``); without a version file, its location and the
    modification time of its ``__init__.py``. None when it is not installed."""
    import importlib.util
    import sys

    mod = sys.modules.get(name)
    if mod is not None and isinstance(getattr(mod, "__version__", None), str):
        return f"{name} {mod.__version__}"
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError):
        return None
    if spec is None or not spec.origin or not os.path.isfile(spec.origin):
        return None
    root = os.path.dirname(spec.origin)
    try:
        with open(os.path.join(root, "_version.py"), encoding="utf-8") as f:
            for line in f.read(8192).splitlines():
                if line.startswith(("version =", "__version__ =")):
                    return f"{name} " + line.split("=", 1)[1].strip().strip("'\"")
    except OSError:
        pass
    try:
        return f"{name} at {root}, {os.stat(spec.origin).st_mtime_ns}"
    except OSError:
        return None


@functools.lru_cache(maxsize=1)
def engine_fingerprint() -> str:
    """SHA-1 of the refnlos version and of the source under :data:`ENGINE_SOURCES`
    (:func:`source_fingerprint`); computed once per process."""
    from .. import __version__

    h = hashlib.sha1(f"refnlos {__version__}".encode())
    h.update(source_fingerprint(ENGINE_SOURCES).encode())
    return h.hexdigest()


def _path(kind: str, key: str) -> Optional[Path]:
    d = cache_dir()
    if d is None:
        return None
    name = hashlib.sha1(f"{kind}|{key}|{engine_fingerprint()}".encode()).hexdigest()
    return d / f"{kind}-{name}.npz"


def load(kind: str, key: str) -> Optional[Dict[str, np.ndarray]]:
    """The arrays stored for (``kind``, ``key``) by this engine version, or None."""
    p = _path(kind, key)
    if p is None or not p.is_file():
        stats["misses"] += 1
        return None
    try:
        with np.load(p, allow_pickle=False) as z:
            out = {k: z[k] for k in z.files}
    except Exception:              # truncated / foreign file: drop it, rebuild
        try:
            p.unlink()
        except OSError:
            pass
        stats["misses"] += 1
        return None
    try:
        os.utime(p)                # least recently *used* eviction
    except OSError:
        pass
    stats["hits"] += 1
    return out


def store(kind: str, key: str, arrays: Dict[str, np.ndarray]) -> bool:
    """Store ``arrays`` for (``kind``, ``key``) atomically; False when the cache is off or the
    folder cannot be written (warned once per process)."""
    p = _path(kind, key)
    if p is None:
        return False
    tmp = p.with_name(f".{p.stem}.{uuid.uuid4().hex}.tmp.npz")
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        np.savez(tmp, **{k: np.asarray(v) for k, v in arrays.items()})
        os.replace(tmp, p)
    except OSError as e:
        try:
            tmp.unlink()
        except OSError:
            pass
        if not _warned:
            _warned.append(True)
            warnings.warn(f"refnlos: the set-up cache folder {p.parent} cannot be written "
                          f"({e}); set {ENV_DIR} to a writable folder or to 'off'",
                          RuntimeWarning, stacklevel=3)
        return False
    stats["writes"] += 1
    _prune(p.parent)
    return True


def _prune(d: Path) -> None:
    """Remove the least recently used files while the folder is over the size limit."""
    limit = max_bytes()
    try:
        files = [(f.stat().st_mtime, f.stat().st_size, f) for f in d.glob("*.npz")
                 if not f.name.startswith(".")]
    except OSError:
        return
    total = sum(s for _, s, _ in files)
    for _, size, f in sorted(files, key=lambda t: t[0]):
        if total <= limit:
            break
        try:
            f.unlink()
            total -= size
        except OSError:
            pass


def max_bytes() -> int:
    """The folder's size bound (``$REFNLOS_SETUP_CACHE_MAX_MB``, default 512 MB) in bytes."""
    try:
        return int(float(os.environ.get(ENV_MAX_MB, DEFAULT_MAX_MB)) * (1 << 20))
    except ValueError:
        return DEFAULT_MAX_MB << 20


def info() -> dict:
    """What the cache holds: its folder (None when off), the size bound, and per kind of
    result (``quadrature``, ``occluders``, ``cells``, ...) the files and bytes, with how many
    of them this engine version can read (its fingerprint is in the file name's hash, so the
    others are only counted as files of the kind)."""
    d = cache_dir()
    out = {"folder": None if d is None else str(d), "enabled": d is not None,
           "env": ENV_DIR, "max_bytes": max_bytes(), "engine_fingerprint": engine_fingerprint(),
           "files": 0, "bytes": 0, "kinds": {}}
    if d is None or not d.is_dir():
        return out
    for f in sorted(d.glob("*.npz")):
        if f.name.startswith("."):
            continue
        try:
            size = f.stat().st_size
        except OSError:
            continue
        kind = f.name.rsplit("-", 1)[0]
        k = out["kinds"].setdefault(kind, {"files": 0, "bytes": 0})
        k["files"] += 1
        k["bytes"] += size
        out["files"] += 1
        out["bytes"] += size
    return out


def clear() -> int:
    """Remove every file of the cache folder (this engine version's and others'); returns
    how many were removed."""
    d = cache_dir()
    if d is None or not d.is_dir():
        return 0
    n = 0
    for f in d.glob("*.npz"):
        try:
            f.unlink()
            n += 1
        except OSError:
            pass
    for f in d.glob(".*.tmp.npz"):      # a writer interrupted before its rename
        try:
            f.unlink()
        except OSError:
            pass
    return n
