"""Flatland's download files, read and written (REFERENCE §10, checked against Flatland's code,
``src/tantalum-transient.js``, ``src/transient-core.js`` and ``shaders/h-vert.txt`` /
``h-conf-vert.txt`` / ``bp-frag.txt`` of mpenalm/nlos_flatland).

Files
-----
``Transient_signal.csv`` ("Download transient signal"; ``Transient_signal<k>.csv`` later)
    ``num_spads`` lines of ``num_intervals`` comma-separated numbers, no trailing comma, every
    line ended by ``\\n``; the red channel of Flatland's captured-H texture (float32 printed
    as JavaScript prints the float64 of a float32). Line r is the SPAD at
    y = y_max − (r + ½)·(y_max − y_min)/num_spads: Flatland lists its SPADs **from the top**
    (``setSpadPositions``: ``intermediatePositions(spad_boundaries[1], spad_boundaries[0],
    n)``), the reverse of refnlos's order (``SpadArray.positions``, from ``start``); the
    reader and writer reverse the rows. Bin k covers [k·T/N, (k+1)·T/N) of OPL from emission
    (T = ``max_time``, N = ``num_intervals`` = int(T/Δt + 0.05), clamped by Flatland to the
    GPU's largest texture, a power of two): the device legs are included (refnlos's
    ``first_and_last``), t_start = 0. No configuration is written with it: the reader needs
    the Flatland JSON it was captured with (``--config``, or ``Transient<k>.json`` beside it).
``Transient.json`` ("Download reconstruction data", with ``Transient.csv`` and ``.png``)
    the configuration, Flatland's JSON format (:mod:`refnlos.scene.flatland_json`).
``Transient.csv``
    the filtered reconstruction: ``height`` lines of ``width`` values, each followed by a
    comma; line j is the image row at y = y_min + j·(y_max − y_min)/(height − 1) and value i
    the column at x = x_min + i·(x_max − x_min)/(width − 1) (Flatland's ``linspace`` over its
    box [−1.78, 1.78] × [−1, 1]: pixel centres on the box's edges, not refnlos's cell
    centres). A complex value is ``a+bi`` / ``a-bi``, a real one ``a`` (written when the
    imaginary part is 0). The phasor filter with the confocal or time-gated camera gives
    complex values (stored here as magnitude and phase, as refnlos's phasor images); every
    other image is the real part (what Flatland displays).

Scale and sensor cosine (the relation, stated in every output's metadata)
------------------------------------------------------------------------
Flatland's histogram is a raw sum over the N paths traced per laser spot (no 1/N), and each
wall deposit carries the wall pdf toward the sensor device (``h-vert.txt``: cos θ_s / 2,
θ_s the angle between the wall normal and x_s0 − x_s; REFERENCE §4), which refnlos's H (the
radiance toward x_s0, §2) does not have. So, per SPAD s and bin n::

    H_flatland[s, n] ≈ κ · N · w_s · H_refnlos[s, n]

with w_s = cos θ_s (non-confocal) and κ ≈ 0.083–0.092 per path, measured by running Flatland
headless beside refnlos on fig4 / fig6 (REFERENCE §10; :data:`KAPPA_RANGE`, nominal
:data:`KAPPA_NOMINAL`, the middle of the range, ±5 %). κ is not derived: it holds Flatland's
emitter power, the 1/2 of its pdf and its rasterisation's bias correction (1 to √2 per path).
For the confocal capture Flatland's ``h-conf-vert.txt`` takes the dot product with the
*unnormalised* direction, w_s = cos θ_s · |x_s0 − x_s|; this is read from the code, not
measured (``sensor_factor_verified: false`` in the metadata).

``--scale flatland`` (the default of both commands) keeps Flatland's numbers (import: H is
the CSV's values bit for bit; export: κ·N·w_s·H). ``--scale refnlos`` converts with
the relation (import: H = raw / (κ·N·w_s), approximate to κ's ±5 %; export: H as is).
"""
from __future__ import annotations

import json
import math
import os
import re
import warnings
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

PathLike = Union[str, os.PathLike]

from .flatland_constants import KAPPA_NOMINAL, KAPPA_RANGE, SCALES
#: Flatland's reconstruction box (``bboxCorners``): x ∈ [−1.78, 1.78], y ∈ [−1, 1].
FLATLAND_EXTENT = (-1.78, 1.78, -1.0, 1.0)
FLATLAND_WALL_X_M = 1.2
#: Flatland's names of refnlos's cameras and filters (what its JSON writer uses).
CAMERA_NAMES = {"confocal": "Confocal", "time-gated": "Time-gated",
                "steady-state": "Steady-state"}
FILTER_NAMES = {"none": "None", "laplacian": "Laplacian", "log": "LoG",
                "phasor": "Phasor-based"}
RELATION = "H_flatland[s, n] ≈ kappa · N · w_s · H_refnlos[s, n]"
_SOURCE = ("REFERENCE.md §4 / §10 (kappa measured by running Flatland headless beside refnlos "
           "on fig4 / fig6); w_s from Flatland's shaders/h-vert.txt and h-conf-vert.txt")


class FlatlandFileError(ValueError):
    """A Flatland download file (or a capture / image to export) cannot be used: one line
    naming the file, the line / value or field, the problem and the fix."""

    def __init__(self, path, problem: str, *, line: Optional[int] = None,
                 value: Optional[int] = None, field: Optional[str] = None,
                 fix: Optional[str] = None):
        where = os.fspath(path) if path is not None else "<input>"
        if line is not None:
            where += f": line {line}"
            if value is not None:
                where += f", value {value}"
        if field is not None:
            where += f": {field}"
        self.path, self.line, self.value, self.field, self.fix = path, line, value, field, fix
        self.problem = problem
        super().__init__(f"{where}: {problem}" + (f"; {fix}" if fix else ""))

    def with_path(self, path) -> "FlatlandFileError":
        """The same error naming ``path`` (when it names no file yet)."""
        if self.path is not None:
            return self
        return FlatlandFileError(path, self.problem, line=self.line, value=self.value,
                                 field=self.field, fix=self.fix)


