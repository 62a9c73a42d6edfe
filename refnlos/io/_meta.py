"""Metadata text that is both exact JSON (for refnlos) and valid YAML (for tal's ``scene_info``).

tal stores ``scene_info`` as a YAML string and parses it with PyYAML (``yaml.load``). JSON is a
subset of YAML 1.2 but PyYAML implements YAML 1.1, which reads a float without a dot (``1e-05``,
what Python's ``repr`` gives) as a *string*. :func:`dumps` therefore writes floats with a dot in
the mantissa (``1.0e-05``) and escapes all non-ASCII characters, so the same text loads with
``json.loads`` (exactly, refnlos's reader) and with ``yaml.safe_load`` (tal), no PyYAML needed to
write it. Non-finite floats are written as JSON's ``NaN`` / ``Infinity`` extensions (Python's
json reads them back; PyYAML reads them as strings).
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import warnings
from typing import Any

import numpy as np


def to_plain(obj: Any, _where: str = "metadata") -> Any:
    """Convert ``obj`` into JSON types (dict with str keys, list, str, int, float, bool, None).

    NumPy scalars and arrays, tuples, paths and dataclasses are converted; anything else is
    stored as ``str(obj)`` with a warning (so a long render is never lost to an odd value).
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, (int, float)):
        return obj
    if isinstance(obj, np.generic):
        return to_plain(obj.item(), _where)
    if isinstance(obj, np.ndarray):
        return to_plain(obj.tolist(), _where)
    if isinstance(obj, dict):
        return {str(k): to_plain(v, f"{_where}[{k!r}]") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v, f"{_where}[{i}]") for i, v in enumerate(obj)]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return to_plain(dataclasses.asdict(obj), _where)
    warnings.warn(f"{_where}: {type(obj).__name__} value stored as its text {str(obj)!r}",
                  stacklevel=3)
    return str(obj)


def _float_text(x: float) -> str:
    if math.isnan(x):
        return "NaN"
    if math.isinf(x):
        return "Infinity" if x > 0 else "-Infinity"
    s = repr(float(x))
    if "e" in s or "E" in s:
        mant, exp = s.lower().split("e")
        if "." not in mant:
            mant += ".0"
        if exp[0] not in "+-":
            exp = "+" + exp
        s = f"{mant}e{exp}"
    elif "." not in s:
        s += ".0"
    return s


def _emit(obj: Any, out: list, indent: int) -> None:
    pad = " " * indent
    if obj is None:
        out.append("null")
    elif obj is True:
        out.append("true")
    elif obj is False:
        out.append("false")
    elif isinstance(obj, int):
        out.append(str(int(obj)))
    elif isinstance(obj, float):
        out.append(_float_text(obj))
    elif isinstance(obj, str):
        out.append(json.dumps(obj, ensure_ascii=True))
    elif isinstance(obj, dict):
        if not obj:
            out.append("{}")
            return
        out.append("{\n")
        items = list(obj.items())
        for i, (k, v) in enumerate(items):
            out.append(f"{pad}  {json.dumps(str(k), ensure_ascii=True)}: ")
            _emit(v, out, indent + 2)
            out.append(",\n" if i + 1 < len(items) else "\n")
        out.append(pad + " }")  # closing brace indented: a YAML flow collection continues
    elif isinstance(obj, list):
        if not obj:
            out.append("[]")
            return
        if all(isinstance(v, (int, float, bool)) or v is None for v in obj):
            out.append("[")
            for i, v in enumerate(obj):
                _emit(v, out, indent)
                if i + 1 < len(obj):
                    out.append(", ")
            out.append("]")
            return
        out.append("[\n")
        for i, v in enumerate(obj):
            out.append(pad + "  ")
            _emit(v, out, indent + 2)
            out.append(",\n" if i + 1 < len(obj) else "\n")
        out.append(pad + " ]")
    else:  # pragma: no cover - to_plain ran first
        raise TypeError(f"cannot encode {type(obj).__name__}")


def dumps(obj: Any) -> str:
    """Text of ``obj`` (after :func:`to_plain`) that ``json.loads`` and ``yaml.safe_load`` both
    read back as the same value (for finite floats)."""
    out: list = []
    _emit(to_plain(obj), out, 0)
    return "".join(out) + "\n"


def loads(text: str) -> Any:
    """Inverse of :func:`dumps` (plain ``json.loads``)."""
    return json.loads(text)
