"""Validation of a :class:`~refnlos.scene.model.Scene` (types, ranges, geometry).

Used by every loader (TOML, Flatland JSON, built-ins) and available for scenes built in Python:
``validate_scene(scene)`` raises a :class:`SceneError` naming the first bad field (dotted path,
e.g. ``objects[2].material.albedo``), its value and the fix, before any long work starts.
"""
from __future__ import annotations

import math
from numbers import Integral, Real
from typing import Any, Optional

from ..materials import registry as _materials
from .errors import MISSING, SceneError, did_you_mean
import numpy as np

from .geometry import GeometryError, shape_edges
from .model import (CAMERA_MODELS, CAPTURE_MODES, ESTIMATORS, FILTERS, LENS_SHAPES, LIGHT_SPREADS,
                    AreaEmitter,
                    BeamEmitter, Box, CaptureSettings, Circle, ConeEmitter,
                    LaserDevice, LaserEmitter, Lens, PointEmitter, Polygon, Polyline,
                    Prism, ReconstructionSettings, RelayWall, Scene,
                    SceneBounds, Segment, SensorDevice, SpadArray, shape_kind)

__all__ = ["validate_scene", "validate_material", "validate_shape", "validate_emitter",
           "validate_capture", "validate_reconstruction", "MAX_SPADS", "MAX_BINS",
           "MAX_SAMPLES", "ON_WALL_TOLERANCE_M"]

#: Sanity limits (an accidental 10^9 would exhaust memory long before an error).
MAX_SPADS = 1 << 16
#: smallest time bin (OPL metres, 3.3 fs): the float32 kernels take 1/Δt and Δt/8
MIN_DELTA_T_M = 1e-6
MAX_BINS = 10_000_000
MAX_SAMPLES = 10 ** 15
MAX_BOUNCES = 1000
MAX_POINTS = 1_000_000
#: Largest reconstruction grid: width and height, and voxels in all.
MAX_RESOLUTION = 1 << 16
MAX_VOXELS = 1 << 26
MAX_VOXELS_TEXT = "8192 x 8192"
#: SPAD and laser points must lie this close to the relay wall segment.
ON_WALL_TOLERANCE_M = 1e-6
def wall_materials() -> tuple:
    """The material types the capture estimators support on the relay wall (REFERENCE §4):
    the non-delta ones with an eval (``MaterialType.wall_ok``)."""
    return tuple(t for t in _materials.types() if t.wall_ok)


def _err(path: str, value: Any, message: str, **kw) -> SceneError:
    return SceneError(message, field=path, value=value, **kw)


def _is_number(x) -> bool:
    return isinstance(x, Real) and not isinstance(x, bool)


def _is_int(x) -> bool:
    return isinstance(x, Integral) and not isinstance(x, bool)


def _finite(x) -> bool:
    """A real that converts to a finite float (huge Python ints do not)."""
    try:
        return math.isfinite(float(x))
    except (OverflowError, ValueError, TypeError):
        return False


def check_number(x, path: str, *, lo: Optional[float] = None, hi: Optional[float] = None,
                 lo_open: bool = False, what: str = "a number", example: str = "") -> float:
    """``x`` must be a finite real in [lo, hi] (or (lo, hi] with ``lo_open``)."""
    eg = f" (e.g. {example})" if example else ""
    if not _is_number(x) or not _finite(x):
        raise _err(path, x, f"must be {what}{eg}")
    v = float(x)
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise _err(path, x, f"must be {what}{eg}")
    if hi is not None and v > hi:
        raise _err(path, x, f"must be {what}{eg}")
    return v


def check_positive(x, path: str, what: str = "a positive number", example: str = "") -> float:
    return check_number(x, path, lo=0.0, lo_open=True, what=what, example=example)


def check_int(x, path: str, *, lo: Optional[int] = None, hi: Optional[int] = None,
              what: str = "an integer", example: str = "") -> int:
    eg = f" (e.g. {example})" if example else ""
    if not _is_int(x):
        raise _err(path, x, f"must be {what}{eg}")
    if (lo is not None and x < lo) or (hi is not None and x > hi):
        raise _err(path, x, f"must be {what}{eg}")
    return int(x)


