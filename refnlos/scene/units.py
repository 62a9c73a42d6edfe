"""Strict parsing of unit strings (Flatland's ``"6 cm"``, ``"1000000 light paths"``, ...).

Grammar: ``<number> <unit>`` with optional spaces between them and around; ``<number>`` is a
decimal (``3``, ``-0.5``, ``1.4706``, ``2e-3``). Anything else is a :class:`SceneError` naming
the field. Lengths come back in metres; optical path lengths may also be given as times (``"10
ps"``), converted with c = 299 792 458 m/s (REFERENCE §1: time is OPL in metres).
"""
from __future__ import annotations

import math
import re
from typing import Optional, Tuple

from .errors import SceneError

__all__ = [
    "SPEED_OF_LIGHT_M_PER_S", "LENGTH_UNITS", "TIME_UNITS", "parse_length", "parse_opl",
    "parse_light_paths", "parse_resolution",
]

SPEED_OF_LIGHT_M_PER_S = 299_792_458.0

#: metres per unit
LENGTH_UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6, "µm": 1e-6, "μm": 1e-6,
                "nm": 1e-9, "km": 1e3}
#: seconds per unit
TIME_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "µs": 1e-6, "μs": 1e-6, "ns": 1e-9,
              "ps": 1e-12, "fs": 1e-15}

_NUMBER = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?"
_QUANTITY = re.compile(rf"^\s*({_NUMBER})\s*([^\s\d.+-][^\s]*)\s*$", re.ASCII)
_PATHS = re.compile(r"^\s*(\d+)\s+light\s+paths?\s*$", re.ASCII)
_RESOLUTION = re.compile(r"^\s*(\d+)\s*[xX×]\s*(\d+)\s*$", re.ASCII)


def _fail(text, what: str, example: str, field, file, allowed=None) -> SceneError:
    return SceneError(f"must be {what} (e.g. {example})", file=file, field=field, value=text,
                      allowed=allowed)


def _split(text, what, example, field, file, allowed) -> Tuple[float, str]:
    if not isinstance(text, str):
        raise _fail(text, what, example, field, file)
    m = _QUANTITY.match(text)
    if not m:
        raise _fail(text, what, example, field, file, allowed)
    value = float(m.group(1))
    if not math.isfinite(value):
        raise _fail(text, what, example, field, file)
    return value, m.group(2)


def parse_length(text: str, *, field: Optional[str] = None, file: Optional[str] = None) -> float:
    """Parse a length string (``"6 cm"``, ``"0 m"``, ``"3.5 mm"``) into metres.

    Parameters
    ----------
    text : the string; units m, cm, mm, um/µm, nm, km.
    field, file : named in the error.

    Raises
    ------
    SceneError : not a string, no unit, an unknown unit, a malformed or non-finite number.
    """
    what, example = "a length with a unit", '"6 cm"'
    value, unit = _split(text, what, example, field, file, list(LENGTH_UNITS))
    if unit not in LENGTH_UNITS:
        raise _fail(text, what, example, field, file, list(LENGTH_UNITS))
    out = value * LENGTH_UNITS[unit]
    if not math.isfinite(out):
        raise _fail(text, what, example, field, file)
    return out


def parse_opl(text: str, *, field: Optional[str] = None, file: Optional[str] = None) -> float:
    """Parse an optical path length given as a length (``"3 mm"``) or a time (``"10 ps"``, c·t)
    into metres of OPL."""
    what, example = "a length or a time with a unit", '"3 mm" or "10 ps"'
    allowed = list(LENGTH_UNITS) + list(TIME_UNITS)
    value, unit = _split(text, what, example, field, file, allowed)
    if unit in LENGTH_UNITS:
        out = value * LENGTH_UNITS[unit]
    elif unit in TIME_UNITS:
        out = value * TIME_UNITS[unit] * SPEED_OF_LIGHT_M_PER_S
    else:
        raise _fail(text, what, example, field, file, allowed)
    if not math.isfinite(out):
        raise _fail(text, what, example, field, file)
    return out


#: longest integer text read (Python refuses int() of more than 4300 digits with a ValueError
#: that is not a SceneError, #35; no valid count has more than 30)
MAX_INT_DIGITS = 30


def parse_light_paths(text: str, *, field: Optional[str] = None,
                      file: Optional[str] = None) -> int:
    """Parse Flatland's sample count ``"1000000 light paths"`` into an int."""
    if not isinstance(text, str) or not _PATHS.match(text) or \
            len(_PATHS.match(text).group(1)) > MAX_INT_DIGITS:
        raise _fail(text, "a count of light paths", '"1000000 light paths"', field, file)
    return int(_PATHS.match(text).group(1))


def parse_resolution(text: str, *, field: Optional[str] = None,
                     file: Optional[str] = None) -> Tuple[int, int]:
    """Parse Flatland's reconstruction resolution ``"910x512"`` into ``(width, height)``."""
    if not isinstance(text, str) or not _RESOLUTION.match(text):
        raise _fail(text, "a resolution WIDTHxHEIGHT", '"910x512"', field, file)
    m = _RESOLUTION.match(text)
    if max(len(m.group(1)), len(m.group(2))) > MAX_INT_DIGITS:
        raise _fail(text, "a resolution WIDTHxHEIGHT", '"910x512"', field, file)
    return int(m.group(1)), int(m.group(2))
