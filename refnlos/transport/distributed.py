"""One render spread over a Dask cluster, bit for bit the render of one machine (issue #37).

A render is a sum of independent batches: batch b traces ``min(batch_size, samples - i *
batch_size)`` paths per spot (i = b - first_batch) with the random stream ``batch_seed(seed,
b)`` (:mod:`refnlos.transport.render`). :func:`render_distributed` makes each batch (or a run of
``batches_per_task`` consecutive batches) a Dask task that traces exactly that launch
(:func:`refnlos.transport.render.trace_batch`) and returns the kernel's H of each batch
unchanged (float32, float64 with ``reproducible``), its vertices and the worker's peak memory.
The client adds the batch H's into one float64 accumulator **in batch order**, one batch at a
time, exactly as ``render`` does on one machine (``acc.H_sum += H``), and builds the capture
with the same :meth:`_Run.capture` (the bounce-3 quadrature H of ``auto`` / ``deterministic``
is computed once, by the client's ``_Run``, and added there; the workers' ``_Run`` find it in
the set-up caches and never add it). So the float32 H is bitwise identical to
``refnlos.render`` of the same scene, seed, batch size and backend whenever one machine's H is
reproducible run to run: ``threads=1`` or ``reproducible=True`` (docs/reproducibility.md,
docs/distributed.md).

Faults: results are kept by batch index and added exactly once (a batch recomputed by Dask
after a worker died, or a duplicate, is never counted twice). A ``KeyboardInterrupt`` (Ctrl-C;
SIGTERM / SIGHUP inside :func:`stop_signals_raise`) cancels the tasks and returns the partial,
correctly normalised capture of the batches summed so far (``metadata["interrupted"]``); with
``checkpoint=PATH`` the float64 sum of those batches and every batch finished out of order are
written to PATH (``.npz``, atomically), and a later call with the same checkpoint traces only
the missing batches, on any cluster size, still bitwise identical. Workers whose Dask
``memory_limit`` is below a batch's memory estimate get no task (:func:`check_worker_memory`);
with none left the render is refused before any task starts.

The engine (``_Run``, :func:`~refnlos.transport.render.trace_batch`, the memory check) is
handed in by :mod:`refnlos.transport.render` (:func:`~refnlos.transport.render.
distributed_engine`), as ``batch_seed`` is to :mod:`refnlos.transport.thinning`: this module
imports nothing of it, so ``render(client=)`` forwards here without an import cycle. Call
:func:`refnlos.transport.render.render_distributed` (or ``render(client=)``).
"""
from __future__ import annotations

import contextlib
import hashlib
import os
import signal
import sys
import threading
import time
import uuid
import warnings
from typing import Callable, Optional

import numpy as np

from .scene_data import TransportError
from .tracer import record_buffer_bytes

#: Version of the checkpoint file layout.
CHECKPOINT_VERSION = 1
#: Seconds between checkpoint writes while batches arrive (and always at the end / on a stop).
CHECKPOINT_S = 30.0
#: The worker-side _Run objects kept per process (one per render token).
_RUNS: dict = {}
_RUNS_LOCK = threading.Lock()


class WorkerMemoryError(TransportError):
    """A worker's Dask memory limit is below the memory one batch needs."""


# ----------------------------------------------------------------------------- worker side


def _peak_rss() -> int:
    try:
        import resource

        r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return int(r) * (1 if sys.platform == "darwin" else 1024)
    except Exception:  # pragma: no cover
        return 0


def _worker_run(engine, token: str, spec: dict):
    with _RUNS_LOCK:
        run = _RUNS.get(token)
        if run is None:
            kw = dict(spec["internal"])
            run = engine.Run(spec["scene"], spec["samples"], spec["seed"], spec["estimator"],
                       spec["mode"], spec["backend"], spec["batch_size"], spec["threads"],
                       first_batch=spec["first_batch"], extruded=spec["extruded"],
                       reproducible=spec["reproducible"],
                       emitter_profile=spec["emitter_profile"],
                       sensor_profile=spec["sensor_profile"],
                       scattering_delays=spec["scattering_delays"], **kw)
            while len(_RUNS) >= 2:
                _RUNS.pop(next(iter(_RUNS)))
            _RUNS[token] = run
    return run


