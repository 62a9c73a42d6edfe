"""Validation of the messages the studio page sends, and the scene <-> message conversion.

Every message is one JSON object with a ``type``; each is checked here before the engine sees it,
and every failure is a :class:`MessageError` with one line naming the field and the fix (the
page shows it; the server keeps running). Scenes travel as the dictionary of a refnlos TOML scene
file (what :func:`refnlos.scene.toml_io.scene_from_dict` reads) and are validated exactly like a
scene file. The page never names a file on the server, and the studio builds scenes with **no
file access at all**:

- object types are canonicalised exactly as the loader does
  (:func:`refnlos.scene.toml_io.canonical_type_name`: ``"Segments CSV"``, ``"segments-csv"`` and
  ``" segments_csv"`` are all ``segments_csv``) and only the inline types
  (:data:`INLINE_OBJECT_TYPES`) pass; ``segments_csv`` (which reads a path), or any other type,
  is refused before the loader sees the scene;
- the whole build runs under :func:`no_file_access`: an ``open`` of anything but a built-in
  scene file or a Python module (a lazy import) raises :class:`ServerFileRefused` in that
  thread *before* the file is opened, so no FIFO can block, no device file can be read, no
  file's existence can be probed, and no error can echo a file's contents;
- uploads carry their text.

Every message gets an answer: :func:`parse_message` raises only :class:`MessageError` (a
malformed number, an unhashable type, a loader bug: all become one-line errors; unexpected ones
are logged on the server's stderr too).

Messages from the page
----------------------
``{"type": "scene", "seq": int, "scene": {...}}``  the edited scene (full)
``{"type": "open", "seq": int, "name": str}``      a built-in scene by name
``{"type": "upload", "seq": int, "filename": str, "text": str}``  a .toml or Flatland .json
``{"type": "facet", "seq": int, "scene": {...}, "object": int | null, "feature_size_m": float}``
                                                   Flatland's facets (zig-zags of the feature
                                                   size, :mod:`refnlos.scene.facets`) on one
                                                   object of the scene (null: every object);
                                                   answered with the faceted scene
``{"type": "view", "fluence": bool, "phase": bool, "overlay": bool}``  what the frames carry
                                                   besides H and image (``overlay``: the true
                                                   hidden geometry; optional)
``{"type": "stop"}``                                stop the running render (and an image
                                                   being computed)
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import re
import stat
import sys
import threading
import traceback
from typing import Any, Dict

import numpy as np

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from ..scene import builtin_names, dumps_toml, scenes_dir
from ..scene.errors import SceneError, did_you_mean
from ..scene.flatland_json import loads_flatland_json
from ..scene.model import Scene, Segment
from ..scene.validate import MAX_COORDINATE_M, MAX_POINTS
from ..scene.toml_io import SHAPE_KEYS as _SHAPE_KEYS, scene_from_dict
from ..scene.toml_io import canonical_type_name   # the loader's own normalisation

__all__ = ["MessageError", "ServerFileRefused", "studio_builtins", "message_type",
           "MAX_MESSAGE_BYTES", "MAX_SAMPLES_STUDIO", "MAX_VOXELS_STUDIO", "MAX_H_ENTRIES_STUDIO",
           "MIN_DELTA_T_M_STUDIO", "MAX_SHAPES_STUDIO", "MAX_NUMBER_DIGITS",
           "INLINE_OBJECT_TYPES", "parse_message", "no_file_access", "check_studio_limits",
           "scene_to_message", "scene_from_message", "scene_from_upload"]

#: Largest message accepted (bytes of the JSON text): a scene of ~400 000 segments.
MAX_MESSAGE_BYTES = 16 * 1024 * 1024
#: Messages up to this size are peeked at (type only) in the event loop, larger ones only in a
#: worker thread.
PEEK_BYTES = 1 << 20
#: Largest ``capture.samples`` the studio renders (paths per laser spot; the CLI has no cap, but
#: a browser session should end on its own).
MAX_SAMPLES_STUDIO = 10 ** 10
#: Per-tab limits of the studio (the CLI has none of these): they bound one engine call, so
#: that no tab holds the engine long (other tabs' frames wait for it) and no frame is huge.
#: Largest reconstruction grid (voxels; 2048 x 2048 images in ~0.3 s on 2 cores, a 16 MiB
#: float32 frame; the page offers up to 1821 x 1024).
MAX_VOXELS_STUDIO = 1 << 22
#: Largest H (laser rows x SPADs x time bins; 2^26 float32 entries = 256 MiB).
MAX_H_ENTRIES_STUDIO = 1 << 26
#: Smallest time bin (m): the page's slider starts at 5e-4 m; a bin below ~1e-38 m is an
#: infinite 1/Δt in float32 (the engine then divides by zero), and the bounce-3 quadrature
#: cuts the hidden curves into cells of Δt/8.
MIN_DELTA_T_M_STUDIO = 1e-5
#: Most shapes (after ``segments`` objects expand).
MAX_SHAPES_STUDIO = 100_000
#: Longest number in a message or an upload (digits): Python refuses to convert integers of
#: more than 4300 digits (a ValueError, not a JSON error); 10**400 (401 digits) still reaches
#: the loader, which names the field.
MAX_NUMBER_DIGITS = 1000

_TYPES = {
    "scene": {"type", "seq", "scene"},
    "open": {"type", "seq", "name"},
    "upload": {"type", "seq", "filename", "text"},
    "facet": {"type", "seq", "scene", "object", "feature_size_m"},
    "view": {"type", "fluence", "phase", "overlay"},
    "stop": {"type"},
}
#: The object types a studio scene may use: those whose data is inline. Everything else the
#: loader knows (``segments_csv``: a path on the server) is refused, whatever its spelling.
INLINE_OBJECT_TYPES = tuple(t for t in ("segment", "segments", "polyline", "polygon", "box",
                                        "circle", "lens", "prism") if t in _SHAPE_KEYS)


class MessageError(ValueError):
    """A malformed, oversized or out-of-range message (one line naming the field); ``seq`` is
    the message's sequence number when it was read before the error (else None)."""

    seq = None


