"""pytest configuration of the benchmark suites (only used when pytest is pointed at benchmarks/).

- Collects ``bench_*.py`` files as test modules (the default run, ``testpaths = ["tests"]``,
  never sees them).
- ``REFNLOS_BENCH_SMOKE=1`` shrinks every size (see :mod:`benchmarks._common`); the smoke test in
  ``tests/test_benchmarks_smoke.py`` runs the whole suite that way with ``--benchmark-disable``.
- The ``record`` fixture collects each test's measured figures; at the end of the session they
  are written as JSON to ``$REFNLOS_BENCH_RECORD`` (if set) for ``make_results.py``, and copied into
  pytest-benchmark's ``extra_info`` when the test uses the ``benchmark`` fixture.
"""
from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

_HERE = Path(__file__).resolve().parent
for p in (str(_HERE.parent), str(_HERE)):
    if p not in sys.path:
        sys.path.insert(0, p)

_RECORDS: list = []


def pytest_collect_file(file_path, parent):
    if file_path.suffix == ".py" and file_path.name.startswith("bench_"):
        return pytest.Module.from_parent(parent, path=file_path)
    return None


@pytest.fixture
def record(request):
    """A dict the test fills with its figures (JSON-serialisable); stored with the node id."""
    d: dict = {}
    if "benchmark" in request.fixturenames:
        d = request.getfixturevalue("benchmark").extra_info   # same dict: lands in the JSON
    yield d
    if not d:   # skipped before measuring anything
        return
    entry = {"nodeid": request.node.nodeid, "name": request.node.name,
             "module": request.node.module.__name__.rsplit(".", 1)[-1], **d}
    _RECORDS.append(entry)


def _jsonable(v) -> bool:
    try:
        json.dumps(v)
        return True
    except (TypeError, ValueError):
        return False


def pytest_sessionfinish(session, exitstatus):
    out = os.environ.get("REFNLOS_BENCH_RECORD")
    if not out:
        return
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    clean = [{k: v for k, v in r.items() if _jsonable(v)} for r in _RECORDS]
    Path(out).write_text(json.dumps(clean, indent=1))
