"""``refnlos dataset``: N scenes' captures with their ground truth, in HDF5 shards.

Spec (TOML)::

    [dataset]
    family = "random_segments"   # a family of refnlos.compare.families, or a user generator
                                 # "package.module:function", or instead of family:
    # scenes = ["a.toml", "b.json"]   # refnlos / Flatland scene files, or a glob "dir/*.toml"
    count = 64                   # N scenes (with scenes: the number of files, may be left out)
    seed = 0                     # scene i: family seed and noise seed  seed + i
    shard_size = 16              # scenes per shard file
    render_seed = 1
    [family]                     # the family's / generator's parameters (not with scenes)
    count = 3
    region = [0.3, 0.9, -0.4, 0.4]
    [capture]                    # one capture condition (keys of a study's [capture])
    spads = 32
    n_bins = 450
    t_start_m = 2.8
    [sensor]                     # optional (keys of a study's [sensor], scalars): noise with
    photons = 5e5                # seed = the scene's noise seed
    jitter_ps = 160
    [grid]                       # ground-truth grid
    resolution = [64, 64]
    extent = [0.1, 1.15, -0.6, 0.6]

Scene sources:

- a built-in ``family``: scene i is ``build_family(family, seed=seed + i, **[family])``;
- a user generator ``family = "package.module:function"`` (importable where the command runs;
  resolved like a user method, :func:`refnlos.compare.methods.resolve_method`), called as
  ``function(seed=seed + i, **[family])`` and returning ``(shapes, info)`` like the built-ins,
  a full :class:`~refnlos.scene.model.Scene`, or ``(Scene, info)``;
- ``scenes``: a list of scene files or one glob (relative paths against the spec file's folder,
  matches sorted by name); each file is one scene, scene i is the i-th file.

Every scene then gets the ``[capture]`` condition (SPAD count and aperture on its own SPAD line,
mode, bins, bounces, estimator, samples) and the render seed. Generators are checked by calling
them once for scene 0, scene files by loading them: every error comes before any work.

Folder ``OUT``:

- ``OUT/dataset.json``: ``{"format": "refnlos-dataset", "format_version": 1, "spec_hash",
  "spec", "refnlos_version"}``, ``spec`` the canonical spec (every default filled in, scene
  files by name and content digest), ``spec_hash`` its :func:`~refnlos.compare.spec.digest`.
  Written atomically before the first shard. A rerun with the same spec resumes (complete shards
  of this spec are skipped); a rerun with another spec is refused before any work, naming what
  differs, unless ``--overwrite`` (``overwrite=True``): then the old ``dataset.json`` and shards
  are deleted first. A folder with shards but no ``dataset.json`` is refused the same way.
- ``OUT/shard-NNNNN.h5``, for its n scenes: ``H`` (n, n_spads, n_bins) float32, the capture
  after the sensor noise (an extra laser axis for exhaustive captures); ``H_clean`` (same
  shape), the noise-free render; ``distance_m`` and ``visible_distance_m`` (n, ny, nx) float32;
  ``x_m`` (nx,), ``y_m`` (ny,); ``spad_points`` (n_spads, 2); ``scene_index`` (n,) int64 (i in
  0 .. N-1); ``scene_seed`` (n,) int64 (the family seed, seed + i); ``noise_seed`` (n,) int64
  (the seed of the noise of H); ``scene_toml`` (n,) strings (the rendered scene);
  ``scene_file`` (n,) strings with ``scenes`` only. Attributes: ``delta_t_m``, ``t_start_m``,
  ``mode``, ``render_seed``, ``source`` (family | generator | scenes), ``family`` (its name;
  ``"scenes"`` for scene files), ``sensor`` (JSON: the sensor condition, ``photons``,
  ``jitter_ps``, ``dark_counts_per_bin``, ``photons_unit`` and the background rates of
  :mod:`refnlos.compare.sensor`; photons null = no counting noise), each of its fields also as
  a scalar attribute (``photons`` NaN when null), ``photons_total`` (M_p of
  :func:`refnlos.add_noise`, NaN when noise-free) and ``background_per_bin`` (its
  ``dark_counts_per_bin``: the noise of H is ``apply_sensor`` of ``H_clean`` with
  ``noise_seed``), ``refnlos_version``, ``spec_hash``, ``dataset_spec`` (the canonical spec,
  JSON). A shard counts as complete only if its ``spec_hash`` is this spec's and it holds all
  its scenes; shards are written atomically.
"""
from __future__ import annotations