def studio_builtins() -> list:
    """The built-in scenes the studio opens (all: scenes without a relay wall show their
    fluence only)."""
    return list(builtin_names())


class ServerFileRefused(Exception):
    """Raised inside :func:`no_file_access` by an attempt to open a file (before it is
    opened). Deliberately not an OSError: no loader turns it into "cannot read the file"."""


def _short(v: Any, limit: int = 40) -> str:
    r = repr(v)
    return r if len(r) <= limit else r[:limit - 3] + "..."


def _check_objects(data: Dict[str, Any], where: str) -> None:
    """Refuse every object whose type, canonicalised as the loader does, is not inline data
    (the loader never sees it)."""
    objs = data.get("objects", [])
    if not isinstance(objs, list):
        return  # scene_from_dict names the type error
    for i, o in enumerate(objs):
        if not isinstance(o, dict) or "type" not in o:
            continue   # the loader names it (no type: no file)
        t = o["type"]
        if not isinstance(t, str):
            raise MessageError(f"{where}: objects[{i}].type = {_short(t)}: must be a string, "
                               f"one of {', '.join(INLINE_OBJECT_TYPES)}")
        kind = canonical_type_name(t)
        if kind in INLINE_OBJECT_TYPES:
            continue
        if kind in _SHAPE_KEYS:
            raise MessageError(
                f"{where}: objects[{i}].type = {_short(t)} reads a file on the server, which "
                "the studio does not allow: list the segments inline "
                "(type = \"segments\", segments = [[x1, y1, x2, y2], ...])")
        guess = did_you_mean(t, INLINE_OBJECT_TYPES)
        raise MessageError(f"{where}: objects[{i}].type = {_short(t)} is not a known object "
                           f"type (one of {', '.join(INLINE_OBJECT_TYPES)})"
                           + (f"; did you mean '{guess}'?" if guess else ""))



# --------------------------------------------------------------------------------------------
# No file access while a scene is built
# --------------------------------------------------------------------------------------------