def check_bool(x, path: str) -> bool:
    if not isinstance(x, bool):
        raise _err(path, x, "must be true or false")
    return x


def check_str(x, path: str) -> str:
    if not isinstance(x, str):
        raise _err(path, x, "must be a string")
    try:
        x.encode("utf-8")
    except UnicodeEncodeError:
        raise _err(path, x.encode("utf-8", "backslashreplace").decode("ascii", "replace"),
                   "must be valid Unicode text (it holds a lone surrogate)") from None
    return x


def check_enum(x, path: str, allowed) -> str:
    if not isinstance(x, str) or x not in allowed:
        guess = did_you_mean(x, allowed) if isinstance(x, str) else None
        raise _err(path, x, "is not a known value", allowed=list(allowed),
                   fix=f"did you mean '{guess}'?" if guess else None)
    return x


#: Coordinates beyond this (metres) are taken for mistakes (and would lose float precision).
MAX_COORDINATE_M = 1e6


def check_point(p, path: str) -> tuple:
    if (not isinstance(p, (tuple, list)) or len(p) != 2
            or not all(_is_number(c) and _finite(c) for c in p)):
        raise _err(path, p, "must be a point [x, y] of 2 finite numbers (metres)")
    if not all(abs(float(c)) <= MAX_COORDINATE_M for c in p):
        raise _err(path, p, f"must have coordinates within ±{MAX_COORDINATE_M:g} m")
    return (float(p[0]), float(p[1]))


def check_points(pts, path: str, min_count: int = 1) -> tuple:
    if not isinstance(pts, (tuple, list)):
        raise _err(path, pts, "must be an array of points [[x, y], ...]")
    if len(pts) < min_count:
        raise _err(path, pts, f"needs at least {min_count} point(s)")
    if len(pts) > MAX_POINTS:
        raise _err(path, f"<{len(pts)} points>", f"has more than {MAX_POINTS} points")
    return tuple(check_point(p, f"{path}[{i}]") for i, p in enumerate(pts))


# --------------------------------------------------------------------------------------------
# Materials, shapes, emitters
# --------------------------------------------------------------------------------------------


def validate_material(m, path: str = "material") -> None:
    """Check one material: each parameter against the range its material type declares
    (:mod:`refnlos.materials`), then the type's own check."""
    try:
        mt = _materials.of(m)
    except TypeError:
        raise _err(path, m, "is not a material", allowed=list(_materials.TYPES)) from None
    for p in mt.params:
        x = getattr(m, p.name)
        if p.kind == "triple":
            if x is not None and (not isinstance(x, (tuple, list)) or len(x) != 3
                                  or not all(_is_number(v) and _finite(v) for v in x)):
                raise _err(f"{path}.{p.name}", x, "must be 3 finite numbers")
        else:
            check_number(x, f"{path}.{p.name}", lo=p.lo, hi=p.hi, lo_open=p.lo_open,
                         what=p.what, example=p.example)
    if mt.check is not None:
        bad = mt.check(m)
        if bad is not None:
            name, value, message = bad
            raise _err(f"{path}.{name}", value, message)


