"""One render over a Dask cluster (refnlos.transport.distributed, issue #37): bitwise the H of
one machine, a killed worker, an interrupted render resumed on another cluster size, the
worker memory refusal and the command line. A LocalCluster of 2 processes x 1 thread (started
once for the module); tiny Line renders."""
import logging
import os
import signal
import time

import numpy as np
import pytest

distributed = pytest.importorskip("distributed")

from refnlos import api  # noqa: E402
from refnlos.transport import render  # noqa: E402
from refnlos.transport.distributed import WorkerMemoryError, check_worker_memory  # noqa: E402
from refnlos.transport.render import _Run, distributed_engine, render_distributed  # noqa: E402

ENGINE = distributed_engine()
KW = dict(samples=20_000, batch_size=2_000, seed=11, threads=1)


@pytest.fixture(scope="module")
def scene():
    return api.load_scene("Line")


def _cluster(n):
    # the workers import refnlos from this checkout (PYTHONPATH is inherited)
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    os.environ["PYTHONPATH"] = os.pathsep.join(
        [root] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])
    cluster = distributed.LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                       dashboard_address=":0", silence_logs=logging.CRITICAL)
    return cluster, distributed.Client(cluster)


@pytest.fixture(scope="module")
def client():
    cluster, c = _cluster(2)
    yield c
    c.close()
    cluster.close()


@pytest.mark.parametrize("estimator", ["connect", "auto"])
def test_two_workers_give_the_single_machine_H(scene, client, estimator):
    one = render(scene, estimator=estimator, **KW)
    two = render(scene, estimator=estimator, client=client, **KW)
    assert np.array_equal(two.H, one.H)
    assert two.samples == one.samples and two.metadata["batches_done"] == 10
    assert two.metadata["estimator_used"] == one.metadata["estimator_used"]
    assert two.metadata["paths_traced"] == one.metadata["paths_traced"] == 20_000
    workers = two.metadata["workers"]
    assert sum(w["batches"] for w in workers.values()) == 10
    assert all(w["peak_rss_bytes"] > 0 for w in workers.values())
    # the public API forwards too, and several batches per task change nothing
    three = api.render(scene, estimator=estimator, client=client, batches_per_task=3, **KW)
    assert np.array_equal(three.H, one.H)


def test_reproducible_with_two_threads_is_identical(scene, client):
    kw = dict(KW, threads=2, reproducible=True)
    assert np.array_equal(render(scene, client=client, **kw).H, render(scene, **kw).H)


def test_float32_atomics_with_threads_differ_by_rounding_only(scene, client):
    """The documented bound (docs/reproducibility.md): default accumulation with several
    threads differs from one machine in the last bits only, as two runs on one machine do."""
    kw = dict(KW, threads=2)
    a, b = render(scene, client=client, **kw).H, render(scene, **kw).H
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6 * float(np.abs(b).max()))


def test_a_killed_worker_changes_nothing(scene, client):
    one = render(scene, estimator="connect", **dict(KW, batch_size=500))
    pids = client.run(os.getpid)
    killed = []

    def kill(info):   # the first time a worker has batches in flight
        busy = [a for a, t in client.processing().items() if t and a in pids]
        if not killed and busy:
            os.kill(pids[busy[0]], signal.SIGKILL)
            killed.append(busy[0])
            time.sleep(0.5)

    two = render(scene, estimator="connect", client=client, callback=kill,
                 **dict(KW, batch_size=500))
    assert killed, "no worker had batches in flight"
    assert np.array_equal(two.H, one.H)
    assert two.metadata["batches_done"] == 40 and two.samples == one.samples
    client.wait_for_workers(2, timeout=60)   # the nanny restarts it for the next tests


def test_interrupted_render_resumes_on_another_cluster_size(scene, client, tmp_path):
    ck = tmp_path / "render.batches.npz"
    one = render(scene, estimator="auto", **KW)
    seen = []

    def stop(info):
        seen.append(info.batch)
        if len(seen) == 3:
            raise KeyboardInterrupt

    part = render(scene, estimator="auto", client=client, checkpoint=ck, callback=stop, **KW)
    assert part.metadata["interrupted"] and part.metadata["partial"]
    assert part.metadata["batches_done"] == 3 and part.samples == 6000
    assert ck.exists()
    with np.load(ck) as z:
        assert int(z["next"]) == 3
    cluster1, c1 = _cluster(1)
    try:
        full = render_distributed(scene, c1, estimator="auto", checkpoint=ck, **KW)
    finally:
        c1.close()
        cluster1.close()
    assert not full.metadata["interrupted"]
    assert full.metadata["distributed"]["resumed_batches"] >= 3
    assert np.array_equal(full.H, one.H)
    # a checkpoint of another render is refused
    with pytest.raises(ValueError, match="another render"):
        render(scene, client=client, checkpoint=ck, **dict(KW, seed=12))