import glob as _glob
import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

from . import families as _fam
from .spec import (CaptureCondition, SceneItem, SensorCondition, StudyError, _captures, _err,
                   _grid, _is_file, _num, _sensors, _short, _unknown_keys, digest, scene_for,
                   tomllib)

FORMAT = "refnlos-dataset"
FORMAT_VERSION = 1
META_NAME = "dataset.json"
SHARD_GLOB = "shard-[0-9]*.h5"
#: most scenes of one dataset (at ~10 scenes/s on 2 cores, a day of work)
MAX_DATASET_SCENES = 1_000_000

_DATASET_KEYS = {"family", "scenes", "count", "seed", "shard_size", "render_seed"}
_NO_NOISE = SensorCondition(None, 0.0, 0.0)


class DatasetError(StudyError):
    """A dataset spec or output folder that cannot be used (the message names the field or the
    folder and the fix)."""


@dataclass
class DatasetSpec:
    """A validated dataset spec (module docstring).

    Attributes
    ----------
    family : a built-in family, a user generator ``package.module:function``, or ``""`` when
        the scenes come from ``scene_files``.
    family_params : the ``[family]`` table as given (defaults not filled in).
    count : number of scenes N.
    seed : scene i uses family seed and noise seed ``seed + i``.
    shard_size, render_seed : scenes per shard; the Monte Carlo seed of every render.
    capture, sensor, grid : the capture condition, the sensor noise (None: noise-free) and the
        ground-truth grid.
    scene_files : the scene files (absolute paths) when the source is ``scenes``.
    scenes : the loaded scenes of ``scene_files``.
    base_dir : the spec file's folder (scene file names in the canonical spec are relative to
        it).
    """

    family: str
    family_params: dict
    count: int
    seed: int
    shard_size: int
    render_seed: int
    capture: CaptureCondition
    sensor: Optional[SensorCondition]
    grid: object
    scene_files: Tuple[str, ...] = ()
    scenes: tuple = field(default=(), repr=False)
    base_dir: Optional[str] = None

    @property
    def source(self) -> str:
        """``family`` (built-in), ``generator`` (``module:function``) or ``scenes``."""
        if self.scene_files:
            return "scenes"
        return "generator" if _fam.is_generator(self.family) else "family"


# ---------------------------------------------------------------------------------------------
def _scene_files(value, base: Optional[Path]) -> List[Path]:
    where = "[dataset] scenes"
    if isinstance(value, str):
        patterns = [value]
    elif isinstance(value, list) and value and all(isinstance(v, str) for v in value):
        patterns = list(value)
    else:
        raise _err(where, f"{value!r} must be a non-empty list of scene files or one glob "
                          "string, e.g. scenes = \"scenes/*.toml\"")
    files: List[Path] = []
    for pat in patterns:
        q = Path(os.path.expanduser(pat))
        if not q.is_absolute() and base is not None:
            q = base / q
        if _glob.has_magic(pat):
            hits = sorted(Path(h) for h in _glob.glob(str(q)))
            hits = [h for h in hits if _is_file(h)]
            if not hits:
                rel = f" (relative to {base})" if base is not None and not Path(pat).is_absolute() \
                    else ""
                raise _err(where, f"{pat!r} matches no file{rel}; check the pattern or list "
                                  "the files")
            files.extend(hits)
        else:
            if not _is_file(q):
                raise _err(where, f"scene file {_short(str(q), 300)} does not exist (relative "
                                  "paths are resolved against the spec file's folder)")
            files.append(q)
    for f in files:
        if f.suffix.lower() not in (".toml", ".json"):
            raise _err(where, f"{str(f)!r} is not a scene file (.toml or .json); narrow the glob "
                              "or remove it from the list")
    return files