def validate_shape(s, path: str = "object", check_geometry: bool = True) -> None:
    """Check one shape: field types and ranges, its material, then that it can be built
    (no zero-length edges, lens faces that do not cross, ...)."""
    if isinstance(s, Segment):
        check_point(s.p0, f"{path}.p0")
        check_point(s.p1, f"{path}.p1")
        if tuple(s.p0) == tuple(s.p1):
            raise _err(f"{path}.p1", s.p1, "equals p0: a segment needs two distinct end points")
    elif isinstance(s, (Polyline, Polygon)):
        pts = check_points(s.points, f"{path}.points", 2 if isinstance(s, Polyline) else 3)
        closed = isinstance(s, Polygon)
        for i in range(len(pts) if closed else len(pts) - 1):
            j = (i + 1) % len(pts)
            if pts[i] == pts[j]:
                raise _err(f"{path}.points[{j}]", s.points[j],
                           f"equals points[{i}]: consecutive points must differ "
                           "(zero-length edge)")
    elif isinstance(s, Box):
        for k in ("x_min", "x_max", "y_min", "y_max"):
            check_number(getattr(s, k), f"{path}.{k}", what="a finite number (metres)")
        if not s.x_max > s.x_min:
            raise _err(f"{path}.x_max", s.x_max, f"must be greater than x_min = {s.x_min}")
        if not s.y_max > s.y_min:
            raise _err(f"{path}.y_max", s.y_max, f"must be greater than y_min = {s.y_min}")
        check_number(s.rotation_deg, f"{path}.rotation_deg", what="a finite angle in degrees")
    elif isinstance(s, Circle):
        check_point(s.center, f"{path}.center")
        check_positive(s.radius_m, f"{path}.radius_m", "a positive radius in metres", "0.4")
    elif isinstance(s, Lens):
        check_enum(s.shape, f"{path}.shape", LENS_SHAPES)
        check_point(s.center, f"{path}.center")
        check_positive(s.aperture_m, f"{path}.aperture_m", "a positive aperture in metres", "0.3")
        check_positive(s.thickness_m, f"{path}.thickness_m",
                       "a positive thickness in metres", "0.05")
        check_positive(s.radius_left_m, f"{path}.radius_left_m",
                       "a positive radius of curvature in metres", "0.5")
        check_positive(s.radius_right_m, f"{path}.radius_right_m",
                       "a positive radius of curvature in metres", "0.5")
        check_number(s.rotation_deg, f"{path}.rotation_deg", what="a finite angle in degrees")
    elif isinstance(s, Prism):
        check_point(s.center, f"{path}.center")
        check_positive(s.side_m, f"{path}.side_m", "a positive side length in metres", "0.5")
        check_number(s.rotation_deg, f"{path}.rotation_deg", what="a finite angle in degrees")
    else:
        raise _err(path, s, "is not a shape",
                   allowed=["segment", "polyline", "polygon", "box", "circle", "lens", "prism"])
    validate_material(s.material, f"{path}.material")
    if check_geometry and isinstance(s, Segment):
        # the outline check below, in scalar arithmetic (a Flatland scene has hundreds of
        # segments; NumPy per segment cost ~0.15 ms each): finite end points, a non-zero
        # length and a finite unit normal
        dx = float(s.p1[0]) - float(s.p0[0])
        dy = float(s.p1[1]) - float(s.p0[1])
        length = math.hypot(dx, dy)
        if not (math.isfinite(length) and math.isfinite(dx / length if length else math.inf)
                and math.isfinite(dy / length if length else math.inf)):
            raise _err(path, MISSING, "segment: its outline or normals are not finite (sizes "
                                      "too large or too small?)" if length else
                       "segment: its outline has zero-length edges (sizes too small?)")
        if not length > 0:
            raise _err(path, MISSING, "segment: its outline has zero-length edges (sizes too "
                                      "small?)")
    elif check_geometry:
        try:
            with np.errstate(all="ignore"):
                edges = shape_edges(s)
            if not all(np.all(np.isfinite(a)) for a in edges[:4]):
                raise GeometryError(f"{shape_kind(s)}: its outline or normals are not finite "
                                    "(sizes too large or too small?)")
            if np.any(np.linalg.norm(edges[1] - edges[0], axis=1) <= 0):
                raise GeometryError(f"{shape_kind(s)}: its outline has zero-length edges "
                                    "(sizes too small?)")
        except GeometryError as e:
            raise _err(path, MISSING, str(e)) from None
        except (ValueError, ArithmeticError, TypeError) as e:  # numpy oddities
            raise _err(path, MISSING, f"cannot be built: {e}") from None


