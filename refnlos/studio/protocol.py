"""Validation of the messages the studio page sends, and the scene <-> message conversion.

Every message is one JSON object with a ``type``; each is checked here before the engine sees it,
and every failure is a :class:`MessageError` with one line naming the field and the fix (the
page shows it; the server keeps running). Scenes travel as the dictionary of a refnlos TOML scene
file (what :func:`refnlos.scene.toml_io.scene_from_dict` reads) and are validated exactly like a
scene file. The page never names a file on the server: objects that read server files
(``segments_csv``) are refused, uploads carry their text.

Messages from the page
----------------------
``{"type": "scene", "seq": int, "scene": {...}}``  the edited scene (full)
``{"type": "open", "seq": int, "name": str}``      a built-in scene by name
``{"type": "upload", "seq": int, "filename": str, "text": str}``  a .toml or Flatland .json
``{"type": "view", "fluence": bool, "phase": bool}``  what the frames carry besides H and image
``{"type": "stop"}``                                stop the running render
"""
from __future__ import annotations

import json
import math
from typing import Any, Dict

import numpy as np

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from ..scene import builtin_names, dumps_toml
from ..scene.errors import SceneError
from ..scene.flatland_json import loads_flatland_json
from ..scene.model import Scene, Segment
from ..scene.validate import MAX_COORDINATE_M, MAX_POINTS
from ..scene.toml_io import scene_from_dict

__all__ = ["MessageError", "studio_builtins", "message_type", "MAX_MESSAGE_BYTES", "MAX_SAMPLES_STUDIO", "parse_message",
           "scene_to_message", "scene_from_message", "scene_from_upload"]

#: Largest message accepted (bytes of the JSON text): a scene of ~400 000 segments.
MAX_MESSAGE_BYTES = 16 * 1024 * 1024
#: Messages up to this size are peeked at (type only) in the event loop, larger ones only in a
#: worker thread.
PEEK_BYTES = 1 << 20
#: Largest ``capture.samples`` the studio renders (paths per laser spot; the CLI has no cap, but
#: a browser session should end on its own).
MAX_SAMPLES_STUDIO = 10 ** 10

_TYPES = {
    "scene": {"type", "seq", "scene"},
    "open": {"type", "seq", "name"},
    "upload": {"type", "seq", "filename", "text"},
    "view": {"type", "fluence", "phase"},
    "stop": {"type"},
}
_SERVER_FILE_TYPES = ("segments_csv",)


class MessageError(ValueError):
    """A malformed, oversized or out-of-range message (one line naming the field); ``seq`` is
    the message's sequence number when it was read before the error (else None)."""

    seq = None


def studio_builtins() -> list:
    """The built-in scenes the studio opens (all: scenes without a relay wall show their
    fluence only)."""
    return list(builtin_names())


def _reject_server_files(data: Dict[str, Any], where: str) -> None:
    objs = data.get("objects", [])
    if not isinstance(objs, list):
        return  # scene_from_dict names the type error
    for i, o in enumerate(objs):
        if isinstance(o, dict) and str(o.get("type", "")).lower() in _SERVER_FILE_TYPES:
            raise MessageError(
                f"{where}: objects[{i}].type = \"{o['type']}\" reads a file on the server, "
                "which the studio does not allow: list the segments inline "
                "(type = \"segments\", segments = [[x1, y1, x2, y2], ...])")


def _check_samples(scene: Scene, where: str) -> Scene:
    if scene.capture.samples > MAX_SAMPLES_STUDIO:
        raise MessageError(f"{where}: capture.samples = {scene.capture.samples} is more than the "
                           f"studio renders ({MAX_SAMPLES_STUDIO:.0e} paths per spot): lower it")
    return scene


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


def parse_message(text: Any) -> dict:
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
        msg = json.loads(text, parse_constant=_no_constants)
    except json.JSONDecodeError as e:
        raise MessageError(f"message: JSON syntax error: {e.msg} (column {e.colno})") from None
    except RecursionError:
        raise MessageError("message: nested too deeply") from None
    if not isinstance(msg, dict):
        raise MessageError("message: must be a JSON object with a \"type\"")
    kind = msg.get("type")
    if kind not in _TYPES:
        raise MessageError(f"type: {kind!r} is not one of {', '.join(sorted(_TYPES))}")
    extra = sorted(set(msg) - _TYPES[kind])
    if extra:
        raise MessageError(f"{kind}.{extra[0]}: unknown field (allowed: "
                           f"{', '.join(sorted(_TYPES[kind]))})")
    out: dict = {"type": kind}
    if kind in ("scene", "open", "upload"):
        out["seq"] = _seq(msg)
    try:
        _parse_body(kind, msg, out)
    except MessageError as e:
        e.seq = out.get("seq")
        raise
    return out


def _parse_body(kind: str, msg: dict, out: dict) -> None:
    """The type-specific fields of a parsed message, into ``out``."""
    if kind == "scene":
        out["scene"] = scene_from_message(msg.get("scene"))
    elif kind == "open":
        name = msg.get("name")
        names = studio_builtins()
        if name not in names:
            raise MessageError(f"open.name: {name!r} is not a built-in scene (one of "
                               f"{', '.join(names)})")
        from ..scene import builtin_scene

        out["scene"] = builtin_scene(name)
    elif kind == "upload":
        out["scene"] = scene_from_upload(msg.get("filename"), msg.get("text"))
    elif kind == "view":
        for key in ("fluence", "phase"):
            v = msg.get(key, False)
            if not isinstance(v, bool):
                raise MessageError(f"view.{key}: {v!r} must be true or false")
            out[key] = v


def scene_from_message(data: Any) -> Scene:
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
    _reject_server_files(data, "scene")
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
    return _check_samples(scene, "scene")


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


def scene_from_upload(filename: Any, text: Any) -> Scene:
    """A :class:`Scene` from an uploaded file's name and text (``.toml`` or Flatland ``.json``)."""
    if not isinstance(filename, str) or not filename:
        raise MessageError("upload.filename: must be the file's name (ending in .toml or .json)")
    if not isinstance(text, str):
        raise MessageError("upload.text: must be the file's text")
    name = filename.replace("\\", "/").rsplit("/", 1)[-1][:200]
    low = name.lower()
    try:
        if low.endswith(".json"):
            scene = loads_flatland_json(text, source=name)
        elif low.endswith(".toml"):
            try:
                data = tomllib.loads(text)
            except tomllib.TOMLDecodeError as e:
                raise MessageError(f"{name}: TOML syntax error: {e}") from None
            except (RecursionError, ValueError, TypeError, OverflowError) as e:
                raise MessageError(f"{name}: TOML syntax error: {e}") from None
            _reject_server_files(data, name)
            stem = name.rsplit(".", 1)[0] or "scene"
            scene = scene_from_dict(data, source=name, default_name=stem)
        else:
            raise MessageError(f"upload.filename: {name!r} must end in .toml (refnlos) or "
                               ".json (Flatland)")
    except SceneError as e:
        raise MessageError(str(e)) from None
    return _check_samples(scene, name)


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