# ============================================================================================
# numbers as JavaScript writes them
# ============================================================================================


def js_number(x: float) -> str:
    """``x`` as JavaScript's ``String(x)`` writes it (ECMAScript Number::toString: the
    shortest digits that read back as ``x``; plain notation for 1e-6 <= |x| < 1e21, else
    ``1.5e-7`` / ``1e+21``; ``0`` for ±0, ``NaN``, ``Infinity``)."""
    x = float(x)
    if x != x:
        return "NaN"
    if math.isinf(x):
        return "Infinity" if x > 0 else "-Infinity"
    if x == 0.0:
        return "0"
    r = repr(x)
    sign = ""
    if r[0] == "-":
        sign, r = "-", r[1:]
    mant, _, exp = r.partition("e")
    ip, _, fp = mant.partition(".")
    digits = ip + fp
    n = len(ip) + (int(exp) if exp else 0)
    stripped = digits.lstrip("0")
    n -= len(digits) - len(stripped)
    digits = stripped.rstrip("0")
    k = len(digits)
    if k <= n <= 21:
        out = digits + "0" * (n - k)
    elif 0 < n <= 21:
        out = digits[:n] + "." + digits[n:]
    elif -6 < n <= 0:
        out = "0." + "0" * (-n) + digits
    else:
        e = n - 1
        es = ("+" if e >= 0 else "-") + str(abs(e))
        out = (digits + "e" + es) if k == 1 else (digits[0] + "." + digits[1:] + "e" + es)
    return sign + out


def js_float32(x: float) -> str:
    """A float32 value as Flatland writes it (JavaScript prints the float64 of a
    ``Float32Array`` element)."""
    return js_number(float(np.float32(x)))


_NUM = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?|[+-]?Infinity|NaN"
_COMPLEX = re.compile(rf"^(?P<re>{_NUM})(?P<im>[+-](?:(?:\d+(?:\.\d*)?|\.\d+)"
                      rf"(?:[eE][+-]?\d+)?|Infinity|NaN))i$")
_REAL = re.compile(rf"^(?:{_NUM})$")


def parse_value(token: str) -> complex:
    """A value of a Flatland CSV: ``a``, ``a+bi`` or ``a-bi`` (JavaScript numbers); raises
    ValueError."""
    t = token.strip()
    if _REAL.match(t):
        return complex(float(t.replace("Infinity", "inf")), 0.0)
    m = _COMPLEX.match(t)
    if m:
        return complex(float(m["re"].replace("Infinity", "inf")),
                       float(m["im"].replace("Infinity", "inf")))
    raise ValueError(f"{token!r} is not a number (a, a+bi or a-bi)")


# ============================================================================================
# the configuration
# ============================================================================================


def flatland_bins(max_time: float, delta_t: float) -> int:
    """Flatland's ``numIntervals = parseInt(maxTime / deltaT + 0.05)``."""
    return int(float(max_time) / float(delta_t) + 0.05)


def _load_json_text(text: str, source: str) -> dict:
    from ..scene.errors import SceneError

    if text.startswith("\ufeff"):
        text = text[1:]
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise SceneError(f"JSON syntax error: {e.msg} (column {e.colno})", file=source,
                         line=e.lineno) from None
    if not isinstance(data, dict):
        raise SceneError("a Flatland configuration must be a JSON object", file=source)
    return data


class FlatlandConfig:
    """A Flatland configuration read for an import: the validated scene, the parsed JSON and
    its text. ``geometry_known`` is False when its ``scene`` section names no scene refnlos
    knows (then the scene holds a stand-in geometry: only its capture, devices and
    reconstruction settings are used)."""

    def __init__(self, scene, data: dict, text: str, path: Optional[str],
                 geometry_known: bool = True, geometry_note: Optional[str] = None):
        self.scene, self.data, self.text, self.path = scene, data, text, path
        self.geometry_known, self.geometry_note = geometry_known, geometry_note

    @property
    def capture(self) -> dict:
        return self.data.get("capture", {})

    @classmethod
    def read(cls, config: Union[PathLike, "FlatlandConfig"]) -> "FlatlandConfig":
        from ..scene.errors import SceneError
        from ..scene.flatland_json import flatland_scene_from_dict

        if isinstance(config, FlatlandConfig):
            return config
        p = Path(config)
        try:
            text = p.read_bytes().decode("utf-8")
        except OSError as e:
            raise FlatlandFileError(p, f"cannot read the configuration ({e.strerror or e})",
                                    fix="give the Flatland JSON (Transient.json) with --config")
        except UnicodeDecodeError:
            raise FlatlandFileError(p, "is not UTF-8 text (not a Flatland JSON configuration)",
                                    fix="give the Flatland JSON (Transient.json) with --config")
        data = _load_json_text(text, str(p))
        try:
            scene = flatland_scene_from_dict(data, source=str(p))
            return cls(scene, data, text, str(p))
        except SceneError as e:
            if not (e.field or "").startswith("scene") or "capture" not in data:
                raise
            note = str(e)
        # the scene section names no scene refnlos knows (e.g. a refnlos scene exported to
        # Flatland's format): the capture needs only the rest
        stand_in = dict(data, scene={"name": "Line"})
        scene = flatland_scene_from_dict(stand_in, source=str(p))
        return cls(scene, data, text, str(p), geometry_known=False, geometry_note=note)