def validate_emitter(e, path: str = "emitter") -> None:
    """Check one emitter (positions, power, angles, widths)."""
    if isinstance(e, AreaEmitter):
        check_point(e.p0, f"{path}.p0")
        check_point(e.p1, f"{path}.p1")
        if tuple(e.p0) == tuple(e.p1):
            raise _err(f"{path}.p1", e.p1, "equals p0: an area light needs a segment of "
                                          "positive length")
        check_bool(e.two_sided, f"{path}.two_sided")
    elif isinstance(e, (PointEmitter, ConeEmitter, BeamEmitter, LaserEmitter)):
        check_point(e.position, f"{path}.position")
        if not isinstance(e, PointEmitter):
            check_number(e.direction_deg, f"{path}.direction_deg",
                         what="a finite angle in degrees")
        if isinstance(e, ConeEmitter):
            check_number(e.spread_rad, f"{path}.spread_rad", lo=0.0, lo_open=True,
                         hi=2 * math.pi, what="a full cone angle in (0, 2π] radians",
                         example="0.942")
        if isinstance(e, BeamEmitter):
            check_positive(e.width_m, f"{path}.width_m", "a positive beam width in metres",
                           "0.1")
    else:
        raise _err(path, e, "is not an emitter",
                   allowed=["point", "cone", "beam", "laser", "area"])
    check_positive(e.power_w, f"{path}.power_w", "a positive power in watts", "1.0")


# --------------------------------------------------------------------------------------------
# NLOS setup
# --------------------------------------------------------------------------------------------


def validate_spread(laser: LaserDevice, capture) -> None:
    """The light device's ``spread`` (:class:`~refnlos.options.LightSpread`), its cone angle and
    width, and the capture modes it allows (a spread other than ``laser`` has no laser spot to
    move: ``single`` captures only)."""
    if laser.spread not in LIGHT_SPREADS:
        raise _err("laser.spread", laser.spread, "is not a light spread",
                   allowed=list(LIGHT_SPREADS))
    check_number(laser.spread_rad, "laser.spread_rad", lo=0.0, lo_open=True, hi=2 * math.pi,
                 what="a full cone angle in (0, 2π] radians", example="0.942")
    check_positive(laser.width_m, "laser.width_m", "a positive emitter width in metres", "0.4")
    if laser.spread != "laser" and getattr(capture, "mode", "single") != "single":
        raise _err("laser.spread", laser.spread,
                   f"is not a laser, and a {capture.mode} capture moves a laser spot over the "
                   "wall", fix='use spread = "laser", or mode = "single"')


def _dist_to_segment(p, a, b) -> float:
    ax, ay = a
    bx, by = b
    dx, dy = bx - ax, by - ay
    L2 = dx * dx + dy * dy
    t = 0.0 if L2 == 0 else max(0.0, min(1.0, ((p[0] - ax) * dx + (p[1] - ay) * dy) / L2))
    return math.hypot(p[0] - (ax + t * dx), p[1] - (ay + t * dy))


def validate_wall(w, path: str = "wall") -> None:
    if not isinstance(w, RelayWall):
        raise _err(path, w, "must be a relay wall table (or false for a scene without one)")
    check_point(w.p0, f"{path}.p0")
    check_point(w.p1, f"{path}.p1")
    if tuple(w.p0) == tuple(w.p1):
        raise _err(f"{path}.p1", w.p1, "equals p0: the relay wall needs a positive length")
    validate_material(w.material, f"{path}.material")
    walls = wall_materials()
    if not any(type(w.material) is t.cls for t in walls):
        names = [t.name for t in walls]
        raise _err(f"{path}.material", w.material,
                   f"the relay wall must be {' or '.join(names)} (REFERENCE §4)", allowed=names)


def spad_spacing_m(spads: SpadArray) -> float:
    """Distance between neighbouring SPAD points without building a huge list."""
    if spads.points is not None:
        pts = spads.points
        if len(pts) < 2:
            return math.inf
        return min(math.dist(a, b) for a, b in zip(pts[:-1], pts[1:]))
    if spads.count < 2:
        return math.inf
    return math.dist(spads.start, spads.end) / spads.count


