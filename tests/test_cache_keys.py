"""No stale H (issue #32): a render whose scene, capture option or engine version changed is
never served what the set-up caches (memory and disk) stored for another one, and
``refnlos cache info|clear`` shows and empties the disk cache.

Expectation: with both caches warm from the original scene, the changed render equals the same
render with every cache off and empty (the quadrature's float64 atomic sums may round
differently between two builds: compared at 1e-6 of H's maximum, while each change moves H by
far more than that, checked too); a changed engine fingerprint (another version) misses.
"""
import dataclasses
import json
import os
import subprocess
import sys

import numpy as np
import pytest

import refnlos
from refnlos.runtime import disk_cache
from refnlos.scene import builtin_scene
from refnlos.transport.render import translate_scene
from refnlos.transport import setup_cache

N = 4000


def _render(sc):
    return refnlos.render(sc, samples=N, seed=5, threads=1, reproducible=True).H.astype(
        np.float64)


def _uncached(sc, monkeypatch):
    with monkeypatch.context() as m:
        m.setenv(disk_cache.ENV_DIR, "off")
        setup_cache.clear()
        return _render(sc)


def _moved(sc, dy):
    """The hidden objects moved by dy (the wall, SPADs and devices stay)."""
    moved = translate_scene(sc.replace(wall=None), 0.0, dy)
    return sc.replace(objects=moved.objects)


@pytest.fixture
def warm(tmp_path, monkeypatch):
    monkeypatch.setenv(disk_cache.ENV_DIR, str(tmp_path / "setup"))
    setup_cache.clear()
    sc = builtin_scene("Line")
    H0 = _render(sc)                     # fills both caches (the quadrature H among them)
    assert disk_cache.info()["kinds"].get("quadrature", {}).get("files", 0) >= 1
    return sc, H0


@pytest.mark.parametrize("change", ["moved", "bins", "albedo", "spads"])
def test_a_changed_render_is_never_served_the_old_h(warm, monkeypatch, change):
    sc, H0 = warm
    if change == "moved":
        new = _moved(sc, 1e-3)
    elif change == "bins":
        new = sc.with_capture(delta_t_m=0.0031, n_bins=3200)
    elif change == "albedo":
        new = sc.replace(wall=dataclasses.replace(
            sc.wall, material=dataclasses.replace(sc.wall.material, albedo=0.6)))
    else:
        new = sc.replace(spads=dataclasses.replace(sc.spads, start=(1.2, -0.45)))
    for keep_memory in (True, False):    # warm in memory, or a fresh process reading the disk
        if not keep_memory:
            setup_cache.clear()
        H = _render(new)
        ref = _uncached(new, monkeypatch)
        tol = 1e-6 * ref.max()
        np.testing.assert_allclose(H, ref, rtol=0, atol=tol)
        if H.shape == H0.shape:
            assert np.abs(H - H0).max() > 100 * tol, "the change must move H"


def test_another_engine_version_misses(warm, monkeypatch):
    sc, _ = warm
    setup_cache.clear()
    before = dict(disk_cache.stats)
    _render(sc)
    assert disk_cache.stats["hits"] > before["hits"]          # the same engine: read back
    monkeypatch.setattr(refnlos, "__version__", "0.0.0-other")
    disk_cache.engine_fingerprint.cache_clear()
    try:
        setup_cache.clear()
        before = dict(disk_cache.stats)
        _render(sc)
        assert disk_cache.stats["hits"] == before["hits"]      # nothing of the other version
        assert disk_cache.stats["misses"] > before["misses"]
    finally:
        disk_cache.engine_fingerprint.cache_clear()


def test_cache_command_info_and_clear(warm, tmp_path):
    env = dict(os.environ, REFNLOS_SETUP_CACHE_DIR=str(tmp_path / "setup"))

    def cli(*args):
        p = subprocess.run([sys.executable, "-m", "refnlos", "cache", *args], env=env,
                           capture_output=True, text=True, timeout=120)
        assert p.returncode == 0, p.stderr
        return p.stdout

    st = json.loads(cli("info", "--json"))
    files = list((tmp_path / "setup").glob("*.npz"))
    assert st["enabled"] and st["files"] == len(files) >= 1
    assert st["bytes"] == sum(f.stat().st_size for f in files)
    assert st["max_bytes"] == disk_cache.DEFAULT_MAX_MB << 20
    assert "quadrature" in cli("info")
    assert f"removed {len(files)} files" in cli("clear")
    assert not list((tmp_path / "setup").glob("*.npz"))
    assert json.loads(cli("info", "--json"))["files"] == 0
    env["REFNLOS_SETUP_CACHE_DIR"] = "off"
    assert "off" in cli("info")
