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
