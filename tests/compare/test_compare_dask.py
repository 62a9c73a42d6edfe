"""Studies on Dask: a real `dask scheduler` + two `dask worker` processes on loopback equal the
LocalCluster result; a worker killed mid-study; --resume after a killed study."""
import json
import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from compare_helpers import TINY, quality_rows, subprocess_env
from refnlos.compare import load_study, read_table, run_study

pytest.importorskip("distributed")


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_for(pred, timeout_s, what):
    t = time.time()
    while time.time() - t < timeout_s:
        if pred():
            return
        time.sleep(0.1)
    raise TimeoutError(f"{what} within {timeout_s} s")


@pytest.fixture(scope="module")
def loopback_cluster(tmp_path_factory):
    """`dask scheduler` and two `dask worker` processes (no nanny, 1 thread) on 127.0.0.1."""
    from distributed import Client

    d = tmp_path_factory.mktemp("cluster")
    port = _free_port()
    addr = f"tcp://127.0.0.1:{port}"
    env = subprocess_env()
    logs = [open(d / f"{n}.log", "w") for n in ("scheduler", "w1", "w2")]
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler",
                               "--host", "127.0.0.1", "--port", str(port),
                               "--dashboard-address", ":0"],
                              env=env, stdout=logs[0], stderr=subprocess.STDOUT, cwd=d)]
    try:
        for i in (1, 2):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", addr, "--nthreads", "1",
                 "--no-nanny", "--host", "127.0.0.1", "--dashboard-address", ":0",
                 "--name", f"w{i}"], env=env, stdout=logs[i], stderr=subprocess.STDOUT,
                cwd=d))

        def two_workers():
            try:
                with Client(addr, timeout="2s") as c:
                    return len(c.scheduler_info()["workers"]) == 2
            except OSError:
                return False

        _wait_for(two_workers, 60, "two dask workers did not connect")
        yield addr, procs
    finally:
        for p in procs[:0:-1] + procs[:1]:       # workers first, then the scheduler
            if p.poll() is None:
                p.kill()
            p.wait(10)
        for f in logs:
            f.close()


@pytest.fixture(scope="module")
def serial_reference(tiny_run):
    return quality_rows(read_table(tiny_run[1]))


def test_scheduler_and_two_workers_equal_local_cluster(loopback_cluster, serial_reference,
                                                       tmp_path):
    addr, _ = loopback_cluster
    p = tmp_path / "tiny.toml"
    p.write_text(TINY)
    st = load_study(p)
    a = run_study(st, tmp_path / "remote", scheduler=addr, cache_dir=tmp_path / "c1",
                  progress=False)
    b = run_study(st, tmp_path / "local", workers=2, cache_dir=tmp_path / "c2",
                  progress=False)
    assert a["errors"] == b["errors"] == 0 and a["computed"] == b["computed"] == 24
    ra = quality_rows(read_table(tmp_path / "remote"))
    rb = quality_rows(read_table(tmp_path / "local"))
    # renders are reproducible=True (bitwise identical in any process), noise is seeded:
    # the tables agree exactly, and with the in-process run
    assert ra.equals(rb)
    assert ra.equals(serial_reference)


def test_worker_killed_mid_study_completes_equal(loopback_cluster, serial_reference, tmp_path):
    addr, procs = loopback_cluster
    p = tmp_path / "tiny.toml"
    p.write_text(TINY.replace('method = "user_methods:phasor_bp"',
                              'method = "user_methods:slow_phasor"'))
    killed = []

    def on_cell(rec):
        if len(killed) == 0:
            w = procs[1]
            os.kill(w.pid, signal.SIGKILL)    # a worker dies while cells are still running
            w.wait(10)
            killed.append(w.pid)

    s = run_study(load_study(p), tmp_path / "out", scheduler=addr, cache_dir=tmp_path / "c",
                  progress=False, on_cell=on_cell)
    assert killed and procs[1].poll() is not None
    assert s["errors"] == 0 and s["computed"] == 24
    got = quality_rows(read_table(tmp_path / "out"))
    ref = serial_reference.copy()
    # the slow user method computes the same image as phasor_bp; only its parameters (the
    # method target) differ, hence its cell ids: compare by (scene, method, sensor, seed)
    key = ["scene", "method", "sensor", "seed", "metric"]
    g = got.drop(columns="cell_id").sort_values(key).reset_index(drop=True)
    r = ref.drop(columns="cell_id").sort_values(key).reset_index(drop=True)
    assert g.equals(r)


def test_resume_after_a_killed_study_recomputes_only_unfinished_cells(serial_reference,
                                                                      tmp_path):
    p = tmp_path / "tiny.toml"
    p.write_text(TINY.replace('method = "user_methods:phasor_bp"',
                              'method = "user_methods:slow_phasor"'))
    out, cache = tmp_path / "out", tmp_path / "cache"
    proc = subprocess.Popen([sys.executable, "-m", "refnlos", "compare", str(p), "-o", str(out),
                             "--workers", "0", "--cache", str(cache), "--no-progress"],
                            env=subprocess_env(), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    cells = out / "cells"
    try:
        _wait_for(lambda: cells.is_dir() and len(list(cells.glob("*.json"))) >= 4, 120,
                  "the study did not finish 4 cells")
    finally:
        proc.send_signal(signal.SIGKILL)       # no chance to clean up
        proc.wait(10)
    before = {f.name: f.read_bytes() for f in cells.glob("*.json")}
    assert 4 <= len(before) < 24, "the study finished before it could be interrupted"
    assert not list(cells.glob("*.tmp"))       # atomic writes: no partial cell files
    seen = []
    s = run_study(load_study(p), out, workers=0, cache_dir=cache, resume=True, progress=False,
                  on_cell=lambda rec: seen.append(rec["cell"]["id"] + ".json"))
    assert s["computed"] == 24 - len(before) and s["skipped"] == len(before)
    assert set(seen).isdisjoint(before) and len(set(seen)) == len(seen)
    assert {f.name: f.read_bytes() for f in cells.glob("*.json") if f.name in before} == before
    got = quality_rows(read_table(out))
    key = ["scene", "method", "sensor", "seed", "metric"]
    g = got.drop(columns="cell_id").sort_values(key).reset_index(drop=True)
    r = serial_reference.drop(columns="cell_id").sort_values(key).reset_index(drop=True)
    assert g.equals(r)
    # a second resume has nothing left to do
    again = run_study(load_study(p), out, workers=0, cache_dir=cache, resume=True,
                      progress=False)
    assert again["computed"] == 0


def test_without_resume_a_used_folder_is_refused(tmp_path):
    p = tmp_path / "tiny.toml"
    p.write_text(TINY)
    (tmp_path / "out" / "cells").mkdir(parents=True)
    (tmp_path / "out" / "cells" / "x.json").write_text(json.dumps(
        {"cell": {"id": "x"}, "status": "ok"}))
    with pytest.raises(ValueError, match="--resume"):
        run_study(load_study(p), tmp_path / "out", workers=0, cache_dir=tmp_path / "c",
                  progress=False)
