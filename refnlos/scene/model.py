"""The scene model: plain, immutable data describing a flatland NLOS (or non-NLOS) scene.

This module imports neither drjit nor mitsuba. Loaders (TOML, Flatland JSON, built-ins) produce a
:class:`Scene`; the transport, imaging and validation code consume it.

Conventions (see ``shared/REFERENCE.md`` §1): lengths in metres, time as optical path length (OPL)
in metres, points are ``(x, y)`` tuples in the flatland plane. Vertex numbering follows Flatland:
x0 = laser device, x1 = laser spot on the relay wall, x2 = first hidden vertex, ... a path captured
at vertex x_k has k bounces.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Optional, Tuple, Union

from ..options import Camera, CaptureMode, Estimator, Filter, LensShape, LightSpread

Point = Tuple[float, float]

# --------------------------------------------------------------------------------------------
# Materials (REFERENCE §3)
# --------------------------------------------------------------------------------------------


# The material dataclasses live in their material modules (refnlos.materials, one module per
# material type, registered once); the scene model re-exports them.
from ..materials import (BK7_SELLMEIER_B, BK7_SELLMEIER_C, Dielectric, Diffuse,  # noqa: E402
                         Mirror, RoughDielectric, RoughMirror)
from ..materials import registry as _materials  # noqa: E402

#: Any registered material dataclass (the built-ins are listed for type checkers).
Material = Union[Diffuse, Mirror, Dielectric, RoughMirror, RoughDielectric]
#: Material type name → dataclass, in kind order: the material registry's live table.
MATERIAL_TYPES = _materials.TYPES


def _canonicalise(obj, **options) -> None:
    """Replace each named string field of a frozen dataclass by its canonical option name
    (:mod:`refnlos.options`); values that are no known name are left unchanged."""
    for name, option in options.items():
        c = option.lookup(getattr(obj, name))
        if c is not None and c != getattr(obj, name):
            object.__setattr__(obj, name, c)


def _kind_of(obj, table: dict, what: str) -> str:
    for name, cls in table.items():
        if type(obj) is cls:
            return name
    raise TypeError(f"not a refnlos {what}: {obj!r}")


def material_kind(material: Material) -> str:
    """The snake_case kind name of a material (``"diffuse"``, ``"rough_mirror"``, ...)."""
    return _materials.of(material).name


# --------------------------------------------------------------------------------------------
# Geometry primitives (all carry their material). Primitives are flattened into line segments
# by :mod:`refnlos.scene.geometry` for the engine.
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Segment:
    """A straight segment from ``p0`` to ``p1`` (two-sided)."""

    p0: Point
    p1: Point
    material: Material = field(default_factory=Diffuse)


@dataclass(frozen=True)
class Polyline:
    """An open chain of segments through ``points``."""

    points: Tuple[Point, ...]
    material: Material = field(default_factory=Diffuse)


@dataclass(frozen=True)
class Polygon:
    """A closed polygon through ``points`` (the last point joins the first)."""

    points: Tuple[Point, ...]
    material: Material = field(default_factory=Diffuse)


@dataclass(frozen=True)
class Box:
    """A solid axis-aligned box [x_min, x_max] × [y_min, y_max], optionally rotated about its
    centre by ``rotation_deg`` (counter-clockwise)."""

    x_min: float
    x_max: float
    y_min: float
    y_max: float
    material: Material = field(default_factory=Diffuse)
    rotation_deg: float = 0.0


@dataclass(frozen=True)
class Circle:
    """A solid circle (disc boundary) of ``radius_m`` around ``center``."""

    center: Point
    radius_m: float
    material: Material = field(default_factory=Diffuse)


LENS_SHAPES = LensShape.values()


@dataclass(frozen=True)
class Lens:
    """A Tantalum-style lens built by CSG of a slab and two circles, optical axis along +x
    before rotation.

    Parameters
    ----------
    shape : one of ``LENS_SHAPES``.
    center : lens centre.
    aperture_m : full height of the lens (along y before rotation).
    thickness_m : thickness on the optical axis (for concave shapes, the thinnest part).
    radius_left_m, radius_right_m : radii of curvature of the two faces (positive numbers;
        the shape decides whether a face bulges out or in; ignored for plano faces).
    rotation_deg : counter-clockwise rotation about ``center``.
    """

    shape: str
    center: Point
    aperture_m: float
    thickness_m: float
    radius_left_m: float = 1.0
    radius_right_m: float = 1.0
    material: Material = field(default_factory=Dielectric)
    rotation_deg: float = 0.0

    def __post_init__(self):
        _canonicalise(self, shape=LensShape)


@dataclass(frozen=True)
class Prism:
    """An equilateral triangular prism of side ``side_m`` centred at ``center``."""

    center: Point
    side_m: float
    material: Material = field(default_factory=Dielectric)
    rotation_deg: float = 0.0


Shape = Union[Segment, Polyline, Polygon, Box, Circle, Lens, Prism]
SHAPE_TYPES = {
    "segment": Segment,
    "polyline": Polyline,
    "polygon": Polygon,
    "box": Box,
    "circle": Circle,
    "lens": Lens,
    "prism": Prism,
}


def shape_kind(shape: Shape) -> str:
    """The kind name of a shape (``"segment"``, ``"box"``, ...)."""
    return _kind_of(shape, SHAPE_TYPES, "shape")


# --------------------------------------------------------------------------------------------
# Emitters for non-NLOS (Tantalum-style) scenes. NLOS scenes use the laser device below.
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PointEmitter:
    """Isotropic point light of total (flatland) power ``power_w``."""

    position: Point
    power_w: float = 1.0


@dataclass(frozen=True)
class ConeEmitter:
    """Point light emitting uniformly in angle inside a cone of full angle ``spread_rad`` around
    ``direction_deg``."""

    position: Point
    direction_deg: float = 0.0
    spread_rad: float = 0.3 * math.pi
    power_w: float = 1.0


@dataclass(frozen=True)
class BeamEmitter:
    """Collimated beam of width ``width_m`` centred at ``position`` travelling along
    ``direction_deg``."""

    position: Point
    direction_deg: float = 0.0
    width_m: float = 0.1
    power_w: float = 1.0


@dataclass(frozen=True)
class LaserEmitter:
    """A single collimated ray from ``position`` along ``direction_deg``."""

    position: Point
    direction_deg: float = 0.0
    power_w: float = 1.0


@dataclass(frozen=True)
class AreaEmitter:
    """Lambertian (cosine) area light on the segment ``p0``–``p1``, emitting to the side of its
    left normal (rotate p1 − p0 by +90°), or both sides when ``two_sided``."""

    p0: Point
    p1: Point
    power_w: float = 1.0
    two_sided: bool = False


Emitter = Union[PointEmitter, ConeEmitter, BeamEmitter, LaserEmitter, AreaEmitter]
EMITTER_TYPES = {
    "point": PointEmitter,
    "cone": ConeEmitter,
    "beam": BeamEmitter,
    "laser": LaserEmitter,
    "area": AreaEmitter,
}


# --------------------------------------------------------------------------------------------
# NLOS setup: relay wall, SPADs, devices, capture settings
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RelayWall:
    """The relay wall: a segment ``p0``–``p1`` with a material (two-sided for light transport).

    Its ``normal`` (facing the hidden scene and the devices) is the left normal of p0→p1, so the
    default wall from (1.2, −1) to (1.2, 1) has Flatland's normal (−1, 0).
    """

    p0: Point = (1.2, -1.0)
    p1: Point = (1.2, 1.0)
    material: Material = field(default_factory=Diffuse)

    @property
    def length_m(self) -> float:
        return math.hypot(self.p1[0] - self.p0[0], self.p1[1] - self.p0[1])

    @property
    def tangent(self) -> Point:
        L = self.length_m
        return ((self.p1[0] - self.p0[0]) / L, (self.p1[1] - self.p0[1]) / L)

    @property
    def normal(self) -> Point:
        """Unit normal facing the hidden scene: the tangent rotated by +90° (left normal)."""
        tx, ty = self.tangent
        return (-ty, tx)

    def point_at(self, u_m: float) -> Point:
        """The wall point at arc length ``u_m`` from ``p0``."""
        tx, ty = self.tangent
        return (self.p0[0] + u_m * tx, self.p0[1] + u_m * ty)


@dataclass(frozen=True)
class SpadArray:
    """The sensed points x_s on the relay wall.

    Either ``count`` SPADs at the centres of equal cells of the segment ``start``–``end`` (points
    on the wall; Flatland's ``spad_boundaries`` [−0.5, 0.5] on the default wall is
    start = (1.2, −0.5), end = (1.2, 0.5)), or an explicit list ``points``.
    """

    count: int = 64
    start: Point = (1.2, -0.5)
    end: Point = (1.2, 0.5)
    points: Optional[Tuple[Point, ...]] = None

    def positions(self) -> Tuple[Point, ...]:
        """The SPAD points x_s (metres)."""
        if self.points is not None:
            return tuple(self.points)
        n = self.count
        return tuple(
            (
                self.start[0] + (i + 0.5) / n * (self.end[0] - self.start[0]),
                self.start[1] + (i + 0.5) / n * (self.end[1] - self.start[1]),
            )
            for i in range(n)
        )

    @property
    def n_spads(self) -> int:
        return len(self.points) if self.points is not None else self.count

    @property
    def spacing_m(self) -> float:
        """Distance between neighbouring SPAD points (the minimum, for an explicit list)."""
        pts = self.positions()
        if len(pts) < 2:
            return math.inf
        return min(math.dist(a, b) for a, b in zip(pts[:-1], pts[1:]))


LIGHT_SPREADS = LightSpread.values()


@dataclass(frozen=True)
class LaserDevice:
    """The light device x0 and the point it aims at (the laser spot x1 on the wall, for a single
    capture).

    ``spread`` is how it emits (Flatland's ``light_source.spread``, :class:`LightSpread`):
    ``laser`` (default) is one ray from ``origin`` to ``target``; the others start each light
    path with a ray drawn from the device, aimed at ``target``, and vertex x1 is wherever that
    ray first hits (the wall or a hidden object):

    - ``point``: isotropic from ``origin`` (uniform in angle over 2π);
    - ``cone``: from ``origin``, uniform in angle over the full angle ``spread_rad`` about the aim
      (Flatland: 0.3π);
    - ``beam``: collimated along the aim, uniform across ``width_m`` (Flatland: 0.4 m) centred
      at ``origin``;
    - ``area``: a Lambertian (cosine) strip of width ``width_m`` centred at ``origin``, facing
      the aim (Flatland samples it uniform in angle over π; refnlos emits the physical cosine
      distribution, as its ``AreaEmitter`` does).

    H is normalised per unit emitted power whatever the spread (REFERENCE §2); Flatland's
    per-spread display powers (0.1, 0.03, 0.03, 0.05, 0.1) are not applied. Only ``single``
    captures allow a spread other than ``laser`` (confocal and exhaustive captures move a laser
    spot), and the imaging of such a capture drops the device → spot distance (δ = 0), as
    Flatland's backprojection does.
    """

    origin: Point = (0.0, -0.6)
    target: Point = (1.1988720173535785, 0.0)
    spread: str = "laser"
    spread_rad: float = 0.3 * math.pi
    width_m: float = 0.4

    def __post_init__(self):
        _canonicalise(self, spread=LightSpread)

    @property
    def is_laser(self) -> bool:
        """One ray at the laser spot (``spread == "laser"``)."""
        return self.spread == LightSpread.LASER.value


@dataclass(frozen=True)
class SensorDevice:
    """The SPAD sensor device x_s0 (it focuses on the SPAD points; no 1/r, no sensor cosine)."""

    origin: Point = (0.0, -0.6)


CAPTURE_MODES = CaptureMode.values()
ESTIMATORS = Estimator.values()


@dataclass(frozen=True)
class CaptureSettings:
    """How H is recorded.

    Parameters
    ----------
    mode : ``single`` (one laser spot, H[s, t]), ``confocal`` (spot = each SPAD, H[s, t]) or
        ``exhaustive`` (every laser spot × every SPAD, H[l, s, t]).
    delta_t_m : bin width in OPL metres (> 0).
    t_start_m : OPL of the start of bin 0 (metres).
    n_bins : number of time bins N_t.
    bounce_min, bounce_max : recorded bounce window [min, max] (vertex index of the captured wall
        vertex, Flatland's ``bounces_saved``).
    first_and_last : whether |x0 − x1| and |x_s − x_s0| are part of the recorded time.
    estimator : ``auto`` (default: bounce-3 quadrature + connection for the other orders),
        ``vicinity`` (Flatland), ``connect`` (deterministic connection to every SPAD) or
        ``deterministic`` (quadrature for the low orders + Monte Carlo for the rest).
    capture_radius_m : vicinity estimator radius r (at most half the SPAD spacing).
    samples : light paths traced per laser spot.
    seed : random seed.
    laser_points : laser spots for exhaustive captures (default: the SPAD points).
    rel_error : optional accuracy target in (0, 1): stop the render once the estimated relative
        standard error of H reaches it (``samples`` is then the most paths per spot;
        :func:`refnlos.transport.render`'s ``rel_error``).
    """

    mode: str = "single"
    delta_t_m: float = 0.003
    t_start_m: float = 0.0
    n_bins: int = 3333
    bounce_min: int = 3
    bounce_max: int = 11
    first_and_last: bool = True
    estimator: str = "auto"
    capture_radius_m: float = 0.0035
    samples: int = 1_000_000
    seed: int = 0
    laser_points: Optional[Tuple[Point, ...]] = None
    rel_error: Optional[float] = None

    def __post_init__(self):
        # Aliases ("non-confocal", ...) become the canonical names of refnlos.options; an
        # unknown name is kept for validate_scene to report with the allowed values.
        _canonicalise(self, mode=CaptureMode, estimator=Estimator)

    @property
    def t_max_m(self) -> float:
        """OPL at the end of the last bin."""
        return self.t_start_m + self.n_bins * self.delta_t_m


CAMERA_MODELS = Camera.values()
FILTERS = Filter.values()


@dataclass(frozen=True)
class ReconstructionSettings:
    """Imaging parameters carried by a scene file (Flatland's ``reconstruction`` block).

    ``resolution`` is (width, height) in voxels over ``extent`` = (x0, x1, y0, y1) metres;
    ``gate_time_m`` is the time-gated camera's t_g (OPL metres); phasor ``wavelength_m`` and
    ``sigma_m`` in metres; LoG ``log_size_px`` and ``log_sigma_px`` in pixels.
    """

    camera: str = "confocal"
    filter: str = "phasor"
    resolution: Tuple[int, int] = (910, 512)
    extent: Tuple[float, float, float, float] = (-1.78, 1.78, -1.0, 1.0)
    gate_time_m: float = 0.0
    wavelength_m: float = 0.03
    sigma_m: float = 0.03
    log_size_px: int = 45
    log_sigma_px: float = 1.5

    def __post_init__(self):
        _canonicalise(self, camera=Camera, filter=Filter)


@dataclass(frozen=True)
class SceneBounds:
    """The absorbing scene box: rays leaving it are terminated. Flatland's is centred at the
    origin with half-size (1.79, 1.0)."""

    center: Point = (0.0, 0.0)
    half_size: Point = (1.79, 1.0)


@dataclass(frozen=True)
class Scene:
    """A complete flatland scene: hidden geometry plus the NLOS setup (or free emitters).

    ``objects`` are the hidden-scene shapes (the relay wall is separate). An NLOS scene has a
    ``wall``, ``spads``, ``laser`` and ``sensor``; a non-NLOS (Tantalum-style) scene has
    ``emitters`` and may have no wall (``wall = None``).
    """

    name: str = "scene"
    objects: Tuple[Shape, ...] = ()
    wall: Optional[RelayWall] = field(default_factory=RelayWall)
    spads: SpadArray = field(default_factory=SpadArray)
    laser: LaserDevice = field(default_factory=LaserDevice)
    sensor: SensorDevice = field(default_factory=SensorDevice)
    capture: CaptureSettings = field(default_factory=CaptureSettings)
    reconstruction: ReconstructionSettings = field(default_factory=ReconstructionSettings)
    emitters: Tuple[Emitter, ...] = ()
    bounds: SceneBounds = field(default_factory=SceneBounds)
    description: str = ""

    @property
    def is_nlos(self) -> bool:
        return self.wall is not None

    def replace(self, **changes) -> "Scene":
        """A copy with the given top-level fields replaced."""
        import dataclasses

        return dataclasses.replace(self, **changes)

    def with_capture(self, **changes) -> "Scene":
        """A copy whose capture settings have the given fields replaced."""
        import dataclasses

        return dataclasses.replace(self, capture=dataclasses.replace(self.capture, **changes))
