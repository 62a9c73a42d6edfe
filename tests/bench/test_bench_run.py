"""``refnlos bench run``: passes of pytest-benchmark, merged into one run file with every raw
timing, the commit, dirty flag, machine, backend, threads, CPU load and each row's cache
state; the plugin that runs inside each pass."""
import json
import subprocess
import textwrap

import numpy as np
import pytest

from refnlos.bench import plugin
from refnlos.bench.files import BenchError
from refnlos.bench.run import (QUICK, checkout_root, merge_passes, more_passes_needed,
                               resolve_suites)
from refnlos.cli import main

FAKE_SETUP_CACHE = '''
stats = {"bvh": [0, 0], "quadrature": [0, 0]}
_c = {}


def lookup(key):
    for name in stats:
        if (name, key) in _c:
            stats[name][0] += 1
        else:
            stats[name][1] += 1
            _c[(name, key)] = 1


def clear():
    _c.clear()
    for v in stats.values():
        v[0] = v[1] = 0
'''

TOY_BENCH = '''
import time

from refnlos.transport import setup_cache


def test_warm_render(benchmark):
    def f():
        setup_cache.lookup("scene")
        time.sleep(0.002)
    benchmark.pedantic(f, rounds=4, warmup_rounds=1, iterations=1)


def test_new_scene_render(benchmark):
    def f():
        setup_cache.clear()
        setup_cache.lookup("scene")
        time.sleep(0.002)
    benchmark.pedantic(f, rounds=4, warmup_rounds=1, iterations=1)


def test_reconstruct(benchmark):
    benchmark.pedantic(lambda: time.sleep(0.001), rounds=4, warmup_rounds=1, iterations=1)
'''

CONFTEST = '''
import pytest


def pytest_collect_file(file_path, parent):
    if file_path.suffix == ".py" and file_path.name.startswith("bench_"):
        return pytest.Module.from_parent(parent, path=file_path)
'''


@pytest.fixture
def toy_tree(tmp_path):
    """A tree shaped like refnlos's: benchmarks/ with a conftest collecting bench_*.py, and a
    stand-in refnlos.transport.setup_cache whose counters the plugin reads."""
    t = tmp_path / "tree"
    (t / "benchmarks").mkdir(parents=True)
    (t / "refnlos" / "transport").mkdir(parents=True)
    (t / "refnlos" / "__init__.py").write_text('__version__ = "toy"\n')
    (t / "refnlos" / "transport" / "__init__.py").write_text("")
    (t / "refnlos" / "transport" / "setup_cache.py").write_text(FAKE_SETUP_CACHE)
    (t / "benchmarks" / "conftest.py").write_text(CONFTEST)
    (t / "benchmarks" / "bench_toy.py").write_text(textwrap.dedent(TOY_BENCH))
    return t


def test_run_writes_one_pytest_benchmark_file_with_every_round(capsys, tmp_path, toy_tree):
    out = tmp_path / "run.json"
    # the file named explicitly: pytest collects it twice (conftest + argument); the plugin
    # keeps one of each
    rc = main(["bench", "run", "toy", "--tree", str(toy_tree), "-o", str(out), "--passes", "2",
               "--no-progress"])
    stdout = capsys.readouterr().out
    assert rc == 0, stdout
    assert "3 benchmarks, 2 passes" in stdout
    run = json.loads(out.read_text())
    assert {"machine_info", "commit_info", "benchmarks", "datetime", "version"} <= set(run)
    rows = {b["name"]: b for b in run["benchmarks"]}
    assert set(rows) == {"test_warm_render", "test_new_scene_render", "test_reconstruct"}
    for b in rows.values():
        assert b["extra_info"]["refnlos_rounds_per_pass"] == [4, 4]
        assert len(b["stats"]["data"]) == 8 and b["stats"]["rounds"] == 8
        assert b["stats"]["median"] > 0.0009
        assert len(b["extra_info"]["refnlos_pass_disturbed"]) == 2
        assert b["extra_info"]["refnlos_cache_source"].startswith("measured")
    assert rows["test_warm_render"]["extra_info"]["refnlos_cache_state"] == "cached"
    assert rows["test_new_scene_render"]["extra_info"]["refnlos_cache_state"] == "new scene"
    assert rows["test_reconstruct"]["extra_info"]["refnlos_cache_state"] == "no set-up cache"
    ref = run["refnlos"]
    assert ref["commit"] is None and ref["refnlos_version"] == "toy"   # not a git checkout
    assert ref["backend"] == "llvm" and ref["machine"]["usable_cpus"] >= 1
    assert len(ref["passes"]) == 2
    for p in ref["passes"]:
        assert p["rc"] == 0 and p["wall_s"] > 0 and isinstance(p["disturbed"], bool)
        assert p["others_cores"] is None or p["others_cores"] >= 0
    assert run["machine_info"]["cpu"]["brand_raw"]


