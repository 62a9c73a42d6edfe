"""Fixtures for the io tests (helpers live in _io_captures.py, a unique module name)."""
import pytest

from _io_captures import build_capture


@pytest.fixture
def make_capture():
    return build_capture
