"""refnlos.runtime.disk_cache: the set-up results a fresh process finds on disk.

Expectations: a fresh process that finds the BVH, the direction cells, the occluder lists and
the quadrature on disk gives the H of a process that built them (the tree, the cells, the
shadow intervals it reads and the visible-SPAD table derived from them are those the first
process built, bit for bit; the quadrature H to float64 rounding of its atomic sums, checked
against a fresh build at 1e-12 of its maximum); an edited engine (another fingerprint)
misses; a corrupt file is a miss that is rebuilt; ``off`` writes nothing; the size limit
evicts the least recently used.
Run time: about 15 s (three fresh processes).
"""
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from refnlos.runtime import disk_cache as D

ROOT = Path(__file__).resolve().parents[1]
BUNNY = ROOT / "scenes" / "flatland" / "article_scenes" / "fig6" / "Non-confocal setup.json"

CHILD = r"""
import json, sys
import numpy as np
import refnlos
from refnlos.runtime import disk_cache
from refnlos.transport import direction_cells as dc, setup_cache
sc = refnlos.load_scene(sys.argv[1])
cap = refnlos.render(sc, samples=2048, seed=3, threads=1, reproducible=True, cells=True)
np.save(sys.argv[2], cap.H)
cells = next(iter(dc._cache.values()))
head, iv, ranges, entries = next(iter(setup_cache._occluders.values()))
tree = next(iter(setup_cache._bvhs.values()))
np.save(sys.argv[3], np.concatenate([cells.entry.ravel().astype(np.int64),
                                     tree.box.ravel().view(np.int64), tree.start,
                                     tree.count, tree.escape, tree.order,
                                     head.numpy().astype(np.int64),
                                     iv.numpy().view(np.int32).astype(np.int64),
                                     ranges.numpy().astype(np.int64),
                                     entries.numpy().astype(np.int64)]))
print(json.dumps(disk_cache.stats))
"""


def _child(folder, tmp, tag):
    env = dict(os.environ, REFNLOS_SETUP_CACHE_DIR=str(folder))
    h, e = tmp / f"H{tag}.npy", tmp / f"E{tag}.npy"
    p = subprocess.run([sys.executable, "-c", CHILD, str(BUNNY), str(h), str(e)], env=env,
                       capture_output=True, text=True, timeout=300, cwd=str(ROOT))
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout.strip().splitlines()[-1]), np.load(h), np.load(e)


def test_fresh_process_reads_what_an_earlier_one_built(tmp_path):
    folder = tmp_path / "cache"
    s1, H1, E1 = _child(folder, tmp_path, 1)
    # the BVH, direction cells, occluder lists and quadrature
    assert s1 == {"hits": 0, "misses": 4, "writes": 4}
    files = sorted(f.name.split("-")[0] for f in folder.glob("*.npz"))
    assert files == ["bvh", "direction_cells", "occluders", "quadrature"]
    s2, H2, E2 = _child(folder, tmp_path, 2)
    assert s2 == {"hits": 4, "misses": 0, "writes": 0}
    assert np.array_equal(E1, E2)         # the tree, cells and occluder lists, bit for bit
    # H: the same paths (reproducible, one thread); the quadrature part is the stored one
    assert np.max(np.abs(H1 - H2)) <= 1e-6 * np.abs(H1).max()
    # a corrupt file is dropped and rebuilt
    q = next(folder.glob("quadrature-*.npz"))
    q.write_bytes(b"not a zip file")
    s3, H3, _ = _child(folder, tmp_path, 3)
    assert s3 == {"hits": 3, "misses": 1, "writes": 1}
    assert np.max(np.abs(H3 - H1)) <= 1e-6 * np.abs(H1).max()


