"""The refnlos TOML scene format: read, validate, write.

A scene file is plain TOML written to be pleasant by hand (see ``docs/scene_format.md`` for the
complete reference and an example)::

    name = "Line"

    [capture]
    delta_t_m = 0.003        # or "3 mm", or "10.007 ps"
    n_bins = 3333            # or t_max_m = 9.999

    [[objects]]
    type = "segment"
    p0 = [0.0, 0.2]
    p1 = [0.0, -0.2]
    material = { type = "diffuse", albedo = 0.5 }

Every omitted field takes the Flatland default of REFERENCE §4 (the defaults of
:mod:`refnlos.scene.model`). Loading validates everything and raises :class:`SceneError` naming
the field for any malformed input; ``dumps_toml`` writes every field, so TOML → model → TOML →
model is lossless (dataclass equality).
"""
from __future__ import annotations

import csv
import io
import math
import os
import re
import tempfile
import tomllib
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

from ..options import (Camera, CaptureMode, Choice, Estimator, Filter, LensShape, LightSpread,
                       MaterialKind)
from .errors import decode_scene_text, MISSING, SceneError, did_you_mean, join_path
from ..materials import registry as _materials
from .model import (MATERIAL_TYPES, AreaEmitter, BeamEmitter, Box, CaptureSettings, Circle,
                    ConeEmitter, Dielectric, Diffuse, LaserDevice, LaserEmitter, Lens, Material,
                    PointEmitter, Polygon, Polyline, Prism, ReconstructionSettings,
                    RelayWall, Scene, SceneBounds, Segment,
                    SensorDevice, Shape, SpadArray, shape_kind)
from .units import parse_length, parse_opl
from .validate import (MAX_BINS, MAX_POINTS, spad_spacing_m, validate_emitter,
                       validate_material, validate_scene, validate_shape)

__all__ = ["FORMAT_VERSION", "loads_toml", "load_toml", "dumps_toml", "save_toml",
           "scene_from_dict"]

FORMAT_VERSION = 1
PathLike = Union[str, "os.PathLike[str]"]

_TYPE_NAMES = {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
               list: "an array", dict: "a table", type(None): "null"}


def _float(v) -> float:
    """float(v), with ints too large for a float mapped to inf (rejected as non-finite)."""
    try:
        return float(v)
    except OverflowError:
        return math.inf


def _type_name(v: Any) -> str:
    for t, name in _TYPE_NAMES.items():
        if type(v) is t:
            return name
    return "a date/time" if hasattr(v, "isoformat") else type(v).__name__


def _norm(word: str) -> str:
    return re.sub(r"[\s_\-]+", "_", word.strip().lower())


#: Material types come from the material registry (refnlos.materials): type name → dataclass.
_MATERIAL_CLASSES = MATERIAL_TYPES
_SHAPE_TYPES = ("segment", "segments", "segments_csv", "polyline", "polygon", "box", "circle",
                "lens", "prism")
_EMITTER_TYPES = ("point", "cone", "beam", "laser", "area")


# --------------------------------------------------------------------------------------------
# A checked view of one TOML table
# --------------------------------------------------------------------------------------------


