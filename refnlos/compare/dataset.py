"""``refnlos dataset``: N generated scenes' captures with their ground truth, in HDF5 shards.

Spec (TOML)::

    [dataset]
    family = "random_segments"   # a family of refnlos.compare.families
    count = 64                   # N scenes; scene i uses family seed  seed + i
    seed = 0
    shard_size = 16              # scenes per shard file
    render_seed = 1
    [family]                     # the family's parameters (scalars)
    count = 3
    region = [0.3, 0.9, -0.4, 0.4]
    [capture]                    # one capture condition (keys of a study's [capture])
    spads = 32
    n_bins = 450
    t_start_m = 2.8
    [sensor]                     # optional: noise with seed = the scene's seed
    photons = 5e5
    jitter_ps = 160
    [grid]                       # ground-truth grid
    resolution = [64, 64]
    extent = [0.1, 1.15, -0.6, 0.6]

Shard ``OUT/shard-NNNNN.h5`` holds, for its n scenes: ``H`` (n, n_spads, n_bins) float32 (an
extra laser axis for exhaustive captures), ``distance_m`` and ``visible_distance_m`` (n, ny, nx)
float32, ``x_m`` (nx,), ``y_m`` (ny,), ``spad_points`` (n_spads, 2), ``scene_seed`` (n,) int64,
``scene_toml`` (n,) strings; attributes ``delta_t_m``, ``t_start_m``, ``mode``, ``family``,
``sensor`` (JSON). Shards are written atomically; a rerun skips shards already complete.
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from . import families as _fam
from .spec import (CaptureCondition, SceneItem, SensorCondition, StudyError, _captures, _err,
                   _grid, _num, _sensors, _unknown_keys, scene_for, tomllib)


@dataclass
class DatasetSpec:
    family: str
    family_params: dict
    count: int
    seed: int
    shard_size: int
    render_seed: int
    capture: CaptureCondition
    sensor: Optional[SensorCondition]
    grid: object


def parse_dataset_spec(data: dict) -> DatasetSpec:
    _unknown_keys(data, {"dataset", "family", "capture", "sensor", "grid"}, "dataset spec")
    ds = data.get("dataset")
    if not isinstance(ds, dict):
        raise _err("[dataset]", "the spec needs a [dataset] table with family and count")
    _unknown_keys(ds, {"family", "count", "seed", "shard_size", "render_seed"}, "[dataset]")
    fam = ds.get("family")
    if fam not in _fam.FAMILIES:
        raise _err("[dataset] family", f"{fam!r} is not one of {list(_fam.FAMILIES)}")
    fp = data.get("family", {})
    _unknown_keys(fp, set(_fam.family_params(fam)) - {"seed"}, "[family]")
    try:
        _fam.build_family(fam, "check", **fp, seed=0)
    except (TypeError, ValueError) as e:
        raise _err("[family]", str(e)) from None
    count = _num(ds.get("count"), "[dataset] count", integer=True, positive=True)
    shard = _num(ds.get("shard_size", 16), "[dataset] shard_size", integer=True, positive=True)
    caps = _captures(data.get("capture", {}))
    if len(caps) != 1:
        raise _err("[capture]", f"a dataset has one capture condition; the lists span {len(caps)}")
    sensor = None
    if "sensor" in data:
        sens = _sensors(data["sensor"])
        if len(sens) != 1:
            raise _err("[sensor]", "a dataset has one sensor condition (scalars only)")
        sensor = sens[0]
    return DatasetSpec(fam, fp, count, _num(ds.get("seed", 0), "[dataset] seed", integer=True),
                       shard, _num(ds.get("render_seed", 1), "[dataset] render_seed",
                                   integer=True), caps[0], sensor, _grid(data.get("grid", {})))


def load_dataset_spec(path) -> DatasetSpec:
    p = Path(path)
    if not p.is_file():
        raise StudyError(f"{p}: dataset spec does not exist")
    try:
        return parse_dataset_spec(tomllib.loads(p.read_text(encoding="utf-8")))
    except tomllib.TOMLDecodeError as e:
        raise StudyError(f"{p}: not valid TOML ({e})") from None
    except StudyError as e:
        raise StudyError(f"{p}: {e}") from None


def _noisy_H(path, sensor, seed):
    from .. import api

    cap = api.load_capture(path)
    if sensor is not None and (sensor.photons is not None or sensor.jitter_ps > 0 or
                               sensor.dark_counts_per_bin > 0):
        cap = api.add_noise(cap, photons=sensor.photons, jitter_fwhm_ps=sensor.jitter_ps or None,
                            dark_counts_per_bin=sensor.dark_counts_per_bin, seed=seed)
    return cap.H


def write_dataset(spec: DatasetSpec, out_dir, *, scheduler=None, workers=None, cache_dir=None,
                  progress=True) -> dict:
    """Render the dataset's scenes (Dask, render cache) and write the shards. Returns counts."""
    import h5py

    from ..io._atomic import atomic_path
    from ..scene import dumps_toml
    from .cache import default_cache_dir
    from .execute import _client, ground_truth_task, render_task

    t0 = time.time()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cache_dir = str(cache_dir or default_cache_dir())
    grid = spec.grid
    seeds = [spec.seed + i for i in range(spec.count)]
    shards = [seeds[i:i + spec.shard_size] for i in range(0, len(seeds), spec.shard_size)]
    todo = [(k, s) for k, s in enumerate(shards) if not (out_dir / f"shard-{k:05d}.h5").is_file()]
    written = 0
    if todo:
        client, cluster = _client(scheduler, workers)
        try:
            for k, shard_seeds in todo:
                scenes, futs = [], []
                for sd in shard_seeds:
                    sc, info = _fam.build_family(spec.family, f"{spec.family} {sd}",
                                                 **spec.family_params, seed=sd)
                    sc = scene_for(SceneItem("x", "family", scene=sc), spec.capture)
                    sc = sc.with_capture(seed=spec.render_seed)
                    rf = client.submit(render_task, sc, cache_dir, pure=False, retries=3)
                    hf = client.submit(_noisy_H, rf, spec.sensor, sd, pure=False, retries=3)
                    gf = client.submit(ground_truth_task, sc, grid.x_m, grid.y_m,
                                       spec.capture.mode, info, pure=False, retries=3)
                    scenes.append(sc)
                    futs.append((hf, gf))
                Hs = [np.asarray(h.result(), np.float32) for h, _ in futs]
                gts = [g.result() for _, g in futs]
                path = out_dir / f"shard-{k:05d}.h5"
                with atomic_path(path) as tmp:
                    with h5py.File(tmp, "w") as f:
                        f["H"] = np.stack(Hs)
                        f["distance_m"] = np.stack([g.distance_m for g in gts]).astype(
                            np.float32)
                        f["visible_distance_m"] = np.stack(
                            [g.visible_distance_m for g in gts]).astype(np.float32)
                        f["x_m"], f["y_m"] = grid.x_m, grid.y_m
                        f["spad_points"] = np.asarray(scenes[0].spads.positions(), float)
                        f["scene_seed"] = np.asarray(shard_seeds, np.int64)
                        f["scene_toml"] = np.array([dumps_toml(s) for s in scenes],
                                                   dtype=h5py.string_dtype())
                        f.attrs["delta_t_m"] = spec.capture.delta_t_m
                        f.attrs["t_start_m"] = spec.capture.t_start_m
                        f.attrs["mode"] = spec.capture.mode
                        f.attrs["family"] = spec.family
                        f.attrs["sensor"] = json.dumps(asdict(spec.sensor) if spec.sensor
                                                       else None)
                written += 1
                if progress:
                    print(f"dataset: shard {k + 1}/{len(shards)} ({len(shard_seeds)} scenes), "
                          f"{time.time() - t0:.0f} s", flush=True)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    return {"scenes": spec.count, "shards": len(shards), "written": written,
            "elapsed_s": time.time() - t0}