_GUARD = threading.local()
_HOOK_LOCK = threading.Lock()
_HOOKED = False
_MODULE_FILE = re.compile(r"\.(py|pyc|so|pyd)$")


def _allowed_open(path) -> bool:
    """Opens allowed inside :func:`no_file_access`: Python modules (a lazy import, its
    ``__pycache__``), the regular files of the built-in scene folder, and a file object on a
    descriptor that is already open (``os.fdopen(fd)``: the loader's ``segments_csv`` reader
    opens with ``os.open``, which this check saw by its path, then wraps the descriptor; no
    file is opened by it. Refusing it made every built-in with a CSV, the Bunny, fail to
    open from the page's menu)."""
    if isinstance(path, int):
        return not isinstance(path, bool) and path >= 0
    try:
        p = os.fsdecode(path)
    except (TypeError, ValueError):
        return False
    try:
        if _MODULE_FILE.search(p) or f"{os.sep}__pycache__{os.sep}" in p:
            real = os.path.realpath(p)     # a module: only where imports look for one
            return any(os.path.commonpath([os.path.realpath(e or "."), real])
                       == os.path.realpath(e or ".") for e in list(sys.path)
                       if isinstance(e, str))
    except (OSError, ValueError):
        return False
    try:
        root = os.path.realpath(scenes_dir())
        real = os.path.realpath(p)
        return (os.path.commonpath([root, real]) == root
                and stat.S_ISREG(os.stat(real).st_mode))
    except (OSError, ValueError):
        return False


def _audit(event: str, args) -> None:
    if event != "open" or not getattr(_GUARD, "depth", 0):
        return
    if not (args and _allowed_open(args[0])):
        raise ServerFileRefused("the studio opens no files on the server")


@contextlib.contextmanager
def no_file_access():
    """While the block runs, this thread cannot open files: every ``open`` (``open()``,
    ``io.open``, ``os.open``, ``Path.read_text``, ...) other than of a Python module or a
    built-in scene file raises :class:`ServerFileRefused` before the file is opened (a Python
    audit hook, installed once per process; other threads are not affected)."""
    global _HOOKED
    if not _HOOKED:
        with _HOOK_LOCK:
            if not _HOOKED:
                sys.addaudithook(_audit)
                _HOOKED = True
    _GUARD.depth = getattr(_GUARD, "depth", 0) + 1
    try:
        yield
    finally:
        _GUARD.depth -= 1


# --------------------------------------------------------------------------------------------
# The studio's per-tab limits
# --------------------------------------------------------------------------------------------

def check_studio_limits(scene: Scene, where: str) -> Scene:
    """``scene`` when it is within the studio's per-tab limits (samples, time bin, H size,
    grid, shapes), else a :class:`MessageError` naming the field."""
    c = scene.capture
    if c.samples > MAX_SAMPLES_STUDIO:
        raise MessageError(f"{where}: capture.samples = {c.samples} is more than the "
                           f"studio renders ({MAX_SAMPLES_STUDIO:.0e} paths per spot): lower it")
    if len(scene.objects) > MAX_SHAPES_STUDIO:
        raise MessageError(f"{where}: objects: {len(scene.objects)} shapes are more than the "
                           f"studio renders per tab ({MAX_SHAPES_STUDIO}): use fewer segments "
                           "(or the command line: refnlos render)")
    if not scene.is_nlos:
        return scene
    if not c.delta_t_m >= MIN_DELTA_T_M_STUDIO:
        raise MessageError(f"{where}: capture.delta_t_m = {c.delta_t_m!r}: the studio renders "
                           f"time bins of at least {MIN_DELTA_T_M_STUDIO:g} m "
                           f"({MIN_DELTA_T_M_STUDIO / 2.99792458e8 * 1e15:.0f} fs): use a "
                           "larger Δt")
    from .budget import h_entries

    n = h_entries(scene)
    if n > MAX_H_ENTRIES_STUDIO:
        from ..runtime.resources import format_bytes

        raise MessageError(
            f"{where}: capture: H of {n} entries ({scene.spads.count} SPADs x {c.n_bins} bins"
            + (f" x {n // (scene.spads.count * c.n_bins)} laser rows" if c.mode == "exhaustive"
               else "") + f") needs {format_bytes(28 * n)} of memory for its render, more "
            f"than the studio renders per tab ({MAX_H_ENTRIES_STUDIO} entries): reduce "
            "capture.n_bins or spads.count")
    _check_extent(scene, where)
    nx, ny = scene.reconstruction.resolution
    if nx * ny > MAX_VOXELS_STUDIO:
        raise MessageError(f"{where}: reconstruction.resolution = [{nx}, {ny}]: {nx * ny} "
                           f"voxels are more than the studio images per frame "
                           f"({MAX_VOXELS_STUDIO} = 2048 x 2048): use a coarser grid")
    return scene