def find_config(csv_path: PathLike) -> Optional[Path]:
    """The configuration Flatland wrote beside a download, if there: ``Transient<k>.json``
    for ``Transient<k>.csv``; for ``Transient_signal<k>.csv`` the one of the k-th
    reconstruction download (``Transient.json`` for k = 0 or 1, ``Transient<k>.json`` from
    k = 2, Flatland's numbering); else ``<stem>.json``."""
    p = Path(csv_path)
    m = re.match(r"^transient_signal(\d*)$", p.stem, re.IGNORECASE)
    if m:
        k = int(m.group(1) or 0)
        name = "Transient.json" if k <= 1 else f"Transient{k}.json"
    else:
        name = p.stem + ".json"
    cand = p.with_name(name)
    return cand if cand.is_file() else None


def detect_kind(path: PathLike, lines: Sequence[str]) -> str:
    """``signal`` or ``reconstruction``: by Flatland's file names, else by the trailing
    comma that only the reconstruction's lines have."""
    stem = Path(path).stem.lower()
    if re.match(r"^transient_signal\d*$", stem):
        return "signal"
    if re.match(r"^transient\d*$", stem):
        return "reconstruction"
    first = next((ln for ln in lines if ln.strip()), "")
    return "reconstruction" if first.rstrip().endswith(",") else "signal"


def _read_lines(path: PathLike) -> List[str]:
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as e:
        raise FlatlandFileError(p, f"cannot be read ({e.strerror or e})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise FlatlandFileError(p, f"is not UTF-8 text (byte {e.start}): not a Flatland CSV "
                                "download") from None
    if text.startswith("\ufeff"):
        text = text[1:]
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    if lines and lines[-1] == "":
        lines.pop()   # Flatland ends every line with \n
    while lines and not lines[-1].strip():
        lines.pop()
    if not lines:
        raise FlatlandFileError(p, "is empty (no lines)",
                                fix="download it again from Flatland")
    return lines


def _parse_row(path, r: int, tokens: List[str], complex_ok: bool) -> np.ndarray:
    """One CSV line as float64 (real) or complex128 values; errors name line and value."""
    try:
        return np.array(tokens, dtype=np.float64)
    except ValueError:
        pass
    out = np.empty(len(tokens), dtype=np.complex128)
    for c, tok in enumerate(tokens):
        try:
            out[c] = parse_value(tok)
        except ValueError:
            if tok.strip() == "":
                raise FlatlandFileError(path, "an empty value (two commas in a row, or a line "
                                        "ending with a comma)", line=r + 1, value=c + 1,
                                        fix="is this the right file? A transient signal line "
                                        "has no trailing comma") from None
            raise FlatlandFileError(path, f"{tok.strip()[:40]!r} is not a number",
                                    line=r + 1, value=c + 1,
                                    fix="values are JavaScript numbers (1.5, 2e-7), "
                                    "complex ones a+bi / a-bi") from None
    if not complex_ok:
        c = int(np.argmax(out.imag != 0)) if np.any(out.imag != 0) else None
        if c is not None:
            raise FlatlandFileError(path, f"{tokens[c].strip()!r} is complex; a transient "
                                    "signal holds real numbers", line=r + 1, value=c + 1,
                                    fix="import reconstruction data (Transient.csv) with "
                                    "--kind reconstruction")
        return out.real.copy()
    return out


def _finite(path, rows: np.ndarray, what: str) -> None:
    bad = ~np.isfinite(rows)
    if bad.any():
        r, c = (int(v) for v in np.argwhere(bad)[0])
        raise FlatlandFileError(path, f"{int(bad.sum())} NaN or infinite values in the "
                                f"{what} (first: {rows[r, c]})", line=r + 1, value=c + 1,
                                fix="download the file again from Flatland (a render that "
                                "diverged gives them)")


# ============================================================================================
# reading
# ============================================================================================


def sensor_factors(spad_points, spad_normals, sensor_origin, mode: str) -> np.ndarray:
    """w_s of the relation (module docstring): cos θ_s toward the sensor device for a
    non-confocal capture, n · (x_s0 − x_s) (cos θ_s times the distance: Flatland's
    ``h-conf-vert.txt`` does not normalise the direction) for a confocal one; 0 where the
    sensor is behind the wall (Flatland's pdf is 0 there)."""
    pts = np.asarray(spad_points, np.float64).reshape(-1, 2)
    n = np.asarray(spad_normals, np.float64).reshape(-1, 2)
    v = np.asarray(sensor_origin, np.float64).reshape(1, 2) - pts
    dot = np.sum(n * v, axis=1)
    if mode != "confocal":
        dot = dot / np.linalg.norm(v, axis=1)
    return np.maximum(dot, 0.0)


def _laser_spot(origin, target, p0, p1) -> Optional[np.ndarray]:
    """Where the ray origin → target meets the wall line p0–p1 (as the renderer's laser spot,
    refnlos.transport.scene_data), or None."""
    o = np.asarray(origin, float)
    d = np.asarray(target, float) - o
    e = np.asarray(p1, float) - np.asarray(p0, float)
    den = d[0] * e[1] - d[1] * e[0]
    if not np.linalg.norm(d) > 0 or abs(den) < 1e-12:
        return None
    w = np.asarray(p0, float) - o
    t = (w[0] * e[1] - w[1] * e[0]) / den
    return o + t * d if t > 0 else None


