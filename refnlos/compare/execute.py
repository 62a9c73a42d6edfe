"""Running a study on Dask distributed.

Task graph: one *render* task per distinct capture (:func:`refnlos.compare.cache.cached_render`,
content-hash cached on disk), one *ground-truth* task per (scene, capture geometry, grid), and one
*cell* task per (capture, sensor condition, noise seed, method): noise → method → metrics. The
client writes each finished cell to ``OUT/cells/<cell id>.json`` atomically as it arrives, so a
study interrupted at any point keeps every finished cell; ``resume=True`` skips the cells whose
file holds a successful result (failed cells are recomputed). Noise seeds: :func:`noise_seed`. A cell whose method (or render)
raises records ``status = "error"`` and the message (naming the method and the scene), and the
study goes on. Lost workers: Dask recomputes their tasks elsewhere (``retries``). A cell over its
time limit records ``status = "timeout"`` and its worker is restarted; cell ids include the
method's code; each record keeps the scene's warnings (``"warnings"``): all three in
:mod:`refnlos.compare.robust`, whose :func:`~refnlos.compare.robust.run_cell` wraps
:func:`cell_task` on the workers.

Execution back-ends: a ``LocalCluster`` (``workers`` processes, one thread each; default: the
CPU count), an existing scheduler (``scheduler="tcp://HOST:PORT"``), or ``workers=0``: in this
process without Dask (debugging).
"""
from __future__ import annotations

import contextlib
import json
import os
import sys
import time
import uuid
from dataclasses import asdict
from pathlib import Path
from typing import Callable, Dict, Optional

import numpy as np

from . import robust
from .cache import default_cache_dir, render_key
from .cell import (_PeakRSS, _image_only_metrics, _load_capture, cell_task,  # noqa: F401
                   ground_truth_task, render_task)
from .spec import Study, digest, scene_for

CELL_DIR = "cells"
IMAGE_DIR = "images"


# -- worker-side functions: refnlos/compare/cell.py (re-exported here) -----------------


def git_commit() -> str:
    """The commit of the refnlos checkout (``-dirty`` when the code a study runs — the package
    ``refnlos/`` and the built-in ``scenes/`` — has uncommitted changes to tracked files; other
    files being rewritten, e.g. another report, do not count), or ``unknown``."""
    import subprocess

    root = Path(__file__).resolve().parents[2]
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                "--untracked-files=no", "--", "refnlos", "scenes"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return (sha or "unknown") + ("-dirty" if sha and dirty else "")


def noise_seed(seed: int, render_key: str) -> int:
    """The numpy seed of a cell's sensor noise: a 63-bit hash of (study seed, capture key).
    The same for every method and sensor condition of a capture (paired comparisons: all
    methods see the same draws), independent between captures."""
    return int(digest([int(seed), render_key]), 16) & ((1 << 63) - 1)


# -- planning ---------------------------------------------------------------------------------
def plan(study: Study, cache_dir) -> tuple:
    """(renders, truths, cells) of a study: dicts key → task arguments and the list of cell
    descriptors (plain dicts; ``cell["id"]`` is a content hash of everything that determines
    its result, so re-planning the same study gives the same ids). That includes the method's
    code (:func:`refnlos.compare.robust.method_code`: its source, its module's file, the
    refnlos version), so an edited plug-in gets new ids; ``cell["code"]`` lets the workers
    check and reload the module (:func:`refnlos.compare.robust.ensure_fresh`)."""
    from .. import api
    from .robust import method_code

    renders, truths, cells = {}, {}, []
    codes = {m.target: method_code(m.target) for m in study.methods}
    grid = study.grid
    gdict = {"resolution": list(grid.resolution), "extent": list(grid.extent)}
    x_m, y_m = grid.x_m, grid.y_m
    for item in study.scenes:
        if item.capture_file:
            data = Path(item.capture_file).read_bytes()
            import hashlib

            rkey = "file-" + hashlib.sha256(data).hexdigest()[:24]
            renders[rkey] = ("file", item.capture_file)
            mode = api.load_capture(item.capture_file).mode
            conds = [(None, rkey, mode, item.scene)]
        else:
            conds = []
            for cond in study.captures:
                sc = scene_for(item, cond).with_capture(seed=study.render_seed)
                rkey = render_key(sc)
                renders[rkey] = ("render", sc)
                conds.append((cond, rkey, cond.mode, sc))
        for cond, rkey, mode, sc in conds:
            gkey = None
            if sc is not None:
                gkey = digest([rkey, gdict, mode, item.info])
                truths[gkey] = (sc, x_m, y_m, mode, item.info)
            for sensor in study.sensors:
                for seed in study.seeds:
                    for m in study.methods:
                        desc = dict(
                            render=rkey, truth=gkey, sensor=asdict(sensor), seed=seed,
                            noise_seed=noise_seed(seed, rkey),
                            method=dict(label=m.label, target=m.target,
                                        params=[list(p) for p in m.params],
                                        code=codes[m.target]["hash"]),
                            grid=gdict, metrics=list(study.metrics),
                            metric_options=study.metric_options(),
                            weighting=cond.weighting if cond else "refnlos")
                        cid = digest(desc)
                        desc.update(
                            id=cid, scene=item.id, kind=item.kind, family=item.family,
                            scene_params=item.params, condition=asdict(cond) if cond else {},
                            mode=mode, save_image=(seed == study.mosaic_seed),
                            code=codes[m.target])
                        cells.append(desc)
    return renders, truths, cells