def test_a_worker_without_the_memory_is_refused(scene):
    run = _Run(scene, 20_000, 1, "connect", None, None, 20_000, 1)
    assert check_worker_memory(ENGINE, run, {"tcp://a": {"memory_limit": 0}}) == ["tcp://a"]
    with pytest.raises(WorkerMemoryError) as e:
        check_worker_memory(ENGINE, run, {"tcp://a": {"memory_limit": 1 << 20},
                                  "tcp://b": {"memory_limit": 2 << 20}})
    msg = str(e.value)
    for word in ("memory_limit", "batch_size", "capture.n_bins", "--memory-limit",
                 "tcp://a"):
        assert word in msg
    with pytest.warns(RuntimeWarning, match="tcp://small get no batch"):
        fit = check_worker_memory(ENGINE, run, {"tcp://small": {"memory_limit": 1 << 20},
                                        "tcp://big": {"memory_limit": 64 << 30}})
    assert fit == ["tcp://big"]


def test_cli_render_with_workers_writes_the_same_H(tmp_path, capsys):
    from refnlos.cli import main

    common = ["render", "Line", "--samples", "20000", "--batch-size", "2500", "--threads", "1",
              "--no-progress"]
    assert main(common + ["-o", str(tmp_path / "one.h5")]) == 0
    assert main(common + ["-o", str(tmp_path / "two.h5"), "--workers", "2"]) == 0
    a, b = api.load_capture(tmp_path / "one.h5"), api.load_capture(tmp_path / "two.h5")
    assert np.array_equal(a.H, b.H) and "workers" in b.metadata
    assert not (tmp_path / "two.h5.batches.npz").exists()
    rc = main(common + ["-o", str(tmp_path / "x.h5"), "--workers", "2", "--scheduler",
                        "tcp://127.0.0.1:1"])
    assert rc == 2 and "not both" in capsys.readouterr().err


def test_sigterm_keeps_the_finished_batches(scene, client, tmp_path):
    ck = tmp_path / "term.batches.npz"
    n = []
    before = signal.getsignal(signal.SIGTERM)

    def term(info):
        n.append(info.batch)
        if len(n) == 2:
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1.0)   # the handler raises here

    part = render(scene, client=client, checkpoint=ck, callback=term, **KW)
    assert part.metadata["interrupted_by"] == "SIGTERM" and part.metadata["batches_done"] >= 2
    assert signal.getsignal(signal.SIGTERM) is before   # the handler is put back
    full = render(scene, client=client, checkpoint=ck, **KW)
    assert np.array_equal(full.H, render(scene, **KW).H)


def test_rel_error_stops_at_the_same_batch(scene, client):
    kw = dict(samples=40_000, batch_size=1_000, seed=3, threads=1, estimator="connect",
              rel_error=0.2)
    one = render(scene, **kw)
    two = render(scene, client=client, **kw)
    assert two.metadata["batches_done"] == one.metadata["batches_done"]
    assert two.metadata["rel_error_estimate"] == one.metadata["rel_error_estimate"]
    assert np.array_equal(two.H, one.H)


def test_cli_resume_continues_the_batches_on_dask(scene, client, tmp_path, capsys):
    """An interrupted distributed render's OUTPUT.batches.npz, continued by `refnlos render
    --workers 1 --resume`: the H of one uninterrupted machine."""
    from refnlos.cli import main

    out = tmp_path / "r.h5"
    kw = dict(samples=20_000, batch_size=2_500, seed=0, threads=1)
    n = []

    def stop(info):
        n.append(1)
        if len(n) == 2:
            raise KeyboardInterrupt

    part = render(scene, client=client, checkpoint=str(out) + ".batches.npz", callback=stop,
                  **kw)
    assert part.metadata["interrupted"]
    args = ["render", "Line", "-o", str(out), "--samples", "20000", "--batch-size", "2500",
            "--threads", "1", "--seed", "0", "--no-progress", "--workers", "1"]
    assert main(args + ["--resume"]) == 0
    got = api.load_capture(out)
    assert got.metadata["distributed"]["resumed_batches"] >= 2
    assert np.array_equal(got.H, render(scene, **kw).H)
    assert main(args[:-2] + ["-o", str(tmp_path / "none.h5"), "--workers", "1", "--resume"]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_one_progress_line_over_all_workers(scene, client, capsys):
    render(scene, client=client, progress=True, **KW)
    err = capsys.readouterr().err
    last = err.rstrip("\n").split("\r")[-1]
    assert "10/10 batches" in last and "paths/s" in last and "workers" in last
    assert err.count("\n") == 1        # one line, redrawn in place


def test_cli_run_with_workers(tmp_path):
    from refnlos.cli import main

    args = ["run", "Line", "--samples", "20000", "--batch-size", "2500", "--threads", "1",
            "--no-progress", "--grid", "24x16"]
    assert main(args + ["-o", str(tmp_path / "a")]) == 0
    assert main(args + ["-o", str(tmp_path / "b"), "--workers", "2"]) == 0
    a = api.load_capture(tmp_path / "a" / "capture.h5")
    b = api.load_capture(tmp_path / "b" / "capture.h5")
    assert np.array_equal(a.H, b.H) and "workers" in b.metadata
