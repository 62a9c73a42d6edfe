"""Run files of the regression benchmarks: reading, checking and writing them atomically.

A run file is pytest-benchmark's JSON (``pytest --benchmark-json``): ``machine_info``,
``commit_info``, ``datetime``, ``version`` and ``benchmarks``, each benchmark with ``name``,
``fullname``, ``group``, ``params``, ``extra_info`` and ``stats`` whose ``data`` holds every
raw round time in seconds. ``refnlos bench run`` adds a ``refnlos`` section (commit, dirty
flag, machine, Dr.Jit backend and threads, CPU load per pass, the passes' records) and, per
benchmark, ``extra_info["refnlos_rounds_per_pass"]``, ``extra_info["refnlos_pass_disturbed"]`` and
``extra_info["refnlos_cache_state"]`` (:mod:`refnlos.bench.plugin`). Plain pytest-benchmark
files are read as one pass each.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Dict


class BenchError(ValueError):
    """A bad input of a ``refnlos bench`` command (a file, an option): one line, exit 2."""


def _finite(obj):
    """``obj`` with non-finite floats replaced by None (JSON has no NaN or infinity)."""
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def write_json(path, obj: Any) -> Path:
    """Write ``obj`` as indented JSON to ``path`` atomically (a reader sees the old file or the
    new one, never half of it); non-finite floats become null. Returns the path."""
    from ..io._atomic import atomic_path

    path = Path(path)
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(_finite(obj), indent=1, allow_nan=False)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text + "\n", encoding="utf-8")
    return path


def write_text(path, text: str) -> Path:
    """Write ``text`` to ``path`` atomically."""
    from ..io._atomic import atomic_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8")
    return path


def read_json(path, what: str) -> Any:
    """The JSON content of ``path``; :class:`BenchError` naming ``what`` and the fix when the
    file is missing or not JSON."""
    p = Path(path)
    if not p.is_file():
        raise BenchError(f"{what} {p}: no such file")
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise BenchError(f"{what} {p}: not a JSON file ({e}); give a file written by "
                         "`refnlos bench run` or `pytest --benchmark-json`") from None


def load_run(path) -> Dict[str, Any]:
    """A run file, checked: every benchmark has a ``fullname`` and raw timings.

    Raises
    ------
    BenchError
        naming the file, the benchmark and the field, and how to get a usable file.
    """
    run = read_json(path, "run file")
    if not isinstance(run, dict) or not isinstance(run.get("benchmarks"), list):
        raise BenchError(f"run file {path}: no 'benchmarks' list; give a pytest-benchmark JSON "
                         "file (`refnlos bench run -o RUN.json` or `pytest --benchmark-json`)")
    for i, b in enumerate(run["benchmarks"]):
        name = b.get("fullname") or b.get("name") if isinstance(b, dict) else None
        if not name:
            raise BenchError(f"run file {path}: benchmarks[{i}] has no 'fullname' or 'name'")
        data = (b.get("stats") or {}).get("data")
        if not data:
            raise BenchError(f"run file {path}: benchmark {name!r} has no raw timings "
                             "(stats.data); pytest-benchmark keeps them with --benchmark-json "
                             "(or --benchmark-save-data), `refnlos bench run` always does")
        if not all(isinstance(x, (int, float)) and x > 0 and math.isfinite(x) for x in data):
            raise BenchError(f"run file {path}: benchmark {name!r}: stats.data must be "
                             "positive round times in seconds")
    return run


def bench_key(b: dict) -> str:
    """The identity of a benchmark across runs: its ``fullname`` (file::test[params])."""
    return b.get("fullname") or b["name"]


def rounds_per_pass(b: dict):
    """The rounds of each pass of benchmark ``b`` (None: one pass)."""
    r = (b.get("extra_info") or {}).get("refnlos_rounds_per_pass")
    data = (b.get("stats") or {}).get("data") or []
    if isinstance(r, list) and r and sum(r) == len(data):
        return [int(x) for x in r]
    return None


def pass_disturbed(b: dict):
    """Per pass of benchmark ``b``: whether other processes took the cores while it ran (None
    when the file does not say)."""
    d = (b.get("extra_info") or {}).get("refnlos_pass_disturbed")
    r = rounds_per_pass(b)
    if isinstance(d, list) and r and len(d) == len(r):
        return [bool(x) for x in d]
    return None


def run_label(run: dict) -> str:
    """A short label of a run: the commit (+ ``*`` when dirty) or its date."""
    ref = run.get("refnlos") or {}
    ci = run.get("commit_info") or {}
    sha = ref.get("commit") or ci.get("id")
    dirty = ref.get("dirty", ci.get("dirty"))
    if sha:
        return f"{sha[:10]}{'*' if dirty else ''}"
    return str(run.get("datetime", "unknown"))[:19]


def machine_key(run: dict) -> str:
    """Which machine a run was measured on (host name and CPU model)."""
    ref = (run.get("refnlos") or {}).get("machine") or {}
    mi = run.get("machine_info") or {}
    host = ref.get("node") or mi.get("node") or "unknown"
    cpu = ref.get("cpu") or ((mi.get("cpu") or {}).get("brand_raw")) or mi.get("processor") \
        or ""
    return f"{host} ({cpu})" if cpu else host
