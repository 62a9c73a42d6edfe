"""Generated scene families: hidden geometry made from a few parameters and a seed.

Every family returns a tuple of :mod:`refnlos.scene.model` shapes plus a ``info`` dict of the
numbers a metric needs (e.g. the two patch centres of a resolution target). The relay wall,
SPADs and devices are those of the default :class:`~refnlos.scene.model.Scene` (wall x = 1.2 m,
normal −x) unless the study overrides them; all lengths in metres.

- ``random_segments``: ``count`` diffuse segments with centres uniform in ``region`` =
  (x0, x1, y0, y1), lengths uniform in ``length_m`` = (min, max), orientations uniform in
  [0, 180°), from ``numpy.random.default_rng(seed)``.
- ``resolution_target``: two diffuse patches (segments of length ``patch_m`` parallel to the
  wall, i.e. along y) centred at ``center`` ± (0, separation_m / 2).
- ``letter``: the stroke outline of a capital letter (``L``, ``T``, ``E``, ``F``, ``H``, ``I``,
  ``U``, ``V``, ``X``, ``Z``) of height ``size_m`` centred at ``center``, one diffuse segment per
  stroke; strokes are drawn in the (depth, lateral) = (x, y) plane with the letter's up = +y.

User generators are named ``package.module:function`` (resolved like user methods, see
:func:`refnlos.compare.methods.resolve_method`) and called as ``function(seed=..., **params)``;
they return ``(shapes, info)`` like the built-ins, a full :class:`Scene`, or ``(Scene, info)``
(:func:`build_family` accepts them wherever it accepts a built-in name).
"""
from __future__ import annotations

import math
import typing
from typing import Any, Callable, Dict, Tuple

import numpy as np

from ..scene.model import Diffuse, Scene, Segment, Shape

#: The hidden-scene shape classes a family may return.
SHAPE_TYPES = typing.get_args(Shape)

FAMILIES = ("random_segments", "resolution_target", "letter")

# Unit strokes of the letters on a [-0.5, 0.5] × [-0.5, 0.5] box (x right, y up), then mapped
# to (depth x, lateral y) = (center_x + u·0.6·size, center_y + v·size).
_LETTERS: Dict[str, Tuple[Tuple[Tuple[float, float], Tuple[float, float]], ...]] = {
    "L": (((-0.5, 0.5), (-0.5, -0.5)), ((-0.5, -0.5), (0.5, -0.5))),
    "T": (((-0.5, 0.5), (0.5, 0.5)), ((0.0, 0.5), (0.0, -0.5))),
    "E": (((-0.5, 0.5), (-0.5, -0.5)), ((-0.5, 0.5), (0.5, 0.5)), ((-0.5, 0.0), (0.3, 0.0)),
          ((-0.5, -0.5), (0.5, -0.5))),
    "F": (((-0.5, 0.5), (-0.5, -0.5)), ((-0.5, 0.5), (0.5, 0.5)), ((-0.5, 0.0), (0.3, 0.0))),
    "H": (((-0.5, 0.5), (-0.5, -0.5)), ((0.5, 0.5), (0.5, -0.5)), ((-0.5, 0.0), (0.5, 0.0))),
    "I": (((0.0, 0.5), (0.0, -0.5)),),
    "U": (((-0.5, 0.5), (-0.5, -0.5)), ((-0.5, -0.5), (0.5, -0.5)), ((0.5, -0.5), (0.5, 0.5))),
    "V": (((-0.5, 0.5), (0.0, -0.5)), ((0.0, -0.5), (0.5, 0.5))),
    "X": (((-0.5, 0.5), (0.5, -0.5)), ((-0.5, -0.5), (0.5, 0.5))),
    "Z": (((-0.5, 0.5), (0.5, 0.5)), ((0.5, 0.5), (-0.5, -0.5)), ((-0.5, -0.5), (0.5, -0.5))),
}
LETTERS = tuple(_LETTERS)


def _pair(value, name):
    try:
        a, b = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: {value!r} must be a pair of numbers (metres)")
    return a, b


#: most segments of one random_segments scene (the Bunny has 779; a study or dataset scene
#: beyond this would spend its memory and time building geometry, #35)
MAX_RANDOM_SEGMENTS = 10_000


def random_segments(count: int = 3, region=(0.3, 0.9, -0.4, 0.4), length_m=(0.1, 0.3),
                    albedo: float = 0.5, seed: int = 0):
    """``count`` random diffuse segments (module docstring). Returns (shapes, info)."""
    if isinstance(count, bool) or not isinstance(count, (int, float)) or \
            int(count) != count or count < 1:
        raise ValueError(f"count: {count!r} must be an integer >= 1")
    if count > MAX_RANDOM_SEGMENTS:
        raise ValueError(f"count: {count!r} segments is more than {MAX_RANDOM_SEGMENTS} per "
                         "random scene; use fewer segments (or a scene file for a large scene)")
    x0, x1, y0, y1 = (float(v) for v in region)
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"region: {tuple(region)!r} must be (x0, x1, y0, y1) with x1 > x0, "
                         "y1 > y0")
    lmin, lmax = _pair(length_m, "length_m")
    if not (0 < lmin <= lmax):
        raise ValueError(f"length_m: {(lmin, lmax)!r} must satisfy 0 < min <= max")
    rng = np.random.default_rng(int(seed))
    shapes = []
    for _ in range(int(count)):
        c = rng.uniform([x0, y0], [x1, y1])
        L = rng.uniform(lmin, lmax)
        a = rng.uniform(0.0, math.pi)
        d = 0.5 * L * np.array([math.cos(a), math.sin(a)])
        shapes.append(Segment(tuple(map(float, c - d)), tuple(map(float, c + d)),
                              Diffuse(float(albedo))))
    return tuple(shapes), {}