def _check_generator(fam: str, fp: dict, seed: int):
    """Resolve a user generator, check its parameters and call it for the first scene."""
    try:
        names = _fam.family_params(fam)
    except ValueError as e:
        raise _err("[dataset] family", str(e).removeprefix("family: ")) from None
    anykw = _fam.accepts_any_params(fam)
    if "seed" not in names and not anykw:
        raise _err("[dataset] family", f"generator {fam!r} must take a seed= keyword (it is "
                                       "called as function(seed=..., **[family]))")
    if not anykw:
        _unknown_keys(fp, set(names) - {"seed"}, f"[family] (parameters of {fam})")
    try:
        out = _fam.resolve_generator(fam)(**fp, seed=seed)
    except Exception as e:  # noqa: BLE001 - any failure of user code, reported with its type
        raise _err("[dataset] family", f"generator {fam!r} failed for seed {seed}: "
                                       f"{type(e).__name__}: {e}") from None
    try:
        sc, _ = _fam._as_scene(out, fam, f"{fam} {seed}", _fam.Scene(), fp)
    except ValueError as e:
        raise _err("[dataset] family", f"{e} (seed {seed})") from None
    from ..scene import SceneError
    from ..scene.validate import validate_scene

    try:
        validate_scene(sc)
    except SceneError as e:
        raise _err("[dataset] family", f"generator {fam!r} made an invalid scene for seed "
                                       f"{seed}: {e}") from None


def parse_dataset_spec(data: dict, path=None) -> DatasetSpec:
    """Validate a parsed dataset spec (the dict of a TOML file; module docstring).

    Parameters
    ----------
    data : the parsed TOML.
    path : the spec file (its folder resolves relative scene files; default: the current
        folder).

    Raises
    ------
    StudyError
        naming the field and the fix, before any work.
    """
    base = Path(path).resolve().parent if path else None
    if not isinstance(data, dict):
        raise StudyError("dataset spec: must be a TOML table")
    _unknown_keys(data, {"dataset", "family", "capture", "sensor", "grid"}, "dataset spec")
    ds = data.get("dataset")
    if not isinstance(ds, dict):
        raise _err("[dataset]", "the spec needs a [dataset] table with family (or scenes) and "
                                "count")
    _unknown_keys(ds, _DATASET_KEYS, "[dataset]")
    fp = data.get("family", {})
    if not isinstance(fp, dict):
        raise _err("[family]", "must be a table of the family's parameters")
    seed = _num(ds.get("seed", 0), "[dataset] seed", integer=True)
    fam = ds.get("family")
    files: List[Path] = []
    scenes: tuple = ()
    if ("family" in ds) == ("scenes" in ds):
        raise _err("[dataset]", "give exactly one of family = \"<built-in or "
                                "package.module:function>\" and scenes = [scene files] "
                                f"(got {'both' if 'family' in ds else 'neither'})")
    if "scenes" in ds:
        if fp:
            raise _err("[family]", "parameters are for a family; with scenes = ... remove the "
                                   "[family] table")
        files = _scene_files(ds["scenes"], base)
        from ..scene import SceneError, load_scene

        loaded = []
        for f in files:
            try:
                loaded.append(load_scene(str(f)))
            except SceneError as e:
                raise _err("[dataset] scenes", f"{f}: {e}") from None
        scenes = tuple(loaded)
        if "count" in ds:
            count = _num(ds["count"], "[dataset] count", integer=True, positive=True)
            if count != len(files):
                raise _err("[dataset] count", f"{count} but scenes gives {len(files)} files; "
                                              "leave count out (it is the number of files)")
        count = len(files)
        fam = ""
    else:
        if not isinstance(fam, str) or not fam:
            raise _err("[dataset] family", f"{fam!r} is not one of {list(_fam.FAMILIES)} or a "
                                           "user generator 'package.module:function'")
        if _fam.is_generator(fam):
            _check_generator(fam, fp, seed)
        else:
            if fam not in _fam.FAMILIES:
                raise _err("[dataset] family", f"{fam!r} is not one of {list(_fam.FAMILIES)} "
                                               "(or a user generator 'package.module:function')")
            _unknown_keys(fp, set(_fam.family_params(fam)) - {"seed"}, "[family]")
            try:
                _fam.build_family(fam, "check", **fp, seed=seed)
            except (TypeError, ValueError, OverflowError) as e:
                raise _err("[family]", str(e)) from None
            except Exception as e:   # a user generator's own failure, named
                raise _err("[family]", f"family raised {type(e).__name__}: {e}") from None
        count = _num(ds.get("count"), "[dataset] count", integer=True, positive=True)
    if count > MAX_DATASET_SCENES:
        raise _err("[dataset] count", f"{count} scenes is more than {MAX_DATASET_SCENES} per "
                                      "dataset; write several datasets (other seeds) instead")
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
    return DatasetSpec(fam, dict(fp), count, seed, shard,
                       _num(ds.get("render_seed", 1), "[dataset] render_seed", integer=True),
                       caps[0], sensor, _grid(data.get("grid", {})),
                       scene_files=tuple(str(f.resolve()) for f in files), scenes=scenes,
                       base_dir=str(base) if base is not None else None)