def test_cache_state_from_the_name_where_there_are_no_counters(tmp_path):
    t = tmp_path / "plain"
    (t / "benchmarks").mkdir(parents=True)
    (t / "benchmarks" / "test_b.py").write_text(textwrap.dedent('''
        import time
        def test_new_scene(benchmark):
            benchmark.pedantic(time.sleep, args=(0.001,), rounds=3, iterations=1)
        def test_other(benchmark):
            benchmark.pedantic(time.sleep, args=(0.001,), rounds=3, iterations=1)
    '''))
    from refnlos.bench.run import bench_run

    run = bench_run(tmp_path / "r.json", ["benchmarks"], tree=t, passes=1, progress=False)
    info = {b["name"]: b["extra_info"] for b in run["benchmarks"]}
    assert info["test_new_scene"]["refnlos_cache_state"] == "new scene"
    assert info["test_new_scene"]["refnlos_cache_source"] == "inferred from the test name"
    assert info["test_other"]["refnlos_cache_state"] == "unknown"


def test_classify():
    z = {"bvh": (0, 0)}
    assert plugin.classify(z, {"bvh": (5, 1)}, 5) == "cached"
    assert plugin.classify(z, {"bvh": (0, 6)}, 5) == "new scene"
    assert plugin.classify({"bvh": (9, 9)}, {"bvh": (0, 1)}, 5) == "new scene"   # reset
    assert plugin.classify(z, {"bvh": (0, 1)}, 5) == "no set-up cache"           # set-up only
    assert plugin.classify(z, {"bvh": (0, 1)}, 5, clears=5) == "new scene"
    assert plugin.classify(None, z, 5) is None
    assert plugin.infer_from_name("test_x[auto-new-scene]") == "new scene"
    assert plugin.infer_from_name("test_jit[warm]") == "cached"
    assert plugin.infer_from_name("test_x") is None


def test_merge_passes_concatenates_rounds_and_marks_mixed_cache_states(tmp_path):
    def pass_(i, data, state, disturbed=False):
        return {"json": {"machine_info": {"node": "vm"}, "commit_info": {},
                         "refnlos_pass": {"backend": "llvm", "threads": 2},
                         "benchmarks": [{"fullname": "f::t", "name": "t", "extra_info":
                                         {"refnlos_cache_state": state},
                                         "stats": {"data": data}}]},
                "records": [{"kind": "x"}], "info": {"index": i, "warmup": i == 0,
                                                     "disturbed": disturbed}}

    passes = [pass_(0, [9.0], "cached"), pass_(1, [1.0, 1.2], "cached"),
              pass_(2, [1.1, 1.3, 1.4], "new scene", True)]
    run = merge_passes(passes, tree=tmp_path, selection=["benchmarks"])
    b = run["benchmarks"][0]
    assert b["stats"]["data"] == [1.0, 1.2, 1.1, 1.3, 1.4]      # the warm-up pass left out
    assert b["stats"]["median"] == 1.2 and b["stats"]["rounds"] == 5
    assert b["extra_info"]["refnlos_rounds_per_pass"] == [2, 3]
    assert b["extra_info"]["refnlos_pass_disturbed"] == [False, True]
    assert b["extra_info"]["refnlos_cache_state"] == "mixed: cached, new scene"
    assert run["refnlos"]["threads"] == 2 and run["refnlos"]["disturbed_passes"] == 1
    assert len(run["refnlos"]["records"]) == 2
    with pytest.raises(BenchError, match="no benchmark ran"):
        merge_passes([{"json": None, "records": None, "info": {"index": 0, "warmup": False,
                                                               "rc": 4, "log_tail": "boom"}}],
                     tree=tmp_path, selection=[])


def test_passes_needed_grows_with_the_spread():
    rng = np.random.default_rng(0)

    def run(sigma_w, sigma_b):
        d = np.concatenate([0.1 * np.exp(rng.normal(0, sigma_b)) * rng.lognormal(0, sigma_w, 5)
                            for _ in range(4)])
        return {"benchmarks": [{"fullname": "f::a", "stats": {"data": list(d)},
                                "extra_info": {"refnlos_rounds_per_pass": [5] * 4}}]}

    quiet, noisy, drifting = run(0.01, 0.0), run(0.10, 0.0), run(0.01, 0.10)
    assert more_passes_needed([quiet], 0.10) == 1
    assert more_passes_needed([noisy], 0.10) > 1
    assert more_passes_needed([drifting], 0.10) > 1       # between-process spread counts
    assert more_passes_needed([noisy], 0.30) < more_passes_needed([noisy], 0.10)


def test_suites_resolve_in_the_checkout():
    root = checkout_root()
    assert resolve_suites(root, ["throughput"]) == ["benchmarks/bench_throughput.py"]
    assert resolve_suites(root, ["bench_imaging.py::test_reconstructions_per_second"]) == [
        "benchmarks/bench_imaging.py::test_reconstructions_per_second"]
    assert resolve_suites(root, []) == ["benchmarks"]
    assert resolve_suites(root, [], quick=True) == list(QUICK)
    for q in QUICK:
        assert (root / q.split("::")[0]).is_file()
    # the quick node ids are collected by the suites as they are now
    p = subprocess.run(["python3", "-m", "pytest", "--collect-only", "-q", "-p",
                        "no:cacheprovider", *QUICK], cwd=root, capture_output=True, text=True,
                       timeout=120)
    assert all(q in p.stdout for q in QUICK), p.stdout[-2000:]
    with pytest.raises(BenchError, match="suite 'nope'.*suites: .*throughput"):
        resolve_suites(root, ["nope"])