def _flatland_metadata(scale, kappa, N, w, mode, bin_width, extra=None) -> dict:
    meta = {
        "scale": scale,
        "relation": RELATION,
        "kappa_range": list(KAPPA_RANGE),
        "kappa": float(kappa),
        "kappa_source": _SOURCE,
        "paths_per_laser_spot_N": int(N),
        "sensor_factor": ("cos θ_s·|x_s0 − x_s| = n·(x_s0 − x_s) (confocal: Flatland's "
                          "h-conf-vert.txt does not normalise the direction)"
                          if mode == "confocal" else
                          "cos θ_s = n·(x_s0 − x_s)/|x_s0 − x_s| (Flatland's h-vert.txt "
                          "deposits the wall pdf cos θ_s / 2)"),
        "sensor_factor_verified": mode != "confocal",
        "sensor_factor_w_s": [float(v) for v in w],
        "row_order": "CSV line r is refnlos SPAD n−1−r (Flatland lists its SPADs from y_max "
                     "down; refnlos from spads.start)",
        "bin_width_m": float(bin_width),
        "time_origin": "bin 0 starts at emission (t = 0); the device legs are included",
    }
    if extra:
        meta.update(extra)
    return meta


def read_transient_signal(path: PathLike, config, *, scale: str = "flatland",
                          kappa: float = KAPPA_NOMINAL):
    """A Flatland ``Transient_signal.csv`` and its configuration → a
    :class:`~refnlos.capture.Capture` (SPADs in refnlos's order, the scene's points, devices,
    bins; ``metadata["flatland"]`` states the relation to refnlos's H).

    ``scale="flatland"``: H is the CSV's values (float32, bit for bit); ``"refnlos"``: H is
    raw / (κ·N·w_s), refnlos's absolute H to κ's ±5 %.
    """
    from ..capture import Capture

    if scale not in SCALES:
        raise ValueError(f"scale: {scale!r} is not one of {', '.join(SCALES)}")
    if not (np.isfinite(kappa) and kappa > 0):
        raise ValueError(f"kappa: {kappa!r} must be a positive number (Flatland's raw H per "
                         f"path over refnlos's H; measured {KAPPA_RANGE[0]}–{KAPPA_RANGE[1]})")
    cfg = FlatlandConfig.read(config)
    sc = cfg.scene
    ct = cfg.capture
    lines = _read_lines(path)
    S = sc.spads.n_spads
    if len(lines) != S:
        raise FlatlandFileError(path, f"has {len(lines)} lines, but the configuration's "
                                f"capture.num_spads is {S} (one line per SPAD)",
                                fix=f"give the configuration this signal was downloaded with "
                                f"(--config; now {cfg.path})")
    expected = flatland_bins(ct.get("max_time"), ct.get("delta_t"))
    rows = []
    ncols = None
    for r, ln in enumerate(lines):
        if not ln.strip():
            raise FlatlandFileError(path, "is an empty line", line=r + 1,
                                    fix="every line holds the histogram of one SPAD")
        tokens = ln.split(",")
        if tokens[-1].strip() == "" and len(tokens) > 1:
            raise FlatlandFileError(path, "ends with a comma: this looks like reconstruction "
                                    "data (Transient.csv), not a transient signal", line=r + 1,
                                    fix="import it with --kind reconstruction, or give "
                                    "Transient_signal.csv")
        if ncols is None:
            ncols = len(tokens)
            clamped = ncols < expected and ncols >= 1024 and (ncols & (ncols - 1)) == 0
            if ncols != expected and not clamped:
                raise FlatlandFileError(
                    path, f"has {ncols} values, but the configuration gives "
                    f"int(capture.max_time / capture.delta_t + 0.05) = {expected} bins",
                    line=r + 1, fix="give the configuration this signal was downloaded with "
                    f"(--config; now {cfg.path})")
        elif len(tokens) != ncols:
            raise FlatlandFileError(path, f"has {len(tokens)} values, line 1 has {ncols}",
                                    line=r + 1, fix="download the file again (every line "
                                    "holds the same number of bins)")
        rows.append(_parse_row(path, r, tokens, complex_ok=False))
    raw = np.stack(rows)
    _finite(path, raw, "signal")
    neg = raw < 0
    if neg.any():
        r, c = (int(v) for v in np.argwhere(neg)[0])
        warnings.warn(f"{os.fspath(path)}: {int(neg.sum())} negative values (first at line "
                      f"{r + 1}, value {c + 1}: {raw[r, c]:g}); Flatland's histogram is "
                      "non-negative: the file was processed after the download?", stacklevel=2)
    max_time = float(ct["max_time"])
    dt_json = float(ct["delta_t"])
    bin_width = max_time / ncols
    if abs(bin_width - dt_json) <= 1e-9 * dt_json:
        bin_width = dt_json
    H32 = raw[::-1].astype(np.float32)        # refnlos SPAD order (from spads.start)
    spads = np.asarray(sc.spads.positions(), np.float64).reshape(-1, 2)
    normals = np.tile(np.asarray(sc.wall.normal, np.float64), (S, 1))
    mode = sc.capture.mode
    if mode == "confocal":
        spots = spads.copy()
    else:
        hit = _laser_spot(sc.laser.origin, sc.laser.target, sc.wall.p0, sc.wall.p1)
        if hit is None:
            raise FlatlandFileError(cfg.path, "the laser ray does not meet the relay wall",
                                    field="light_source.look_at",
                                    fix="aim the laser at the wall x = 1.2")
        spots = hit[None, :]
    N = int(sc.capture.samples)
    w = sensor_factors(spads, normals, sc.sensor.origin, mode)
    extra = {"delta_t_json_m": dt_json, "max_time_m": max_time, "bins": int(ncols)}
    if ncols != expected:
        extra["texture_clamp"] = (f"{ncols} bins instead of {expected}: Flatland clamps the "
                                  "bins to the GPU's largest texture; each bin is max_time / "
                                  f"{ncols} = {bin_width:.6g} m wide")
    if scale == "refnlos":
        den = kappa * N * w
        ok = den > 0
        rev = raw[::-1]
        H = np.zeros(raw.shape, np.float64)
        H[ok] = rev[ok] / den[ok, None]
        if np.any(rev[~ok] != 0):
            warnings.warn(f"{os.fspath(path)}: SPADs {np.nonzero(~ok)[0].tolist()} face away "
                          "from the sensor (w_s = 0) but hold values; set to 0", stacklevel=2)
        H32 = H.astype(np.float32)
        extra["divided_by"] = "kappa · N · w_s (H is refnlos's absolute H to kappa's ±5 %)"
        unit = "rad⁻¹ for 1 W of laser, via kappa ±5 %"
    else:
        unit = "Flatland raw units"   # the relation: metadata["flatland"]
    flat = _flatland_metadata(scale, kappa, N, w, mode, bin_width, extra)
    meta = {
        "source_format": "flatland-transient-signal",
        "source_file": os.fspath(path), "config_file": cfg.path,
        "scene_text": cfg.text, "scene_format": "flatland-json",
        "scene_name": cfg.data.get("scene", {}).get("name") if isinstance(
            cfg.data.get("scene"), dict) else None,
        "bounce_min": int(sc.capture.bounce_min), "bounce_max": int(sc.capture.bounce_max),
        "H_unit": unit, "flatland": flat, "mode": mode,
    }
    if not cfg.geometry_known:
        meta["scene_geometry"] = f"unknown to refnlos ({cfg.geometry_note})"
    return Capture(H=H32, mode=mode, spad_points=spads, spad_normals=normals,
                   laser_points=spots, laser_normals=np.tile(normals[0], (len(spots), 1)),
                   laser_origin=np.asarray(sc.laser.origin, float),
                   sensor_origin=np.asarray(sc.sensor.origin, float), delta_t_m=bin_width,
                   t_start_m=0.0, first_and_last=True, samples=N, metadata=meta)


