"""Read and write captures in tal's HDF5 format (REFERENCE §8), so tal can image refnlos data
and refnlos can image tal data.

Layout written (checked against tal 0.20.0, ``tal/io/capture_data.py`` and ``tal/enums.py``):

======================================  ==================================================
dataset                                 content
======================================  ==================================================
``H``                                   float32, time axis first. single / confocal:
                                        (T, S) with ``H_format = T_Si``; exhaustive:
                                        (T, L, S) with ``H_format = T_Li_Si``.
``H_format``                            HDF5 enum of shape (1,), tal's ``HFormat`` values
                                        (T_Sx_Sy = 1, T_Lx_Ly_Sx_Sy = 2, T_Si = 3, T_Li_Si = 4),
                                        written exactly as ``tal.io.write_capture`` does.
``sensor_xyz``, ``laser_xyz``           (3,) float64 device origins x_s0, x_l0 (z = 0).
``sensor_grid_xyz``                     (S, 3) SPAD points x_s (z = 0).
``sensor_grid_normals``                 (S, 3) wall normals at x_s (z = 0).
``laser_grid_xyz``, ``..._normals``     (L, 3) laser spots: one row (single), the SPAD points
                                        (confocal; tal's ``is_confocal()`` tests
                                        ``allclose(sensor_grid_xyz, laser_grid_xyz)``), or the
                                        L illuminated points (exhaustive).
``sensor_grid_format``,                 enum ``GridFormat.N_3`` (= 1).
``laser_grid_format``
``delta_t``, ``t_start``                float64 scalars, OPL metres; bin n covers
                                        [t_start + n·delta_t, t_start + (n+1)·delta_t).
``t_accounts_first_and_last_bounces``   bool (refnlos ``first_and_last``).
``scene_info``                          text, YAML for tal: ``{"original_format": "refnlos",
                                        "refnlos": {format_version, version, mode, samples,
                                        units, metadata}}``. Written as YAML-compatible JSON
                                        (see :mod:`refnlos.io._meta`).
======================================  ==================================================

tal's reader rejects any other top-level dataset or group (``AssertionError: raw_data contains
unknown key``), so refnlos's own metadata lives inside ``scene_info`` (plus two root attributes,
which tal ignores); the scene file text is ``metadata["scene_text"]`` with
``metadata["scene_format"]``.

The reader also takes tal files written by other tools (``T_Sx_Sy`` / ``T_Lx_Ly_Sx_Sy`` grids
are flattened to point lists in C order, as tal's own ``convert_to_N_3`` does; z is dropped with
a :class:`CaptureFileWarning` when it is not 0) and raises :class:`CaptureFileError` naming the
file, the dataset and the problem for anything it cannot use.
"""
from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any, Optional, Tuple, Union

import numpy as np

from ..capture import Capture
from . import _meta
from ._atomic import atomic_path

PathLike = Union[str, os.PathLike]

#: tal.enums.HFormat values (tal 0.20.0).
H_FORMATS = {"UNKNOWN": 0, "T_Sx_Sy": 1, "T_Lx_Ly_Sx_Sy": 2, "T_Si": 3, "T_Li_Si": 4}
#: tal.enums.GridFormat values.
GRID_FORMATS = {"UNKNOWN": 0, "N_3": 1, "X_Y_3": 2}
_H_NAMES = {v: k for k, v in H_FORMATS.items()}
_GRID_NAMES = {v: k for k, v in GRID_FORMATS.items()}

#: Version of the refnlos section of ``scene_info``.
FORMAT_VERSION = 1

#: Required tal datasets (the others have defaults, with a warning).
REQUIRED = ("H", "H_format", "sensor_grid_xyz", "laser_grid_xyz", "delta_t")

_Z_TOL = 1e-9
_BLOCK_BYTES = 64 << 20  # H is transposed in blocks of this size (bounded extra memory)