def validate_spads(sp, path: str = "spads") -> None:
    if not isinstance(sp, SpadArray):
        raise _err(path, sp, "must be a SPAD array table")
    check_int(sp.count, f"{path}.count", lo=1, hi=MAX_SPADS,
              what=f"a SPAD count in [1, {MAX_SPADS}]", example="64")
    check_point(sp.start, f"{path}.start")
    check_point(sp.end, f"{path}.end")
    if sp.points is not None:
        check_points(sp.points, f"{path}.points", 1)
        if len(sp.points) > MAX_SPADS:
            raise _err(f"{path}.points", f"<{len(sp.points)} points>",
                       f"has more than {MAX_SPADS} SPADs")
        if sp.count != SpadArray().count and sp.count != len(sp.points):
            raise _err(f"{path}.count", sp.count,
                       f"disagrees with the {len(sp.points)} explicit points",
                       fix="drop count when listing points")
        for i, p in enumerate(sp.points):
            for q in sp.points[:i]:
                if tuple(q) == tuple(p):
                    raise _err(f"{path}.points[{i}]", p, "repeats an earlier SPAD point")
            if i > 256:  # quadratic check only for small arrays
                break
    elif sp.count > 1 and tuple(sp.start) == tuple(sp.end):
        raise _err(f"{path}.end", sp.end, f"equals start: {sp.count} SPADs need a segment of "
                                          "positive length")


def validate_capture(c, path: str = "capture") -> None:
    if not isinstance(c, CaptureSettings):
        raise _err(path, c, "must be a capture settings table")
    check_enum(c.mode, f"{path}.mode", CAPTURE_MODES)
    check_positive(c.delta_t_m, f"{path}.delta_t_m", "a positive number of metres", "0.003")
    if c.delta_t_m < MIN_DELTA_T_M:     # 1e-300 divided by zero in float32 (#35)
        raise _err(f"{path}.delta_t_m", c.delta_t_m,
                   f"is below the smallest time bin, {MIN_DELTA_T_M:g} m (3.3 fs); use a larger "
                   "bin (e.g. 0.003)")
    check_number(c.t_start_m, f"{path}.t_start_m", lo=0.0,
                 what="a non-negative number of metres", example="0.0")
    check_int(c.n_bins, f"{path}.n_bins", lo=1, hi=MAX_BINS,
              what=f"a number of time bins in [1, {MAX_BINS}]", example="3333")
    check_int(c.bounce_min, f"{path}.bounce_min", lo=1, hi=MAX_BOUNCES,
              what=f"a bounce index in [1, {MAX_BOUNCES}]", example="3")
    check_int(c.bounce_max, f"{path}.bounce_max", lo=1, hi=MAX_BOUNCES,
              what=f"a bounce index in [1, {MAX_BOUNCES}]", example="11")
    if c.bounce_min > c.bounce_max:
        raise _err(f"{path}.bounce_min", c.bounce_min,
                   f"must not exceed bounce_max = {c.bounce_max}")
    check_bool(c.first_and_last, f"{path}.first_and_last")
    check_enum(c.estimator, f"{path}.estimator", ESTIMATORS)
    check_positive(c.capture_radius_m, f"{path}.capture_radius_m",
                   "a positive radius in metres", "0.0035")
    check_int(c.samples, f"{path}.samples", lo=1, hi=MAX_SAMPLES,
              what="a positive number of light paths", example="1000000")
    check_int(c.seed, f"{path}.seed", lo=0, hi=(1 << 64) - 1,
              what="a non-negative 64-bit integer", example="0")
    rel = getattr(c, "rel_error", None)
    if rel is not None and (isinstance(rel, bool) or not isinstance(rel, (int, float))
                            or not 0.0 < float(rel) < 1.0):
        raise _err(f"{path}.rel_error", rel, "must be a number in (0, 1), the target relative "
                   "standard error of H (e.g. 0.01 for 1 %)")
    if c.laser_points is not None:
        check_points(c.laser_points, f"{path}.laser_points", 1)
        if len(c.laser_points) > MAX_SPADS:
            raise _err(f"{path}.laser_points", f"<{len(c.laser_points)} points>",
                       f"has more than {MAX_SPADS} points")