#: The reconstruction's extent must lie within the scene's bounds grown by this many times
#: their half-size on every side (nothing outside the bounds is traced; an extent of -1e6 m
#: made voxels of a kilometre).
EXTENT_BOUNDS_FACTOR = 10.0


def _check_extent(scene: Scene, where: str) -> None:
    b = scene.bounds
    x0, x1, y0, y1 = (float(v) for v in scene.reconstruction.extent)
    hx, hy = (EXTENT_BOUNDS_FACTOR * float(h) for h in b.half_size)
    lo_x, hi_x = b.center[0] - hx, b.center[0] + hx
    lo_y, hi_y = b.center[1] - hy, b.center[1] + hy
    bad = [(name, v, lo, hi) for name, v, lo, hi in
           (("x0", x0, lo_x, hi_x), ("x1", x1, lo_x, hi_x), ("y0", y0, lo_y, hi_y),
            ("y1", y1, lo_y, hi_y)) if not lo <= v <= hi]
    if bad:
        name, v, lo, hi = bad[0]
        raise MessageError(
            f"{where}: reconstruction.extent = [{x0:g}, {x1:g}, {y0:g}, {y1:g}]: {name} = "
            f"{v:g} m is far outside the scene (its bounds are x in "
            f"[{b.center[0] - b.half_size[0]:g}, {b.center[0] + b.half_size[0]:g}] m, y in "
            f"[{b.center[1] - b.half_size[1]:g}, {b.center[1] + b.half_size[1]:g}] m): the "
            f"studio images within [{lo:g}, {hi:g}] m")


def _upload_name(filename: Any) -> str:
    return filename.replace("\\", "/").rsplit("/", 1)[-1][:200] if isinstance(filename, str) \
        else ""


#: Most facets one ``facet`` message may make (all the edges it facets together).
MAX_FACETS_STUDIO = 100_000


def _edge_length(shape) -> float:
    """Total length of the straight edges Flatland's faceting cuts (0 for circles, lenses)."""
    from ..scene.facets import _box_corners, _prism_corners
    from ..scene.model import Box, Polygon, Polyline, Prism

    def chain(pts, closed):
        pts = list(pts) + ([pts[0]] if closed and pts else [])
        return sum(math.dist(a, b) for a, b in zip(pts[:-1], pts[1:]))

    if isinstance(shape, Segment):
        return math.dist(shape.p0, shape.p1)
    if isinstance(shape, Polyline):
        return chain(shape.points, False)
    if isinstance(shape, Polygon):
        return chain(shape.points, True)
    if isinstance(shape, Box):
        return chain(_box_corners(shape), True)
    if isinstance(shape, Prism):
        return chain(_prism_corners(shape), True)
    return 0.0