class CaptureFileError(ValueError):
    """A capture file cannot be read (or written): names the file, the dataset and the problem."""

    def __init__(self, path: PathLike, dataset: Optional[str], problem: str):
        self.path = os.fspath(path)
        self.dataset = dataset
        self.problem = problem
        where = f"{self.path}: dataset '{dataset}'" if dataset else self.path
        super().__init__(f"{where}: {problem}")


class CaptureFileWarning(UserWarning):
    """A capture file was read with an assumption (z dropped, a default filled in, ...)."""


# ============================================================================================
# writing
# ============================================================================================


def _xyz(points2: np.ndarray) -> np.ndarray:
    pts = np.asarray(points2, dtype=np.float64).reshape(-1, 2)
    return np.concatenate([pts, np.zeros((len(pts), 1))], axis=1)


def _enum_dataset(f, name: str, values: dict, value: int) -> None:
    # Exactly what tal.io.capture_data.write_hdf5 does for an Enum: a (1,) dataset of an HDF5
    # enum type with integer base (so h5dump shows the names and tal parses ``HFormat(int)``).
    import h5py

    dt = h5py.enum_dtype(dict(values), basetype="i")
    ds = f.create_dataset(name, (1,), dtype=dt)
    ds[0] = value


def scene_info_for(capture: Capture, scene_text: Optional[str] = None,
                   scene_format: Optional[str] = None) -> dict:
    """The ``scene_info`` dictionary written for ``capture`` (a copy of its metadata plus the
    refnlos fields that tal has no dataset for)."""
    from .. import __version__

    metadata = dict(capture.metadata)
    if scene_text is not None:
        metadata["scene_text"] = scene_text
    if scene_format is not None:
        metadata["scene_format"] = scene_format
    return {
        "original_format": "refnlos",
        "refnlos": {
            "format_version": FORMAT_VERSION,
            "version": __version__,
            "mode": capture.mode,
            "samples": int(capture.samples),
            "units": {"length": "m", "time": "optical path length, m (c = 1)",
                      "H": "radiance integrated over the bin, unit-power laser"},
            "dimensions": 2,
            "metadata": metadata,
        },
    }


def write_capture(path: PathLike, capture: Capture, *, scene_text: Optional[str] = None,
                  scene_format: Optional[str] = None, compression_level: int = 0) -> None:
    """Write ``capture`` to ``path`` in tal's HDF5 format, atomically.

    Parameters
    ----------
    path : file name (``.h5`` / ``.hdf5`` by convention). The file is written to
        ``path + ".tmp"`` in the same folder and renamed over ``path`` only when complete, so a
        crash or kill never leaves a truncated file under ``path`` (the previous file survives).
    capture : the :class:`~refnlos.capture.Capture` to store.
    scene_text : text of the scene file (TOML or Flatland JSON) to embed, stored as
        ``metadata["scene_text"]`` (overrides a value already in ``capture.metadata``).
    scene_format : its format name (``"refnlos-toml"``, ``"flatland-json"``), stored as
        ``metadata["scene_format"]``.
    compression_level : gzip level 0–9 for ``H`` (0: none, the default, as in tal).

    Raises
    ------
    CaptureFileError
        if the folder cannot be written (the message names the file).
    """
    import h5py

    if not isinstance(capture, Capture):
        raise TypeError(f"write_capture: expected a refnlos Capture, got {type(capture).__name__}")
    if not (isinstance(compression_level, (int, np.integer)) and 0 <= compression_level <= 9):
        raise ValueError(f"write_capture: compression_level={compression_level!r} must be an "
                         "integer 0..9")
    info_text = _meta.dumps(scene_info_for(capture, scene_text, scene_format))
    H = capture.H
    n_bad = int(np.count_nonzero(~np.isfinite(H)))
    if n_bad:
        warnings.warn(f"write_capture: Capture.H has {n_bad} NaN or infinite values; the file is "
                      f"written, but read it back with read_capture({os.fspath(path)!r}, "
                      "allow_nonfinite=True)", CaptureFileWarning, stacklevel=2)
    from .. import __version__

    try:
        with atomic_path(path) as tmp:
            with h5py.File(tmp, "w") as f:
                f.attrs["creator"] = f"refnlos {__version__}"
                f.attrs["refnlos_format_version"] = FORMAT_VERSION
                _write_H(f, H, capture.mode, int(compression_level))
                exhaustive = capture.mode == "exhaustive"
                _enum_dataset(f, "H_format", H_FORMATS,
                              H_FORMATS["T_Li_Si" if exhaustive else "T_Si"])
                f["sensor_xyz"] = _xyz(capture.sensor_origin)[0]
                f["laser_xyz"] = _xyz(capture.laser_origin)[0]
                f["sensor_grid_xyz"] = _xyz(capture.spad_points)
                f["sensor_grid_normals"] = _xyz(capture.spad_normals)
                f["laser_grid_xyz"] = _xyz(capture.laser_points)
                f["laser_grid_normals"] = _xyz(capture.laser_normals)
                _enum_dataset(f, "sensor_grid_format", GRID_FORMATS, GRID_FORMATS["N_3"])
                _enum_dataset(f, "laser_grid_format", GRID_FORMATS, GRID_FORMATS["N_3"])
                f["delta_t"] = np.float64(capture.delta_t_m)
                f["t_start"] = np.float64(capture.t_start_m)
                f["t_accounts_first_and_last_bounces"] = np.bool_(capture.first_and_last)
                f["scene_info"] = info_text
    except OSError as e:
        raise CaptureFileError(path, None, f"cannot write the file ({e})") from e