def load_dataset_spec(path) -> DatasetSpec:
    """Read and validate a dataset spec TOML file. Raises :class:`StudyError` (file: field:
    problem and fix)."""
    p = Path(path)
    if not p.is_file():
        raise StudyError(f"{p}: dataset spec does not exist")
    try:
        return parse_dataset_spec(tomllib.loads(p.read_text(encoding="utf-8")), str(p))
    except tomllib.TOMLDecodeError as e:
        raise StudyError(f"{p}: not valid TOML ({e})") from None
    except UnicodeDecodeError as e:
        raise StudyError(f"{p}: not UTF-8 text (byte {e.start}); save the spec as UTF-8") \
            from None
    except OSError as e:
        raise StudyError(f"{p}: cannot be read ({e.strerror})") from None
    except StudyError as e:
        raise StudyError(f"{p}: {e}") from None


# ---------------------------------------------------------------------------------------------
def _plain(x):
    """JSON-able, with tuples as lists and integral floats as ints (so 5e4 and 50000 agree);
    dict order kept (the hash sorts the keys)."""
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        v = float(x)
        return int(v) if math.isfinite(v) and v.is_integer() and abs(v) < 2 ** 53 else v
    if x is None or isinstance(x, str):
        return x
    return str(x)


def _sensor_of(spec: DatasetSpec) -> SensorCondition:
    return spec.sensor if spec.sensor is not None else _NO_NOISE


def canonical_spec(spec: DatasetSpec) -> dict:
    """The spec as a canonical JSON-able dict: every default filled in, scene files by name
    (relative to the spec's folder) and content digest. Its :func:`digest` is the spec hash."""
    from ..scene import dumps_toml

    files = None
    if spec.scene_files:
        files = []
        for f, sc in zip(spec.scene_files, spec.scenes):
            name = f
            if spec.base_dir:
                try:
                    name = os.path.relpath(f, spec.base_dir)
                except ValueError:   # another drive (Windows)
                    pass
            files.append({"file": name, "scene": digest(dumps_toml(sc))})
    params = {}
    if spec.family:
        params = {**_fam.family_defaults(spec.family), **spec.family_params}
    g = spec.grid
    return _plain({
        "dataset": {"family": spec.family or None, "scenes": files, "count": spec.count,
                    "seed": spec.seed, "shard_size": spec.shard_size,
                    "render_seed": spec.render_seed},
        "family": params,
        "capture": asdict(spec.capture),
        "sensor": asdict(_sensor_of(spec)),
        "grid": {"resolution": list(g.resolution), "extent": list(g.extent)},
    })


def spec_hash(spec: DatasetSpec) -> str:
    """The content hash of :func:`canonical_spec` (24 hex digits)."""
    return digest(canonical_spec(spec))


def _flatten(x, prefix="") -> Dict[str, Any]:
    if isinstance(x, dict) and x:
        out: Dict[str, Any] = {}
        for k, v in x.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    if isinstance(x, list) and x and any(isinstance(v, (dict, list)) for v in x):
        out = {}
        for i, v in enumerate(x):
            out.update(_flatten(v, f"{prefix[:-1]}[{i}]."))
        return out
    return {prefix[:-1]: x}