class _Table:
    """Typed access to one TOML table; remembers which keys were read so that unknown keys
    can be reported (with a did-you-mean)."""

    def __init__(self, data: Any, path: str, allowed: Sequence[str]):
        if not isinstance(data, dict):
            raise SceneError(f"must be a table (got {_type_name(data)})", field=path or None,
                             value=data)
        self.data = data
        self.path = path
        self.allowed = tuple(allowed)
        unknown = [k for k in data if k not in self.allowed]
        if unknown:
            raise SceneError.unknown_key(unknown[0], self.allowed, prefix=path)

    def p(self, key) -> str:
        return join_path(self.path, key)

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default=MISSING):
        return self.data.get(key, default)

    def _missing(self, key: str, what: str):
        return SceneError(f"is required ({what})", field=self.p(key))

    def number(self, key: str, default=MISSING, unit: Optional[str] = None,
               what: str = "a number") -> float:
        v = self.data.get(key, MISSING)
        if v is MISSING:
            if default is MISSING:
                raise self._missing(key, what)
            return default
        if isinstance(v, str) and unit is not None:
            parse = parse_opl if unit == "opl" else parse_length
            return parse(v, field=self.p(key))
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            extra = ' or a string with a unit like "3 mm"' if unit else ""
            raise SceneError(f"must be {what}{extra} (got {_type_name(v)})", field=self.p(key),
                             value=v)
        f = _float(v)
        if not math.isfinite(f):
            raise SceneError("must be a finite number", field=self.p(key), value=v)
        return f

    def integer(self, key: str, default=MISSING, what: str = "an integer") -> int:
        v = self.data.get(key, MISSING)
        if v is MISSING:
            if default is MISSING:
                raise self._missing(key, what)
            return default
        if isinstance(v, float) and not isinstance(v, bool):
            raise SceneError(f"must be {what}, a whole number (got the fractional number "
                             f"{v!r})" if math.isfinite(v) and v != int(v) else
                             f"must be {what}, written without a decimal point (got {v!r})",
                             field=self.p(key), value=v)
        if isinstance(v, bool) or not isinstance(v, int):
            raise SceneError(f"must be {what} (got {_type_name(v)})", field=self.p(key), value=v)
        if not -(1 << 63) <= v < (1 << 64):
            raise SceneError(f"must be {what} within the 64-bit range", field=self.p(key),
                             value=v)
        return v

    def boolean(self, key: str, default=MISSING) -> bool:
        v = self.data.get(key, MISSING)
        if v is MISSING:
            if default is MISSING:
                raise self._missing(key, "true or false")
            return default
        if not isinstance(v, bool):
            raise SceneError(f"must be true or false (got {_type_name(v)})", field=self.p(key),
                             value=v)
        return v

    def string(self, key: str, default=MISSING) -> str:
        v = self.data.get(key, MISSING)
        if v is MISSING:
            if default is MISSING:
                raise self._missing(key, "a string")
            return default
        if not isinstance(v, str):
            raise SceneError(f"must be a string (got {_type_name(v)})", field=self.p(key),
                             value=v)
        return v

    def enum(self, key: str, allowed, default=MISSING) -> str:
        """A name among ``allowed``: a :class:`refnlos.options.Choice` (its canonical names and
        aliases) or a sequence of names (matched case-, space-, '-' and '_'-insensitively)."""
        option = allowed if isinstance(allowed, type) and issubclass(allowed, Choice) else None
        if option is not None:
            allowed = option.values()
        v = self.data.get(key, MISSING)
        if v is MISSING:
            if default is MISSING:
                raise self._missing(key, "one of " + ", ".join(repr(a) for a in allowed))
            return default
        if isinstance(v, str):
            if v in allowed:
                return v
            if option is not None and option.lookup(v) is not None:
                return option.lookup(v)
            n = _norm(v)
            for a in allowed:
                if _norm(a) == n:
                    return a
        guess = did_you_mean(v, allowed) if isinstance(v, str) else None
        raise SceneError("is not a known value", field=self.p(key), value=v,
                         allowed=list(allowed), fix=f"did you mean '{guess}'?" if guess else None)

    def point(self, key: str, default=MISSING) -> Tuple[float, float]:
        v = self.data.get(key, MISSING)
        if v is MISSING:
            if default is MISSING:
                raise self._missing(key, "a point [x, y]")
            return default
        return _point(v, self.p(key))

    def points(self, key: str, default=MISSING, min_count: int = 1):
        v = self.data.get(key, MISSING)
        if v is MISSING:
            if default is MISSING:
                raise self._missing(key, "an array of points [[x, y], ...]")
            return default
        return _points(v, self.p(key), min_count)

    def table(self, key: str, allowed: Sequence[str]) -> Optional["_Table"]:
        v = self.data.get(key, MISSING)
        if v is MISSING:
            return None
        return _Table(v, self.p(key), allowed)


def _point(v, path: str) -> Tuple[float, float]:
    if (not isinstance(v, list) or len(v) != 2
            or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in v)):
        raise SceneError("must be a point [x, y] of 2 numbers (metres)", field=path, value=v)
    x, y = _float(v[0]), _float(v[1])
    if not (math.isfinite(x) and math.isfinite(y)):
        raise SceneError("must be a point of 2 finite numbers (metres)", field=path, value=v)
    return (x, y)


def _points(v, path: str, min_count: int) -> Tuple[Tuple[float, float], ...]:
    if not isinstance(v, list):
        raise SceneError(f"must be an array of points [[x, y], ...] (got {_type_name(v)})",
                         field=path, value=v)
    if len(v) < min_count:
        raise SceneError(f"needs at least {min_count} point(s)", field=path, value=v)
    if len(v) > MAX_POINTS:
        raise SceneError(f"has more than {MAX_POINTS} points", field=path)
    return tuple(_point(p, f"{path}[{i}]") for i, p in enumerate(v))


def _number_list(v, path: str, n: int, what: str) -> Tuple[float, ...]:
    if (not isinstance(v, list) or len(v) != n
            or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in v)):
        raise SceneError(f"must be {what}", field=path, value=v)
    out = tuple(_float(c) for c in v)
    if not all(math.isfinite(c) for c in out):
        raise SceneError(f"must be {what} (finite)", field=path, value=v)
    return out


# --------------------------------------------------------------------------------------------
# Materials, shapes, emitters
# --------------------------------------------------------------------------------------------

def _material_keys(mt) -> tuple:
    """The keys a material table of type ``mt`` may hold: type, its parameters, its presets."""
    return ("type",) + tuple(p.name for p in mt.params) + tuple(mt.presets)