def resolution_target(separation_m: float = 0.1, center=(0.6, 0.0), patch_m: float = 0.04,
                      albedo: float = 0.5, seed: int = 0):
    """Two patches at lateral separation ``separation_m`` (centre to centre). Returns
    (shapes, info) with ``info["targets"]`` = the two patch centres."""
    d = float(separation_m)
    w = float(patch_m)
    if not (d > 0 and w > 0):
        raise ValueError(f"separation_m / patch_m: {d!r} / {w!r} must be positive lengths")
    if w >= d:
        raise ValueError(f"patch_m: {w} m must be smaller than separation_m = {d} m (the "
                         "patches would touch)")
    cx, cy = _pair(center, "center")
    shapes, targets = [], []
    for sgn in (-1.0, 1.0):
        y = cy + sgn * d / 2
        shapes.append(Segment((cx, y - w / 2), (cx, y + w / 2), Diffuse(float(albedo))))
        targets.append((cx, y))
    return tuple(shapes), {"targets": targets, "separation_m": d}


def letter(letter: str = "L", center=(0.6, 0.0), size_m: float = 0.4, albedo: float = 0.5,
           seed: int = 0):
    """The stroke outline of a capital letter. Returns (shapes, info)."""
    key = str(letter).upper()
    if key not in _LETTERS:
        raise ValueError(f"letter: {letter!r} is not one of {LETTERS}")
    if not size_m > 0:
        raise ValueError(f"size_m: {size_m!r} must be a positive length")
    cx, cy = _pair(center, "center")
    s = float(size_m)
    shapes = tuple(Segment((cx + 0.6 * s * u0, cy + s * v0), (cx + 0.6 * s * u1, cy + s * v1),
                           Diffuse(float(albedo)))
                   for (u0, v0), (u1, v1) in _LETTERS[key])
    return shapes, {}


_BUILDERS = {"random_segments": random_segments, "resolution_target": resolution_target,
             "letter": letter}


def is_generator(family) -> bool:
    """``family`` names a user generator (``package.module:function``), not a built-in."""
    return isinstance(family, str) and ":" in family


def resolve_generator(family: str, where: str = "family") -> Callable:
    """The callable of a built-in family or of a user generator ``package.module:function``.

    Resolution of ``module:function`` is :func:`refnlos.compare.methods.resolve_method`'s;
    errors are :class:`ValueError` naming ``where`` and the fix.
    """
    if family in _BUILDERS:
        return _BUILDERS[family]
    if not is_generator(family):
        raise ValueError(f"{where}: {family!r} is not one of {list(FAMILIES)} and not a user "
                         "generator 'package.module:function'")
    from .methods import MethodError, resolve_method

    try:
        return resolve_method(family)
    except MethodError as e:
        msg = str(e)
        if msg.startswith("method: "):
            msg = msg[len("method: "):]
        raise ValueError(f"{where}: {msg}") from None


def family_params(family: str):
    """Names of the parameters of ``family`` (a built-in or a user generator; for validating
    study and dataset files). A generator taking ``**kwargs`` lists only its named ones."""
    import inspect

    fn = resolve_generator(family)
    try:
        sig = inspect.signature(fn)
    except (TypeError, ValueError):   # a builtin/extension callable without a signature
        return ()
    return tuple(n for n, p in sig.parameters.items()
                 if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY))


def family_defaults(family: str) -> Dict[str, Any]:
    """The default values of the parameters of ``family`` (those that have one, ``seed``
    excluded)."""
    import inspect

    try:
        sig = inspect.signature(resolve_generator(family))
    except (TypeError, ValueError):
        return {}
    return {n: p.default for n, p in sig.parameters.items()
            if n != "seed" and p.default is not p.empty and
            p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)}


def accepts_any_params(family: str) -> bool:
    """``family``'s callable takes ``**kwargs`` (so any [family] field may be passed)."""
    import inspect

    try:
        sig = inspect.signature(resolve_generator(family))
    except (TypeError, ValueError):
        return True
    return any(p.kind is p.VAR_KEYWORD for p in sig.parameters.values())


def _as_scene(out, family: str, name: str, base: Scene, params: dict):
    """(scene, info) from what a family returned: (shapes, info), a Scene or (Scene, info)."""
    info: Any = {}
    if isinstance(out, tuple) and len(out) == 2 and (
            isinstance(out[1], dict) or out[1] is None) and not isinstance(out[0], dict):
        out, info = out
    info = dict(info or {})
    if isinstance(out, Scene):
        return out, info
    if isinstance(out, (tuple, list)) and out and all(isinstance(s, SHAPE_TYPES) for s in out):
        desc = f"generated family {family} " + ", ".join(f"{k}={v!r}" for k, v in
                                                         sorted(params.items()))
        return base.replace(name=name, objects=tuple(out), description=desc), info
    raise ValueError(
        f"family {family!r} returned {type(out).__name__} {_short(out)}; a family must return "
        "(shapes, info) with shapes a non-empty tuple of refnlos.scene.model shapes (Segment, "
        "Polyline, ...) and info a dict, a Scene, or (Scene, info)")


def _short(x, n=60) -> str:
    r = repr(x)
    return r if len(r) <= n else r[:n - 3] + "..."


def build_family(family: str, name: str, base: Scene | None = None, **params):
    """A :class:`Scene` named ``name`` holding the generated geometry of ``family`` (a
    built-in or a user generator ``package.module:function``) on the setup of ``base``
    (default: the default Scene). A generator that returns a full Scene keeps it as it is.
    Returns (scene, info)."""
    fn = resolve_generator(family)
    out = fn(**params)
    return _as_scene(out, family, name, base if base is not None else Scene(), params)