def _write_H(f, H: np.ndarray, mode: str, compression_level: int) -> None:
    """H[..., t] → dataset with time first, transposed in bounded blocks."""
    kw = {"compression": "gzip", "compression_opts": compression_level} if compression_level \
        else {}
    if mode != "exhaustive":  # (S, T) → (T, S), in blocks of time bins (no full copy of H)
        S, T = H.shape
        ds = f.create_dataset("H", shape=(T, S), dtype=np.float32, **kw)
        step = max(1, _BLOCK_BYTES // max(1, S * 4))
        for t0 in range(0, T, step):
            t1 = min(T, t0 + step)
            ds[t0:t1, :] = np.ascontiguousarray(H[:, t0:t1].T, dtype=np.float32)
        return
    L, S, T = H.shape
    ds = f.create_dataset("H", shape=(T, L, S), dtype=np.float32, **kw)
    step = max(1, _BLOCK_BYTES // max(1, S * T * 4))
    for l0 in range(0, L, step):
        l1 = min(L, l0 + step)
        ds[:, l0:l1, :] = np.moveaxis(H[l0:l1], -1, 0)


# ============================================================================================
# reading
# ============================================================================================


class _Reader:
    """Reads datasets of one open file, turning every low-level failure into CaptureFileError."""

    def __init__(self, f, path: Path):
        self.f = f
        self.path = path

    def error(self, dataset: Optional[str], problem: str) -> CaptureFileError:
        return CaptureFileError(self.path, dataset, problem)

    def has(self, name: str) -> bool:
        return name in self.f

    def raw(self, name: str, required: bool = True) -> Any:
        """Value of dataset ``name`` (None when absent / empty and not required)."""
        import h5py

        if name not in self.f:
            if required:
                raise self.error(name, "is missing (a tal capture file needs it)")
            return None
        obj = self.f[name]
        if not isinstance(obj, h5py.Dataset):
            raise self.error(name, f"is a {type(obj).__name__}, expected a dataset")
        try:
            value = obj[()]
        except (OSError, RuntimeError, ValueError, TypeError) as e:
            raise self.error(name, f"cannot be read (damaged or truncated file?): {e}") from None
        if isinstance(value, h5py.Empty):
            if required:
                raise self.error(name, "is empty")
            return None
        return value

    def enum(self, name: str, names: dict, required: bool = True) -> Optional[str]:
        value = self.raw(name, required)
        if value is None:
            return None
        if isinstance(value, np.ndarray):
            if value.size != 1:
                raise self.error(name, f"must hold one value, has shape {value.shape}")
            value = value.reshape(-1)[0]
        if isinstance(value, (bytes, np.bytes_)):
            value = value.decode("utf-8", "replace")
        if isinstance(value, str):
            if value in names.values():
                return value
            raise self.error(name, f"{value!r} is not one of {sorted(names.values())}")
        try:
            iv = int(value)
        except (TypeError, ValueError):
            raise self.error(name, f"{value!r} is not a format code") from None
        if iv not in names or names[iv] == "UNKNOWN":
            known = ", ".join(f"{v} ({k})" for k, v in names.items() if v != "UNKNOWN")
            raise self.error(name, f"unknown value {iv}; known: {known}")
        return names[iv]

    def scalar(self, name: str, required: bool = True) -> Optional[float]:
        value = self.raw(name, required)
        if value is None:
            return None
        arr = np.asarray(value)
        if arr.size != 1 or arr.dtype.kind not in "fiub":
            raise self.error(name, f"must be one number, got {arr.dtype} of shape {arr.shape}")
        x = float(arr.reshape(-1)[0])
        if not np.isfinite(x):
            raise self.error(name, f"{x} is not a finite number")
        return x

    def points(self, name: str, fmt: str, required: bool = True) -> Optional[np.ndarray]:
        """An (N, 3) or (X, Y, 3) grid as (N, 3) float64 (C order, as tal's convert_to_N_3)."""
        value = self.raw(name, required)
        if value is None:
            return None
        arr = np.asarray(value)
        if arr.dtype.kind not in "fiu":
            raise self.error(name, f"must hold numbers, has dtype {arr.dtype}")
        want = 2 if fmt == "N_3" else 3
        if arr.ndim != want or arr.shape[-1] != 3:
            shape = "(N, 3)" if fmt == "N_3" else "(X, Y, 3)"
            raise self.error(name, f"has shape {arr.shape}; grid format {fmt} needs {shape}")
        arr = arr.astype(np.float64).reshape(-1, 3)
        if not np.all(np.isfinite(arr)):
            raise self.error(name, "contains NaN or infinite coordinates")
        return arr


def _grid_format(r: _Reader, name: str, grid_name: str) -> str:
    fmt = r.enum(name, _GRID_NAMES, required=False)
    if fmt is not None:
        return fmt
    # tal's own writers always store it; infer from the grid for other writers.
    value = r.raw(grid_name, required=True)
    nd = np.ndim(value)
    if nd == 2:
        return "N_3"
    if nd == 3:
        return "X_Y_3"
    raise r.error(grid_name, f"has shape {np.shape(value)}; expected (N, 3) or (X, Y, 3)")


def _to_2d(r: _Reader, xyz: np.ndarray, name: str, normals: bool, z_notes: list) -> np.ndarray:
    z = xyz[:, 2]
    if np.any(np.abs(z) > _Z_TOL):
        z_notes.append(f"{name} (max |z| = {np.max(np.abs(z)):.3g})")
    xy = xyz[:, :2].copy()
    if normals:
        n = np.linalg.norm(xy, axis=1)
        flat = n <= 1e-12
        if np.any(flat):
            warnings.warn(
                f"{r.path}: dataset '{name}': {int(flat.sum())} normals are perpendicular to the "
                "flatland (x, y) plane (a 3-D capture with its wall in the z = 0 plane?); they "
                "are left as (0, 0)", CaptureFileWarning, stacklevel=4)
        xy[~flat] /= n[~flat, None]
    return xy


def _declared_H(r: _Reader, h_format: str):
    """The H dataset and its shape in refnlos order ((S, T) or (L, S, T)), checked without
    reading any data."""
    import h5py

    if "H" not in r.f:
        raise r.error("H", "is missing (a tal capture file needs it)")
    ds = r.f["H"]
    if not isinstance(ds, h5py.Dataset):
        raise r.error("H", f"is a {type(ds).__name__}, expected a dataset")
    if ds.shape is None:
        raise r.error("H", "is empty")
    want = {"T_Si": 2, "T_Sx_Sy": 3, "T_Li_Si": 3, "T_Lx_Ly_Sx_Sy": 5}[h_format]
    if len(ds.shape) != want:
        raise r.error("H", f"has shape {ds.shape} but H_format {h_format} needs {want} axes "
                      f"({', '.join(h_format.split('_'))})")
    if ds.dtype.kind not in "fiu":
        raise r.error("H", f"has dtype {ds.dtype}; expected real numbers (float32)")
    if 0 in ds.shape:
        raise r.error("H", f"has shape {ds.shape} (an empty axis)")
    sh = tuple(int(v) for v in ds.shape)
    T = sh[0]
    if h_format == "T_Si":
        shape = (sh[1], T)
    elif h_format == "T_Sx_Sy":
        shape = (sh[1] * sh[2], T)
    elif h_format == "T_Li_Si":
        shape = (sh[1], sh[2], T)
    else:
        shape = (sh[1] * sh[2], sh[3] * sh[4], T)
    return ds, shape


def H_read_bytes(ds, shape) -> list:
    """The allocations of reading dataset ``ds`` as a refnlos float32 H of ``shape``: the
    result, the whole dataset in its own dtype (2-D and grid formats) or one block
    (``T_Li_Si``), and the finite-value mask."""
    n = int(np.prod(shape, dtype=np.int64))
    item = int(ds.dtype.itemsize)
    raw = n * item if len(shape) == 2 or len(ds.shape) == 5 else min(n * item, 2 * _BLOCK_BYTES)
    return [("H (float32)", 4 * n), (f"H as stored ({ds.dtype})", raw),
            ("finite-value mask", n)]


def _read_H(r: _Reader, h_format: str,
            allow_nonfinite: bool) -> Tuple[np.ndarray, Tuple[int, ...]]:
    """H with the time axis last: (S, T) or (L, S, T); also the file's shape."""
    ds, _ = _declared_H(r, h_format)
    T = ds.shape[0]
    try:
        if h_format in ("T_Si", "T_Sx_Sy"):
            H = np.ascontiguousarray(ds[()].reshape(T, -1).T, dtype=np.float32)
        else:
            if h_format == "T_Li_Si":
                src = ds
            else:  # (T, Lx, Ly, Sx, Sy): rare; flatten in memory (C order, as tal does)
                src = ds[()].reshape(T, ds.shape[1] * ds.shape[2], -1)
            L, S = src.shape[1], src.shape[2]
            H = np.empty((L, S, T), dtype=np.float32)
            step = max(1, _BLOCK_BYTES // max(1, S * T * 4))
            for l0 in range(0, L, step):
                l1 = min(L, l0 + step)
                H[l0:l1] = np.moveaxis(src[:, l0:l1, :], 0, -1)
    except (OSError, RuntimeError) as e:
        raise r.error("H", f"cannot be read (damaged or truncated file?): {e}") from None
    bad = ~np.isfinite(H)
    if bad.any() and allow_nonfinite:
        warnings.warn(f"{r.path}: dataset 'H': contains {int(bad.sum())} NaN or infinite values "
                      "(read anyway: allow_nonfinite=True)", CaptureFileWarning, stacklevel=4)
    elif bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        n = int(bad.sum())
        raise r.error("H", f"contains {n} NaN or infinite values (first at H{list(idx)} in "
                      "refnlos order [..., spad, bin]); to inspect it anyway use "
                      "read_capture(path, allow_nonfinite=True)")
    return H, tuple(ds.shape)


def _scene_info(r: _Reader) -> Tuple[Optional[dict], Optional[str]]:
    value = r.raw("scene_info", required=False)
    if value is None:
        return None, None
    if isinstance(value, np.ndarray) and value.size == 1:
        value = value.reshape(-1)[0]
    if isinstance(value, (bytes, np.bytes_)):
        text = value.decode("utf-8", "replace")
    elif isinstance(value, str):
        text = value
    else:
        return None, None
    try:
        parsed = _meta.loads(text)
    except ValueError:
        try:
            import yaml  # tal's own files: YAML written by PyYAML

            parsed = yaml.safe_load(text)
        except Exception:
            parsed = None
    return (parsed if isinstance(parsed, dict) else None), text


def read_capture(path: PathLike, *, allow_nonfinite: bool = False,
                 header_only: bool = False) -> Capture:
    """Read a capture from a tal-format HDF5 file (written by refnlos, tal or another tool).

    The result has H with the time axis last (``H[s, t]`` or ``H[l, s, t]``) and 2-D points. For
    files written by refnlos everything round-trips exactly (H bit for bit, points, mode,
    samples, metadata). For other tal files: the mode is inferred (one laser point: single;
    laser points equal to the SPAD points: confocal; ``T_Li_Si`` / ``T_Lx_Ly_Sx_Sy``:
    exhaustive), grids are flattened in C order, z is dropped (a :class:`CaptureFileWarning`
    when it is not 0), and the parsed ``scene_info`` goes to ``metadata["scene_info"]``.

    ``allow_nonfinite=True`` accepts NaN / infinite values in H (with a warning) instead of
    raising, to inspect a damaged render.

    The declared shape of H is checked against the grids and its reading against the
    available memory (every copy counted, :func:`H_read_bytes`) before any of it is read.
    ``header_only=True`` reads everything but H: the result's H is a read-only array of zeros
    of the declared shape that takes no memory (what ``refnlos info`` uses).

    Raises
    ------
    CaptureFileError
        naming the file, the dataset and the problem: no such file, not an HDF5 file,
        truncated / damaged data, a missing dataset, a shape that does not match ``H_format`` or
        the grids, NaN / infinite values in H or the grids, an unknown ``H_format``.
    """
    import h5py

    p = Path(path)
    if not p.exists():
        raise CaptureFileError(p, None, "no such file")
    if p.is_dir():
        raise CaptureFileError(p, None, "is a folder, not a capture file")
    try:
        f = h5py.File(p, "r")
    except OSError as e:
        raise CaptureFileError(p, None, f"is not a readable HDF5 file ({e})") from None
    try:
        with f:
            return _read(_Reader(f, p), allow_nonfinite, header_only)
    except CaptureFileError:
        raise
    except OSError as e:  # anything h5py raises that a dataset read did not catch
        raise CaptureFileError(p, None, f"cannot be read (damaged or truncated file?): {e}") \
            from None
    except (KeyError, ValueError, TypeError, IndexError, AttributeError, OverflowError,
            RuntimeError, UnicodeError) as e:
        # A damaged file makes h5py fail in many ways (a corrupted datatype message raises
        # KeyError or ValueError when an object is opened): report it as a bad file.
        raise CaptureFileError(p, None, "cannot be read (damaged file or unexpected content): "
                               f"{type(e).__name__}: {e}") from None


def H_stats(path: PathLike, max_bytes: int = 1 << 30) -> Optional[dict]:
    """Sum (float64), maximum and non-finite count of the stored H, read in blocks of bounded
    size, or None when the stored H is larger than ``max_bytes``."""
    import h5py

    with h5py.File(path, "r") as f:
        ds = f["H"]
        if ds.size * ds.dtype.itemsize > max_bytes:
            return None
        total, vmax, bad = 0.0, -np.inf, 0
        step = max(1, _BLOCK_BYTES // max(1, int(np.prod(ds.shape[1:])) * ds.dtype.itemsize))
        for t0 in range(0, ds.shape[0], step):
            blk = np.asarray(ds[t0:t0 + step], dtype=np.float64)
            fin = np.isfinite(blk)
            bad += int(blk.size - np.count_nonzero(fin))
            total += float(blk[fin].sum())
            if fin.any():
                vmax = max(vmax, float(blk[fin].max()))
        return {"H_sum": total, "H_max": vmax if np.isfinite(vmax) else 0.0,
                "H_nonfinite": bad}


def _read(r: _Reader, allow_nonfinite: bool = False, header_only: bool = False) -> Capture:
    h_format = r.enum("H_format", _H_NAMES, required=True)
    ds, declared = _declared_H(r, h_format)
    file_shape = tuple(ds.shape)

    s_fmt = _grid_format(r, "sensor_grid_format", "sensor_grid_xyz")
    l_fmt = _grid_format(r, "laser_grid_format", "laser_grid_xyz")
    s_xyz = r.points("sensor_grid_xyz", s_fmt)
    l_xyz = r.points("laser_grid_xyz", l_fmt)
    # Shapes and memory from the declared shape, before reading any of H (a small file can
    # declare a huge, compressed or unallocated H).
    if declared[-2] != len(s_xyz):
        raise r.error("H", f"has shape {file_shape}: {declared[-2]} sensor points but "
                      f"sensor_grid_xyz has {len(s_xyz)}")
    if len(declared) == 3 and declared[0] != len(l_xyz):
        raise r.error("H", f"has shape {file_shape}: {declared[0]} laser points but "
                      f"laser_grid_xyz has {len(l_xyz)}")
    if header_only:
        H = np.broadcast_to(np.float32(0.0), declared)
    else:
        from ..runtime.resources import InsufficientMemoryError, check_memory

        try:
            check_memory(H_read_bytes(ds, declared), what=f"reading H of shape {file_shape}",
                         fix="Read it on a machine with more memory.")
        except InsufficientMemoryError as e:
            raise r.error("H", str(e)) from None
        H, file_shape = _read_H(r, h_format, allow_nonfinite)
    s_n = r.points("sensor_grid_normals", s_fmt, required=False)
    l_n = r.points("laser_grid_normals", l_fmt, required=False)
    for name, grid, ref in (("sensor_grid_normals", s_n, s_xyz),
                            ("laser_grid_normals", l_n, l_xyz)):
        if grid is not None and grid.shape != ref.shape:
            raise r.error(name, f"has {len(grid)} points but the grid has {len(ref)}")

    delta_t = r.scalar("delta_t")
    if delta_t <= 0:
        raise r.error("delta_t", f"{delta_t} must be positive (bin width, OPL metres)")
    t_start = r.scalar("t_start", required=False)
    if t_start is None:
        warnings.warn(f"{r.path}: dataset 't_start' is missing; using 0", CaptureFileWarning,
                      stacklevel=3)
        t_start = 0.0
    fl = r.raw("t_accounts_first_and_last_bounces", required=False)
    if fl is None:
        warnings.warn(f"{r.path}: dataset 't_accounts_first_and_last_bounces' is missing; "
                      "assuming True", CaptureFileWarning, stacklevel=3)
        first_and_last = True
    else:
        arr = np.asarray(fl)
        if arr.size != 1 or arr.dtype.kind not in "biuf" or not np.all(np.isfinite(arr)):
            raise r.error("t_accounts_first_and_last_bounces",
                          f"must be one boolean, got {arr.dtype} of shape {arr.shape}")
        first_and_last = bool(arr.reshape(-1)[0])

    devices = {}
    for name in ("sensor_xyz", "laser_xyz"):
        v = r.raw(name, required=False)
        if v is None:
            if first_and_last:
                raise r.error(name, "is missing, and t_accounts_first_and_last_bounces is True "
                              "(the device position is part of every recorded time)")
            warnings.warn(f"{r.path}: dataset '{name}' is missing; using the origin",
                          CaptureFileWarning, stacklevel=3)
            v = np.zeros(3)
        v = np.asarray(v)
        if v.dtype.kind not in "biuf":
            raise r.error(name, f"must be 3 finite coordinates, got {v.dtype} of shape {v.shape}")
        v = v.astype(np.float64)
        if v.size != 3 or not np.all(np.isfinite(v)):
            raise r.error(name, f"must be 3 finite coordinates, got shape {v.shape}")
        devices[name] = v.reshape(1, 3)

    info, info_text = _scene_info(r)
    own = info is not None and info.get("original_format") == "refnlos" \
        and isinstance(info.get("refnlos"), dict)
    ours = info["refnlos"] if own else {}

    # -- shapes: H against the grids -----------------------------------------------------
    n_s, n_l = len(s_xyz), len(l_xyz)
    exhaustive = h_format in ("T_Li_Si", "T_Lx_Ly_Sx_Sy")
    if H.shape[-2] != n_s:
        raise r.error("H", f"has shape {file_shape}: {H.shape[-2]} sensor points but "
                      f"sensor_grid_xyz has {n_s}")
    if exhaustive and H.shape[0] != n_l:
        raise r.error("H", f"has shape {file_shape}: {H.shape[0]} laser points but "
                      f"laser_grid_xyz has {n_l}")

    # -- mode ----------------------------------------------------------------------------
    if exhaustive:
        mode = "exhaustive"
    elif n_l == 1 and not (n_s == 1 and ours.get("mode") == "confocal"):
        mode = "single"
    elif n_l == n_s and np.allclose(l_xyz, s_xyz):
        mode = "confocal"
    else:
        raise r.error("laser_grid_xyz", f"has {n_l} points for {h_format} data with {n_s} "
                      "sensor points: refnlos reads one laser point (single) or laser points "
                      "equal to the sensor points (confocal)")
    if own and ours.get("mode") not in (None, mode):
        raise r.error("scene_info", f"says mode {ours.get('mode')!r} but the datasets describe "
                      f"a {mode} capture")

    z_notes: list = []
    spad_points = _to_2d(r, s_xyz, "sensor_grid_xyz", False, z_notes)
    laser_points = _to_2d(r, l_xyz, "laser_grid_xyz", False, z_notes)
    origin_s = _to_2d(r, devices["sensor_xyz"], "sensor_xyz", False, z_notes)[0]
    origin_l = _to_2d(r, devices["laser_xyz"], "laser_xyz", False, z_notes)[0]
    if z_notes:
        warnings.warn(f"{r.path}: z is not 0 in {', '.join(z_notes)}; refnlos is 2-D and drops "
                      "z (projection onto the flatland plane)", CaptureFileWarning, stacklevel=3)
    normals = {}
    for name, grid, n in (("sensor_grid_normals", s_n, n_s), ("laser_grid_normals", l_n, n_l)):
        if grid is None:
            warnings.warn(f"{r.path}: dataset '{name}' is missing; normals set to (0, 0)",
                          CaptureFileWarning, stacklevel=3)
            normals[name] = np.zeros((n, 2))
        elif own:
            normals[name] = grid[:, :2].copy()  # exact round trip, no renormalisation
        else:
            normals[name] = _to_2d(r, grid, name, True, [])

    if own:
        metadata = ours.get("metadata") or {}
        if not isinstance(metadata, dict):
            raise r.error("scene_info", "refnlos.metadata is not a mapping")
        samples = ours.get("samples", 0)
    else:
        metadata = {"source_format": "tal"}
        if info is not None:
            metadata["scene_info"] = info
        elif info_text is not None:
            metadata["scene_info_text"] = info_text
        samples = 0
    try:
        samples = int(samples)
    except (TypeError, ValueError):
        raise r.error("scene_info", f"refnlos.samples = {samples!r} is not an integer") from None

    try:
        return Capture(
            H=H, mode=mode, spad_points=spad_points, spad_normals=normals["sensor_grid_normals"],
            laser_points=laser_points, laser_normals=normals["laser_grid_normals"],
            laser_origin=origin_l, sensor_origin=origin_s, delta_t_m=delta_t, t_start_m=t_start,
            first_and_last=first_and_last, samples=samples, metadata=dict(metadata))
    except ValueError as e:
        raise CaptureFileError(r.path, None, f"inconsistent capture: {e}") from None


__all__ = ["write_capture", "read_capture", "H_stats", "H_read_bytes", "CaptureFileError", "CaptureFileWarning",
           "H_FORMATS", "GRID_FORMATS", "scene_info_for"]