def _material(v, path: str, named: Dict[str, Material]) -> Material:
    if isinstance(v, str):
        if v in named:
            return named[v]
        kind = MaterialKind.lookup(v)
        if kind is not None:
            return _MATERIAL_CLASSES[kind]()
        choices = sorted(named) + list(_MATERIAL_CLASSES)
        guess = did_you_mean(v, choices + sorted(set(MaterialKind.aliases()) - set(choices)))
        raise SceneError("is neither a material type nor a name from [materials]", field=path,
                         value=v, allowed=choices,
                         fix=f"did you mean '{guess}'?" if guess else None)
    if not isinstance(v, dict):
        raise SceneError('must be a material table like { type = "diffuse", albedo = 0.5 } or '
                         f"a material name (got {_type_name(v)})", field=path, value=v)
    if "type" not in v:
        raise SceneError(f"is required (one of {', '.join(_MATERIAL_CLASSES)})",
                         field=join_path(path, "type"))
    t0 = v["type"]
    kind = MaterialKind.lookup(t0)
    if kind is None:
        guess = did_you_mean(t0, list(_MATERIAL_CLASSES)) if isinstance(t0, str) else None
        raise SceneError("is not a known material type", field=join_path(path, "type"),
                         value=t0, allowed=list(_MATERIAL_CLASSES),
                         fix=f"did you mean '{guess}'?" if guess else None)
    mt = _materials.get(kind)
    t = _Table(v, path, _material_keys(mt))
    values = {}
    for key, presets in mt.presets.items():
        if t.has(key):
            names = sorted({p for preset in presets.values() for p in preset})
            if any(t.has(p) for p in names):
                raise SceneError(f"give either a {key} preset or {'/'.join(names)}, not both",
                                 field=t.p(key), value=t.raw(key))
            values.update(presets[t.enum(key, list(presets))])
    for p in mt.params:
        if p.kind == "triple":
            if t.has(p.name):
                values[p.name] = _number_list(t.raw(p.name), t.p(p.name), 3, p.what)
        else:
            values[p.name] = t.number(p.name, p.default)
    m = mt.cls(**values)
    validate_material(m, path)
    return m


_SHAPE_KEYS = {
    "segment": ("p0", "p1"),
    "segments": ("segments",),
    "segments_csv": ("path",),
    "polyline": ("points",),
    "polygon": ("points",),
    "box": ("x_min", "x_max", "y_min", "y_max", "center", "size", "rotation_deg"),
    "circle": ("center", "radius_m"),
    "lens": ("shape", "center", "aperture_m", "thickness_m", "radius_left_m", "radius_right_m",
             "rotation_deg"),
    "prism": ("center", "side_m", "rotation_deg"),
}
#: Shape type name (as the loader normalises it, :func:`canonical_type_name`) → its keys
#: besides ``type`` and ``material`` (public: the studio checks messages against it).
SHAPE_KEYS = _SHAPE_KEYS


def canonical_type_name(word: str) -> str:
    """The loader's spelling of a type name: lower case, runs of spaces, ``-`` and ``_`` as one
    ``_`` (``"Segments CSV"``, ``"segments-csv"`` → ``"segments_csv"``)."""
    return _norm(word)


#: largest segments file read (64 MiB: ~10^6 segments)
SEGMENTS_CSV_MAX_BYTES = 64 << 20


def _read_regular_file(p: Path, max_bytes: int) -> bytes:
    """The bytes of ``p``, refused (OSError) unless it is a regular file of at most
    ``max_bytes``: opened without blocking, so a FIFO or a device never stalls the reader and an
    endless device is never read (#35)."""
    import errno
    import stat

    fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise OSError(errno.EINVAL, "not a regular file")
        if st.st_size > max_bytes:
            raise OSError(errno.EFBIG, f"larger than {max_bytes >> 20} MiB")
        with os.fdopen(fd, "rb", closefd=True) as f:
            fd = -1
            return f.read(max_bytes + 1)[:max_bytes]
    finally:
        if fd >= 0:
            os.close(fd)


def _read_segments_csv(path_value: str, field: str, base_dir: Optional[Path]):
    p = Path(path_value)
    if not p.is_absolute():
        p = (base_dir or Path.cwd()) / p
    try:
        text = _read_regular_file(p, SEGMENTS_CSV_MAX_BYTES).decode("utf-8-sig")
    except OSError as e:
        raise SceneError(f"cannot read the segments file {str(p)!r} ({e.strerror or e})",
                         field=field, value=path_value) from None
    except UnicodeDecodeError:
        raise SceneError(f"{str(p)!r} is not UTF-8 text", field=field, value=path_value) from None
    rows = list(csv.reader(io.StringIO(text)))
    if not rows or [c.strip() for c in rows[0]] != ["x1", "y1", "x2", "y2"]:
        raise SceneError(f"{str(p)!r} must start with the header x1,y1,x2,y2", field=field,
                         value=path_value)
    segs = []
    for i, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        try:
            vals = [float(c) for c in row]
        except ValueError:
            vals = []
        if len(vals) != 4 or not all(math.isfinite(c) for c in vals):
            # the row itself is not echoed: an error must never show a file's contents (#35)
            raise SceneError(f"line {i} of {p.name} must be 4 finite numbers x1,y1,x2,y2 "
                             f"(it has {len(row)} fields)", field=field, value=path_value)
        segs.append(((vals[0], vals[1]), (vals[2], vals[3]), i))
    if not segs:
        raise SceneError(f"{str(p)!r} holds no segments", field=field, value=path_value)
    return segs