def _scene_geometry(study: Study) -> dict:
    """Per scene: the family's numbers (e.g. resolution-target centres) and the relay wall's
    point and normal — what the report's resolution law needs besides the table."""
    out = {}
    for item in study.scenes:
        sc = item.scene
        wall = getattr(sc, "wall", None) if sc is not None else None
        out[item.id] = {"info": {k: v for k, v in item.info.items()
                                 if isinstance(v, (int, float, str, list, tuple))},
                        "wall_p0": list(wall.p0) if wall is not None else None,
                        "wall_normal": list(wall.normal) if wall is not None else None}
    return out


# -- results on disk --------------------------------------------------------------------------
def _write_json_atomic(path: Path, obj) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    tmp.write_text(json.dumps(obj, default=_json_default), encoding="utf-8")
    os.replace(tmp, path)


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(repr(o))


def check_output_folder(out_dir, markers, what: str) -> Path:
    """``out_dir`` as a Path, refused (ValueError naming the folder and the fix) when it is
    empty text, or an existing folder that holds files but none matching ``markers`` (glob
    patterns of the files a ``what`` folder has): no command writes into the current folder
    or over unrelated files (``-o ""`` once overwrote a README.md, #35)."""
    if out_dir is None or not str(out_dir).strip():
        raise ValueError(f"output: {out_dir!r} is empty; name a new folder for the {what}, "
                         f"e.g. -o out/my-{what}")
    p = Path(out_dir)
    if p.exists() and not p.is_dir():
        raise ValueError(f"output: {p} is a file; name a folder for the {what}")
    if p.is_dir():
        try:
            names = sorted(x.name for x in p.iterdir())
        except OSError as e:
            raise ValueError(f"output: {p} cannot be read ({e.strerror})") from None
        names = [n for n in names if not n.startswith(".")]
        import fnmatch

        if names and not any(fnmatch.fnmatch(n, m) for n in names for m in markers):
            shown = ", ".join(names[:4]) + (", ..." if len(names) > 4 else "")
            raise ValueError(f"output: {p} holds files that are not a {what}'s ({shown}); "
                             f"choose a new or empty folder")
    return p