def _show(v) -> str:
    if v is _ABSENT:
        return "(absent)"
    if v is None:
        return "none"
    if isinstance(v, str):
        return repr(v)
    if isinstance(v, (list, dict)):
        return json.dumps(v, separators=(",", ":"))
    return str(v)


_ABSENT = object()


def spec_differences(old: dict, new: dict, limit: int = 8) -> str:
    """What differs between two canonical specs, one line: ``sensor.photons 50000 → 500,
    count 5 → 6`` (the [dataset] fields without prefix)."""
    a, b = _flatten(old if isinstance(old, dict) else {}), _flatten(new)
    keys = list(b) + [k for k in a if k not in b]
    parts = []
    for k in keys:
        va, vb = a.get(k, _ABSENT), b.get(k, _ABSENT)
        if va != vb or isinstance(va, bool) != isinstance(vb, bool):
            name = k[len("dataset."):] if k.startswith("dataset.") else k
            parts.append(f"{name} {_show(va)} → {_show(vb)}")
    if not parts:
        return "the spec format differs"
    more = f" and {len(parts) - limit} more" if len(parts) > limit else ""
    return ", ".join(parts[:limit]) + more


# ---------------------------------------------------------------------------------------------
def _read_meta(path: Path) -> Tuple[Optional[dict], Optional[str]]:
    """(metadata, None) or (None, why it cannot be read)."""
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        return None, f"{type(e).__name__}: {e}".replace("\n", " ")
    if not (isinstance(meta, dict) and meta.get("format") == FORMAT and
            isinstance(meta.get("spec_hash"), str)):
        return None, f"not a {FORMAT} file"
    return meta, None


def _shard_files(out: Path) -> List[Path]:
    return sorted(out.glob(SHARD_GLOB))


def check_folder(spec: DatasetSpec, out_dir, *, overwrite: bool = False) -> str:
    """What a run of ``spec`` into ``out_dir`` does: ``new`` (no dataset there), ``resume``
    (the same spec) or ``overwrite`` (another dataset, replaced as asked). Changes nothing.

    Raises
    ------
    DatasetError
        when ``out_dir`` holds another dataset (or shards without a recorded spec) and
        ``overwrite`` is False; the one-line message names the folder, what differs and the fix.
    """
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise DatasetError(f"{out}: is a file, not a folder; give -o a folder for the shards")
    if not out.is_dir():
        return "new"
    fix = ("rerun with --overwrite (overwrite=True in write_dataset) to delete it and write "
           "this dataset, or choose another folder")
    shards = _shard_files(out)
    meta_path = out / META_NAME
    if meta_path.exists():
        meta, why = _read_meta(meta_path)
        h = spec_hash(spec)
        if meta is not None and meta["spec_hash"] == h:
            return "resume"
        if overwrite:
            return "overwrite"
        if meta is None:
            raise DatasetError(f"{out}: {META_NAME} cannot be read ({why}), so the dataset there "
                               f"({_n_shards(len(shards))}) is of an unknown spec; {fix}")
        diff = spec_differences(meta.get("spec"), canonical_spec(spec))
        raise DatasetError(f"{out}: holds another dataset ({_n_shards(len(shards))}, spec "
                           f"{meta['spec_hash']}; this spec {h}): {diff}; {fix}")
    if shards:
        if overwrite:
            return "overwrite"
        raise DatasetError(f"{out}: holds {_n_shards(len(shards))} but no {META_NAME} (their "
                           f"spec is unknown: written by an older refnlos or by hand); {fix}")
    return "new"


def _n_shards(n: int) -> str:
    return f"{n} shard" + ("" if n == 1 else "s")


def _remove_old(out: Path) -> int:
    """Delete the dataset files of ``out`` (dataset.json first, then the shards and their
    leftover temporaries); other files are kept. Returns the number of shards deleted."""
    n = 0
    meta = out / META_NAME
    if meta.exists():
        meta.unlink()
    for p in _shard_files(out):
        p.unlink()
        n += 1
    for p in list(out.glob(".shard-*.tmp*")) + list(out.glob(f".{META_NAME}.*.tmp*")):
        try:
            p.unlink()
        except OSError:
            pass
    return n


