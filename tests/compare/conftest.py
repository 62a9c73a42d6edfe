import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

from compare_helpers import TINY  # noqa: E402


@pytest.fixture
def tiny_study(tmp_path):
    p = tmp_path / "tiny.toml"
    p.write_text(TINY)
    return p


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """The tiny study run in-process once per session: (summary, out, cache, study path)."""
    from refnlos.compare import load_study, run_study

    d = tmp_path_factory.mktemp("tiny")
    p = d / "tiny.toml"
    p.write_text(TINY)
    out, cache = d / "out", d / "cache"
    summary = run_study(load_study(p), out, workers=0, cache_dir=cache, progress=False)
    return summary, out, cache, p
