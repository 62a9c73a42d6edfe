"""Import of Looking Around Flatland's JSON scene configurations (REFERENCE §10).

Flatland saves a configuration as JSON (with a UTF-8 BOM)::

    {"scene": {"name": "Line modified", "hidden_mat": "RoughMirror", "hidden_roughness": 0.2,
               "wall_mat": "Diffuse", "feature_size": "40.0000 cm"},
     "light_source": {"spread": "Laser", "origin": [0, -0.6], "look_at": [1.1988720173535785, 0]},
     "capture": {"method": "Non-confocal", "num_spads": 64, "spad_boundaries": [-0.5, 0.5],
                 "delta_t": 0.003, "max_time": 9.999, "bounces_saved": [3, 11],
                 "sample_count": "10000000 light paths"},
     "reconstruction": {"resolution": "910x512", "camera_model": {"type": "Confocal"},
                        "instant": 0, "time": "0 m",
                        "filter": {"type": "Phasor-based", "wl": "3 cm", "sigma": "3 cm"}},
     "superimpose_geometry": false}

Mapping to the scene model (following Flatland's ``SceneData`` and ``SceneGenerator``):

- ``scene.name``: a built-in name (``Line``, ``Circle``, ``Box``, ``Three segments``,
  ``Infinity mirror``, ``Rotated segment``, ``Two boxes``, ``Bunny``); ``Custom`` (the segment
  (x1, y1)–(x2, y2), closed into a box of ``box-width`` when > 1e-5 m); or ``"<built-in>
  modified"`` (one of the first six but Circle, re-faceted). Custom and modified scenes use
  ``hidden_mat`` (albedo 0.5 for Diffuse, as Flatland), ``hidden_roughness`` (RoughMirror,
  RoughDielectric), ``hidden_ior`` (Dielectric, RoughDielectric; default 1.3 as Flatland's
  shader), ``wall_mat`` (Diffuse ρ = 0.5 or RoughMirror with ``wall_roughness``) and
  ``feature_size`` (facets: :mod:`refnlos.scene.facets`; Flatland computes n from the scene
  length 0.4 m or 0.5 m for modified scenes and applies it to every segment).
- ``light_source``: ``spread`` (``Laser``, or ``Point``, ``Cone``, ``Beam``, ``Area`` for a
  Non-confocal capture: :class:`~refnlos.scene.model.LaserDevice`, with Flatland's cone angle
  0.3π and source width 0.4 m); ``origin`` → light device, ``look_at`` → its target.
  ``capture.origin`` (when present) → sensor device, else the laser origin.
- ``capture``: ``Non-confocal`` → mode ``single``, ``Confocal`` → ``confocal``; ``num_spads``
  SPADs at the cell centres of ``spad_boundaries`` (y on the wall x = 1.2);
  n_bins = max_time / delta_t (9.999 / 0.003 = 3333); ``bounces_saved`` → [bounce_min,
  bounce_max] (inclusive); ``sample_count`` → samples. Estimator ``auto`` (refnlos's default: the bounce-3 quadrature and
  unbiased ``connect`` for the other orders; Flatland names none), with Flatland's capture radius
  3.5 mm, at most half the SPAD spacing, filled in for ``vicinity``.
- ``reconstruction``: resolution ``"WxH"``, camera ``Confocal``/``Time-gated``/``Steady-state``,
  gate time = ``instant`` × delta_t (or ``time``), filter ``None``/``Laplacian``/``Laplacian of
  Gaussian`` (``LoG``)/``Phasor-based`` (``Phasor Fields``) with ``wl`` and ``sigma``.
  ``camera_model.add_mode`` and ``superimpose_geometry`` are display settings: checked, unused.

Strict: unknown keys (with a did-you-mean), missing keys, wrong types and bad unit strings all
raise :class:`SceneError` naming the field.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any, Tuple, Union

from .errors import decode_scene_text, MISSING, SceneError, did_you_mean
from .facets import (FLATLAND_GEOMETRY_LENGTH_M, FLATLAND_MODIFIABLE_SEGMENTS, facet_count,
                     flatland_custom_objects, flatland_modified_objects)
from ..materials import registry as _materials
from .model import (CaptureSettings, Diffuse, LaserDevice, Material, ReconstructionSettings,
                    RelayWall, Scene, SensorDevice, SpadArray)
from .toml_io import _float, _Table, _type_name
from .units import parse_length, parse_light_paths, parse_resolution
from .validate import MAX_BINS, MAX_SPADS, validate_scene

__all__ = ["load_flatland_json", "loads_flatland_json", "flatland_scene_from_dict",
           "FLATLAND_CAPTURE_RADIUS_M", "FLATLAND_WALL_X_M"]

FLATLAND_CAPTURE_RADIUS_M = 0.0035
FLATLAND_WALL_X_M = 1.2
FLATLAND_HIDDEN_ALBEDO = 0.5
FLATLAND_DEFAULT_IOR = 1.3

_TOP = ("scene", "light_source", "capture", "reconstruction", "superimpose_geometry")
_SCENE = ("name", "x1", "y1", "x2", "y2", "box-width", "hidden_mat", "hidden_roughness",
          "hidden_ior", "wall_mat", "wall_roughness", "feature_size")
_LIGHT = ("spread", "origin", "look_at")
_CAPTURE = ("method", "origin", "num_spads", "spad_boundaries", "delta_t", "max_time",
            "bounces_saved", "sample_count")
_RECON = ("resolution", "camera_model", "instant", "time", "filter")
_CAMERA_KEYS = ("type", "add_mode")
_FILTER_KEYS = ("type", "wl", "sigma")

# Flatland's own spellings (this loader reads Flatland's format and accepts exactly what Flatland
# writes); each maps to the refnlos.options name of the same meaning (tests/test_options.py).
#: (The material names are the registered types' ``flatland_name``: _flatland_types.)
_SPREADS = ("Point", "Cone", "Beam", "Laser", "Area")
#: Flatland's spread names → refnlos's (:class:`~refnlos.options.LightSpread`)
_SPREAD_OF = {"Point": "point", "Cone": "cone", "Beam": "beam", "Laser": "laser", "Area": "area"}
#: Flatland's cone width (``computeSpread``: 0.3π) and the spatial width of its Beam and Area
#: sources (0.4 scene units = metres), REFERENCE §10
FLATLAND_CONE_RAD = 0.3 * math.pi
FLATLAND_SOURCE_WIDTH_M = 0.4
_METHODS = {"Non-confocal": "single", "Confocal": "confocal"}
_CAMERAS = {"Confocal": "confocal", "Time-gated": "time-gated", "Steady-state": "steady-state",
            "Transient": "time-gated", "Conventional": "steady-state"}
_FILTERS = {"None": "none", "Laplacian": "laplacian", "Laplacian of Gaussian": "log",
            "LoG": "log", "Phasor-based": "phasor", "Phasor Fields": "phasor"}
_ADD_MODES = ("Absolute space", "Complex space")
_FLATLAND_NAMES = ("Line", "Circle", "Box", "Three segments", "Infinity mirror",
                   "Rotated segment", "Two boxes", "Bunny")


def _choice(t: _Table, key: str, allowed, default=MISSING) -> str:
    """A case-insensitive choice among ``allowed`` (returns the canonical spelling)."""
    v = t.raw(key, MISSING)
    if v is MISSING:
        if default is MISSING:
            raise SceneError("is required (one of " + ", ".join(repr(a) for a in allowed) + ")",
                             field=t.p(key))
        return default
    if isinstance(v, str):
        for a in allowed:
            if v == a or v.strip().lower() == a.lower():
                return a
    guess = did_you_mean(v, list(allowed)) if isinstance(v, str) else None
    raise SceneError("is not a known value", field=t.p(key), value=v, allowed=list(allowed),
                     fix=f"did you mean '{guess}'?" if guess else None)


def _positive(t: _Table, key: str, what: str, example: str, default=MISSING) -> float:
    v = t.number(key, default, what=what)
    if not v > 0:
        raise SceneError(f"must be {what} (e.g. {example})", field=t.p(key), value=t.raw(key))
    return v


def _length(t: _Table, key: str, positive: bool, example: str, default=MISSING) -> float:
    v = t.raw(key, MISSING)
    if v is MISSING:
        if default is MISSING:
            raise SceneError(f"is required (a length string like {example})", field=t.p(key))
        return default
    m = parse_length(v, field=t.p(key))
    if positive and not m > 0:
        raise SceneError(f"must be a positive length (e.g. {example})", field=t.p(key), value=v)
    if not positive and m < 0:
        raise SceneError(f"must not be negative (e.g. {example})", field=t.p(key), value=v)
    return m


def _pair(t: _Table, key: str, ints: bool, what: str) -> Tuple[Any, Any]:
    v = t.raw(key, MISSING)
    if v is MISSING:
        raise SceneError(f"is required ({what})", field=t.p(key))
    ok = isinstance(v, list) and len(v) == 2 and all(
        not isinstance(x, bool) and (isinstance(x, int) if ints else isinstance(x, (int, float)))
        for x in v)
    if ok and not ints:
        ok = all(math.isfinite(_float(x)) for x in v)
    if not ok:
        raise SceneError(f"must be {what}", field=t.p(key), value=v)
    return (v[0], v[1]) if ints else (_float(v[0]), _float(v[1]))


def _flatland_types(wall: bool = False) -> dict:
    """Flatland material name → refnlos material type (the registered types with a Flatland
    name; on the wall only those the estimators support)."""
    return {t.flatland_name: t for t in _materials.types()
            if t.flatland_name and (t.wall_ok or not wall)}


def _with(param: str) -> str:
    return " or ".join(n for n, t in _flatland_types().items()
                       if param in {p.name for p in t.params})


def _hidden_material(st: _Table) -> Material:
    types = _flatland_types()
    kind = _choice(st, "hidden_mat", tuple(types))
    mt = types[kind]
    names = {p.name for p in mt.params}
    rough, glass = "roughness" in names, "ior" in names
    if st.has("hidden_roughness") and not rough:
        raise SceneError(f"is only used with {_with('roughness')} (hidden_mat is "
                         f"{kind!r})", field="scene.hidden_roughness",
                         value=st.raw("hidden_roughness"))
    if st.has("hidden_ior") and not glass:
        raise SceneError(f"is only used with {_with('ior')} (hidden_mat is "
                         f"{kind!r})", field="scene.hidden_ior", value=st.raw("hidden_ior"))
    kw = {}
    if rough:
        kw["roughness"] = _positive(st, "hidden_roughness", "a positive roughness", "0.2")
    if glass:
        kw["ior"] = _positive(st, "hidden_ior", "a positive index of refraction", "1.5",
                              FLATLAND_DEFAULT_IOR)
    if "albedo" in names:
        kw["albedo"] = FLATLAND_HIDDEN_ALBEDO
    return mt.cls(**kw)


def _wall_material(st: _Table) -> Material:
    types = _flatland_types(wall=True)
    kind = _choice(st, "wall_mat", tuple(types))
    mt = types[kind]
    if "roughness" not in {p.name for p in mt.params}:
        if st.has("wall_roughness"):
            raise SceneError(f"is only used with wall_mat = {_with_wall('roughness')}",
                             field="scene.wall_roughness", value=st.raw("wall_roughness"))
        return mt.cls(**({"albedo": 0.5} if mt.albedo_param == "albedo" else {}))
    return mt.cls(roughness=_positive(st, "wall_roughness", "a positive roughness", "0.5"))


def _with_wall(param: str) -> str:
    return " or ".join(f'"{n}"' for n, t in _flatland_types(wall=True).items()
                       if param in {p.name for p in t.params})


def _hidden_scene(st: _Table):
    """(objects, wall material, kind) for the ``scene`` block."""
    from .builtin import builtin_scene

    name = st.string("name")
    words = name.split(" ")
    if words[0] == "Custom":
        kind = "custom"
    elif len(words) > 1 and words[-1] == "modified":
        kind = "modified"
    else:
        kind = "builtin"
    custom_keys = ("x1", "y1", "x2", "y2", "box-width")
    mod_keys = ("hidden_mat", "hidden_roughness", "hidden_ior", "wall_mat", "wall_roughness",
                "feature_size")
    if kind == "builtin":
        canonical = next((n for n in _FLATLAND_NAMES if n.lower() == name.strip().lower()), None)
        if canonical is None:
            guess = did_you_mean(name, list(_FLATLAND_NAMES) + ["Custom"])
            raise SceneError("is not a Flatland scene (a built-in name, 'Custom' or "
                             "'<built-in> modified')", field="scene.name", value=name,
                             allowed=list(_FLATLAND_NAMES) + ["Custom"],
                             fix=f"did you mean '{guess}'?" if guess else None)
        extra = [k for k in custom_keys + mod_keys if st.has(k)]
        if extra:
            raise SceneError(f"is only used by 'Custom' and '<built-in> modified' scenes, not by "
                             f"the built-in {canonical!r}", field=f"scene.{extra[0]}",
                             value=st.raw(extra[0]))
        return builtin_scene(canonical).objects, Diffuse(albedo=0.5), canonical
    for k in ("hidden_mat", "wall_mat", "feature_size"):
        if not st.has(k):
            raise SceneError(f"is required for a {'Custom' if kind == 'custom' else 'modified'} "
                             "scene", field=f"scene.{k}")
    material = _hidden_material(st)
    wall_mat = _wall_material(st)
    fs = _length(st, "feature_size", True, '"1.5385 cm"')
    if kind == "modified":
        base0 = " ".join(words[:-1])
        base = next((n for n in FLATLAND_MODIFIABLE_SEGMENTS if n.lower() == base0.lower()), None)
        if base is None:
            guess = did_you_mean(base0, list(FLATLAND_MODIFIABLE_SEGMENTS))
            raise SceneError(f"{base0!r} cannot be modified in Flatland", field="scene.name",
                             value=name,
                             allowed=[n + " modified" for n in FLATLAND_MODIFIABLE_SEGMENTS],
                             fix=f"did you mean '{guess} modified'?" if guess else None)
        bad = [k for k in custom_keys if st.has(k)]
        if bad:
            raise SceneError("is only used by 'Custom' scenes", field=f"scene.{bad[0]}",
                             value=st.raw(bad[0]))
        n = facet_count(FLATLAND_GEOMETRY_LENGTH_M[base], fs, label_decimals=4,
                        field="scene.feature_size")
        if n == 1:
            objs = tuple(dataclasses.replace(o, material=material)
                         for o in builtin_scene(base).objects)
        else:
            objs = flatland_modified_objects(base, n, material)
        return objs, wall_mat, f"{base} modified"
    if name != "Custom":
        raise SceneError("a custom scene must be named exactly 'Custom'", field="scene.name",
                         value=name)
    x1 = st.number("x1", what="a number (metres)")
    y1 = st.number("y1", what="a number (metres)")
    x2 = st.number("x2", what="a number (metres)")
    y2 = st.number("y2", what="a number (metres)")
    bw = st.number("box-width", 0.0, what="a number (metres)")
    if bw < 0:
        raise SceneError("must not be negative (0 for a plain segment)", field="scene.box-width",
                         value=st.raw("box-width"))
    length = math.hypot(x2 - x1, y2 - y1)
    if not length > 0:
        raise SceneError("equals (x1, y1): the custom segment needs a positive length",
                         field="scene.x2", value=[x2, y2])
    n = facet_count(length, fs, label_decimals=4, field="scene.feature_size")
    return flatland_custom_objects((x1, y1), (x2, y2), bw, n, material), wall_mat, "Custom"


def flatland_scene_from_dict(data: Any, *, source: str = "<dict>") -> Scene:
    """Build and validate a :class:`Scene` from a parsed Flatland JSON configuration."""
    try:
        return _scene(data, source)
    except SceneError as e:
        raise e.with_file(source)
    except RecursionError:
        raise SceneError("the configuration is nested too deeply", file=source) from None


def _scene(data: Any, source: str) -> Scene:
    top = _Table(data, "", _TOP)
    for k in ("scene", "light_source", "capture", "reconstruction"):
        if not top.has(k):
            raise SceneError("is required", field=k)
    if top.has("superimpose_geometry"):
        top.boolean("superimpose_geometry")  # display only

    st = top.table("scene", _SCENE)
    objects, wall_material, _ = _hidden_scene(st)

    lt = top.table("light_source", _LIGHT)
    spread = _choice(lt, "spread", _SPREADS)
    origin = lt.point("origin")
    look_at = lt.point("look_at")
    if origin == look_at:
        raise SceneError("equals light_source.origin: the light source needs a direction",
                         field="light_source.look_at", value=list(look_at))

    ct = top.table("capture", _CAPTURE)
    mode = _METHODS[_choice(ct, "method", list(_METHODS))]
    if spread != "Laser" and mode != "single":
        raise SceneError(f"is {spread!r}, but a Confocal capture scans a laser spot over the "
                         "wall; refnlos captures the other spreads Non-confocal only",
                         field="light_source.spread", value=spread,
                         fix='use "spread": "Laser", or capture "method": "Non-confocal"')
    sensor_origin = ct.point("origin") if ct.has("origin") else origin
    n_spads = ct.integer("num_spads", what="a number of SPADs")
    if not 1 <= n_spads <= MAX_SPADS:
        raise SceneError(f"must be a SPAD count in [1, {MAX_SPADS}] (e.g. 64)",
                         field="capture.num_spads", value=n_spads)
    lo, hi = _pair(ct, "spad_boundaries", False, "[y_min, y_max], 2 numbers in [-1, 1] (metres "
                                                "along the wall x = 1.2)")
    if not (-1.0 <= lo < hi <= 1.0):
        raise SceneError("must be [y_min, y_max] with -1 <= y_min < y_max <= 1 (the relay wall)",
                         field="capture.spad_boundaries", value=[lo, hi])
    dt = _positive(ct, "delta_t", "a positive bin width in metres", "0.003")
    t_max = _positive(ct, "max_time", "a positive time in metres", "9.999")
    x = t_max / dt
    if not (math.isfinite(x) and 1.0 - 1e-9 <= x <= MAX_BINS + 1):
        raise SceneError(f"must give between 1 and {MAX_BINS} bins of delta_t = {dt} m",
                         field="capture.max_time", value=t_max)
    n_bins = int(round(x)) if abs(x - round(x)) <= 1e-6 * max(1.0, x) else int(math.floor(x))
    bmin, bmax = _pair(ct, "bounces_saved", True, "[min, max], two integers (e.g. [3, 11])")
    if bmin < 1:
        raise SceneError("must start at bounce 1 or later (e.g. [3, 11])",
                         field="capture.bounces_saved", value=[bmin, bmax])
    if bmin > bmax:
        raise SceneError("must be [min, max] with min <= max (e.g. [3, 11])",
                         field="capture.bounces_saved", value=[bmin, bmax])
    if not ct.has("sample_count"):
        raise SceneError('is required (e.g. "1000000 light paths")', field="capture.sample_count")
    samples = parse_light_paths(ct.raw("sample_count"), field="capture.sample_count")
    if samples < 1:
        raise SceneError("must be at least 1 light path", field="capture.sample_count",
                         value=ct.raw("sample_count"))
    spacing = (hi - lo) / n_spads if n_spads > 1 else math.inf
    radius = min(FLATLAND_CAPTURE_RADIUS_M, 0.5 * spacing)

    rt = top.table("reconstruction", _RECON)
    if not rt.has("resolution"):
        raise SceneError('is required (e.g. "910x512")', field="reconstruction.resolution")
    res = parse_resolution(rt.raw("resolution"), field="reconstruction.resolution")
    if not (1 <= res[0] <= 1 << 16 and 1 <= res[1] <= 1 << 16):
        raise SceneError("must be at least 1x1 pixels", field="reconstruction.resolution",
                         value=rt.raw("resolution"))
    if not rt.has("camera_model"):
        raise SceneError('is required (e.g. {"type": "Confocal"})',
                         field="reconstruction.camera_model")
    cam_t = rt.table("camera_model", _CAMERA_KEYS)
    camera = _CAMERAS[_choice(cam_t, "type", list(_CAMERAS))]
    if cam_t.has("add_mode"):
        _choice(cam_t, "add_mode", _ADD_MODES)  # display setting of the steady-state camera
    gate = 0.0
    if rt.has("instant"):
        instant = rt.integer("instant", what="a time-bin index")
        if not 0 <= instant < n_bins:
            raise SceneError(f"must be a time-bin index in [0, {n_bins - 1}]",
                             field="reconstruction.instant", value=instant)
        gate = instant * dt
        if rt.has("time"):
            t_lbl = _length(rt, "time", False, '"0 m"')
            if abs(t_lbl - gate) > 1e-6 * max(1.0, gate) + 1e-9:
                raise SceneError(f"disagrees with instant × delta_t = {gate:.6g} m",
                                 field="reconstruction.time", value=rt.raw("time"))
    elif rt.has("time"):
        gate = _length(rt, "time", False, '"0 m"')
    if not rt.has("filter"):
        raise SceneError('is required (e.g. {"type": "Phasor-based", "wl": "3 cm", '
                         '"sigma": "3 cm"})', field="reconstruction.filter")
    ft = rt.table("filter", _FILTER_KEYS)
    filt = _FILTERS[_choice(ft, "type", list(_FILTERS))]
    dr = ReconstructionSettings()
    need = MISSING if filt == "phasor" else None
    wl = _length(ft, "wl", True, '"3 cm"', need)
    sigma = _length(ft, "sigma", True, '"3 cm"', need)

    scene = Scene(
        name=st.string("name"),
        objects=tuple(objects),
        wall=RelayWall(p0=(FLATLAND_WALL_X_M, -1.0), p1=(FLATLAND_WALL_X_M, 1.0),
                       material=wall_material),
        spads=SpadArray(count=n_spads, start=(FLATLAND_WALL_X_M, lo),
                        end=(FLATLAND_WALL_X_M, hi)),
        laser=LaserDevice(origin=origin, target=look_at, spread=_SPREAD_OF[spread],
                          spread_rad=FLATLAND_CONE_RAD, width_m=FLATLAND_SOURCE_WIDTH_M),
        sensor=SensorDevice(origin=sensor_origin),
        capture=CaptureSettings(mode=mode, delta_t_m=dt, t_start_m=0.0, n_bins=n_bins,
                                bounce_min=bmin, bounce_max=bmax, first_and_last=True,
                                estimator="auto", capture_radius_m=radius, samples=samples,
                                seed=0),
        reconstruction=ReconstructionSettings(
            camera=camera, filter=filt, resolution=res, extent=dr.extent, gate_time_m=gate,
            wavelength_m=dr.wavelength_m if wl is None else wl,
            sigma_m=dr.sigma_m if sigma is None else sigma),
        description=f"Imported from the Flatland configuration {source}",
    )
    return validate_scene(scene, check_objects=True)


def loads_flatland_json(text: Union[str, bytes], source: str = "<string>") -> Scene:
    """Parse a Flatland JSON configuration (a leading UTF-8 BOM is allowed).

    Raises
    ------
    SceneError : for any malformed input.
    """
    text = decode_scene_text(text, source, "configuration text")

    def _no_constants(name):
        raise SceneError(f"JSON syntax error: {name} is not a number", file=source)

    try:
        data = json.loads(text, parse_constant=_no_constants)
    except json.JSONDecodeError as e:
        raise SceneError(f"JSON syntax error: {e.msg} (column {e.colno})", file=source,
                         line=e.lineno) from None
    except RecursionError:
        raise SceneError("JSON syntax error: nested too deeply", file=source) from None
    except (ValueError, TypeError, OverflowError) as e:
        raise SceneError(f"JSON syntax error: {e}", file=source) from None
    if not isinstance(data, dict):
        raise SceneError(f"a Flatland configuration must be a JSON object (got "
                         f"{_type_name(data)})", file=source)
    return flatland_scene_from_dict(data, source=source)


def load_flatland_json(path: Union[str, Path]) -> Scene:
    """Read a Flatland JSON configuration file (``encoding="utf-8-sig"``)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise SceneError(f"cannot read the configuration ({e.strerror or e})",
                         file=str(p)) from None
    return loads_flatland_json(raw, source=str(p))
