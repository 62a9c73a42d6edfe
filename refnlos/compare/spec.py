"""Study files: a TOML description of a method comparison, validated before any work starts.

Format (every list-valued field of ``[capture]`` and ``[sensor]`` spans a grid; a scalar is a
list of one; lengths in metres, jitter in picoseconds)::

    [study]
    name = "my study"
    seeds = [0, 1, 2]              # noise seeds (Poisson draws), one cell per seed
    render_seed = 1                # seed of every render
    cell_timeout_s = 600           # time limit of one cell (s): longer cells are recorded
                                   #  with status "timeout" (refnlos.compare.robust)
    [grid]                         # the reconstruction / ground-truth grid
    resolution = [64, 64]          # (nx, ny) voxels
    extent = [0.1, 1.15, -0.6, 0.6]
    [[scenes]]                     # one table per scene (or scene family)
    name = "bunny"
    builtin = "Bunny"              # or  file = "path.toml" / "path.json"
    [[scenes]]
    name = "target"
    family = "resolution_target"   # random_segments | resolution_target | letter
    separation_m = [0.1, 0.2]      # list-valued family parameters give one scene per value
    seeds = [0]                    # family seeds
    [[scenes]]
    name = "measured"
    capture = "capture.h5"         # a tal HDF5 capture (image-only metrics unless
    ground_truth_scene = "s.toml"  #  this scene file gives its hidden geometry)
    [capture]
    spads = [32]                   # SPAD count
    aperture_m = [1.0]             # SPAD array length, centred where the scene's array is
    delta_t_m = [0.006]
    n_bins = [500]
    t_start_m = [0.0]
    mode = ["confocal"]            # single | confocal | exhaustive
    bounces = [[3, 3]]             # [bounce_min, bounce_max]
    estimator = ["connect"]        # vicinity | connect | deterministic
    samples = [20000]              # paths per laser spot
    weighting = ["refnlos"]        # refnlos | flatland (× cos θ_s per SPAD, see external.py)
    [sensor]                       # the sensor model (refnlos/compare/sensor.py)
    photons = ["none", 1e3, 1e2, 1e1]   # detected signal photons; "none" = noise-free
    photons_unit = "laser_spot"    # capture (M_p, default) | laser_spot | spad
    jitter_ps = [0, 60]            # jitter FWHM (ps)
    dark_count_rate_cps = 100      # background (defaults with sources: sensor.py)
    ambient_rate_cps = 1000
    exposure_s = 0.1               # per laser spot
    laser_rep_rate_hz = 1e7
    dark_counts_per_bin = [0.0]    # extra counts per bin, given directly
    [[methods]]
    name = "bp-phasor"             # label in the table
    method = "backprojection"      # built-in, "package.module:function" or an entry point
    camera = "confocal"            # every other key is a keyword parameter of the method
    filter = "phasor"
    wavelength_m = 0.06
    [metrics]
    names = ["fscore_2cm", ...]    # default: all (refnlos.compare.metrics.ALL_METRICS);
                                   # any fscore/precision/recall_<n>cm or _<n>mm too
    threshold = 0.5
    detector = "threshold"         # threshold | ridge
    tolerance_m = 0.04             # default 2 voxels
    resolution_dip = 0.2
    [report]
    mosaic_seed = 0                # images are kept for this seed (report mosaics)

:func:`load_study` returns a :class:`Study`; every problem raises :class:`StudyError` naming the
file, the table and field, the bad value and what is allowed.

``[study] cell_timeout_s`` (seconds, default 600; ``refnlos compare --cell-timeout S`` overrides
it) is not part of the cells' ids: a cell running longer is recorded with ``status =
"timeout"`` and the study goes on. On Dask the worker running it is restarted through its
nanny (a worker without a nanny is stopped); in-process (``--workers 0``) the limit is best
effort: SIGALRM interrupts the method at its next Python bytecode, a long call into compiled
code only when it returns (details: :mod:`refnlos.compare.robust`). ``--resume`` recomputes
timed-out cells.
"""
from __future__ import annotations