def _worker_limit() -> Optional[int]:
    try:
        from distributed import get_worker

        w = get_worker()
        mm = getattr(w, "memory_manager", None)
        lim = getattr(mm, "memory_limit", None) if mm is not None else None
        return int(lim) if lim else None
    except Exception:
        return None


def trace_task(engine, token: str, spec: dict, batches) -> dict:
    """The Dask task: trace ``batches`` [(batch index, paths per spot), ...] of the render
    ``spec`` on this worker; returns {"batches": [(b, n, H, vertices, backhits, flux)],
    "worker", "peak_rss", "busy_s"}. H is the kernel's un-normalised batch sum (None when the
    Monte Carlo part is zero)."""
    t0 = time.perf_counter()
    limit = _worker_limit()
    if limit and spec.get("batch_bytes") and spec["batch_bytes"] > limit:
        raise WorkerMemoryError(
            f"worker memory_limit {limit / 2**20:.0f} MiB is below one batch's need "
            f"({spec['batch_bytes'] / 2**20:.0f} MiB); reduce batch_size or capture.n_bins, or "
            "give the workers more memory (dask worker --memory-limit)")
    run = _worker_run(engine, token, spec)
    out = []
    for b, n in batches:
        H, nv, hits, flux = engine.trace_batch(run, b, n)
        out.append((int(b), int(n), H, int(nv), int(hits), flux))
    try:
        from distributed import get_worker

        addr = get_worker().address
    except Exception:
        addr = f"pid-{os.getpid()}"
    return {"batches": out, "worker": addr, "peak_rss": _peak_rss(),
            "busy_s": time.perf_counter() - t0, "pid": os.getpid()}


# ----------------------------------------------------------------------------- client side


def batch_memory_bytes(engine, run) -> int:
    """What one worker needs for a batch of ``run`` (its _Run's allocations as
    :func:`check_render_memory` counts them, plus the batch H it sends back)."""
    cap = run.scene.capture
    n_spads = len(run.sd.spads)
    records = []
    if run.used != "vicinity" and not run.extruded and run.temporal is None:
        records.append(("connection vertex buffer", record_buffer_bytes(
            run.batch_size * run.n_spots, cap.bounce_max,
            run.sd.features.get("has_dispersion", False))))
    kb = 8 if run.reproducible else 4
    records.append(("batch H sent to the client", kb * run.n_rows * n_spads * run.n_bins))
    return engine.check_render_memory(
        run.mode, run.n_rows, n_spads, run.n_bins, run.lanes,
        deterministic=run.H_det is not None, kernel_float64=run.reproducible,
        available=1 << 62, extra=records)


def check_worker_memory(engine, run, workers: dict) -> list:
    """The addresses of ``workers`` ({address: scheduler info with ``memory_limit``}) whose
    memory limit fits one batch of ``run`` (0 / None: no limit). Warns about the others;
    raises :class:`WorkerMemoryError` (naming the fields and the fix) when none fits."""
    cap = run.scene.capture
    n_spads = len(run.sd.spads)
    kb = 8 if run.reproducible else 4
    extra = [("batch H sent to the client", kb * run.n_rows * n_spads * run.n_bins)]
    if run.used != "vicinity" and not run.extruded and run.temporal is None:
        extra.append(("connection vertex buffer", record_buffer_bytes(
            run.batch_size * run.n_spots, cap.bounce_max,
            run.sd.features.get("has_dispersion", False))))
    fit, refused = [], []
    for addr, info in sorted(workers.items()):
        limit = int((info or {}).get("memory_limit") or 0)
        if limit <= 0:
            fit.append(addr)
            continue
        try:
            engine.check_render_memory(run.mode, run.n_rows, n_spads, run.n_bins, run.lanes,
                                deterministic=run.H_det is not None,
                                kernel_float64=run.reproducible, available=limit,
                                extra=extra)
            fit.append(addr)
        except TransportError as e:
            refused.append((addr, limit, str(e)))
    if refused and not fit:
        addr, limit, msg = refused[0]
        raise WorkerMemoryError(
            f"render on Dask: no worker has the memory for one batch (batch_size "
            f"{run.batch_size}); worker {addr} memory_limit {limit / 2**20:.1f} MiB: {msg} Or "
            "give the workers more memory (`dask worker --memory-limit 8GB`, "
            "LocalCluster(memory_limit=...), dask-jobqueue `memory=`).")
    if refused:
        warnings.warn(
            "render on Dask: workers " + ", ".join(a for a, _, _ in refused) + " get no batch: "
            "their memory_limit is below one batch's need (" + refused[0][2] + ")",
            RuntimeWarning, stacklevel=3)
    return fit