def flatland_grid(width: int, height: int, extent=FLATLAND_EXTENT):
    """(x_m, y_m): Flatland's pixel positions, ``linspace`` over the box (ends included)."""
    x0, x1, y0, y1 = extent
    return (np.linspace(x0, x1, width) if width > 1 else np.array([0.5 * (x0 + x1)]),
            np.linspace(y0, y1, height) if height > 1 else np.array([0.5 * (y0 + y1)]))


def _is_complex_image(camera: str, filt: str) -> bool:
    return filt == "phasor" and camera != "steady-state"


def read_reconstruction(path: PathLike, config):
    """A Flatland ``Transient.csv`` and its configuration → an
    :class:`~refnlos.io.images.ImageData` on Flatland's grid (``params`` state the grid,
    the scale and what the values are)."""
    from .images import ImageData

    cfg = FlatlandConfig.read(config)
    rs = cfg.scene.reconstruction
    W, Hh = (int(v) for v in rs.resolution)
    camera, filt = rs.camera, rs.filter
    lines = _read_lines(path)
    if len(lines) != Hh:
        raise FlatlandFileError(path, f"has {len(lines)} lines, but the configuration's "
                                f"reconstruction.resolution is {W}x{Hh} ({Hh} lines)",
                                fix=f"give the configuration of this download (--config; now "
                                f"{cfg.path})")
    rows = []
    for r, ln in enumerate(lines):
        tokens = ln.split(",")
        if len(tokens) > 1 and tokens[-1].strip() == "":
            tokens = tokens[:-1]       # Flatland ends every value with a comma
        if len(tokens) != W:
            raise FlatlandFileError(path, f"has {len(tokens)} values, but the configuration's "
                                    f"reconstruction.resolution is {W}x{Hh} ({W} per line)",
                                    line=r + 1, fix=f"give the configuration of this download "
                                    f"(--config; now {cfg.path})")
        rows.append(_parse_row(path, r, tokens, complex_ok=True))
    z = np.stack([np.asarray(row, np.complex128) for row in rows])
    _finite(path, np.abs(z), "reconstruction")
    x_m, y_m = flatland_grid(W, Hh)
    cplx = _is_complex_image(camera, filt)
    params = {
        "source_format": "flatland-reconstruction", "source_file": os.fspath(path),
        "config_file": cfg.path, "config": cfg.data,
        "camera": camera, "filter": filt, "resolution": [W, Hh],
        "extent": list(FLATLAND_EXTENT), "gate_time_m": float(rs.gate_time_m),
        "grid": "Flatland's linspace: x_i = x_min + i·(x_max − x_min)/(width − 1), line j "
                "at y = y_min + j·(y_max − y_min)/(height − 1) (pixel centres on the box's "
                "edges; refnlos's grids use cell centres)",
        "value_unit": "Flatland raw units",
        "value": "Flatland's filtered backprojection of its raw H (≈ kappa·N·BP(w_s·H_refnlos), "
                 "BP linear in H)",
        "relation": RELATION + " for the H it was imaged from; the image is linear in H",
        "kappa_range": list(KAPPA_RANGE), "samples": int(cfg.scene.capture.samples),
    }
    if filt == "phasor":
        params.update(wavelength_m=float(rs.wavelength_m), sigma_m=float(rs.sigma_m))
    if cplx:
        image = np.abs(z).astype(np.float32)
        phase = np.angle(z).astype(np.float32)
        params["values"] = "complex a+bi: image = |a+bi|, phase = arg(a+bi)"
    else:
        image = z.real.astype(np.float32)
        phase = None
        params["values"] = "real: Flatland displays (and refnlos keeps) the real part"
        im = np.abs(z.imag)
        if im.max() > 0:
            params["imag_part_ignored_max_abs"] = float(im.max())
    return ImageData(image=image, phase=phase, x_m=x_m, y_m=y_m, camera=camera, filter=filt,
                     params=params)


# ============================================================================================
# writing
# ============================================================================================