import difflib
import hashlib
import itertools
import json
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

from . import families as _fam
from .metrics import ALL_METRICS, DETECTORS
from .methods import BUILTIN_METHODS, CONTROLS, METHOD_MODES, MethodError, VoxelGrid, resolve_method

try:
    import tomllib
except ImportError:  # pragma: no cover
    import tomli as tomllib


class StudyError(ValueError):
    """A study file that cannot be run (the message names the field and the fix)."""


MODES = ("single", "confocal", "exhaustive")
ESTIMATORS = ("vicinity", "connect", "deterministic")
WEIGHTINGS = ("refnlos", "flatland")
_TABLES = {"study", "grid", "scenes", "capture", "sensor", "methods", "metrics", "report"}
_STUDY_KEYS = {"name", "seeds", "render_seed", "description", "cell_timeout_s"}
_GRID_KEYS = {"resolution", "extent"}
_CAPTURE_KEYS = {"spads", "aperture_m", "delta_t_m", "n_bins", "t_start_m", "mode", "bounces",
                 "estimator", "samples", "weighting"}
_SENSOR_KEYS = {"photons", "jitter_ps", "dark_counts_per_bin", "photons_unit",
                "dark_count_rate_cps", "ambient_rate_cps", "exposure_s",
                "laser_rep_rate_hz"}
_METRIC_KEYS = {"names", "threshold", "detector", "tolerance_m", "resolution_dip"}
_REPORT_KEYS = {"mosaic_seed"}
_SCENE_KEYS = {"name", "builtin", "file", "family", "capture", "ground_truth_scene", "seeds"}


@dataclass(frozen=True)
class CaptureCondition:
    """One point of the capture grid (units in the names)."""

    spads: int
    aperture_m: float
    delta_t_m: float
    n_bins: int
    t_start_m: float
    mode: str
    bounce_min: int
    bounce_max: int
    estimator: str
    samples: int
    weighting: str = "refnlos"


@dataclass(frozen=True)
class SensorCondition:
    """One point of the sensor grid (refnlos/compare/sensor.py): photon budget (None =
    noise-free) in ``photons_unit``, jitter FWHM (ps), background (dark and ambient count
    rates, exposure per laser spot, laser repetition rate) and extra dark counts per bin."""

    photons: Optional[float]
    jitter_ps: float
    dark_counts_per_bin: float
    photons_unit: str = "capture"
    dark_count_rate_cps: float = 0.0
    ambient_rate_cps: float = 0.0
    exposure_s: float = 0.1
    laser_rep_rate_hz: float = 1e7

    @property
    def label(self) -> str:
        return sensor_label(self.photons, self.photons_unit)


def sensor_label(photons, unit: str = "capture") -> str:
    """The table's label of a photon budget: ``noise-free``, ``5e+04`` (per capture) or
    ``1e+01/laser_spot``."""
    if photons is None:
        return "noise-free"
    return f"{photons:.0e}" + ("" if unit == "capture" else f"/{unit}")


@dataclass(frozen=True)
class MethodItem:
    """A method of the study: its label, target name and parameters."""

    label: str
    target: str
    params: Tuple[Tuple[str, Any], ...] = ()

    @property
    def kwargs(self) -> dict:
        return {k: (tuple(v) if isinstance(v, list) else v) for k, v in self.params}


@dataclass
class SceneItem:
    """A concrete scene of the study (families expanded).

    ``scene`` is the plain-data Scene (None for an imported capture without ground truth),
    ``capture_file`` an imported tal capture (None for rendered scenes), ``info`` the family's
    numbers (e.g. ``targets``), ``params`` the family parameters that vary (for the table).
    """

    id: str
    kind: str                      # builtin | file | family | capture
    scene: Any = None
    capture_file: Optional[str] = None
    family: str = ""
    params: Dict[str, Any] = field(default_factory=dict)
    info: Dict[str, Any] = field(default_factory=dict)