def _shapes(v, path: str, named: Dict[str, Material], base_dir: Optional[Path]) -> List[Shape]:
    """One [[objects]] table → one or more shapes (``segments``/``segments_csv`` expand)."""
    if not isinstance(v, dict):
        raise SceneError(f"must be a table with a type (got {_type_name(v)})", field=path,
                         value=v)
    if "type" not in v:
        raise SceneError("is required (" + ", ".join(_SHAPE_TYPES) + ")",
                         field=join_path(path, "type"))
    kind0 = v["type"]
    kind = _norm(kind0) if isinstance(kind0, str) else None
    if kind not in _SHAPE_KEYS:
        guess = did_you_mean(kind0, _SHAPE_TYPES) if isinstance(kind0, str) else None
        raise SceneError("is not a known object type", field=join_path(path, "type"),
                         value=kind0, allowed=_SHAPE_TYPES,
                         fix=f"did you mean '{guess}'?" if guess else None)
    t = _Table(v, path, ("type", "material") + _SHAPE_KEYS[kind])
    default_mat = Dielectric() if kind in ("lens", "prism") else Diffuse()
    mat = _material(t.raw("material"), t.p("material"), named) if t.has("material") \
        else default_mat
    out: List[Shape] = []
    if kind == "segment":
        out.append(Segment(p0=t.point("p0"), p1=t.point("p1"), material=mat))
    elif kind in ("polyline", "polygon"):
        cls = Polyline if kind == "polyline" else Polygon
        out.append(cls(points=t.points("points", min_count=2 if kind == "polyline" else 3),
                       material=mat))
    elif kind == "box":
        corners = [k for k in ("x_min", "x_max", "y_min", "y_max") if t.has(k)]
        if t.has("center") or t.has("size"):
            if corners:
                raise SceneError("give either center/size or x_min/x_max/y_min/y_max, not both",
                                 field=t.p(corners[0]), value=t.raw(corners[0]))
            cx, cy = t.point("center")
            if not t.has("size"):
                raise t._missing("size", "[width, height] in metres")
            w, h = _number_list(t.raw("size"), t.p("size"), 2,
                                "[width, height], 2 numbers (metres)")
            box = Box(x_min=cx - w / 2, x_max=cx + w / 2, y_min=cy - h / 2, y_max=cy + h / 2,
                      material=mat, rotation_deg=t.number("rotation_deg", 0.0))
        else:
            box = Box(x_min=t.number("x_min", what="a number (metres)"),
                      x_max=t.number("x_max", what="a number (metres)"),
                      y_min=t.number("y_min", what="a number (metres)"),
                      y_max=t.number("y_max", what="a number (metres)"),
                      material=mat, rotation_deg=t.number("rotation_deg", 0.0))
        out.append(box)
    elif kind == "circle":
        out.append(Circle(center=t.point("center"),
                          radius_m=t.number("radius_m", unit="length", what="a radius"),
                          material=mat))
    elif kind == "lens":
        out.append(Lens(shape=t.enum("shape", LensShape), center=t.point("center"),
                        aperture_m=t.number("aperture_m", unit="length", what="a length"),
                        thickness_m=t.number("thickness_m", unit="length", what="a length"),
                        radius_left_m=t.number("radius_left_m", Lens.radius_left_m, "length"),
                        radius_right_m=t.number("radius_right_m", Lens.radius_right_m,
                                                "length"),
                        material=mat, rotation_deg=t.number("rotation_deg", 0.0)))
    elif kind == "prism":
        out.append(Prism(center=t.point("center"),
                         side_m=t.number("side_m", unit="length", what="a length"),
                         material=mat, rotation_deg=t.number("rotation_deg", 0.0)))
    elif kind == "segments":
        raw = t.raw("segments", MISSING)
        if raw is MISSING:
            raise t._missing("segments", "an array [[x1, y1, x2, y2], ...]")
        if not isinstance(raw, list) or not raw:
            raise SceneError("must be a non-empty array [[x1, y1, x2, y2], ...]",
                             field=t.p("segments"), value=raw)
        if len(raw) > MAX_POINTS:
            raise SceneError(f"has more than {MAX_POINTS} segments", field=t.p("segments"))
        for j, row in enumerate(raw):
            fp = f"{t.p('segments')}[{j}]"
            x1, y1, x2, y2 = _number_list(row, fp, 4, "[x1, y1, x2, y2], 4 numbers (metres)")
            s = Segment(p0=(x1, y1), p1=(x2, y2), material=mat)
            validate_shape(s, fp)
            out.append(s)
        return out
    elif kind == "segments_csv":
        segs = _read_segments_csv(t.string("path"), t.p("path"), base_dir)
        for p0, p1, line in segs:
            s = Segment(p0=p0, p1=p1, material=mat)
            try:
                validate_shape(s, t.p("path"))
            except SceneError as e:
                raise SceneError(f"line {line}: {e.message}", field=t.p("path"),
                                 value=t.raw("path")) from None
            out.append(s)
        return out
    for s in out:
        validate_shape(s, path)
    return out


_EMITTER_KEYS = {
    "point": ("position", "power_w"),
    "cone": ("position", "direction_deg", "spread_rad", "power_w"),
    "beam": ("position", "direction_deg", "width_m", "power_w"),
    "laser": ("position", "direction_deg", "power_w"),
    "area": ("p0", "p1", "power_w", "two_sided"),
}