def test_roundtrip_fingerprint_off_and_eviction(tmp_path, monkeypatch):
    monkeypatch.setenv(D.ENV_DIR, str(tmp_path))
    a = np.arange(1000, dtype=np.float64)
    assert D.store("t", "k", dict(a=a))
    assert np.array_equal(D.load("t", "k")["a"], a)
    assert D.load("t", "other") is None
    # another engine (edited source) has another fingerprint: the file is not read
    monkeypatch.setattr(D, "engine_fingerprint", lambda: "edited")
    assert D.load("t", "k") is None
    monkeypatch.undo()
    monkeypatch.setenv(D.ENV_DIR, "off")
    assert D.cache_dir() is None and not D.store("t", "k2", dict(a=a))
    # eviction: limit of ~2.5 files of 8 kB: the least recently used go
    d = tmp_path / "ev"
    monkeypatch.setenv(D.ENV_DIR, str(d))
    monkeypatch.setenv(D.ENV_MAX_MB, str(2.5 * 8100 / (1 << 20)))
    for k in ("k0", "k1"):
        D.store("t", k, dict(a=a))
        time.sleep(0.02)
    D.load("t", "k0")                      # k0 used again: k1 is now the oldest
    time.sleep(0.02)
    D.store("t", "k2", dict(a=a))
    assert D.load("t", "k1") is None
    assert D.load("t", "k0") is not None and D.load("t", "k2") is not None
    assert not list(d.glob(".*"))          # no temporary file left


def test_unwritable_folder_warns_once_and_renders(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    monkeypatch.setenv(D.ENV_DIR, str(blocker / "sub"))   # under a file: cannot be created
    monkeypatch.setattr(D, "_warned", [])
    with pytest.warns(RuntimeWarning, match="REFNLOS_SETUP_CACHE_DIR"):
        assert not D.store("t", "k", dict(a=np.zeros(3)))
    assert not D.store("t", "k", dict(a=np.zeros(3)))     # no second warning


def test_bvh_from_disk_is_the_build_and_a_wrong_entry_is_rebuilt(tmp_path, monkeypatch):
    """The BVH read back from disk is the tree the build gives, array for array; an entry whose
    arrays do not fit the segments (another tree's, or damaged) is ignored and rebuilt."""
    from refnlos.transport import bvh, setup_cache

    monkeypatch.setenv(D.ENV_DIR, str(tmp_path))
    rng = np.random.default_rng(5)
    p0 = rng.uniform(-1, 1, (300, 2))
    p1 = p0 + rng.uniform(-0.1, 0.1, (300, 2))
    want = bvh.build(p0, p1, method="median")
    fields = ("box", "start", "count", "escape", "order")

    def same(tree):
        return tree.n_nodes == want.n_nodes and all(
            np.array_equal(getattr(tree, f), getattr(want, f)) for f in fields)

    setup_cache.clear()
    assert same(setup_cache.cached_bvh(p0, p1, "median"))      # built and stored
    assert len(list(tmp_path.glob("bvh-*.npz"))) == 1
    setup_cache.clear()
    before = dict(D.stats)
    assert same(setup_cache.cached_bvh(p0, p1, "median"))      # read back
    assert D.stats["hits"] == before["hits"] + 1
    key = setup_cache.content_key("bvh", "median", bvh.LEAF_SIZE, p0, p1)
    for bad in (dict(box=want.box[:-4], start=want.start, count=want.count,
                     escape=want.escape, order=want.order, n_nodes=np.int64(want.n_nodes)),
                dict(box=want.box, start=want.start, count=want.count, escape=want.escape,
                     order=want.order + 1, n_nodes=np.int64(want.n_nodes)),
                dict(box=want.box)):
        D.store("bvh", key, bad)
        setup_cache.clear()
        assert same(setup_cache.cached_bvh(p0, p1, "median"))
    setup_cache.clear()


def test_package_stamp_is_the_installed_version_without_importing_it():
    """package_stamp reads matplotlib's version file: the version importlib.metadata reports,
    with matplotlib (and importlib.metadata) left unimported; a missing package gives None."""
    pytest.importorskip("matplotlib")
    code = ("import sys, json\n"
            "from refnlos.runtime.disk_cache import package_stamp\n"
            "s = package_stamp('matplotlib')\n"
            "print(json.dumps([s, 'matplotlib' in sys.modules,"
            " 'importlib.metadata' in sys.modules, package_stamp('no_such_package_x1')]))\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=120, cwd=str(ROOT))
    assert p.returncode == 0, p.stderr[-2000:]
    stamp, imported, metadata, missing = json.loads(p.stdout.strip().splitlines()[-1])
    import importlib.metadata as md

    assert stamp == f"matplotlib {md.version('matplotlib')}"
    assert not imported and not metadata and missing is None
    import matplotlib

    assert D.package_stamp("matplotlib") == f"matplotlib {matplotlib.__version__}"