def _embedded_scene(capture):
    """(scene, data) of the scene a capture embeds: (Scene or None, Flatland JSON dict or
    None)."""
    text = (capture.metadata or {}).get("scene_text")
    fmt = (capture.metadata or {}).get("scene_format")
    if not text:
        return None, None
    try:
        if fmt == "flatland-json":
            data = _load_json_text(text, "<embedded scene>")
            try:
                from ..scene.flatland_json import flatland_scene_from_dict

                return flatland_scene_from_dict(data, source="<embedded scene>"), data
            except Exception:
                return None, data
        from ..scene.toml_io import loads_toml

        return loads_toml(text, source="<embedded scene>"), None
    except Exception:
        return None, None


def _spad_boundaries(capture, scene) -> Tuple[float, float]:
    """[y_min, y_max] of Flatland's SPAD cells for the capture's SPADs; raises when the SPADs
    are not Flatland's (equal cells on the wall x = 1.2, normal (−1, 0))."""
    pts = np.asarray(capture.spad_points, np.float64)
    nrm = np.asarray(capture.spad_normals, np.float64)
    tol = 1e-9
    if np.any(np.abs(pts[:, 0] - FLATLAND_WALL_X_M) > tol):
        raise FlatlandFileError(None, "the SPADs are not on Flatland's relay wall x = 1.2 "
                                f"(x from {pts[:, 0].min():.6g} to {pts[:, 0].max():.6g})",
                                field="capture.spad_points",
                                fix="Flatland's files describe captures on its wall x = 1.2")
    if np.any(np.abs(nrm - np.array([-1.0, 0.0])) > 1e-6):
        raise FlatlandFileError(None, "the wall normal is not Flatland's (−1, 0)",
                                field="capture.spad_normals")
    y = np.sort(pts[:, 1])
    if scene is not None and getattr(scene, "spads", None) is not None and \
            scene.spads.points is None:
        lo, hi = float(scene.spads.start[1]), float(scene.spads.end[1])
        lo, hi = min(lo, hi), max(lo, hi)
        want = lo + (np.arange(len(y)) + 0.5) / len(y) * (hi - lo)
        if len(want) == len(y) and np.allclose(want, y, rtol=0, atol=1e-9):
            return lo, hi
    if len(y) < 2:
        raise FlatlandFileError(None, "one SPAD and no embedded scene: its cell (Flatland's "
                                "spad_boundaries) is unknown", field="capture.spad_points",
                                fix="export a capture rendered by refnlos (it embeds its scene)")
    d = np.diff(y)
    if np.any(np.abs(d - d.mean()) > 1e-9 * max(1.0, abs(d.mean()))) or d.mean() <= 0:
        raise FlatlandFileError(None, "the SPADs are not equally spaced (Flatland's SPADs are "
                                "the centres of equal cells)", field="capture.spad_points")
    step = float(d.mean())
    lo, hi = float(y[0] - step / 2), float(y[-1] + step / 2)
    lo, hi = round(lo, 12), round(hi, 12)
    if lo < -1 - 1e-9 or hi > 1 + 1e-9:
        raise FlatlandFileError(None, f"the SPAD cells [{lo:g}, {hi:g}] leave Flatland's wall "
                                "y ∈ [−1, 1]", field="capture.spad_points")
    return lo, hi


def _bounces(capture, scene, bounces) -> Tuple[int, int]:
    if bounces is not None:
        return int(bounces[0]), int(bounces[1])
    m = capture.metadata or {}
    if m.get("bounce_min") is not None and m.get("bounce_max") is not None:
        return int(m["bounce_min"]), int(m["bounce_max"])
    if scene is not None:
        return int(scene.capture.bounce_min), int(scene.capture.bounce_max)
    raise FlatlandFileError(None, "the capture does not record its bounce window "
                            "(metadata bounce_min / bounce_max)", field="capture.bounces_saved",
                            fix="give it with --bounces MIN MAX")


def _scene_section(capture, scene, data, notes: list) -> dict:
    from ..scene.flatland_json import _FLATLAND_NAMES

    if data is not None and isinstance(data.get("scene"), dict):
        return dict(data["scene"])
    name = getattr(scene, "name", None) or (capture.metadata or {}).get("scene_name") or \
        "unknown"
    if name not in _FLATLAND_NAMES:
        notes.append(f"scene {name!r} is not one of Flatland's scenes: Flatland cannot load "
                     "this configuration's geometry (its capture and reconstruction settings "
                     "are valid; refnlos import-flatland reads them)")
    return {"name": name}


def _recon_section(rs: dict) -> dict:
    out = {"resolution": f"{int(rs['resolution'][0])}x{int(rs['resolution'][1])}"}
    cam = rs.get("camera") or "confocal"
    out["camera_model"] = {"type": CAMERA_NAMES.get(cam, "Confocal")}
    if cam == "steady-state":
        out["camera_model"]["add_mode"] = "Absolute space"
    else:
        dt = rs.get("delta_t_m")
        g = float(rs.get("gate_time_m") or 0.0)
        if dt:
            inst = int(round(g / dt))
            out["instant"] = inst
            out["time"] = f"{js_number(inst * dt)} m"
        else:
            out["time"] = f"{js_number(g)} m"
    filt = rs.get("filter") or "none"
    f = {"type": FILTER_NAMES.get(filt, "None")}
    if filt == "phasor":
        f["wl"] = f"{100 * float(rs.get('wavelength_m') or 0.03):.10g} cm"
        f["sigma"] = f"{100 * float(rs.get('sigma_m') or 0.03):.10g} cm"
    out["filter"] = f
    return out