def finished_cells(out_dir) -> Dict[str, dict]:
    """Cell id → stored record of the cells finished (successfully or not) in ``out_dir``."""
    d = Path(out_dir) / CELL_DIR
    out = {}
    if d.is_dir():
        for p in d.glob("*.json"):
            try:
                rec = json.loads(p.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue
            out[rec["cell"]["id"]] = rec
    return out


def _store(out_dir: Path, cell: dict, result: dict) -> dict:
    image = ""
    if result.get("image") is not None:
        (out_dir / IMAGE_DIR).mkdir(exist_ok=True)
        image = f"{IMAGE_DIR}/{cell['id']}.npy"
        tmp = out_dir / IMAGE_DIR / f".{cell['id']}.{uuid.uuid4().hex}.npy"
        img = np.asarray(result["image"], np.float64)
        scale = float(np.max(np.abs(img))) if img.size else 0.0
        np.save(tmp, (img / scale if scale > 0 else img).astype(np.float16))  # display only
        os.replace(tmp, out_dir / image)
    rec = {"cell": cell, "status": result["status"], "error": result["error"],
           "metrics": result["metrics"], "image": image,
           "warnings": list(result.get("warnings") or []), "finished_at": time.time()}
    _write_json_atomic(out_dir / CELL_DIR / f"{cell['id']}.json", rec)
    return rec


# -- executors --------------------------------------------------------------------------------
class _Serial:
    """In-process stand-in for a Dask client (``workers=0``)."""

    class _F:
        def __init__(self, fn, args):
            self.fn, self.args, self._done, self._exc = fn, args, False, None

        def result(self):
            if not self._done:
                args = [a.result() if isinstance(a, _Serial._F) else a for a in self.args]
                try:
                    self._value = self.fn(*args)
                except Exception as e:  # noqa: BLE001
                    self._exc = e
                self._done = True
            if self._exc is not None:
                raise self._exc
            return self._value

    def submit(self, fn, *args, **_):
        return _Serial._F(fn, args)

    def as_completed(self, futures):
        for f in futures:
            try:
                f.result()
            except Exception:  # noqa: BLE001
                pass
            yield f

    def close(self):
        pass


class _Progress:
    def __init__(self, total, enabled, stream=sys.stderr):
        self.total, self.enabled, self.stream = total, enabled, stream
        self.done = self.errors = 0
        self.t0 = time.time()
        self.last = 0.0

    def step(self, ok: bool):
        self.done += 1
        self.errors += 0 if ok else 1
        now = time.time()
        if self.enabled and (now - self.last > 1.0 or self.done == self.total):
            el = now - self.t0
            eta = el / self.done * (self.total - self.done)
            print(f"compare: {self.done}/{self.total} cells ({self.errors} errors), "
                  f"{el:.0f} s elapsed, ~{eta:.0f} s left", file=self.stream, flush=True)
            self.last = now


def _client(scheduler, workers):
    if workers == 0 and scheduler is None:
        return _Serial(), None
    import logging

    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="20s"), None
        except (OSError, TimeoutError, ValueError) as e:
            raise ValueError(f"scheduler: cannot connect to {scheduler!r} ({e}); start one with "
                             "`dask scheduler` and give its address, e.g. "
                             "tcp://127.0.0.1:8786") from None
    n = int(workers) if workers else (os.cpu_count() or 1)
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                           dashboard_address=None, silence_logs=logging.CRITICAL)
    return Client(cluster), cluster


def run_study(study: Study, out_dir, *, scheduler: Optional[str] = None,
              workers: Optional[int] = None, resume: bool = False, cache_dir=None,
              progress: bool = True, report: bool = True,
              on_cell: Optional[Callable[[dict], None]] = None,
              command: Optional[str] = None, cell_timeout_s: Optional[float] = None) -> dict:
    """Run every cell of ``study`` and write ``out_dir/results.{parquet,csv}`` and the report.

    Parameters
    ----------
    study : a validated :class:`~refnlos.compare.spec.Study`.
    out_dir : output folder (created). Without ``resume`` it must not hold cells already; an
        existing folder with other files is refused, and a second run on the same folder
        while one is running is refused at once (:func:`refnlos.io._atomic.output_lock`).
    scheduler : address of a running Dask scheduler (``tcp://HOST:PORT``); default: a
        LocalCluster of ``workers`` processes.
    workers : LocalCluster size (default: CPU count); 0 runs in this process without Dask.
    resume : skip the cells already finished successfully in ``out_dir``.
    cache_dir : render cache folder (default :func:`default_cache_dir`).
    progress : print progress lines to stderr.
    report : write the Markdown report after the table.
    on_cell : called with each stored cell record (tests, GUIs).
    command : the command line to record in the report's provenance line.
    cell_timeout_s : time limit of one cell in seconds (default: the study's ``[study]
        cell_timeout_s``). A longer cell is recorded with ``status = "timeout"``; on Dask its
        worker is restarted, in-process the limit is best effort (:mod:`.robust`).

    Returns
    -------
    dict with ``cells`` (total), ``computed`` (this run), ``skipped``, ``errors``,
    ``elapsed_s`` and ``table`` (path of the Parquet table).
    """
    from ..io._atomic import output_lock

    out_dir = check_output_folder(out_dir, ("study.json", CELL_DIR), "study")
    out_dir.mkdir(parents=True, exist_ok=True)
    with output_lock(out_dir / "study.json"):
        return _run_study(study, out_dir, scheduler=scheduler, workers=workers, resume=resume,
                          cache_dir=cache_dir, progress=progress, report=report,
                          on_cell=on_cell, command=command, cell_timeout_s=cell_timeout_s)