def _emitter(v, path: str):
    if not isinstance(v, dict):
        raise SceneError(f"must be a table with a type (got {_type_name(v)})", field=path,
                         value=v)
    if "type" not in v:
        raise SceneError("is required (" + ", ".join(_EMITTER_TYPES) + ")",
                         field=join_path(path, "type"))
    kind0 = v["type"]
    kind = _norm(kind0) if isinstance(kind0, str) else None
    if kind not in _EMITTER_KEYS:
        guess = did_you_mean(kind0, _EMITTER_TYPES) if isinstance(kind0, str) else None
        raise SceneError("is not a known emitter type", field=join_path(path, "type"),
                         value=kind0, allowed=_EMITTER_TYPES,
                         fix=f"did you mean '{guess}'?" if guess else None)
    t = _Table(v, path, ("type",) + _EMITTER_KEYS[kind])
    power = t.number("power_w", 1.0)
    if kind == "point":
        e = PointEmitter(position=t.point("position"), power_w=power)
    elif kind == "cone":
        e = ConeEmitter(position=t.point("position"),
                        direction_deg=t.number("direction_deg", ConeEmitter.direction_deg),
                        spread_rad=t.number("spread_rad", ConeEmitter.spread_rad),
                        power_w=power)
    elif kind == "beam":
        e = BeamEmitter(position=t.point("position"),
                        direction_deg=t.number("direction_deg", BeamEmitter.direction_deg),
                        width_m=t.number("width_m", BeamEmitter.width_m, "length"),
                        power_w=power)
    elif kind == "laser":
        e = LaserEmitter(position=t.point("position"),
                         direction_deg=t.number("direction_deg", LaserEmitter.direction_deg),
                         power_w=power)
    else:
        e = AreaEmitter(p0=t.point("p0"), p1=t.point("p1"), power_w=power,
                        two_sided=t.boolean("two_sided", AreaEmitter.two_sided))
    validate_emitter(e, path)
    return e


# --------------------------------------------------------------------------------------------
# The scene
# --------------------------------------------------------------------------------------------

_TOP_KEYS = ("format_version", "name", "description", "materials", "objects", "emitters", "wall",
             "spads", "laser", "sensor", "capture", "reconstruction", "bounds")
_CAPTURE_KEYS = ("mode", "delta_t_m", "t_start_m", "n_bins", "t_max_m", "bounce_min",
                 "bounce_max", "bounces", "first_and_last", "estimator", "capture_radius_m",
                 "samples", "seed", "laser_points", "rel_error")
_RECON_KEYS = ("camera", "filter", "resolution", "extent", "gate_time_m", "wavelength_m",
               "sigma_m", "log_size_px", "log_sigma_px")


def _array_of_tables(v, path: str) -> list:
    if v is MISSING:
        return []
    if not isinstance(v, list):
        raise SceneError(f"must be an array of tables ([[{path}]]) (got {_type_name(v)})",
                         field=path, value=v)
    return v


def _capture(t: Optional[_Table], spads: SpadArray) -> CaptureSettings:
    d = CaptureSettings()
    if t is None:
        r_default = min(d.capture_radius_m, 0.5 * spad_spacing_m(spads))
        return CaptureSettings(capture_radius_m=r_default)
    mode = t.enum("mode", CaptureMode, d.mode)
    dt = t.number("delta_t_m", d.delta_t_m, "opl")
    t0 = t.number("t_start_m", d.t_start_m, "opl")
    if t.has("n_bins") or not t.has("t_max_m"):
        n_bins = t.integer("n_bins", d.n_bins)
    if t.has("t_max_m"):
        t_max = t.number("t_max_m", unit="opl")
        if not dt > 0:
            raise SceneError("must be a positive number of metres (e.g. 0.003)",
                             field=t.p("delta_t_m"), value=dt)
        x = (t_max - t0) / dt
        if not (math.isfinite(x) and x >= 0.5):
            raise SceneError(f"must exceed t_start_m = {t0} by at least half a bin",
                             field=t.p("t_max_m"), value=t.raw("t_max_m"))
        if x > MAX_BINS + 1:
            raise SceneError(f"gives more than {MAX_BINS} bins", field=t.p("t_max_m"),
                             value=t.raw("t_max_m"))
        n = int(round(x)) if abs(x - round(x)) <= 1e-6 * max(1.0, x) else int(math.ceil(x))
        if t.has("n_bins") and n != n_bins:
            raise SceneError(f"gives {n} bins but n_bins = {n_bins}", field=t.p("t_max_m"),
                             value=t.raw("t_max_m"), fix="give only one of n_bins and t_max_m")
        n_bins = n
    if t.has("bounces"):
        if t.has("bounce_min") or t.has("bounce_max"):
            raise SceneError("give either bounces = [min, max] or bounce_min/bounce_max",
                             field=t.p("bounces"), value=t.raw("bounces"))
        b = t.raw("bounces")
        if (not isinstance(b, list) or len(b) != 2
                or not all(isinstance(x, int) and not isinstance(x, bool) for x in b)):
            raise SceneError("must be [min, max], two integers (e.g. [3, 11])",
                             field=t.p("bounces"), value=b)
        bmin, bmax = b
    else:
        bmin = t.integer("bounce_min", d.bounce_min)
        bmax = t.integer("bounce_max", d.bounce_max)
    if t.has("capture_radius_m"):
        radius = t.number("capture_radius_m", unit="length")
    else:
        radius = min(d.capture_radius_m, 0.5 * spad_spacing_m(spads))
    return CaptureSettings(
        mode=mode, delta_t_m=dt, t_start_m=t0, n_bins=n_bins, bounce_min=bmin, bounce_max=bmax,
        first_and_last=t.boolean("first_and_last", d.first_and_last),
        estimator=t.enum("estimator", Estimator, d.estimator),
        capture_radius_m=radius,
        samples=t.integer("samples", d.samples), seed=t.integer("seed", d.seed),
        laser_points=t.points("laser_points", None),
        rel_error=t.number("rel_error", None))


