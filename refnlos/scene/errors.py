"""The one error type of scene loading and validation.

Every failure while reading or checking a scene (bad TOML or JSON syntax, a wrong type, a value
out of range, an unknown key, a zero-length segment, a missing file) is a :class:`SceneError`
naming the file, the field (a dotted path such as ``capture.delta_t_m`` or ``objects[2].p1``),
the bad value and what would fix it::

    scenes/x.toml: capture.delta_t_m = -0.003: must be a positive number of metres (e.g. 0.003)
"""
from __future__ import annotations

import difflib
import math
from typing import Any, Iterable, Optional, Sequence

__all__ = ["SceneError", "MISSING", "did_you_mean", "format_value", "join_path"]


class _Missing:
    """Marker for "no value" (a missing field), distinct from ``None``."""

    def __repr__(self) -> str:  # pragma: no cover - debugging aid
        return "MISSING"


MISSING: Any = _Missing()


def format_value(value: Any, limit: int = 60) -> str:
    """A short, TOML-like rendering of ``value`` for error messages."""
    if value is None:             # JSON's null (a TOML file has none; a dict or JSON may)
        text = "null"
    elif isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, int) and value.bit_length() > 200:
        text = f"<an integer of {value.bit_length()} bits>"
    elif isinstance(value, str):
        text = '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    elif isinstance(value, float):
        text = "nan" if math.isnan(value) else repr(value)
    elif isinstance(value, dict):
        text = "{" + ", ".join(f"{k} = {format_value(v, limit)}" for k, v in value.items()) + "}"
    elif isinstance(value, (list, tuple)):
        text = "[" + ", ".join(format_value(v, limit) for v in value) + "]"
    else:
        text = repr(value)
    text = text.replace("\n", "\\n")
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return text


def did_you_mean(word: str, candidates: Iterable[str]) -> Optional[str]:
    """The closest candidate to ``word`` (difflib), or None."""
    cands = [str(c) for c in candidates]
    if not isinstance(word, str):
        return None
    lower = {c.lower(): c for c in cands}
    if word.lower() in lower:
        return lower[word.lower()]
    match = difflib.get_close_matches(word, cands, n=1, cutoff=0.6)
    if not match:
        match = difflib.get_close_matches(word.lower(), list(lower), n=1, cutoff=0.6)
        match = [lower[m] for m in match]
    return match[0] if match else None


def join_path(prefix: str, key: Any) -> str:
    """``join_path("objects", 2) -> "objects[2]"``, ``join_path("capture", "n_bins") ->
    "capture.n_bins"``."""
    if isinstance(key, int):
        return f"{prefix}[{key}]"
    return f"{prefix}.{key}" if prefix else str(key)


class SceneError(ValueError):
    """A scene file or scene object is invalid.

    Parameters
    ----------
    message : what is wrong / what is required (e.g. ``"must be a positive number of metres
        (e.g. 0.003)"``).
    file : the scene file (or ``"<string>"``), if known.
    field : dotted path of the offending field (``"capture.delta_t_m"``, ``"objects[2].p1"``).
    value : the offending value (omit for a missing field).
    allowed : the allowed values, for enumerations.
    fix : a hint appended to the message, e.g. ``"did you mean 'delta_t_m'?"``.
    line : line number in the file (syntax errors).
    """

    def __init__(self, message: str, *, file: Optional[str] = None,
                 field: Optional[str] = None, value: Any = MISSING,
                 allowed: Optional[Sequence[Any]] = None, fix: Optional[str] = None,
                 line: Optional[int] = None):
        self.message = message
        self.file = None if file is None else str(file)
        self.field = field
        self.value = value
        self.allowed = None if allowed is None else tuple(allowed)
        self.fix = fix
        self.line = line
        super().__init__(self._render())

    # -- construction helpers ---------------------------------------------------------------
    @classmethod
    def unknown_key(cls, key: str, allowed: Iterable[str], *, prefix: str = "",
                    file: Optional[str] = None) -> "SceneError":
        allowed = sorted(allowed)
        guess = did_you_mean(key, allowed)
        fix = f"did you mean '{guess}'?" if guess else None
        return cls("unknown key", file=file, field=join_path(prefix, key), allowed=allowed,
                   fix=fix)

    def with_file(self, file: Optional[str]) -> "SceneError":
        """This error with ``file`` filled in (if it was not set)."""
        if self.file is None and file is not None:
            self.file = str(file)
            self.args = (self._render(),)
        return self

    def with_prefix(self, prefix: str) -> "SceneError":
        """This error with its field path prefixed (``objects[3]`` + ``p0``)."""
        if prefix:
            if not self.field:
                self.field = prefix
            elif self.field.startswith("["):
                self.field = prefix + self.field
            else:
                self.field = prefix + "." + self.field
            self.args = (self._render(),)
        return self

    # -- rendering ---------------------------------------------------------------------------
    def _render(self) -> str:
        parts = []
        where = self.file or ""
        if self.line is not None:
            where = f"{where}:{self.line}" if where else f"line {self.line}"
        if where:
            parts.append(where)
        if self.field:
            parts.append(self.field if self.value is MISSING
                         else f"{self.field} = {format_value(self.value)}")
        text = ": ".join(parts + [self.message])
        if self.allowed:
            shown = ", ".join(format_value(a) if not isinstance(a, str) else repr(a)
                              for a in self.allowed[:40])
            if len(self.allowed) > 40:
                shown += ", ..."
            text += f" (allowed: {shown})"
        if self.fix:
            text += f"; {self.fix}"
        return text

    def __str__(self) -> str:
        return self._render()


def decode_scene_text(text, source: str, what: str = "scene text") -> str:
    """``text`` as a ``str``: bytes are decoded as UTF-8 (a leading BOM is dropped either way).

    Raises :class:`SceneError` naming ``source`` for non-UTF-8 bytes or a non-string.
    """
    if isinstance(text, (bytes, bytearray)):
        try:
            text = bytes(text).decode("utf-8-sig")
        except UnicodeDecodeError as e:
            raise SceneError(f"is not UTF-8 text ({e.reason} at byte {e.start})",
                             file=source) from None
    if not isinstance(text, str):
        raise SceneError(f"{what} must be a string, not {type(text).__name__}", file=source)
    return text[1:] if text.startswith("\ufeff") else text