def scene_faceted(data: Any, index: Any, feature_size_m: Any) -> Scene:
    """The page's scene ``data`` with Flatland's facets (zig-zags of ``feature_size_m``,
    :func:`refnlos.scene.facets.facet_shape`) on its object ``index`` (an index of the page's
    ``objects`` list, a ``segments`` object being one; None: every object), checked like any
    scene."""
    from ..scene.facets import facet_shape
    from ..scene.validate import validate_scene

    scene = scene_from_message(data)
    if isinstance(feature_size_m, bool) or not isinstance(feature_size_m, (int, float)) \
            or not math.isfinite(feature_size_m) or not feature_size_m > 0:
        raise MessageError(f"facet.feature_size_m: {_short(feature_size_m)} must be a positive "
                           "length in metres (e.g. 0.01)")
    ranges, k = [], 0
    for o in data.get("objects") or []:
        n = _expands_to(o)
        ranges.append((k, k + n))
        k += n
    if k != len(scene.objects):      # defensive: the loader expanded differently
        ranges = [(i, i + 1) for i in range(len(scene.objects))]
    if index is not None and (isinstance(index, bool) or not isinstance(index, int)
                              or not 0 <= index < len(ranges)):
        raise MessageError(f"facet.object: {_short(index)} must be an object index "
                           f"0..{len(ranges) - 1} or null (every object)")
    idx = (range(len(scene.objects)) if index is None else range(*ranges[index]))
    objs = list(scene.objects)
    facets = sum(_edge_length(objs[i]) for i in idx) / float(feature_size_m)
    if facets > MAX_FACETS_STUDIO:
        raise MessageError(f"facet.feature_size_m: {feature_size_m:g} m gives about "
                           f"{facets:.3g} facets, more than the studio makes at once "
                           f"({MAX_FACETS_STUDIO}): use a larger feature size")
    try:
        for i in idx:
            objs[i] = facet_shape(objs[i], float(feature_size_m))
        out = scene.replace(objects=tuple(objs))
        validate_scene(out)
    except SceneError as e:
        raise MessageError(f"facet: {e}") from None
    return check_studio_limits(out, "facet")


def _seq(msg: dict) -> int:
    seq = msg.get("seq", 0)
    if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq < 2 ** 53:
        raise MessageError(f"seq: {seq!r} must be a non-negative integer")
    return seq


def message_type(text: Any):
    """The ``type`` of a message up to ``PEEK_BYTES`` that is a JSON object, else None (cheap
    enough for the event loop: JSON decoding only; :func:`parse_message` validates)."""
    if not isinstance(text, (str, bytes, bytearray)) or len(text) > PEEK_BYTES:
        return None
    try:
        msg = json.loads(text)
    except (ValueError, RecursionError):
        return None
    t = msg.get("type") if isinstance(msg, dict) else None
    return t if isinstance(t, str) else None


def _int(text: str) -> int:
    if len(text) > MAX_NUMBER_DIGITS:
        raise MessageError(f"message: a number of {len(text)} digits is longer than the studio "
                           f"reads ({MAX_NUMBER_DIGITS} digits)")
    return int(text)


def _float(text: str) -> float:
    if len(text) > MAX_NUMBER_DIGITS:
        raise MessageError(f"message: a number of {len(text)} characters is longer than the "
                           f"studio reads ({MAX_NUMBER_DIGITS})")
    return float(text)


_LONG_DIGITS = re.compile(r"[0-9_]{%d,}" % (MAX_NUMBER_DIGITS + 1))


def _unexpected(e: BaseException, where: str) -> MessageError:
    """A one-line MessageError for an exception the validation did not expect (logged on the
    server's stderr with its traceback: it is a bug to fix)."""
    if isinstance(e, ServerFileRefused):
        return MessageError(f"{where}: the scene asks the server to read a file, which the "
                            "studio does not allow: list the shapes inline")
    if isinstance(e, RecursionError):
        return MessageError(f"{where}: nested too deeply")
    if isinstance(e, MemoryError):
        return MessageError(f"{where}: too large to read now (out of memory): send a smaller "
                            "scene")
    text = str(e).splitlines()[0] if str(e) else ""
    if "integer string conversion" in text:
        return MessageError(f"{where}: a number has more digits than can be read "
                            f"(at most {MAX_NUMBER_DIGITS})")
    if isinstance(e, ArithmeticError):
        return MessageError(f"{where}: a value is out of the range that can be computed with "
                            f"({type(e).__name__}: {text[:120]}): check the sizes and times")
    try:
        traceback.print_exception(e, file=sys.stderr)
    except Exception:  # noqa: BLE001 - stderr gone
        pass
    return MessageError(f"{where}: could not be read ({type(e).__name__}: {text[:160]})")