def _write_meta(out: Path, spec: DatasetSpec) -> None:
    from .. import __version__
    from ..io._atomic import atomic_path

    meta = {"format": FORMAT, "format_version": FORMAT_VERSION, "spec_hash": spec_hash(spec),
            "spec": canonical_spec(spec), "refnlos_version": __version__}
    with atomic_path(out / META_NAME) as tmp:
        tmp.write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")


def _shard_complete(path: Path, h: str, n: int) -> bool:
    """The shard exists, belongs to the spec of hash ``h`` and holds its ``n`` scenes."""
    if not path.is_file():
        return False
    import h5py

    try:
        with h5py.File(path, "r") as f:
            return (f.attrs.get("spec_hash") == h and all(k in f for k in ("H", "H_clean")) and
                    f["H"].shape[0] == n and f["H_clean"].shape == f["H"].shape and
                    f["scene_seed"].shape == (n,))
    except (OSError, KeyError, ValueError):
        return False


# ---------------------------------------------------------------------------------------------
def _H_pair(path, sensor, seed):
    """(noise-free H, noisy H, the add_noise arguments) of the render at ``path``: the sensor
    condition applied as in a study (:func:`refnlos.compare.sensor.apply_sensor`) with the
    noise seed ``seed``."""
    from .. import api
    from .sensor import apply_sensor, background_per_bin, total_photons

    cap = api.load_capture(path)
    clean = np.asarray(cap.H, np.float32)
    s = asdict(sensor if sensor is not None else _NO_NOISE)
    photons = total_photons(s, cap)
    used = {"photons_total": float("nan") if photons is None else photons,
            "background_per_bin": background_per_bin(s, cap) if photons is not None
            else float(s.get("dark_counts_per_bin", 0.0))}
    noisy = apply_sensor(cap, s, seed) if sensor is not None else cap
    return clean, np.asarray(noisy.H, np.float32), used


def _scene_of(spec: DatasetSpec, i: int):
    """(scene with the capture condition, info, family seed) of scene ``i``."""
    sd = spec.seed + i
    if spec.scene_files:
        sc, info = spec.scenes[i], {}
    else:
        sc, info = _fam.build_family(spec.family, f"{spec.family} {sd}", **spec.family_params,
                                     seed=sd)
    sc = scene_for(SceneItem("x", "family", scene=sc), spec.capture)
    return sc.with_capture(seed=spec.render_seed), info, sd