def validate_reconstruction(r, path: str = "reconstruction") -> None:
    if not isinstance(r, ReconstructionSettings):
        raise _err(path, r, "must be a reconstruction settings table")
    check_enum(r.camera, f"{path}.camera", CAMERA_MODELS)
    check_enum(r.filter, f"{path}.filter", FILTERS)
    res = r.resolution
    if (not isinstance(res, (tuple, list)) or len(res) != 2
            or not all(_is_int(v) and 1 <= v <= MAX_RESOLUTION for v in res)):
        raise _err(f"{path}.resolution", res,
                   f"must be [width, height], two integers in [1, {MAX_RESOLUTION}] "
                   "(e.g. [910, 512])")
    if res[0] * res[1] > MAX_VOXELS:
        raise _err(f"{path}.resolution", res,
                   f"has {res[0] * res[1]} voxels, more than {MAX_VOXELS} (a {MAX_VOXELS_TEXT} "
                   "grid); use a coarser grid")
    ext = r.extent
    if (not isinstance(ext, (tuple, list)) or len(ext) != 4
            or not all(_is_number(v) and _finite(v) for v in ext)):
        raise _err(f"{path}.extent", ext,
                   "must be [x0, x1, y0, y1], 4 finite numbers (e.g. [-1.78, 1.78, -1.0, 1.0])")
    if not all(abs(float(v)) <= MAX_COORDINATE_M for v in ext):
        raise _err(f"{path}.extent", ext,
                   f"must have coordinates within ±{MAX_COORDINATE_M:g} m")
    if not (ext[1] > ext[0] and ext[3] > ext[2]):
        raise _err(f"{path}.extent", ext, "needs x1 > x0 and y1 > y0")
    check_number(r.gate_time_m, f"{path}.gate_time_m", lo=0.0,
                 what="a non-negative number of metres", example="0.0")
    check_positive(r.wavelength_m, f"{path}.wavelength_m", "a positive wavelength in metres",
                   "0.03")
    check_positive(r.sigma_m, f"{path}.sigma_m", "a positive width in metres", "0.03")
    check_int(r.log_size_px, f"{path}.log_size_px", lo=1, hi=4096,
              what="a positive kernel size in pixels", example="45")
    check_positive(r.log_sigma_px, f"{path}.log_sigma_px", "a positive sigma in pixels", "1.5")


def validate_bounds(b, path: str = "bounds") -> None:
    if not isinstance(b, SceneBounds):
        raise _err(path, b, "must be a bounds table")
    check_point(b.center, f"{path}.center")
    hs = check_point(b.half_size, f"{path}.half_size")
    if not (hs[0] > 0 and hs[1] > 0):
        raise _err(f"{path}.half_size", b.half_size, "must be two positive half sizes (metres)")


def validate_scene(scene: Scene, *, file: Optional[str] = None,
                   check_objects: bool = True) -> Scene:
    """Check a whole scene; return it unchanged or raise :class:`SceneError`.

    Parameters
    ----------
    scene : the scene.
    file : named in the error.
    check_objects : also check every hidden-scene object (set False when the loader already
        checked them under their file paths).
    """
    try:
        _validate(scene, check_objects)
    except SceneError as e:
        raise e.with_file(file)
    return scene