def _run_study(study: Study, out_dir: Path, *, scheduler: Optional[str], workers: Optional[int],
               resume: bool, cache_dir, progress: bool, report: bool,
               on_cell: Optional[Callable[[dict], None]], command: Optional[str],
               cell_timeout_s: Optional[float]) -> dict:
    """The body of :func:`run_study`, under the folder's lock."""
    from .results import write_table

    cache_dir = Path(cache_dir) if cache_dir else default_cache_dir()
    if workers is not None and (int(workers) != workers or workers < 0):
        raise ValueError(f"workers: {workers!r} must be an integer >= 0 (0: no Dask)")
    if scheduler is not None and workers:
        raise ValueError("workers: give either --scheduler (its workers run the study) or "
                         "--workers (a LocalCluster), not both")
    timeout_s = robust.check_timeout(
        study.cell_timeout_s if cell_timeout_s is None else cell_timeout_s,
        "cell_timeout_s (--cell-timeout)")
    t0 = time.time()
    renders, truths, cells = plan(study, cache_dir)
    done = finished_cells(out_dir)
    if done and not resume:
        raise ValueError(f"output: {out_dir} already holds {len(done)} finished cells; use "
                         "--resume to continue that study or choose a new folder")
    todo = [c for c in cells if not (c["id"] in done and done[c["id"]]["status"] == "ok")]
    client, cluster = _client(scheduler, workers) if todo else (None, None)
    (out_dir / CELL_DIR).mkdir(parents=True, exist_ok=True)
    _write_json_atomic(out_dir / "study.json", {
        "name": study.name, "path": study.path, "n_cells": len(cells),
        "grid": {"resolution": list(study.grid.resolution),
                 "extent": list(study.grid.extent)},
        "resolution_dip": study.resolution_dip, "mosaic_seed": study.mosaic_seed,
        "scenes": _scene_geometry(study)})
    computed = 0
    errors = 0
    if todo:
        futs = {}
        # a LocalCluster closes the nanny of a worker that was away for lost-worker-timeout
        # (15 s) when it checks: a restart after a time-out (robust.free_workers) must not
        # look like that
        cfg = (contextlib.nullcontext() if cluster is None else
               __import__("dask").config.set({"distributed.deploy.lost-worker-timeout":
                                              "7 days"}))
        try:
            rfut, gfut = {}, {}
            for c in todo:
                rk = c["render"]
                if rk not in rfut:
                    kind, arg = renders[rk]
                    rfut[rk] = arg if kind == "file" else client.submit(
                        robust.render_task, arg, str(cache_dir), key=f"render-{rk}",
                        retries=3, pure=False)
                gk = c["truth"]
                if gk is not None and gk not in gfut:
                    gfut[gk] = client.submit(ground_truth_task, *truths[gk], key=f"gt-{gk}",
                                             retries=3, pure=False)
            for c in todo:
                f = client.submit(robust.run_cell, rfut[c["render"]],
                                  gfut[c["truth"]] if c["truth"] else None, c, timeout_s,
                                  key=f"cell-{c['id']}", retries=3, pure=False)
                futs[f] = c
            prog = _Progress(len(todo), progress)
            log = (lambda m: print(m, file=sys.stderr, flush=True)) if progress else None
            if isinstance(client, _Serial):
                results = ((futs[f], robust._result_of(f)) for f in
                           client.as_completed(list(futs)))
            else:
                results = robust.watch(client, futs, timeout_s, log=log)
            for c, res in results:
                res = robust.name_error(c, res)
                rec = _store(out_dir, c, res)
                computed += 1
                errors += res["status"] != "ok"
                prog.step(res["status"] == "ok")
                if on_cell is not None:
                    on_cell(rec)
        except BaseException:
            # Ctrl-C or an error: no worker of a shared scheduler may stay busy with a cell
            # nobody waits for (a LocalCluster of ours is closed below)
            if cluster is None and not isinstance(client, _Serial):
                robust.release(client, futs, log=lambda m: print(m, file=sys.stderr,
                                                                  flush=True))
            raise
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
            cfg.__exit__(None, None, None)
    ids = {c["id"] for c in cells}
    records = [r for k, r in finished_cells(out_dir).items() if k in ids]
    table = write_table(records, out_dir)
    meta = json.loads((out_dir / "study.json").read_text(encoding="utf-8"))
    meta["provenance"] = dict(commit=git_commit(), command=command or "run_study(...)",
                              elapsed_s=time.time() - t0, computed=computed,
                              workers=(workers if workers is not None else
                                       ("scheduler" if scheduler else os.cpu_count())),
                              machine=f"{os.cpu_count()} CPU cores",
                              cell_timeout_s=timeout_s)
    _write_json_atomic(out_dir / "study.json", meta)
    if report:
        from .report import write_report

        write_report(out_dir)
    return {"cells": len(cells), "computed": computed, "skipped": len(cells) - len(todo),
            "errors": sum(r["status"] != "ok" for r in records), "elapsed_s": time.time() - t0,
            "table": str(table)}