def parse_message(text: Any) -> dict:
    """Parse and check one message from the page; never raises anything but
    :class:`MessageError` (see :func:`_parse_message`). The scene is built with no file access
    (:func:`no_file_access`)."""
    try:
        with no_file_access():
            return _parse_message(text)
    except MessageError:
        raise
    except Exception as e:  # noqa: BLE001 - every message gets an answer
        raise _unexpected(e, "message") from None


def _parse_message(text: Any) -> dict:
    """Parse and check one message from the page.

    Parameters
    ----------
    text : str or bytes, the websocket message.

    Returns
    -------
    dict with ``type`` and, per type: ``seq`` (int) and ``scene`` (:class:`Scene`) for
    ``scene``/``open``/``upload``; ``fluence``/``phase`` (bool) for ``view``.

    Raises
    ------
    MessageError : one line naming the field and the fix.
    """
    if isinstance(text, (bytes, bytearray)):
        if len(text) > MAX_MESSAGE_BYTES:
            raise MessageError(f"message: {len(text)} bytes is more than the limit of "
                               f"{MAX_MESSAGE_BYTES} bytes: send a smaller scene")
        try:
            text = bytes(text).decode("utf-8")
        except UnicodeDecodeError:
            raise MessageError("message: is not UTF-8 JSON text") from None
    if not isinstance(text, str):
        raise MessageError(f"message: must be JSON text, not {type(text).__name__}")
    if len(text) > MAX_MESSAGE_BYTES:
        raise MessageError(f"message: {len(text)} characters is more than the limit of "
                           f"{MAX_MESSAGE_BYTES}: send a smaller scene")

    def _no_constants(name):
        raise MessageError(f"message: {name} is not a number (use finite numbers)")

    try:
        msg = json.loads(text, parse_constant=_no_constants, parse_int=_int,
                         parse_float=_float)
    except json.JSONDecodeError as e:
        raise MessageError(f"message: JSON syntax error: {e.msg} (column {e.colno})") from None
    except RecursionError:
        raise MessageError("message: nested too deeply") from None
    if not isinstance(msg, dict):
        raise MessageError("message: must be a JSON object with a \"type\"")
    kind = msg.get("type")
    if not isinstance(kind, str) or kind not in _TYPES:
        raise MessageError(f"type: {_short(kind)} is not one of {', '.join(sorted(_TYPES))}")
    extra = sorted(set(msg) - _TYPES[kind])
    if extra:
        raise MessageError(f"{kind}.{extra[0]}: unknown field (allowed: "
                           f"{', '.join(sorted(_TYPES[kind]))})")
    out: dict = {"type": kind}
    if kind in ("scene", "open", "upload", "facet"):
        out["seq"] = _seq(msg)
    try:
        # (a scene without the word null has no JSON null: the Bunny's 779 rows unscanned)
        _parse_body(kind, msg, out, may_have_null="null" in text)
    except MessageError as e:
        e.seq = out.get("seq")
        raise
    except Exception as e:  # noqa: BLE001 - answered with the message's seq
        err = _unexpected(e, kind)
        err.seq = out.get("seq")
        raise err from None
    return out


def _parse_body(kind: str, msg: dict, out: dict, may_have_null: bool = True) -> None:
    """The type-specific fields of a parsed message, into ``out``."""
    if kind == "scene":
        out["scene"] = scene_from_message(msg.get("scene"), check_null=may_have_null)
    elif kind == "open":
        name = msg.get("name")
        names = studio_builtins()
        if not isinstance(name, str) or name not in names:
            raise MessageError(f"open.name: {_short(name)} is not a built-in scene (one of "
                               f"{', '.join(names)})")
        from ..scene import builtin_scene

        out["scene"] = builtin_scene(name)
    elif kind == "upload":
        out["scene"] = scene_from_upload(msg.get("filename"), msg.get("text"))
        out["filename"] = _upload_name(msg.get("filename"))
    elif kind == "facet":
        out["scene"] = scene_faceted(msg.get("scene"), msg.get("object"),
                                     msg.get("feature_size_m"))
    elif kind == "view":
        for key in ("fluence", "phase", "overlay"):
            v = msg.get(key, False)
            if not isinstance(v, bool):
                raise MessageError(f"view.{key}: {_short(v)} must be true or false")
            out[key] = v