def config_for(capture=None, image=None, *, paths: Optional[int] = None,
               bounces=None, scene=None) -> Tuple[dict, List[str]]:
    """The Flatland configuration (``Transient.json``'s content) of a capture and / or an
    image, and notes on what Flatland's format cannot say."""
    notes: List[str] = []
    data = None
    if capture is not None:
        emb, data = _embedded_scene(capture)
        scene = scene or emb
    rs = {}
    if scene is not None:
        r = scene.reconstruction
        rs = dict(resolution=r.resolution, camera=r.camera, filter=r.filter,
                  wavelength_m=r.wavelength_m, sigma_m=r.sigma_m, gate_time_m=r.gate_time_m)
    if image is not None:
        p = image.params or {}
        rs.update({k: v for k, v in dict(
            resolution=(image.image.shape[1], image.image.shape[0]), camera=image.camera,
            filter=image.filter, wavelength_m=p.get("wavelength_m"),
            sigma_m=p.get("sigma_m"), gate_time_m=p.get("gate_time_m")).items()
            if v is not None})
    out: Dict[str, Any] = {}
    if capture is not None:
        out["scene"] = _scene_section(capture, scene, data, notes)
        lo, hi = _spad_boundaries(capture, scene)
        N = int(paths) if paths is not None else int(capture.samples)
        if N < 1:
            raise FlatlandFileError(None, "the capture records no path count (samples = 0)",
                                    field="capture.sample_count",
                                    fix="give Flatland's N (paths per laser spot) with --paths")
        bmin, bmax = _bounces(capture, scene, bounces)
        look = scene.laser.target if scene is not None else tuple(capture.laser_points[0])
        k0 = _t_start_bins(capture)
        nbins = k0 + capture.n_bins
        spread = scene.laser.spread if scene is not None else getattr(capture, "light_spread",
                                                                         "laser")
        out["light_source"] = {"spread": str(spread).capitalize(),
                               "origin": [float(v) for v in capture.laser_origin],
                               "look_at": [float(v) for v in look]}
        out["capture"] = {
            "method": "Confocal" if capture.mode == "confocal" else "Non-confocal",
            "origin": [float(v) for v in capture.sensor_origin],
            "num_spads": int(capture.n_spads),
            "spad_boundaries": [lo, hi],
            "delta_t": float(capture.delta_t_m),
            "max_time": float(nbins * capture.delta_t_m),
            "bounces_saved": [bmin, bmax],
            "sample_count": f"{N} light paths",
        }
        rs.setdefault("delta_t_m", float(capture.delta_t_m))
    elif scene is not None:
        c = scene.capture
        out["scene"] = {"name": scene.name}
        sp = scene.spads
        out["light_source"] = {"spread": scene.laser.spread.capitalize(),
                               "origin": list(scene.laser.origin),
                               "look_at": list(scene.laser.target)}
        out["capture"] = {
            "method": "Confocal" if c.mode == "confocal" else "Non-confocal",
            "origin": list(scene.sensor.origin), "num_spads": int(sp.n_spads),
            "spad_boundaries": sorted([float(sp.start[1]), float(sp.end[1])]),
            "delta_t": float(c.delta_t_m), "max_time": float(c.n_bins * c.delta_t_m),
            "bounces_saved": [int(c.bounce_min), int(c.bounce_max)],
            "sample_count": f"{int(paths or c.samples)} light paths"}
        rs.setdefault("delta_t_m", float(c.delta_t_m))
    if rs.get("resolution") is None and "capture" in out:
        from ..scene.model import ReconstructionSettings

        r = ReconstructionSettings()   # Flatland's defaults: 910x512, confocal, phasor 3 cm
        rs.update(resolution=r.resolution, camera=r.camera, filter=r.filter,
                  wavelength_m=r.wavelength_m, sigma_m=r.sigma_m, gate_time_m=0.0)
        notes.append("reconstruction: the inputs record no settings; Transient.json holds "
                     "Flatland's defaults (910x512, confocal camera, phasor 3 cm / 3 cm)")
    if rs.get("resolution") is not None:
        out["reconstruction"] = _recon_section(rs)
    out["superimpose_geometry"] = False
    return out, notes


def _t_start_bins(capture) -> int:
    """Bins of width Δt before t_start (Flatland's bins start at emission); raises when
    t_start is not a whole number of bins or first_and_last is False."""
    if not capture.first_and_last:
        raise FlatlandFileError(None, "the capture's times exclude the device legs "
                                "(first_and_last False); Flatland's include them",
                                field="capture.first_and_last",
                                fix="render with first_and_last = true")
    k = capture.t_start_m / capture.delta_t_m
    kr = int(round(k))
    if kr < 0 or abs(k - kr) > 1e-6:
        raise FlatlandFileError(None, f"t_start = {capture.t_start_m:g} m is not a whole number "
                                f"of bins of {capture.delta_t_m:g} m (Flatland's bins start "
                                "at t = 0)", field="capture.t_start_m",
                                fix="render with t_start_m a multiple of delta_t_m (or 0)")
    return kr


def signal_text(values_flatland_order: np.ndarray) -> str:
    """The text of a ``Transient_signal.csv``: one line per row, values as Flatland writes
    float32 (no trailing comma, ``\\n`` after every line)."""
    v = np.asarray(values_flatland_order, np.float32)
    lines = []
    for row in v:
        lines.append(",".join("0" if x == 0 else js_number(float(x)) for x in row.tolist()))
    return "\n".join(lines) + "\n"


def _complex_token(a: float, b: float) -> str:
    ra = "0" if a == 0 else js_number(a)
    if b < 0:
        return f"{ra}{js_number(b)}i"
    if b > 0:
        return f"{ra}+{js_number(b)}i"
    return ra


def reconstruction_text(real: np.ndarray, imag: Optional[np.ndarray] = None) -> str:
    """The text of a ``Transient.csv`` (rows = lines, every value followed by a comma)."""
    a = np.asarray(real, np.float32)
    if imag is None:
        return "".join("".join(("0" if x == 0 else js_number(x)) + "," for x in row.tolist())
                       + "\n" for row in a)
    b = np.asarray(imag, np.float32)
    out = []
    for ra, rb in zip(a.tolist(), b.tolist()):
        out.append("".join(_complex_token(x, y) + "," for x, y in zip(ra, rb)) + "\n")
    return "".join(out)