def _validate(scene: Scene, check_objects: bool) -> None:
    if not isinstance(scene, Scene):
        raise _err("scene", scene, "is not a refnlos Scene")
    check_str(scene.name, "name")
    check_str(scene.description, "description")
    if not isinstance(scene.objects, (tuple, list)):
        raise _err("objects", scene.objects, "must be a sequence of shapes")
    if not isinstance(scene.emitters, (tuple, list)):
        raise _err("emitters", scene.emitters, "must be a sequence of emitters")
    if check_objects:
        for i, s in enumerate(scene.objects):
            validate_shape(s, f"objects[{i}]")
    for i, e in enumerate(scene.emitters):
        validate_emitter(e, f"emitters[{i}]")
    validate_bounds(scene.bounds)
    validate_spads(scene.spads)
    if not isinstance(scene.laser, LaserDevice):
        raise _err("laser", scene.laser, "must be a laser device table")
    check_point(scene.laser.origin, "laser.origin")
    check_point(scene.laser.target, "laser.target")
    if tuple(scene.laser.origin) == tuple(scene.laser.target):
        raise _err("laser.target", scene.laser.target, "equals laser.origin: the laser needs "
                                                        "a direction")
    validate_spread(scene.laser, scene.capture)
    if not isinstance(scene.sensor, SensorDevice):
        raise _err("sensor", scene.sensor, "must be a sensor device table")
    check_point(scene.sensor.origin, "sensor.origin")
    validate_capture(scene.capture)
    validate_reconstruction(scene.reconstruction)

    if scene.wall is None:
        if not scene.emitters:
            raise _err("wall", False, "a scene without a relay wall needs at least one emitter",
                       fix="add an [[emitters]] table or a [wall]")
        return
    validate_wall(scene.wall)
    w = scene.wall
    sp = scene.spads
    pts = (("spads.start", sp.start), ("spads.end", sp.end)) if sp.points is None else \
        tuple((f"spads.points[{i}]", p) for i, p in enumerate(sp.points))
    for path, p in pts:
        if _dist_to_segment(p, w.p0, w.p1) > ON_WALL_TOLERANCE_M:
            raise _err(path, p, f"is not on the relay wall {list(w.p0)}–{list(w.p1)}",
                       fix="SPAD points must lie on the wall segment")
    if scene.capture.laser_points is not None:
        for i, p in enumerate(scene.capture.laser_points):
            if _dist_to_segment(p, w.p0, w.p1) > ON_WALL_TOLERANCE_M:
                raise _err(f"capture.laser_points[{i}]", p,
                           f"is not on the relay wall {list(w.p0)}–{list(w.p1)}")
    half = 0.5 * spad_spacing_m(sp)
    r = scene.capture.capture_radius_m
    if r > half * (1 + 1e-9):
        raise _err("capture.capture_radius_m", r,
                   f"must be at most half the SPAD spacing ({half:.6g} m) so that SPAD discs "
                   f"do not overlap", fix=f"set capture_radius_m <= {half:.6g}")


# --------------------------------------------------------------------------------------------
# Physically suspicious scenes (warnings, not errors)
# --------------------------------------------------------------------------------------------

#: Distance (metres) within which a hidden segment counts as lying on the relay wall.
ON_WALL_WARN_M = 1e-5


class SceneWarning(UserWarning):
    """A valid scene that is probably not what was meant (geometry on the wall, a blocked
    device)."""


def _segments_cross(a, b, p, q, eps: float = 1e-9):
    """Mask (len(a) x len(p)): segment a[i]→b[i] crosses p[j]→q[j] strictly inside both."""
    a = np.asarray(a, float)[:, None, :]
    b = np.asarray(b, float)[:, None, :]
    p = np.asarray(p, float)[None, :, :]
    q = np.asarray(q, float)[None, :, :]
    r, s = b - a, q - p
    den = r[..., 0] * s[..., 1] - r[..., 1] * s[..., 0]
    ap = p - a
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ap[..., 0] * s[..., 1] - ap[..., 1] * s[..., 0]) / den
        u = (ap[..., 0] * r[..., 1] - ap[..., 1] * r[..., 0]) / den
    return (np.abs(den) > 1e-300) & (t > eps) & (t < 1 - eps) & (u >= 0) & (u <= 1)