def _reconstruction(t: Optional[_Table]) -> ReconstructionSettings:
    d = ReconstructionSettings()
    if t is None:
        return d
    res = d.resolution
    if t.has("resolution"):
        r = t.raw("resolution")
        if (not isinstance(r, list) or len(r) != 2
                or not all(isinstance(x, int) and not isinstance(x, bool) for x in r)):
            raise SceneError("must be [width, height], two integers (e.g. [910, 512])",
                             field=t.p("resolution"), value=r)
        res = (r[0], r[1])
    ext = d.extent
    if t.has("extent"):
        ext = _number_list(t.raw("extent"), t.p("extent"), 4,
                           "[x0, x1, y0, y1], 4 numbers (metres)")
    return ReconstructionSettings(
        camera=t.enum("camera", Camera, d.camera),
        filter=t.enum("filter", Filter, d.filter),
        resolution=res, extent=ext,
        gate_time_m=t.number("gate_time_m", d.gate_time_m, "opl"),
        wavelength_m=t.number("wavelength_m", d.wavelength_m, "length"),
        sigma_m=t.number("sigma_m", d.sigma_m, "length"),
        log_size_px=t.integer("log_size_px", d.log_size_px),
        log_sigma_px=t.number("log_sigma_px", d.log_sigma_px))


def scene_from_dict(data: Dict[str, Any], *, source: str = "<dict>",
                    base_dir: Optional[PathLike] = None,
                    default_name: str = "scene") -> Scene:
    """Build and validate a :class:`Scene` from parsed TOML (a dict)."""
    base = Path(base_dir) if base_dir is not None else None
    try:
        return _scene_from_dict(data, base, default_name, source)
    except SceneError as e:
        raise e.with_file(source)
    except RecursionError:
        raise SceneError("the scene is nested too deeply", file=source) from None


def _scene_from_dict(data, base_dir, default_name, source) -> Scene:
    top = _Table(data, "", _TOP_KEYS)
    version = top.integer("format_version", FORMAT_VERSION)
    if version != FORMAT_VERSION:
        raise SceneError(f"is not supported (this refnlos reads version {FORMAT_VERSION})",
                         field="format_version", value=version)
    name = top.string("name", default_name)
    description = top.string("description", "")

    named: Dict[str, Material] = {}
    if top.has("materials"):
        mt = top.raw("materials")
        if not isinstance(mt, dict):
            raise SceneError(f"must be a table of named materials (got {_type_name(mt)})",
                             field="materials", value=mt)
        for key, val in mt.items():
            named[key] = _material(val, join_path("materials", key), {})

    # Relay wall: a table, or false for a scene without one (then emitters light it).
    wall: Optional[RelayWall]
    w = top.raw("wall")
    if w is MISSING or w is True:
        wall = RelayWall()
    elif w is False:
        wall = None
    elif isinstance(w, dict):
        wt = _Table(w, "wall", ("p0", "p1", "material"))
        d = RelayWall()
        wall = RelayWall(p0=wt.point("p0", d.p0), p1=wt.point("p1", d.p1),
                         material=_material(wt.raw("material"), "wall.material", named)
                         if wt.has("material") else Diffuse())
    else:
        raise SceneError("must be a [wall] table, or false for a scene without a relay wall",
                         field="wall", value=w)

    st = top.table("spads", ("count", "start", "end", "points"))
    ds = SpadArray()
    if st is None:
        spads = ds
    else:
        pts = st.points("points", None)
        if pts is not None and st.has("count") and st.raw("count") != len(pts):
            raise SceneError(f"disagrees with the {len(pts)} explicit points",
                             field="spads.count", value=st.raw("count"),
                             fix="drop count when listing points")
        spads = SpadArray(count=st.integer("count", ds.count), start=st.point("start", ds.start),
                          end=st.point("end", ds.end), points=pts)

    lt = top.table("laser", ("origin", "target", "spread", "spread_rad", "width_m"))
    dl = LaserDevice()
    laser = dl if lt is None else LaserDevice(
        origin=lt.point("origin", dl.origin), target=lt.point("target", dl.target),
        spread=lt.enum("spread", LightSpread, dl.spread),
        spread_rad=lt.number("spread_rad", dl.spread_rad),
        width_m=lt.number("width_m", dl.width_m, unit="length"))
    snt = top.table("sensor", ("origin",))
    # Flatland: the sensor device sits at the laser device unless placed.
    sensor = SensorDevice(origin=laser.origin) if snt is None else \
        SensorDevice(origin=snt.point("origin", laser.origin))

    capture = _capture(top.table("capture", _CAPTURE_KEYS), spads)
    recon = _reconstruction(top.table("reconstruction", _RECON_KEYS))
    bt = top.table("bounds", ("center", "half_size"))
    db = SceneBounds()
    bounds = db if bt is None else SceneBounds(center=bt.point("center", db.center),
                                               half_size=bt.point("half_size", db.half_size))

    objects: List[Shape] = []
    for i, o in enumerate(_array_of_tables(top.raw("objects"), "objects")):
        objects.extend(_shapes(o, f"objects[{i}]", named, base_dir))
    emitters = tuple(_emitter(e, f"emitters[{i}]")
                     for i, e in enumerate(_array_of_tables(top.raw("emitters"), "emitters")))

    scene = Scene(name=name, objects=tuple(objects), wall=wall, spads=spads, laser=laser,
                  sensor=sensor, capture=capture, reconstruction=recon, emitters=emitters,
                  bounds=bounds, description=description)
    return validate_scene(scene, check_objects=False)