def _scheduler_workers(client) -> dict:
    try:
        info = client.scheduler_info(n_workers=-1)
    except TypeError:  # older distributed
        info = client.scheduler_info()
    return dict(info.get("workers", {}))


def render_token(run, spec: dict) -> str:
    """SHA-256 (hex) of everything that decides the batches of a render: the scene, seed,
    estimator, mode, backend, batch size, first batch and options (checkpoints of another
    render are refused)."""
    parts = [repr(spec["scene"]), run.seed, run.estimator, run.mode, run.backend,
             run.batch_size, run.samples, spec["first_batch"], spec["extruded"],
             spec["reproducible"],
             repr(spec["emitter_profile"]), repr(spec["sensor_profile"]),
             repr(spec["scattering_delays"]), sorted((k, repr(v)) for k, v in
                                                     spec["internal"].items()),
             float(run.connection_probability), spec["threads"]]
    return hashlib.sha256(repr(parts).encode("utf-8")).hexdigest()


@contextlib.contextmanager
def stop_signals_raise():
    """Within the block SIGTERM and SIGHUP raise KeyboardInterrupt (with ``signum``) like
    Ctrl-C (main thread only), so a stopped client keeps its finished batches."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {}

    def handler(signum, frame):
        e = KeyboardInterrupt(signal.Signals(signum).name)
        e.signum = signum
        raise e

    for s in (getattr(signal, "SIGTERM", None), getattr(signal, "SIGHUP", None)):
        if s is not None:
            old[s] = signal.signal(s, handler)
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def _load_checkpoint(path, token, shape):
    if path is None or not os.path.exists(path):
        return None
    with np.load(path, allow_pickle=False) as z:
        if int(z["version"]) != CHECKPOINT_VERSION or str(z["token"]) != token:
            raise TransportError(
                f"checkpoint: {path} belongs to another render (other scene, seed, batch_size, "
                "estimator, mode, backend or options); give a new checkpoint path or the same "
                "settings")
        ck = {"next": int(z["next"]), "paths": int(z["paths"]), "vertices": int(z["vertices"]),
              "backhits": int(z["backhits"]),
              "H_sum": np.array(z["H_sum"]) if z["H_sum"].shape == shape else None,
              "flux": np.array(z["flux"]) if z["flux"].size else None, "extra": {}}
        for b, n, nv, hits in z["extra_index"].tolist():
            H = np.array(z[f"extra_{b}"]) if f"extra_{b}" in z.files else None
            ck["extra"][int(b)] = (int(b), int(n), H, int(nv), int(hits), None)
    return ck


def _write_checkpoint(path, token, st) -> None:
    """Atomic: a temporary file in the same folder, then os.replace."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = os.path.join(d, f".{os.path.basename(path)}.{os.getpid()}.tmp")
    arrays = dict(version=np.int64(CHECKPOINT_VERSION), token=np.array(token),
                  next=np.int64(st["next"]), paths=np.int64(st["paths"]),
                  vertices=np.int64(st["vertices"]), backhits=np.int64(st["backhits"]),
                  H_sum=st["H_sum"] if st["H_sum"] is not None else np.zeros(0),
                  flux=np.asarray(st["flux"]) if st["flux"] is not None else np.zeros(0))
    idx = []
    for b, (_, n, H, nv, hits, _flux) in sorted(st["extra"].items()):
        idx.append((b, n, nv, hits))
        if H is not None:
            arrays[f"extra_{b}"] = H
    arrays["extra_index"] = np.array(idx, np.int64).reshape(-1, 4)
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class _DaskBar:
    """One progress line over all workers: batches, paths/s, ETA, workers busy."""

    MIN_REDRAW_S = 0.2

    def __init__(self, run, total, done0, stream=None):
        self.run, self.total, self.n = run, int(total), int(done0)
        self.n0 = self.n
        self.stream = stream if stream is not None else sys.stderr
        self.t0 = time.perf_counter()
        self.shown = -1.0
        self.workers = set()
        self._draw()

    def _draw(self):
        el = time.perf_counter() - self.t0
        new = self.n - self.n0
        rate = new * self.run.batch_size * self.run.n_spots / el if el > 0 and new else 0.0
        eta = (f", ETA {el / new * (self.total - self.n):.1f} s"
               if new and self.n < self.total else "")
        try:
            self.stream.write(
                f"\rrender {self.run.scene.name} on Dask ({len(self.workers)} workers): "
                f"{self.n}/{self.total} batches, {rate:.3g} paths/s [{el:.1f} s{eta}]")
            self.stream.flush()
        except (OSError, ValueError):
            pass
        self.shown = el

    def update(self, worker):
        self.n += 1
        self.workers.add(worker)
        if self.n >= self.total or time.perf_counter() - self.t0 - self.shown >= \
                self.MIN_REDRAW_S:
            self._draw()

    def close(self):
        try:
            self.stream.write("\n")
            self.stream.flush()
        except (OSError, ValueError):
            pass