@dataclass
class Study:
    """A validated study (see the module docstring)."""

    name: str
    path: Optional[str]
    scenes: List[SceneItem]
    captures: List[CaptureCondition]
    sensors: List[SensorCondition]
    methods: List[MethodItem]
    metrics: Tuple[str, ...]
    grid: VoxelGrid
    seeds: Tuple[int, ...]
    render_seed: int = 1
    threshold: float = 0.5
    detector: str = "threshold"
    tolerance_m: Optional[float] = None
    resolution_dip: float = 0.2
    mosaic_seed: int = 0
    cell_timeout_s: float = 600.0

    @property
    def n_cells(self) -> int:
        n_r = sum(1 if s.capture_file else len(self.captures) for s in self.scenes)
        return n_r * len(self.sensors) * len(self.seeds) * len(self.methods)

    def metric_options(self) -> dict:
        return dict(threshold=self.threshold, detector=self.detector,
                    tolerance_m=self.tolerance_m)


# ---------------------------------------------------------------------------------------------
#: most scenes one study expands to (family parameter lists x seeds), checked before any is built
MAX_SCENES = 10_000
#: most cells of one study (scenes x captures x sensors x seeds x methods)
MAX_CELLS = 1_000_000
#: most histogram cells of one capture (SPADs x bins, x laser spots for exhaustive): 5e7 is
#: 200 MB of float32 H, held several times over by a render and its reconstructions
MAX_H_CELLS = 50_000_000


def _err(where: str, msg: str) -> StudyError:
    msg = f"{where}: {msg}"
    if len(msg) > MAX_ERROR_CHARS:      # a huge value is never echoed whole
        half = MAX_ERROR_CHARS // 2 - 3
        msg = msg[:half] + " ... " + msg[-half:]
    return StudyError(msg)


def _unknown_keys(d: dict, allowed, where: str):
    if not isinstance(d, dict):
        raise _err(where, f"must be a table (got {_short(d)})")
    for k in d:
        if k not in allowed:
            guess = difflib.get_close_matches(str(k), sorted(allowed), n=1)
            hint = f" (did you mean {guess[0]!r}?)" if guess else ""
            raise _err(where, f"unknown field {k!r}{hint}; allowed: {sorted(allowed)}")


def _as_list(v):
    return list(v) if isinstance(v, (list, tuple)) else [v]


def _short(v, n: int = 60) -> str:
    """``repr(v)`` cut to ``n`` characters (errors never echo a 5000-digit value whole)."""
    try:
        r = repr(v)
    except ValueError:                  # an int beyond Python's repr digit limit
        r = f"<{type(v).__name__} of more than 4300 digits>"
    return r if len(r) <= n else r[:n - 3] + "..."


#: longest error message (one line; the middle of a longer one is cut)
MAX_ERROR_CHARS = 600
#: longest scene, method or study name (they label table rows, plots and file names)
MAX_NAME_CHARS = 200


def _label(v, where) -> str:
    """A non-empty name of at most :data:`MAX_NAME_CHARS` characters."""
    if not isinstance(v, str) or not v.strip():
        raise _err(where, f"{_short(v)} must be a non-empty string")
    if len(v) > MAX_NAME_CHARS:
        raise _err(where, f"{_short(v)} has {len(v)} characters; at most {MAX_NAME_CHARS}")
    return v


