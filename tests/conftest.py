"""Settings shared by every test.

The on-disk set-up cache (:mod:`refnlos.runtime.disk_cache`) goes to a fresh temporary folder
for the session (subprocesses inherit it), so tests neither read a result an earlier run left
in ``~/.cache`` nor leave files there.
"""
import os
import shutil
import tempfile

_SETUP_CACHE = tempfile.mkdtemp(prefix="refnlos-test-setup-cache-")
os.environ["REFNLOS_SETUP_CACHE_DIR"] = _SETUP_CACHE


def pytest_unconfigure(config):
    shutil.rmtree(_SETUP_CACHE, ignore_errors=True)