def run_distributed(engine, scene, client, *, samples: Optional[int] = None,
                       seed: Optional[int] = None, estimator: Optional[str] = None,
                       mode: Optional[str] = None, backend: Optional[str] = None,
                       batch_size: Optional[int] = None, threads: Optional[int] = None,
                       progress: bool = False, callback: Optional[Callable] = None,
                       first_batch: int = 0, extruded: bool = False, reproducible: bool = False,
                       emitter_profile=None, sensor_profile=None, scattering_delays=None,
                       rel_error: Optional[float] = None, checkpoint=None,
                       checkpoint_s: float = CHECKPOINT_S, batches_per_task: int = 1,
                       window_batches: Optional[int] = None, **internal):
    """:func:`refnlos.transport.render` with its batches run as tasks of the Dask ``client``.

    Same parameters and result as ``render`` (bitwise the same H where one machine is
    reproducible: ``threads=1`` or ``reproducible=True``), plus:

    checkpoint : path, optional
        ``.npz`` file holding the float64 sum of the batches finished in order and every batch
        finished out of order, written every ``checkpoint_s`` seconds, on an interruption and
        at the end; an existing file of the same render is resumed (any cluster size).
    batches_per_task : int
        Consecutive batches per Dask task (fewer, longer tasks; each batch is still added on
        its own, in order).
    window_batches : int, optional
        Batches submitted ahead of the in-order sum (default 4 per worker and task, at least
        8): the client holds at most this many batch H's out of order.

    ``metadata["workers"]``: per worker address its batches, busy seconds, peak RSS bytes and
    memory limit; ``metadata["distributed"]``: tasks, duplicate results dropped, batches resumed.
    """
    from distributed import as_completed

    internal.pop("interruptible", None)
    if not isinstance(batches_per_task, (int, np.integer)) or isinstance(
            batches_per_task, bool) or batches_per_task < 1:
        raise TransportError(f"batches_per_task: {batches_per_task!r} must be an integer >= 1")
    t0 = time.perf_counter()
    run = engine.Run(scene, samples, seed, estimator, mode, backend, batch_size, threads,
               first_batch=first_batch, extruded=extruded, reproducible=reproducible,
               emitter_profile=emitter_profile, sensor_profile=sensor_profile,
               scattering_delays=scattering_delays, rel_error=rel_error, **internal)
    wint = dict(internal)
    wint.pop("available_memory", None)
    if run.trace and "connection_probability" not in wint:
        wint["connection_probability"] = float(run.connection_probability)  # no pilot there
    spec = dict(scene=scene, samples=run.samples, seed=run.seed, estimator=run.estimator,
                mode=run.mode, backend=run.backend, batch_size=run.batch_size, threads=threads,
                first_batch=run.first_batch, extruded=extruded, reproducible=reproducible,
                emitter_profile=emitter_profile, sensor_profile=sensor_profile,
                scattering_delays=scattering_delays, internal=wint)
    token = render_token(run, spec)
    spec["batch_bytes"] = batch_memory_bytes(engine, run) if run.trace else 0
    sizes = {run.first_batch + i: min(run.batch_size, run.samples - i * run.batch_size)
             for i in range(run.n_batches)}
    order = sorted(sizes)
    shape = (run.n_rows, len(run.sd.spads), run.n_bins)
    st = dict(next=0, paths=0, vertices=0, backhits=0,
              H_sum=np.zeros(shape) if run.trace else None, flux=None, extra={})
    ck = _load_checkpoint(checkpoint, token, shape)
    if ck is not None:
        st.update(ck)
        if run.trace and st["H_sum"] is None:
            st["H_sum"] = np.zeros(shape)
    done = st["next"]               # batches summed in order (indices order[:done])
    todo = [b for b in order[done:] if b not in st["extra"]]
    workers_meta: dict = {}
    dist_meta = dict(tasks=0, duplicates=0, resumed_batches=done + len(
        st["extra"]), batches_per_task=int(batches_per_task))
    sums = []
    det_steady = None if run.H_det is None or run.rel_error is None else run.H_det.sum(-1)
    interrupted, signum = False, None
    futures = []
    bar = None
    last_write = time.monotonic()

    def add(rec):
        b, n, H, nv, hits, flux = rec
        if H is not None:
            st["H_sum"] += H            # the same float64 additions as render()
        if run.rel_error is not None:
            sums.append((n, np.zeros(shape[:2]) if H is None
                         else H.sum(-1, dtype=np.float64) / n))
        st["paths"] += n
        st["vertices"] += nv
        st["backhits"] += hits
        if flux is not None:
            st["flux"] = flux if st["flux"] is None else st["flux"] + flux
        st["next"] += 1
        if callback is not None:
            callback(engine.info(run, b, st["paths"], st["vertices"], time.perf_counter() - t0))

    def drain() -> bool:
        """Add the batches now contiguous; True when a rel_error target is reached."""
        while st["next"] < len(order) and order[st["next"]] in st["extra"]:
            add(st["extra"].pop(order[st["next"]]))
            if run.rel_error is not None and st["next"] >= engine.REL_ERROR_MIN_BATCHES:
                run.rel_estimate = engine.rel_error_estimate(sums, st["paths"], det_steady)
                if run.rel_estimate <= run.rel_error:
                    return True
        return False

    signals = stop_signals_raise()
    try:
        signals.__enter__()
        stop = drain()
        if todo and not stop and run.trace:
            fit = check_worker_memory(engine, run, _scheduler_workers(client))
            restrict = dict(workers=fit, allow_other_workers=False) if fit and len(fit) < len(
                _scheduler_workers(client)) else {}
            # the spec (scene and options, a few kB) travels in each task, not scattered:
            # data scattered to a worker that dies is lost, a task's arguments are not
            call = uuid.uuid4().hex[:8]    # keys unique per call: never an old task's result
            groups = [todo[i:i + batches_per_task]
                      for i in range(0, len(todo), batches_per_task)]
            # a window of tasks ahead of the in-order sum: bounds the batches the client holds
            # out of order (and the scheduler's queue) whatever the render's length
            n_workers = max(1, len(fit) if fit else len(_scheduler_workers(client)))
            window = max(int(window_batches or 0), 4 * n_workers * batches_per_task, 8)
            nxt = [0]

            def submit_more(ac=None):
                while nxt[0] < len(groups) and \
                        groups[nxt[0]][0] - run.first_batch - st["next"] < window:
                    g = groups[nxt[0]]
                    f = client.submit(trace_task, engine, token, spec,
                                      [(b, sizes[b]) for b in g],
                                      key=f"refnlos-batch-{token[:12]}-{call}-{g[0]}-{len(g)}",
                                      pure=False, retries=2, **restrict)
                    futures.append(f)
                    nxt[0] += 1
                    if ac is not None:
                        ac.add(f)

            submit_more()
            dist_meta["tasks"] = len(groups)
            if progress:
                bar = _DaskBar(run, len(order), st["next"] + len(st["extra"]))
            # results fetched by the group of tasks finished together, one gather each (fewer
            # client round trips); not as_completed(with_results=True), which can wait forever
            # for a result already in memory (dask/distributed#7331, seen here in a benchmark)
            ac = as_completed(list(futures))
            for done_fs in ac.batches():
                stop = False
                for f, res in zip(done_fs, client.gather(done_fs)):
                    w = workers_meta.setdefault(res["worker"], dict(batches=0, busy_s=0.0,
                                                                    peak_rss_bytes=0))
                    w["batches"] += len(res["batches"])
                    w["busy_s"] += float(res["busy_s"])
                    w["peak_rss_bytes"] = max(w["peak_rss_bytes"], int(res["peak_rss"]))
                    for rec in res["batches"]:
                        b = rec[0]
                        if b in st["extra"] or b - run.first_batch < st["next"]:
                            dist_meta["duplicates"] += 1     # never counted twice
                            continue
                        st["extra"][b] = rec
                        if bar is not None:
                            bar.update(res["worker"])
                    f.release()
                    futures.remove(f)
                    stop = drain() or stop
                    if stop:
                        break
                if not stop:
                    submit_more(ac)
                if checkpoint is not None and checkpoint_s and \
                        time.monotonic() - last_write >= checkpoint_s:
                    _write_checkpoint(checkpoint, token, st)
                    last_write = time.monotonic()
                if stop:
                    break
        elif todo and not run.trace:
            for b in todo:
                st["extra"][b] = (b, sizes[b], None, 0, 0, None)
            stop = drain()
    except KeyboardInterrupt as e:
        interrupted = True
        signum = getattr(e, "signum", None)
    except BaseException:
        # a task that failed for good (KilledWorker after repeated worker deaths, an error):
        # the finished batches stay in the checkpoint for a later run
        if checkpoint is not None:
            with contextlib.suppress(Exception):
                _write_checkpoint(checkpoint, token, st)
        raise
    finally:
        signals.__exit__(None, None, None)
        if futures:
            try:
                client.cancel(futures)
            except Exception:
                pass
        if bar is not None:
            bar.close()
    if not interrupted and st["next"] < len(order) and not (
            run.rel_error is not None and run.rel_estimate <= run.rel_error):
        raise TransportError(f"render on Dask: {len(order) - st['next']} batches missing")
    if checkpoint is not None:
        _write_checkpoint(checkpoint, token, st)
    run.backhits = st["backhits"]
    run.flux = st["flux"]
    H_sum = st["H_sum"] if run.trace else None
    cap = run.capture(H_sum, st["paths"], st["vertices"], time.perf_counter() - t0,
                      interrupted, batches_done=st["next"])
    limits = {a: i.get("memory_limit") for a, i in _safe_workers(client).items()}
    for a, w in workers_meta.items():
        w["memory_limit"] = limits.get(a)
    dist_meta["batches_in_checkpoint"] = len(st["extra"]) if interrupted else 0
    cap.metadata["workers"] = workers_meta
    cap.metadata["distributed"] = dist_meta
    if interrupted:
        cap.metadata["partial"] = True
        cap.metadata["interrupted_by"] = signal.Signals(signum or signal.SIGINT).name
    return cap


def _safe_workers(client) -> dict:
    try:
        return _scheduler_workers(client)
    except Exception:
        return {}