def scene_from_message(data: Any, check_null: bool = True) -> Scene:
    """A :class:`Scene` from the page's scene dictionary (validated like a TOML scene file).

    Large ``segments`` objects (the Bunny's 779 segments: 0.13–0.16 s of the ~0.45 s from an
    edit to its first image) are checked in one vectorised pass (:func:`_segment_rows`) with
    the same rules :func:`scene_from_dict` applies to each row; the rest of the scene (those
    objects' material with one of their rows included) goes through :func:`scene_from_dict`. The
    result is the same Scene; a segments object that fails any rule goes through the loader
    whole, so its error is the loader's (``tests/studio/test_protocol.py``).
    """
    if not isinstance(data, dict):
        raise MessageError("scene: must be an object (a refnlos TOML scene as JSON)")
    if check_null:
        _check_no_null(data, "scene")
    _check_objects(data, "scene")
    objs = data.get("objects")
    fast = {}
    if isinstance(objs, list):
        for i, o in enumerate(objs):
            rows = _segment_rows(o)
            if rows is not None:
                fast[i] = rows
    try:
        if not fast:
            scene = scene_from_dict(data, source="scene")
        else:
            data2 = dict(data)
            data2["objects"] = [dict(o, segments=[o["segments"][0]]) if i in fast else o
                                for i, o in enumerate(objs)]
            scene = scene_from_dict(data2, source="scene")
            out, k = [], 0
            for i, o in enumerate(objs):
                n = 1 if i in fast else _expands_to(o)
                if i in fast:
                    mat = scene.objects[k].material
                    out.extend(Segment(p0=(r[0], r[1]), p1=(r[2], r[3]), material=mat)
                               for r in fast[i])
                else:
                    out.extend(scene.objects[k:k + n])
                k += n
            if k != len(scene.objects):   # defensive: the loader expanded differently
                scene = scene_from_dict(data, source="scene")
            else:
                scene = scene.replace(objects=tuple(out))
    except SceneError as e:
        raise MessageError(str(e)) from None
    return check_studio_limits(scene, "scene")


#: ``segments`` objects with more rows than this take the vectorised check.
FAST_SEGMENT_ROWS = 32


def _expands_to(o) -> int:
    """How many shapes the loader makes of a (valid) object table."""
    if isinstance(o, dict) and o.get("type") == "segments":
        return len(o["segments"])
    return 1


def _segment_rows(o):
    """The rows of a ``segments`` object table as a list of [x1, y1, x2, y2] floats when every
    row passes the loader's per-row rules (4 JSON numbers, finite, within
    ±MAX_COORDINATE_M, distinct end points, a finite normal; ``_shapes`` + ``validate_shape``
    for a Segment), else None (then the loader checks the object and names the error)."""
    if not (isinstance(o, dict) and o.get("type") == "segments"):
        return None
    raw = o.get("segments")
    if not isinstance(raw, list) or not FAST_SEGMENT_ROWS < len(raw) <= MAX_POINTS:
        return None
    num = (int, float)
    for r in raw:
        if type(r) is not list or len(r) != 4:
            return None
        for c in r:
            if type(c) not in num:
                return None
    try:
        a = np.array(raw, dtype=np.float64)
    except (OverflowError, ValueError, TypeError):
        return None
    if a.shape != (len(raw), 4) or not np.all(np.isfinite(a)) \
            or not np.all(np.abs(a) <= MAX_COORDINATE_M):
        return None
    d = a[:, 2:] - a[:, :2]
    if np.any((a[:, 0] == a[:, 2]) & (a[:, 1] == a[:, 3])):
        return None
    with np.errstate(all="ignore"):
        L = np.linalg.norm(d, axis=1)
        n = np.stack([-d[:, 1], d[:, 0]], axis=1) / L[:, None]
    if not (np.all(L > 0) and np.all(np.isfinite(L)) and np.all(np.isfinite(n))):
        return None
    return a.tolist()