def flatland_signal_values(capture, *, scale: str = "flatland", kappa: float = KAPPA_NOMINAL,
                           paths: Optional[int] = None) -> Tuple[np.ndarray, dict]:
    """(rows in Flatland's SPAD order with t_start padded to t = 0, metadata) of a capture."""
    if capture.mode == "exhaustive":
        raise FlatlandFileError(None, "an exhaustive capture has no Flatland equivalent "
                                "(Flatland captures single or confocal)", field="capture.mode",
                                fix="export one laser spot: Capture.single_laser(i)")
    if scale not in SCALES:
        raise ValueError(f"scale: {scale!r} is not one of {', '.join(SCALES)}")
    if not (np.isfinite(kappa) and kappa > 0):
        raise ValueError(f"kappa: {kappa!r} must be a positive number")
    H = np.asarray(capture.H)
    if not np.all(np.isfinite(H)):
        raise FlatlandFileError(None, "H has NaN or infinite values", field="capture.H")
    k0 = _t_start_bins(capture)
    N = int(paths) if paths is not None else int(capture.samples)
    if N < 1:
        raise FlatlandFileError(None, "the capture records no path count (samples = 0)",
                                field="capture.samples",
                                fix="give Flatland's N (paths per laser spot) with --paths")
    w = sensor_factors(capture.spad_points, capture.spad_normals, capture.sensor_origin,
                       capture.mode)
    if scale == "flatland":
        vals = (float(kappa) * N * w[:, None]) * H.astype(np.float64)
    else:
        vals = H.astype(np.float64)
    order = np.argsort(-np.asarray(capture.spad_points)[:, 1], kind="stable")  # from the top
    rows = np.zeros((len(order), k0 + capture.n_bins), np.float32)
    rows[:, k0:] = vals[order].astype(np.float32)
    meta = _flatland_metadata(scale, kappa, N, w, capture.mode, capture.delta_t_m, {
        "written": ("kappa · N · w_s · H_refnlos (Flatland's scale, to kappa's ±5 %)"
                    if scale == "flatland" else "H_refnlos as is (not Flatland's scale)"),
        "t_start_padding_bins": k0,
        "row_order": "line r is the SPAD with the r-th largest y (Flatland's order, from the "
                     "top); sensor_factor_w_s is in the capture's SPAD order",
    })
    if k0:
        meta["t_start_note"] = (f"the first {k0} bins (before the capture's t_start) were not "
                                "recorded: written as 0")
    return rows, meta


def write_transient_signal(path: PathLike, capture, **kw) -> dict:
    """Write a capture as Flatland's ``Transient_signal.csv``; returns the metadata."""
    from ._atomic import atomic_path

    rows, meta = flatland_signal_values(capture, **kw)
    text = signal_text(rows)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8", newline="")
    return meta


def flatland_image_values(image) -> Tuple[np.ndarray, Optional[np.ndarray], dict]:
    """(real, imag or None, metadata) of an image as Flatland's ``Transient.csv`` holds it."""
    from .images import as_image_data

    d = as_image_data(image, "image")
    img = np.asarray(d.image, np.float64)
    if not np.all(np.isfinite(img)):
        raise FlatlandFileError(None, "the image has NaN or infinite values", field="image")
    flip = d.y_m is not None and len(d.y_m) > 1 and d.y_m[-1] < d.y_m[0]
    cplx = d.phase is not None and _is_complex_image(d.camera or "confocal", d.filter or "")
    if cplx:
        z = img * np.exp(1j * np.asarray(d.phase, np.float64))
        re_, im_ = z.real, z.imag
    else:
        re_, im_ = img, None
    if flip:
        re_ = re_[::-1]
        im_ = None if im_ is None else im_[::-1]
    meta = {"values": "complex a+bi = image·exp(i·phase)" if cplx else "real (the image)",
            "grid": "Flatland reads line j as y = −1 + 2j/(height − 1) and value i as "
                    "x = −1.78 + 3.56 i/(width − 1)"}
    Hh, W = img.shape
    if d.x_m is not None and d.y_m is not None:
        fx, fy = flatland_grid(W, Hh)
        dx = np.max(np.abs(np.sort(d.x_m) - fx))
        dy = np.max(np.abs(np.sort(d.y_m) - fy))
        meta["grid_offset_m"] = [float(dx), float(dy)]
        px = 3.56 / max(W - 1, 1)
        py = 2.0 / max(Hh - 1, 1)
        if dx > 0.51 * px + 1e-9 or dy > 0.51 * py + 1e-9:
            meta["grid_warning"] = (f"the image's voxels are up to {dx:.3g} m (x) / {dy:.3g} m "
                                    "(y) from Flatland's pixels: its extent is not Flatland's "
                                    "box [−1.78, 1.78] × [−1, 1]")
    return re_, im_, meta


def write_reconstruction(path: PathLike, image) -> dict:
    """Write an image as Flatland's ``Transient.csv``; returns the metadata."""
    from ._atomic import atomic_path

    re_, im_, meta = flatland_image_values(image)
    text = reconstruction_text(re_, im_)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(text, encoding="utf-8", newline="")
    return meta


__all__ = ["read_transient_signal", "read_reconstruction", "write_transient_signal",
           "write_reconstruction", "config_for", "sensor_factors", "js_number", "js_float32",
           "parse_value", "signal_text", "reconstruction_text", "flatland_signal_values",
           "flatland_image_values", "flatland_grid", "flatland_bins", "find_config",
           "detect_kind", "FlatlandConfig", "FlatlandFileError", "KAPPA_RANGE",
           "KAPPA_NOMINAL", "FLATLAND_EXTENT", "RELATION"]