def _num(v, where, *, positive=False, nonneg=False, integer=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _err(where, f"{_short(v)} must be a number")
    if isinstance(v, int) and abs(v) >= 2 ** 63:
        raise _err(where, f"{_short(v)} is too large (must be below 2**63)")
    if not math.isfinite(v):
        raise _err(where, f"{v!r} must be finite")
    if integer and int(v) != v:
        raise _err(where, f"{v!r} must be an integer")
    if integer and abs(v) >= 2 ** 63:
        raise _err(where, f"{_short(v)} is too large (must be below 2**63)")
    if positive and not v > 0:
        raise _err(where, f"{v!r} must be > 0")
    if nonneg and not v >= 0:
        raise _err(where, f"{v!r} must be >= 0")
    return int(v) if integer else float(v)


def _choice(v, allowed, where):
    try:
        known = isinstance(v, str) and v in allowed
    except TypeError:                   # an unhashable value (a list or table)
        known = False
    if not known:
        guess = (difflib.get_close_matches(v, [str(a) for a in allowed], n=1)
                 if isinstance(v, str) else [])
        hint = f" (did you mean {guess[0]!r}?)" if guess else ""
        raise _err(where, f"{_short(v)} is not one of {list(allowed)}{hint}")
    return v


def _option(cls, v, where):
    """The canonical name of option ``v`` (refnlos.options: every alias accepted anywhere)."""
    c = cls.lookup(v)
    if c is None:
        _choice(v, cls.values(), where)
    return c


def _is_file(p: Path) -> bool:
    """``p.is_file()``, False for a name the OS refuses (too long, a NUL byte)."""
    try:
        return p.is_file()
    except (OSError, ValueError):
        return False


def _resolve_path(p: str, base: Optional[Path]) -> Path:
    try:
        q = Path(os.path.expanduser(p))
        if not q.is_absolute() and base is not None and not q.exists():
            q = base / q
    except (OSError, ValueError):       # a name the OS refuses: reported as missing
        q = Path(p)
    return q


def _load_scene_source(value, where, base):
    from ..scene import SceneError, load_scene

    src = value
    if str(value).lower().endswith((".toml", ".json")):
        p = _resolve_path(str(value), base)
        if not _is_file(p):
            raise _err(where, f"scene file {_short(str(p), 300)} does not exist")
        src = str(p)
    try:
        return load_scene(src)
    except SceneError as e:
        raise _err(where, str(e)) from None
    except (OSError, ValueError) as e:  # a name the OS refuses (too long, a NUL byte)
        raise _err(where, f"{_short(value)} is neither a built-in scene nor a readable file "
                          f"({type(e).__name__}: {_short(str(e))})") from None


def _scene_items(tables, base) -> List[SceneItem]:
    if not isinstance(tables, list) or not tables:
        raise _err("[[scenes]]", "the study needs at least one [[scenes]] table")
    items: List[SceneItem] = []
    for i, t in enumerate(tables):
        where = f"[[scenes]] #{i + 1}"
        if not isinstance(t, dict):
            raise _err(where, "must be a table")
        fam_name = t.get("family")
        allowed = set(_SCENE_KEYS)
        if fam_name is not None:
            _choice(fam_name, _fam.FAMILIES, f"{where} family")
            allowed |= set(_fam.family_params(fam_name))
        _unknown_keys(t, allowed, where)
        sources = [k for k in ("builtin", "file", "family", "capture") if k in t]
        if len(sources) != 1:
            raise _err(where, f"give exactly one of builtin, file, family, capture (got "
                              f"{sources or 'none'})")
        kind = sources[0]
        name = t.get("name")
        if name is not None:
            _label(name, f"{where} name")
        where = f"[[scenes]] {name or '#' + str(i + 1)}"
        if kind in ("builtin", "file"):
            if not isinstance(t[kind], str):
                raise _err(f"{where} {kind}", f"{t[kind]!r} must be a string")
            if kind == "builtin" and str(t[kind]).lower().endswith((".toml", ".json")):
                raise _err(f"{where} builtin", "names a file; use file = ...")
            sc = _load_scene_source(t[kind], f"{where} {kind}", base)
            items.append(SceneItem(name or sc.name, kind, scene=sc))
        elif kind == "capture":
            p = _resolve_path(str(t["capture"]), base)
            if not _is_file(p):
                raise _err(f"{where} capture",
                           f"capture file {_short(str(p), 300)} does not exist")
            gts = t.get("ground_truth_scene")
            sc = _load_scene_source(gts, f"{where} ground_truth_scene", base) if gts else None
            items.append(SceneItem(name or p.stem, "capture", scene=sc, capture_file=str(p)))
        else:
            params = {k: v for k, v in t.items() if k not in _SCENE_KEYS}
            seeds = [_num(s, f"{where} seeds", integer=True) for s in _as_list(t.get("seeds",
                                                                                    [0]))]
            varying = [k for k, v in params.items() if isinstance(v, list) and
                       not (k in ("region", "length_m", "center") and
                            not any(isinstance(x, list) for x in v))]
            n_combos = math.prod(len(params[k]) for k in varying) * len(seeds)
            if len(items) + n_combos > MAX_SCENES:
                raise _err(where, f"expands to {n_combos} scenes (parameter lists x seeds), "
                                  f"{len(items) + n_combos} in all, more than {MAX_SCENES} per "
                                  "study; use shorter lists or split the study")
            combos = itertools.product(*[params[k] for k in varying]) if varying else [()]
            for combo in combos:
                p = dict(params)
                p.update(dict(zip(varying, combo)))
                for seed in seeds:
                    suffix = "".join(f" {k}={p[k]}" for k in varying)
                    sid = (name or fam_name) + suffix + (f" seed={seed}" if len(seeds) > 1 or
                                                         fam_name == "random_segments" else "")
                    try:
                        sc, info = _fam.build_family(fam_name, sid, **p, seed=seed)
                    except (TypeError, ValueError, OverflowError) as e:
                        raise _err(where, str(e)) from None
                    except Exception as e:   # a user generator's own failure, named
                        raise _err(where, f"family raised {type(e).__name__}: {e}") from None
                    items.append(SceneItem(sid, "family", scene=sc, family=fam_name,
                                           params={**{k: p[k] for k in varying}, "seed": seed},
                                           info=info))
    ids = [s.id for s in items]
    dup = sorted({x for x in ids if ids.count(x) > 1})
    if dup:
        raise _err("[[scenes]] name", f"scene names must be unique; repeated: {dup}")
    return items


def _captures(t) -> List[CaptureCondition]:
    where = "[capture]"
    if not isinstance(t, dict):
        raise _err(where, "must be a table")
    _unknown_keys(t, _CAPTURE_KEYS, where)
    g = lambda k, d: _as_list(t.get(k, d))  # noqa: E731
    spads = [_num(v, f"{where} spads", integer=True, positive=True) for v in g("spads", 32)]
    for v in spads:
        if v < 2:
            raise _err(f"{where} spads", f"{v} must be >= 2 SPADs")
    ap = [_num(v, f"{where} aperture_m", positive=True) for v in g("aperture_m", 1.0)]
    dt = [_num(v, f"{where} delta_t_m", positive=True) for v in g("delta_t_m", 0.006)]
    nb = [_num(v, f"{where} n_bins", integer=True, positive=True) for v in g("n_bins", 500)]
    t0 = [_num(v, f"{where} t_start_m", nonneg=True) for v in g("t_start_m", 0.0)]
    from ..options import CaptureMode, Estimator

    modes = [_option(CaptureMode, v, f"{where} mode") for v in g("mode", "confocal")]
    bounces_raw = t.get("bounces", [[3, 3]])
    if isinstance(bounces_raw, list) and bounces_raw and not isinstance(bounces_raw[0], list):
        bounces_raw = [bounces_raw]
    bounces = []
    for b in _as_list(bounces_raw):
        if not (isinstance(b, list) and len(b) == 2):
            raise _err(f"{where} bounces", f"{b!r} must be [bounce_min, bounce_max]")
        lo, hi = (_num(v, f"{where} bounces", integer=True) for v in b)
        if not 1 <= lo <= hi:
            raise _err(f"{where} bounces", f"{b!r} must satisfy 1 <= bounce_min <= bounce_max")
        bounces.append((lo, hi))
    est = [_option(Estimator, v, f"{where} estimator") for v in g("estimator", "connect")]
    samples = [_num(v, f"{where} samples", integer=True, positive=True)
               for v in g("samples", 20000)]
    wts = [_choice(v, WEIGHTINGS, f"{where} weighting") for v in g("weighting", "refnlos")]
    for s_, n_ in itertools.product(spads, nb):
        for m_ in modes:
            cells = s_ * n_ * (s_ if m_ == "exhaustive" else 1)
            if cells > MAX_H_CELLS:
                spots = f" x {s_} laser spots" if m_ == "exhaustive" else ""
                raise _err(f"{where} n_bins", f"{s_} SPADs x {n_} bins{spots} = {cells:.3g} "
                                              f"histogram cells, more than {MAX_H_CELLS:.0e} per "
                                              "capture; use fewer bins or SPADs")
    out = []
    for (s, a, d, n, ts, m, (lo, hi), e, k, w) in itertools.product(
            spads, ap, dt, nb, t0, modes, bounces, est, samples, wts):
        out.append(CaptureCondition(s, a, d, n, ts, m, lo, hi, e, k, w))
    return out


def _sensors(t) -> List[SensorCondition]:
    from .sensor import DEFAULTS, PHOTON_UNITS

    where = "[sensor]"
    if not isinstance(t, dict):
        raise _err(where, "must be a table")
    _unknown_keys(t, _SENSOR_KEYS, where)
    photons = []
    for v in _as_list(t.get("photons", ["none"])):
        if isinstance(v, str) and v.lower() in ("none", "noise-free", "inf"):
            photons.append(None)
        else:
            photons.append(_num(v, f"{where} photons", positive=True))
    jit = [_num(v, f"{where} jitter_ps", nonneg=True) for v in _as_list(t.get("jitter_ps", 0))]
    dark = [_num(v, f"{where} dark_counts_per_bin", nonneg=True)
            for v in _as_list(t.get("dark_counts_per_bin", 0.0))]
    unit = _choice(t.get("photons_unit", DEFAULTS["photons_unit"]), PHOTON_UNITS,
                   f"{where} photons_unit")
    bg = {k: _num(t.get(k, DEFAULTS[k]), f"{where} {k}", nonneg=True)
          for k in ("dark_count_rate_cps", "ambient_rate_cps", "exposure_s",
                    "laser_rep_rate_hz")}
    return [SensorCondition(p, j, d, unit, **bg) for p, j, d in itertools.product(photons, jit,
                                                                                  dark)]


def _methods(tables, modes) -> List[MethodItem]:
    if not isinstance(tables, list) or not tables:
        raise _err("[[methods]]", "the study needs at least one [[methods]] table")
    out = []
    for i, t in enumerate(tables):
        where = f"[[methods]] #{i + 1}"
        if not isinstance(t, dict) or "method" not in t:
            raise _err(where, f"needs method = one of {list(BUILTIN_METHODS)} or "
                              "'package.module:function'")
        target = t["method"]
        if not isinstance(target, str):
            raise _err(f"{where} method", f"{_short(target)} must be a string: one of "
                                          f"{list(BUILTIN_METHODS)} or 'package.module:function'")
        label = _label(t.get("name", target), f"{where} name")
        where = f"[[methods]] {label}"
        try:
            fn = resolve_method(target)
        except MethodError as e:
            raise _err(where, str(e)) from None
        kw = {k: v for k, v in t.items() if k not in ("name", "method")}
        if target in ("backprojection", "sign_flipped"):
            kw = _check_bp_params(kw, where)
        params = tuple(sorted(kw.items()))
        if target in METHOD_MODES:
            bad = sorted(set(modes) - set(METHOD_MODES[target]))
            if bad:
                raise _err(f"{where} method", f"{target!r} needs a capture mode in "
                           f"{METHOD_MODES[target]}, but [capture] mode includes {bad}")
        if target in METHOD_MODES and target not in ("backprojection", "sign_flipped"):
            import inspect

            target_fn = (fn if target in CONTROLS else
                         getattr(__import__("refnlos.imaging", fromlist=["x"]),
                                 f"reconstruct_{target}"))
            allowed = set(inspect.signature(target_fn).parameters) - {
                "capture", "grid", "ground_truth"}
            _unknown_keys(dict(params), allowed, where)
        _ = fn
        out.append(MethodItem(str(label), target, params))
    labels = [m.label for m in out]
    dup = sorted({x for x in labels if labels.count(x) > 1})
    if dup:
        raise _err("[[methods]] name", f"method names must be unique; repeated: {dup}")
    return out


def _check_bp_params(params, where):
    import inspect

    from ..imaging import reconstruct

    allowed = set(inspect.signature(reconstruct).parameters) - {"capture", "resolution",
                                                                "extent"}
    _unknown_keys(params, allowed, where)
    from ..options import Camera, Filter

    params = dict(params)
    if "camera" in params:
        params["camera"] = _option(Camera, params["camera"], f"{where} camera")
    if "filter" in params:
        params["filter"] = _option(Filter, params["filter"], f"{where} filter")
    return params


def _grid(t) -> VoxelGrid:
    where = "[grid]"
    if not isinstance(t, dict):
        raise _err(where, "the study needs a [grid] table with resolution and extent")
    _unknown_keys(t, _GRID_KEYS, where)
    res = t.get("resolution", [64, 64])
    ext = t.get("extent", [0.1, 1.15, -0.6, 0.6])
    if not (isinstance(res, list) and len(res) == 2):
        raise _err(f"{where} resolution", f"{res!r} must be [nx, ny]")
    nx, ny = (_num(v, f"{where} resolution", integer=True) for v in res)
    if nx < 2 or ny < 2:
        raise _err(f"{where} resolution", f"{res!r}: need at least 2 x 2 voxels")
    if nx * ny > 4_000_000:
        raise _err(f"{where} resolution", f"{res!r}: {nx * ny} voxels is more than 4e6 per "
                                          "image; use a coarser grid")
    if not (isinstance(ext, list) and len(ext) == 4):
        raise _err(f"{where} extent", f"{ext!r} must be [x0, x1, y0, y1] in metres")
    x0, x1, y0, y1 = (_num(v, f"{where} extent") for v in ext)
    if not (x1 > x0 and y1 > y0):
        raise _err(f"{where} extent", f"{ext!r} must have x1 > x0 and y1 > y0")
    return VoxelGrid((nx, ny), (x0, x1, y0, y1))


def _metric_name(v):
    from .metrics import is_metric

    if not (isinstance(v, str) and is_metric(v)):
        _choice(v, ALL_METRICS, "[metrics] names")     # raises with a did-you-mean
    return v


def parse_study(data: dict, path: Optional[str] = None) -> Study:
    """Validate a parsed study (the dict of a TOML file); ``path`` resolves relative files."""
    base = Path(path).parent if path else None
    if not isinstance(data, dict):
        raise StudyError("study: must be a TOML table")
    _unknown_keys(data, _TABLES, "study file")
    st = data.get("study", {})
    _unknown_keys(st, _STUDY_KEYS, "[study]")
    seeds = tuple(_num(v, "[study] seeds", integer=True, nonneg=True)
                  for v in _as_list(st.get("seeds", [0])))
    if not seeds or len(set(seeds)) != len(seeds):
        raise _err("[study] seeds", f"{list(seeds)!r} must be distinct integers (>= 1 seed)")
    render_seed = _num(st.get("render_seed", 1), "[study] render_seed", integer=True,
                       nonneg=True)
    cell_timeout_s = _num(st.get("cell_timeout_s", 600.0), "[study] cell_timeout_s",
                          positive=True)
    grid = _grid(data.get("grid"))
    captures = _captures(data.get("capture", {}))
    sensors = _sensors(data.get("sensor", {}))
    methods = _methods(data.get("methods"), sorted({c.mode for c in captures}))
    scenes = _scene_items(data.get("scenes"), base)
    mt = data.get("metrics", {})
    _unknown_keys(mt, _METRIC_KEYS, "[metrics]")
    names = tuple(_metric_name(v) for v in _as_list(mt.get("names", list(ALL_METRICS))))
    threshold = _num(mt.get("threshold", 0.5), "[metrics] threshold", positive=True)
    if threshold > 1:
        raise _err("[metrics] threshold", f"{threshold} must be in (0, 1] (fraction of max)")
    detector = _choice(mt.get("detector", "threshold"), DETECTORS, "[metrics] detector")
    tol = mt.get("tolerance_m")
    tol = None if tol is None else _num(tol, "[metrics] tolerance_m", positive=True)
    dip = _num(mt.get("resolution_dip", 0.2), "[metrics] resolution_dip", positive=True)
    rp = data.get("report", {})
    _unknown_keys(rp, _REPORT_KEYS, "[report]")
    mosaic_seed = _num(rp.get("mosaic_seed", seeds[0]), "[report] mosaic_seed", integer=True)
    if mosaic_seed not in seeds:
        raise _err("[report] mosaic_seed", f"{mosaic_seed} is not one of the seeds {seeds}")
    n_r = sum(1 if sc.capture_file else len(captures) for sc in scenes)
    n_cells = n_r * len(sensors) * len(seeds) * len(methods)
    if n_cells > MAX_CELLS:
        raise _err("study", f"{n_cells} cells (scenes x captures x sensors x seeds x methods) is "
                            f"more than {MAX_CELLS} per study; shorten the lists or split the "
                            "study")
    study_name = _label(st.get("name", Path(path).stem if path else "study"), "[study] name")
    return Study(name=study_name, path=path,
                 scenes=scenes, captures=captures, sensors=sensors, methods=methods,
                 metrics=names, grid=grid, seeds=seeds, render_seed=render_seed,
                 threshold=threshold, detector=detector, tolerance_m=tol,
                 resolution_dip=dip, mosaic_seed=mosaic_seed, cell_timeout_s=cell_timeout_s)


def load_study(path) -> Study:
    """Read and validate a study TOML file (module docstring). Raises :class:`StudyError`."""
    p = Path(path)
    if not p.is_file():
        raise StudyError(f"{p}: study file does not exist")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise StudyError(f"{p}: not valid TOML ({e})") from None
    except UnicodeDecodeError as e:
        raise StudyError(f"{p}: not UTF-8 text (byte {e.start}); save the study as UTF-8") \
            from None
    except OSError as e:
        raise StudyError(f"{p}: cannot be read ({e.strerror})") from None
    try:
        return parse_study(data, str(p))
    except StudyError as e:
        raise StudyError(f"{p}: {e}") from None


# ---------------------------------------------------------------------------------------------
def scene_for(item: SceneItem, cond: CaptureCondition):
    """The scene of ``item`` with the capture condition applied: ``cond.spads`` SPADs over an
    aperture of ``cond.aperture_m`` centred on the scene's SPAD array (same direction), and the
    capture settings (mode, Δt, bins, bounce window, estimator, samples)."""
    import numpy as np

    from ..scene.model import SpadArray

    sc = item.scene
    a, b = np.asarray(sc.spads.start, float), np.asarray(sc.spads.end, float)
    if sc.spads.points is not None:
        pts = np.asarray(sc.spads.points, float)
        a, b = pts[0], pts[-1]
    c, u = (a + b) / 2, (b - a) / max(np.linalg.norm(b - a), 1e-12)
    half = cond.aperture_m / 2
    spads = SpadArray(count=cond.spads, start=tuple(map(float, c - half * u)),
                      end=tuple(map(float, c + half * u)))
    sc = sc.replace(spads=spads)
    return sc.with_capture(mode=cond.mode, delta_t_m=cond.delta_t_m, n_bins=cond.n_bins,
                           t_start_m=cond.t_start_m, bounce_min=cond.bounce_min,
                           bounce_max=cond.bounce_max, estimator=cond.estimator,
                           samples=cond.samples, laser_points=None,
                           capture_radius_m=min(sc.capture.capture_radius_m,
                                                0.5 * cond.aperture_m / cond.spads))


def digest(obj) -> str:
    """A short stable content hash (sha256 of the canonical JSON) of ``obj``."""
    txt = json.dumps(obj, sort_keys=True, default=str, separators=(",", ":"))
    return hashlib.sha256(txt.encode()).hexdigest()[:24]


def condition_dict(cond) -> dict:
    return asdict(cond)