def _null_path(obj, path: str = ""):
    """The path of the first JSON ``null`` in ``obj`` (None when there is none)."""
    if obj is None:
        return path or "(the value)"
    if isinstance(obj, dict):
        for k, v in obj.items():
            if v is None or isinstance(v, (dict, list)):
                p = _null_path(v, f"{path}.{k}" if path else str(k))
                if p is not None:
                    return p
    elif isinstance(obj, list):
        if obj and all(type(v) in (int, float) for v in obj[:8]) and None not in obj:
            return None          # a row of numbers (the Bunny's 779 rows: fast)
        for i, v in enumerate(obj):
            if v is None or isinstance(v, (dict, list)):
                p = _null_path(v, f"{path}[{i}]")
                if p is not None:
                    return p
    return None


def _check_no_null(data: dict, where: str) -> None:
    """Refuse JSON ``null`` anywhere in a scene with its path (a TOML scene has no null; the
    loader named it with Python's words, ``= None ... (got NoneType)``)."""
    p = _null_path(data)
    if p is not None:
        raise MessageError(f"{where}: {p} = null: must be a value (a number, a string, a list "
                           "or a table); JSON null is not one")


_PY_NONE = re.compile(r"= None\b")


def json_words(text: str) -> str:
    """A loader's message about a JSON file in JSON's words: ``null`` for Python's ``None`` /
    ``NoneType`` (``scene.hidden_ior = None: ... (got NoneType)`` was shown as is)."""
    return _PY_NONE.sub("= null", text).replace("(got NoneType)", "(got null)") \
        .replace("got NoneType", "got null")


def scene_from_upload(filename: Any, text: Any) -> Scene:
    """A :class:`Scene` from an uploaded file's name and text (``.toml`` or Flatland ``.json``)."""
    if not isinstance(filename, str) or not filename:
        raise MessageError("upload.filename: must be the file's name (ending in .toml or .json)")
    if not isinstance(text, str):
        raise MessageError("upload.text: must be the file's text")
    name = filename.replace("\\", "/").rsplit("/", 1)[-1][:200]
    low = name.lower()
    m = _LONG_DIGITS.search(text)
    if m:
        raise MessageError(f"{name}: a number of {len(m.group(0))} digits is longer than the "
                           f"studio reads ({MAX_NUMBER_DIGITS} digits)")
    try:
        if low.endswith(".json"):
            try:
                scene = loads_flatland_json(text, source=name)
            except SceneError as e:
                raise MessageError(json_words(str(e))) from None
        elif low.endswith(".toml"):
            try:
                data = tomllib.loads(text)
            except tomllib.TOMLDecodeError as e:
                raise MessageError(f"{name}: TOML syntax error: {e}") from None
            except (RecursionError, ValueError, TypeError, OverflowError) as e:
                raise MessageError(f"{name}: TOML syntax error: {e}") from None
            _check_objects(data, name)
            stem = name.rsplit(".", 1)[0] or "scene"
            scene = scene_from_dict(data, source=name, default_name=stem)
        else:
            raise MessageError(f"upload.filename: {name!r} must end in .toml (refnlos) or "
                               ".json (Flatland)")
    except SceneError as e:
        raise MessageError(str(e)) from None
    except MessageError:
        raise
    except Exception as e:  # noqa: BLE001 - a loader's ValueError etc.: one line, logged
        raise _unexpected(e, name) from None
    return check_studio_limits(scene, name)


def _finite(obj):
    """Replace non-finite floats (none expected) so that the JSON stays standard."""
    if isinstance(obj, float) and not math.isfinite(obj):
        raise MessageError(f"scene: non-finite number {obj!r} cannot be sent")
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_finite(v) for v in obj]
    return obj


def scene_to_message(scene: Scene) -> dict:
    """The scene as the page edits it: the dictionary of its refnlos TOML text."""
    return _finite(tomllib.loads(dumps_toml(scene)))
