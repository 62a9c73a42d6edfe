"""By-hand benchmark of one render over Dask (issue #37, docs/distributed.md); not part of
RESULTS.md.

    PYTHONPATH=. python3 benchmarks/bench_distributed.py [--samples N] [--batch-size B]
        [--rounds 3] [--json out.json]

Measures, on this machine:

1. wall time of a built-in scene (default the Bunny; auto estimator) on one machine
   (``render``, all cores) and on a LocalCluster of 1 worker (all cores) and of 2 workers
   (1 thread each), median and spread of ``--rounds`` rounds, interleaved (order rotated
   every round); cluster start-up is not counted (a warm cluster, one warm-up render each);
2. the per-task overheads: the round trip of an empty task (submit, wait, result: latency),
   the scheduler's throughput for many empty tasks (tasks/s), the time the client needs to
   receive and add one batch's H, and a batch's own trace time;
3. from them the batch time (and batch size) that keeps the overhead below 5 % at 10, 100
   and 1000 workers, with the model printed.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import statistics
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _noop(x=None):
    return x


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="Bunny")
    ap.add_argument("--samples", type=int, default=20_000_000)
    ap.add_argument("--batch-size", type=int, default=500_000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    os.environ["PYTHONPATH"] = os.pathsep.join(
        [ROOT] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])
    sys.path.insert(0, ROOT)
    import distributed
    from distributed import Client, LocalCluster

    from refnlos import api
    from refnlos.transport import render

    scene = api.load_scene(a.scene)
    kw = dict(samples=a.samples, batch_size=a.batch_size, seed=7, estimator="auto")
    out = dict(scene=a.scene, samples=a.samples, batch_size=a.batch_size, cpu=os.cpu_count(),
               load_before=os.getloadavg())
    c1 = LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address=":0", silence_logs=logging.CRITICAL)
    c2 = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=":0", silence_logs=logging.CRITICAL)
    k1, k2 = Client(c1), Client(c2)
    cases = {"single machine (2 threads)": lambda: render(scene, **kw),
             "Dask 1 worker (2 threads)": lambda: render(scene, client=k1, **kw),
             "Dask 2 workers (1 thread each)": lambda: render(scene, client=k2, threads=1,
                                                               **kw)}
    warm = dict(kw, samples=a.batch_size * 2)
    render(scene, **warm)
    render(scene, client=k1, **warm)
    render(scene, client=k2, threads=1, **warm)
    times = {k: [] for k in cases}
    for r in range(a.rounds):
        names = list(cases)
        for name in names[r % len(names):] + names[:r % len(names)]:   # order rotated
            fn = cases[name]
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
            print(f"round {r}: {name}: {times[name][-1]:.2f} s", flush=True)
    out["render_s"] = {k: dict(median=statistics.median(v), min=min(v), max=max(v), all=v)
                       for k, v in times.items() if v}

    # per-task overheads on the 2-worker cluster
    n = 200
    lat = []
    for _ in range(n):
        t = time.perf_counter()
        k2.submit(_noop, pure=False).result()
        lat.append(time.perf_counter() - t)
    out["empty_task_round_trip_s"] = dict(median=statistics.median(lat), p90=float(
        np.quantile(lat, 0.9)))
    m = 2000
    t = time.perf_counter()
    fs = k2.map(_noop, range(m), pure=False)
    k2.gather(fs)
    out["scheduler_tasks_per_s"] = m / (time.perf_counter() - t)
    del fs
    # one batch: its trace time on a worker and what the client does with its H
    one = render(scene, client=k2, threads=1, **dict(kw, samples=a.batch_size * 4))
    busy = sum(w["busy_s"] for w in one.metadata["workers"].values()) / 4
    out["batch_trace_s_1thread"] = busy
    # c: fetch one finished batch-sized result from a worker and add it (as the client does),
    # minus fetching a finished empty result
    shape = (1,) + one.H.shape
    H = np.zeros(shape, np.float32)

    def fetch(make, add):
        ts = []
        for _ in range(20):
            f = k2.submit(make, pure=False)
            distributed.wait(f)
            acc = np.zeros(shape)
            t = time.perf_counter()
            r = f.result()
            if add:
                acc += r
            ts.append(time.perf_counter() - t)
            del f
        return statistics.median(ts)

    full = fetch(lambda: np.zeros(shape, np.float32), True)
    empty = fetch(lambda: None, False)
    out["client_receive_and_add_H_s"] = full - empty
    out["client_fetch_empty_result_s"] = empty
    out["H_bytes_per_batch"] = int(H.nbytes)
    out["paths_per_s_per_worker"] = a.batch_size / busy
    # model: overhead share of a batch of t_b seconds on W workers
    #   worker side: the per-task latency l (hidden only in part by the scheduler's queue)
    #   scheduler:   W / t_b tasks/s against its throughput R
    #   client:      W / t_b batches/s, each c seconds to receive and add
    #   share = l / t_b + W (1/R + c) / t_b  <= 5 %  =>  t_b >= 20 (l + W (1/R + c))
    lat_m = out["empty_task_round_trip_s"]["median"]
    R = out["scheduler_tasks_per_s"]
    # the client fetches results one at a time: its per-batch cost is the fetch round trip
    # plus receiving and adding the H
    c = out["client_fetch_empty_result_s"] + max(out["client_receive_and_add_H_s"], 0.0)
    out["model"] = ("overhead share = l / t_b + W (1/R + c) / t_b; 5 % => t_b >= 20 (l + W "
                    "(1/R + c)); l: empty-task round trip, R: scheduler tasks/s, c: client "
                    "fetch + receive + add of one batch H, serial on the client")
    out["batch_for_5pct"] = {}
    for W in (10, 100, 1000):
        tb = 20 * (lat_m + W * (1 / R + c))
        out["batch_for_5pct"][W] = dict(batch_s=tb, batch_size=int(
            tb * out["paths_per_s_per_worker"]))
    out["load_after"] = os.getloadavg()
    print(json.dumps(out, indent=1))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    for k in (k1, k2):
        k.close()
    c1.close()
    c2.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