_LINE_RE = re.compile(r"at line (\d+)")


def loads_toml(text: str, source: str = "<string>", *, base_dir: Optional[PathLike] = None,
               default_name: str = "scene") -> Scene:
    """Parse and validate a TOML scene.

    Parameters
    ----------
    text : the TOML text.
    source : file name used in error messages.
    base_dir : directory that relative paths (``segments_csv``) resolve against (default: the
        current directory).
    default_name : the scene name when the file has none.

    Raises
    ------
    SceneError : for any malformed input (syntax, types, ranges, unknown keys, geometry).
    """
    text = decode_scene_text(text, source, "scene text")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        m = _LINE_RE.search(str(e))
        raise SceneError(f"TOML syntax error: {e}", file=source,
                         line=int(m.group(1)) if m else None) from None
    except RecursionError:
        raise SceneError("TOML syntax error: nested too deeply", file=source) from None
    except (ValueError, TypeError, OverflowError) as e:  # e.g. a date out of range
        raise SceneError(f"TOML syntax error: {e}", file=source) from None
    return scene_from_dict(data, source=source, base_dir=base_dir, default_name=default_name)


def load_toml(path: PathLike) -> Scene:
    """Read and validate a TOML scene file (relative ``segments_csv`` paths resolve against
    its directory; the scene name defaults to the file stem)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise SceneError(f"cannot read the scene file ({e.strerror or e})", file=str(p)) from None
    return loads_toml(raw, source=str(p), base_dir=p.parent, default_name=p.stem)


# --------------------------------------------------------------------------------------------
# Writing
# --------------------------------------------------------------------------------------------


def _toml_str(s: str) -> str:
    out = ['"']
    for ch in s:
        o = ord(ch)
        if ch == '"':
            out.append('\\"')
        elif ch == "\\":
            out.append("\\\\")
        elif ch == "\n":
            out.append("\\n")
        elif ch == "\t":
            out.append("\\t")
        elif ch == "\r":
            out.append("\\r")
        elif o < 0x20 or o == 0x7F:
            out.append(f"\\u{o:04x}")
        else:
            out.append(ch)
    out.append('"')
    return "".join(out)


def _fnum(x) -> str:
    x = float(x)
    if not math.isfinite(x):
        raise SceneError("cannot write a non-finite number", value=x)
    return repr(x)


def _pt(p) -> str:
    return f"[{_fnum(p[0])}, {_fnum(p[1])}]"


def _pts(pts) -> str:
    if len(pts) <= 4:
        return "[" + ", ".join(_pt(p) for p in pts) + "]"
    return "[\n" + "".join(f"    {_pt(p)},\n" for p in pts) + "]"


def _nums(xs) -> str:
    return "[" + ", ".join(_fnum(x) for x in xs) + "]"


def _material_inline(m: Material) -> str:
    mt = _materials.of(m)
    items = [f'type = "{mt.name}"']
    for p in mt.params:
        x = getattr(m, p.name)
        if x is not None:
            items.append(f"{p.name} = {_nums(x) if p.kind == 'triple' else _fnum(x)}")
    return "{ " + ", ".join(items) + " }"


def _shape_lines(s: Shape) -> List[str]:
    kind = shape_kind(s)
    lines = [f'type = "{kind}"']
    if isinstance(s, Segment):
        lines += [f"p0 = {_pt(s.p0)}", f"p1 = {_pt(s.p1)}"]
    elif isinstance(s, (Polyline, Polygon)):
        lines += [f"points = {_pts(s.points)}"]
    elif isinstance(s, Box):
        lines += [f"x_min = {_fnum(s.x_min)}", f"x_max = {_fnum(s.x_max)}",
                  f"y_min = {_fnum(s.y_min)}", f"y_max = {_fnum(s.y_max)}",
                  f"rotation_deg = {_fnum(s.rotation_deg)}"]
    elif isinstance(s, Circle):
        lines += [f"center = {_pt(s.center)}", f"radius_m = {_fnum(s.radius_m)}"]
    elif isinstance(s, Lens):
        lines += [f"shape = {_toml_str(s.shape)}", f"center = {_pt(s.center)}",
                  f"aperture_m = {_fnum(s.aperture_m)}", f"thickness_m = {_fnum(s.thickness_m)}",
                  f"radius_left_m = {_fnum(s.radius_left_m)}",
                  f"radius_right_m = {_fnum(s.radius_right_m)}",
                  f"rotation_deg = {_fnum(s.rotation_deg)}"]
    elif isinstance(s, Prism):
        lines += [f"center = {_pt(s.center)}", f"side_m = {_fnum(s.side_m)}",
                  f"rotation_deg = {_fnum(s.rotation_deg)}"]
    lines.append(f"material = {_material_inline(s.material)}")
    return lines


def _emitter_lines(e) -> List[str]:
    kind = {PointEmitter: "point", ConeEmitter: "cone", BeamEmitter: "beam",
            LaserEmitter: "laser", AreaEmitter: "area"}[type(e)]
    lines = [f'type = "{kind}"']
    if isinstance(e, AreaEmitter):
        lines += [f"p0 = {_pt(e.p0)}", f"p1 = {_pt(e.p1)}",
                  f"two_sided = {'true' if e.two_sided else 'false'}"]
    else:
        lines.append(f"position = {_pt(e.position)}")
        if not isinstance(e, PointEmitter):
            lines.append(f"direction_deg = {_fnum(e.direction_deg)}")
        if isinstance(e, ConeEmitter):
            lines.append(f"spread_rad = {_fnum(e.spread_rad)}")
        if isinstance(e, BeamEmitter):
            lines.append(f"width_m = {_fnum(e.width_m)}")
    lines.append(f"power_w = {_fnum(e.power_w)}")
    return lines


#: Runs of at least this many consecutive segments with one material are written as one
#: ``type = "segments"`` table.
SEGMENT_RUN = 8


def dumps_toml(scene: Scene) -> str:
    """The scene as refnlos TOML (every field written; validated first)."""
    validate_scene(scene)
    out: List[str] = [f"# refnlos scene (format_version {FORMAT_VERSION})",
                      f"format_version = {FORMAT_VERSION}",
                      f"name = {_toml_str(scene.name)}",
                      f"description = {_toml_str(scene.description)}"]
    if scene.wall is None:
        out.append("wall = false")
    else:
        w = scene.wall
        out += ["", "[wall]", f"p0 = {_pt(w.p0)}", f"p1 = {_pt(w.p1)}",
                f"material = {_material_inline(w.material)}"]
    sp = scene.spads
    out += ["", "[spads]"]
    d = SpadArray()
    if sp.points is None or sp.count != d.count:
        out.append(f"count = {int(sp.count)}")
    if sp.points is None or tuple(sp.start) != d.start or tuple(sp.end) != d.end:
        out += [f"start = {_pt(sp.start)}", f"end = {_pt(sp.end)}"]
    if sp.points is not None:
        out.append(f"points = {_pts(sp.points)}")
    lz, dlz = scene.laser, LaserDevice()
    out += ["", "[laser]", f"origin = {_pt(lz.origin)}", f"target = {_pt(lz.target)}"]
    if not lz.is_laser:
        out.append(f"spread = {_toml_str(lz.spread)}")
    if lz.spread_rad != dlz.spread_rad:
        out.append(f"spread_rad = {_fnum(lz.spread_rad)}")
    if lz.width_m != dlz.width_m:
        out.append(f"width_m = {_fnum(lz.width_m)}")
    out += [
            "", "[sensor]", f"origin = {_pt(scene.sensor.origin)}"]
    c = scene.capture
    out += ["", "[capture]", f"mode = {_toml_str(c.mode)}", f"delta_t_m = {_fnum(c.delta_t_m)}",
            f"t_start_m = {_fnum(c.t_start_m)}", f"n_bins = {int(c.n_bins)}",
            f"bounce_min = {int(c.bounce_min)}", f"bounce_max = {int(c.bounce_max)}",
            f"first_and_last = {'true' if c.first_and_last else 'false'}",
            f"estimator = {_toml_str(c.estimator)}",
            f"capture_radius_m = {_fnum(c.capture_radius_m)}", f"samples = {int(c.samples)}",
            f"seed = {int(c.seed)}"]
    if c.laser_points is not None:
        out.append(f"laser_points = {_pts(c.laser_points)}")
    if c.rel_error is not None:
        out.append(f"rel_error = {_fnum(c.rel_error)}")
    r = scene.reconstruction
    out += ["", "[reconstruction]", f"camera = {_toml_str(r.camera)}",
            f"filter = {_toml_str(r.filter)}",
            f"resolution = [{int(r.resolution[0])}, {int(r.resolution[1])}]",
            f"extent = {_nums(r.extent)}", f"gate_time_m = {_fnum(r.gate_time_m)}",
            f"wavelength_m = {_fnum(r.wavelength_m)}", f"sigma_m = {_fnum(r.sigma_m)}",
            f"log_size_px = {int(r.log_size_px)}", f"log_sigma_px = {_fnum(r.log_sigma_px)}"]
    b = scene.bounds
    out += ["", "[bounds]", f"center = {_pt(b.center)}", f"half_size = {_pt(b.half_size)}"]

    objs = list(scene.objects)
    i = 0
    while i < len(objs):
        s = objs[i]
        j = i
        if isinstance(s, Segment):
            while (j + 1 < len(objs) and isinstance(objs[j + 1], Segment)
                   and objs[j + 1].material == s.material):
                j += 1
        if j - i + 1 >= SEGMENT_RUN:
            rows = "".join(f"    [{_fnum(o.p0[0])}, {_fnum(o.p0[1])}, {_fnum(o.p1[0])}, "
                           f"{_fnum(o.p1[1])}],\n" for o in objs[i:j + 1])
            out += ["", "[[objects]]", 'type = "segments"', f"segments = [\n{rows}]",
                    f"material = {_material_inline(s.material)}"]
            i = j + 1
            continue
        out += ["", "[[objects]]"] + _shape_lines(s)
        i += 1
    for e in scene.emitters:
        out += ["", "[[emitters]]"] + _emitter_lines(e)
    return "\n".join(out) + "\n"


def save_toml(scene: Scene, path: PathLike) -> None:
    """Write ``scene`` to ``path`` atomically (a temporary file in the same folder, then
    ``os.replace``)."""
    text = dumps_toml(scene)
    p = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent or ".")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
        os.replace(tmp, p)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