def write_dataset(spec: DatasetSpec, out_dir, *, scheduler=None, workers=None, cache_dir=None,
                  progress=True, overwrite: bool = False) -> dict:
    """Render the dataset's scenes (Dask, render cache) and write the shards.

    Parameters
    ----------
    spec : the validated spec.
    out_dir : the dataset folder (module docstring).
    scheduler, workers : an existing Dask scheduler, or LocalCluster workers (0: in-process).
    cache_dir : the render cache (default ``$REFNLOS_CACHE_DIR`` or ``~/.cache/refnlos``).
    progress : print a line per shard.
    overwrite : replace a dataset of another spec in ``out_dir`` (else it is refused).

    Returns
    -------
    dict
        ``scenes``, ``shards`` (of the dataset), ``written`` and ``skipped`` (shards written by
        this run / already complete), ``scenes_written``, ``removed`` (old shards deleted),
        ``mode`` (new | resume | overwrite), ``spec_hash``, ``elapsed_s``.

    Raises
    ------
    DatasetError
        before any work when ``out_dir`` holds another dataset and ``overwrite`` is False.
    """
    import h5py

    from .. import __version__
    from ..io._atomic import atomic_path, output_lock
    from ..scene import dumps_toml
    from .cache import default_cache_dir
    from .execute import _client, ground_truth_task, render_task

    from .execute import check_output_folder

    t0 = time.time()
    out_dir = check_output_folder(out_dir, (META_NAME, SHARD_GLOB), "dataset")
    mode = check_folder(spec, out_dir, overwrite=overwrite)   # refusals before any change
    out_dir.mkdir(parents=True, exist_ok=True)
    h = spec_hash(spec)
    canon_json = json.dumps(canonical_spec(spec), sort_keys=True)
    sensor = _sensor_of(spec)
    cache_dir = str(cache_dir or default_cache_dir())
    grid = spec.grid
    idx = list(range(spec.count))
    shards = [idx[i:i + spec.shard_size] for i in range(0, len(idx), spec.shard_size)]
    written = removed = scenes_written = 0
    with output_lock(out_dir / META_NAME):
        mode = check_folder(spec, out_dir, overwrite=overwrite)   # again, under the lock
        if mode == "overwrite":
            removed = _remove_old(out_dir)
        if mode != "resume":
            _write_meta(out_dir, spec)
        todo = [(k, s) for k, s in enumerate(shards)
                if not _shard_complete(out_dir / f"shard-{k:05d}.h5", h, len(s))]
        if todo:
            client, cluster = _client(scheduler, workers)
            try:
                for k, shard_idx in todo:
                    scenes, futs, seeds = [], [], []
                    for i in shard_idx:
                        sc, info, sd = _scene_of(spec, i)
                        rf = client.submit(render_task, sc, cache_dir, pure=False, retries=3)
                        hf = client.submit(_H_pair, rf, spec.sensor, sd, pure=False, retries=3)
                        gf = client.submit(ground_truth_task, sc, grid.x_m, grid.y_m,
                                           spec.capture.mode, info, pure=False, retries=3)
                        scenes.append(sc)
                        seeds.append(sd)
                        futs.append((hf, gf))
                    pairs = [hf.result() for hf, _ in futs]
                    gts = [g.result() for _, g in futs]
                    path = out_dir / f"shard-{k:05d}.h5"
                    with atomic_path(path) as tmp:
                        with h5py.File(tmp, "w") as f:
                            f["H"] = np.stack([p[1] for p in pairs])
                            f["H_clean"] = np.stack([p[0] for p in pairs])
                            f["distance_m"] = np.stack([g.distance_m for g in gts]).astype(
                                np.float32)
                            f["visible_distance_m"] = np.stack(
                                [g.visible_distance_m for g in gts]).astype(np.float32)
                            f["x_m"], f["y_m"] = grid.x_m, grid.y_m
                            f["spad_points"] = np.asarray(scenes[0].spads.positions(), float)
                            f["scene_index"] = np.asarray(shard_idx, np.int64)
                            f["scene_seed"] = np.asarray(seeds, np.int64)
                            f["noise_seed"] = np.asarray(seeds, np.int64)
                            f["scene_toml"] = np.array([dumps_toml(s) for s in scenes],
                                                       dtype=h5py.string_dtype())
                            if spec.scene_files:
                                f["scene_file"] = np.array(
                                    [spec.scene_files[i] for i in shard_idx],
                                    dtype=h5py.string_dtype())
                            a = f.attrs
                            a["delta_t_m"] = spec.capture.delta_t_m
                            a["t_start_m"] = spec.capture.t_start_m
                            a["mode"] = spec.capture.mode
                            a["render_seed"] = spec.render_seed
                            a["source"] = spec.source
                            a["family"] = spec.family or "scenes"
                            a["sensor"] = json.dumps(asdict(sensor))
                            for key, v in asdict(sensor).items():   # photons, jitter_ps, ...
                                a[key] = float("nan") if v is None else v
                            for key, v in pairs[0][2].items():     # M_p and b of add_noise
                                a[key] = v
                            a["refnlos_version"] = __version__
                            a["spec_hash"] = h
                            a["dataset_spec"] = canon_json
                    written += 1
                    scenes_written += len(shard_idx)
                    if progress:
                        print(f"dataset: shard {k + 1}/{len(shards)} ({len(shard_idx)} scenes), "
                              f"{time.time() - t0:.0f} s", flush=True)
            finally:
                client.close()
                if cluster is not None:
                    cluster.close()
    return {"scenes": spec.count, "shards": len(shards), "written": written,
            "skipped": len(shards) - len(todo), "scenes_written": scenes_written,
            "removed": removed, "mode": mode, "spec_hash": h, "elapsed_s": time.time() - t0}