def suspicious_scene_notes(scene: Scene, soup, spads, laser_spots, laser_origin,
                           sensor_origin) -> list:
    """Messages about a valid but physically suspicious NLOS scene.

    * hidden geometry lying on the relay wall (collinear with it and overlapping it): the
      estimators treat the wall specially, so such a segment is ignored by ``connect`` and
      shadows the capture discs of ``vicinity``;
    * the device legs (laser origin → laser spots, SPADs → sensor origin) cross hidden
      geometry: those legs are not traced for occlusion (REFERENCE: first and last bounce), so
      a laser enclosed by a box still lights the wall.

    ``soup``: the hidden segments (:func:`refnlos.scene.geometry.flatten_scene`, without the
    wall); the points are those of the traced scene (same frame as ``soup``).
    """
    notes = []
    w = scene.wall
    if w is None or len(soup) == 0:
        return notes
    p0 = np.asarray(soup.p0, float)
    p1 = np.asarray(soup.p1, float)
    # the wall in the soup's frame: the SPAD points lie on it
    sp = np.asarray(spads, float).reshape(-1, 2)
    w0 = np.asarray(w.p0, float)
    w1 = np.asarray(w.p1, float)
    shift = sp[0] - _project(sp[0], w0, w1) if len(sp) else np.zeros(2)
    w0, w1 = w0 + shift, w1 + shift
    t = w1 - w0
    L = float(np.hypot(*t))
    if L > 0:
        t = t / L
        n = np.array([-t[1], t[0]])
        d0 = np.abs((p0 - w0) @ n)
        d1 = np.abs((p1 - w0) @ n)
        s0 = (p0 - w0) @ t
        s1 = (p1 - w0) @ t
        lo, hi = np.minimum(s0, s1), np.maximum(s0, s1)
        on = (d0 <= ON_WALL_WARN_M) & (d1 <= ON_WALL_WARN_M) & (hi > 1e-9) & (lo < L - 1e-9) \
            & (hi - lo > 1e-9)
        if np.any(on):
            notes.append(f"{int(on.sum())} hidden segment(s) lie on the relay wall (e.g. "
                         f"{p0[on][0].round(6).tolist()}–{p1[on][0].round(6).tolist()}): the "
                         "capture estimators treat wall hits specially, so this geometry is "
                         "ignored or shadows the SPADs; move it off the wall")
    legs = [("laser", np.repeat(np.asarray(laser_origin, float).reshape(1, 2),
                                len(laser_spots), 0), np.asarray(laser_spots, float)),
            ("sensor", np.repeat(np.asarray(sensor_origin, float).reshape(1, 2), len(sp), 0),
             sp)]
    for name, a, b in legs:
        if len(a) == 0:
            continue
        step = max(1, 4_000_000 // max(1, len(p0)))
        blocked = np.zeros(len(a), bool)
        for i in range(0, len(a), step):
            blocked[i:i + step] = _segments_cross(a[i:i + step], b[i:i + step], p0, p1).any(1)
        if blocked.any():
            notes.append(f"the {name} device's line of sight to {int(blocked.sum())} of "
                         f"{len(a)} wall point(s) crosses hidden geometry; device legs are not "
                         f"traced for occlusion, so the capture still counts that light (is "
                         f"the {name} enclosed?)")
    return notes


def _project(p, a, b):
    t = b - a
    L2 = float(t @ t)
    u = 0.0 if L2 == 0 else float((p - a) @ t) / L2
    return a + u * t


def validate_reconstruction_kwargs(kwargs: dict) -> None:
    """Check the keyword arguments of :func:`refnlos.reconstruct` that are also scene-file
    fields (camera, filter, wavelength_m, sigma_m, resolution, extent, gate_time_m,
    log_size_px, log_sigma_px) with the scene file's rules and messages, and ``cycles``."""
    import dataclasses

    names = {f.name for f in dataclasses.fields(ReconstructionSettings)}
    given = {k: v for k, v in kwargs.items() if k in names and v is not None}
    for k in ("resolution", "extent"):
        if k in given and isinstance(given[k], (list, tuple)):
            given[k] = tuple(v.item() if hasattr(v, "item") else v for v in given[k])
    validate_reconstruction(dataclasses.replace(ReconstructionSettings(), **given))
    if kwargs.get("cycles") is not None:
        check_positive(kwargs["cycles"], "reconstruction.cycles",
                       "a positive number of cycles", "4")
