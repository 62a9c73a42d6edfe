"""Save and load reconstructions: lossless float files and display pictures.

``save_image`` picks the format from the extension:

======  ===============================================================================
ext     content
======  ===============================================================================
.npy    the image array itself (its float dtype, unchanged)
.npz    ``image``, ``x_m``, ``y_m``, ``phase`` (when present), ``camera``, ``filter``,
        ``params`` (JSON text): lossless (arrays stored in their dtype, float32 stays float32)
.h5     the same as datasets (``image``, ``x_m``, ``y_m``, ``phase``) and attributes
.png    display picture (REFERENCE §5): normalised by the maximum, tone-mapped, colormap
        "hot" (Flatland's), **y up** (the top row of the picture is the largest y)
======  ===============================================================================

A reconstruction is any object with an ``image`` (ny, nx) attribute and optionally ``phase``,
``x_m`` (nx,), ``y_m`` (ny,), ``camera``, ``filter``, ``params`` (duck typing:
``refnlos.imaging.Reconstruction`` or :class:`ImageData`), or a plain 2-D array (coordinates
unknown; row 0 is taken as the smallest y, the refnlos convention). Every write is atomic.
"""
from __future__ import annotations

import io as _io
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, Optional, Sequence, Union

import numpy as np

from . import _meta
from ._atomic import atomic_path
from ..options import ToneMap

PathLike = Union[str, os.PathLike]

TONES = ToneMap.values()
IMAGE_EXTENSIONS = (".npy", ".npz", ".h5", ".hdf5", ".png")
VIDEO_EXTENSIONS = (".gif", ".mp4")


class ImageFileError(ValueError):
    """An image file cannot be written or read (bad extension, bad array, missing package)."""


@dataclass
class ImageData:
    """A reconstruction as stored in an image file (duck-types ``Reconstruction``).

    Attributes
    ----------
    image : (ny, nx) float array (magnitude).
    phase : (ny, nx) float array in radians, or None.
    x_m : (nx,) voxel-centre x coordinates (metres), or None when unknown.
    y_m : (ny,) voxel-centre y coordinates (metres), or None when unknown.
    camera, filter : names, or None.
    params : the imaging parameters.
    """

    image: np.ndarray
    phase: Optional[np.ndarray] = None
    x_m: Optional[np.ndarray] = None
    y_m: Optional[np.ndarray] = None
    camera: Optional[str] = None
    filter: Optional[str] = None
    params: Dict[str, Any] = field(default_factory=dict)

    @property
    def extent(self):
        """(x_min, x_max, y_min, y_max) of the voxel edges, for ``imshow(origin="lower")``."""
        return _extent(self.x_m, self.y_m, self.image.shape)


# --------------------------------------------------------------------------------------------
# input normalisation
# --------------------------------------------------------------------------------------------


def as_image_data(obj: Any, what: str = "image") -> ImageData:
    """An :class:`ImageData` view of a reconstruction-like object or a 2-D array."""
    if isinstance(obj, ImageData):
        return obj
    if isinstance(obj, np.ndarray) or isinstance(obj, (list, tuple)):
        img = np.asarray(obj)
        _check_2d(img, what)
        return ImageData(image=img)
    if not hasattr(obj, "image"):
        raise ImageFileError(f"{what}: expected a 2-D array or an object with an 'image' "
                             f"attribute (a Reconstruction), got {type(obj).__name__}")
    img = np.asarray(obj.image)
    _check_2d(img, f"{what}.image")
    phase = getattr(obj, "phase", None)
    if phase is not None:
        phase = np.asarray(phase)
        if phase.shape != img.shape:
            raise ImageFileError(f"{what}.phase: shape {phase.shape} differs from image "
                                 f"{img.shape}")
    x_m, y_m = getattr(obj, "x_m", None), getattr(obj, "y_m", None)
    x_m = None if x_m is None else np.asarray(x_m, dtype=np.float64).reshape(-1)
    y_m = None if y_m is None else np.asarray(y_m, dtype=np.float64).reshape(-1)
    if x_m is not None and len(x_m) != img.shape[1]:
        raise ImageFileError(f"{what}.x_m: {len(x_m)} values for an image {img.shape[1]} wide")
    if y_m is not None and len(y_m) != img.shape[0]:
        raise ImageFileError(f"{what}.y_m: {len(y_m)} values for an image {img.shape[0]} high")
    params = getattr(obj, "params", None)
    return ImageData(image=img, phase=phase, x_m=x_m, y_m=y_m,
                     camera=_opt_str(getattr(obj, "camera", None)),
                     filter=_opt_str(getattr(obj, "filter", None)),
                     params=dict(params) if isinstance(params, dict) else {})


def _opt_str(v):
    return None if v is None else str(v)


def _check_2d(img: np.ndarray, what: str) -> None:
    if img.ndim != 2:
        raise ImageFileError(f"{what}: expected a 2-D (ny, nx) array, got shape {img.shape}")
    if img.dtype.kind not in "fiub":
        raise ImageFileError(f"{what}: expected real numbers, got dtype {img.dtype} (save "
                             "np.abs() of a complex image, or its phase with save_phase_png)")
    if 0 in img.shape:
        raise ImageFileError(f"{what}: empty image of shape {img.shape}")


def _extent(x_m, y_m, shape):
    ny, nx = shape
    if x_m is None or y_m is None:
        return (-0.5, nx - 0.5, -0.5, ny - 0.5)

    def edges(c):
        if len(c) == 1:
            return c[0] - 0.5, c[0] + 0.5
        h = 0.5 * (c[-1] - c[0]) / (len(c) - 1)
        return c[0] - h, c[-1] + h

    x0, x1 = edges(x_m)
    y0, y1 = edges(y_m)
    return (float(x0), float(x1), float(y0), float(y1))


def _ext(path: PathLike, allowed: Sequence[str], what: str) -> str:
    ext = Path(path).suffix.lower()
    if ext not in allowed:
        raise ImageFileError(f"{what}: {os.fspath(path)!r} has extension {ext or '(none)'!r}; "
                             f"use one of {', '.join(allowed)}")
    return ext


# --------------------------------------------------------------------------------------------
# tone mapping and colour
# --------------------------------------------------------------------------------------------


NORMALIZATIONS = ("auto", "max", "minmax")


def tone_map(image: np.ndarray, tone: str = "linear", *, vmax: Optional[float] = None,
             log_decades: float = 3.0, normalize: str = "auto") -> np.ndarray:
    """Display values in [0, 1].

    Normalisation (REFERENCE §5): ``max`` divides by ``vmax`` (default: the image maximum) and
    clips below 0; ``minmax`` maps [min, max] to [0, 1] (Flatland's display of the signed
    Laplacian / LoG images); ``auto`` (default) is ``max`` for non-negative images and
    ``minmax`` when the image has negative values. Then ``tone``: ``linear`` (as is), ``sqrt``,
    or ``log`` (``1 + log10(v) / log_decades``: the top ``log_decades`` decades map to [0, 1]).
    An all-zero image maps to 0; NaN / inf pixels map to 0.
    """
    tone = ToneMap.canonical(tone, error=ImageFileError)
    if normalize not in NORMALIZATIONS:
        raise ImageFileError(f"normalize: {normalize!r} is not one of "
                             f"{', '.join(NORMALIZATIONS)}")
    if not (log_decades > 0):
        raise ImageFileError(f"log_decades: {log_decades!r} must be positive")
    img = np.asarray(image, dtype=np.float64)
    finite = np.isfinite(img)
    img = np.where(finite, img, 0.0)
    lo = float(np.min(img[finite])) if finite.any() else 0.0
    if normalize == "minmax" or (normalize == "auto" and lo < 0 and vmax is None):
        hi = float(np.max(img[finite])) if vmax is None else float(vmax)
        v = (img - lo) / (hi - lo) if hi > lo else np.zeros_like(img)
        v[~finite] = 0.0
    else:
        if vmax is None:
            vmax = float(np.max(img[finite])) if finite.any() else 0.0
        v = img / vmax if vmax > 0 else np.zeros_like(img)
    v = np.clip(v, 0.0, 1.0)
    if tone == "sqrt":
        v = np.sqrt(v)
    elif tone == "log":
        v = np.clip(1.0 + np.log10(np.maximum(v, 1e-300)) / log_decades, 0.0, 1.0)
    return v


def _colormap(cmap: str):
    import matplotlib

    try:
        return matplotlib.colormaps[cmap]
    except KeyError:
        raise ImageFileError(f"cmap: {cmap!r} is not a matplotlib colormap (try 'hot', "
                             "'inferno', 'gray', 'twilight')") from None


#: Colour tables of the colormaps used in this process: name → (N, 3) uint8.
_LUTS: Dict[str, np.ndarray] = {}


def _colormap_lut(cmap: str) -> np.ndarray:
    """The (N, 3) uint8 colour table of the matplotlib colormap ``cmap`` (N entries, 256 for
    most). Importing matplotlib costs ~0.15 s of a short command, so the table is kept in the
    on-disk set-up cache (:mod:`refnlos.runtime.disk_cache`, keyed by the name and
    matplotlib's version) and a later process reads it from there."""
    lut = _LUTS.get(cmap)
    if lut is not None:
        return lut
    from ..runtime import disk_cache

    stamp = disk_cache.package_stamp("matplotlib")
    key = f"{cmap}|{stamp}" if stamp is not None else None
    z = disk_cache.load("colormap", key) if key is not None else None
    if z is not None and z["lut"].dtype == np.uint8 and z["lut"].ndim == 2 and \
            z["lut"].shape[1] == 3 and len(z["lut"]):
        lut = np.array(z["lut"])
    else:
        cm = _colormap(cmap)
        lut = np.ascontiguousarray(cm(np.arange(cm.N), bytes=True)[:, :3])
        if key is not None:
            disk_cache.store("colormap", key, dict(lut=lut))
    _LUTS[cmap] = lut
    return lut


def colorize(values01: np.ndarray, cmap: str = "hot") -> np.ndarray:
    """(ny, nx) values in [0, 1] → (ny, nx, 3) uint8 RGB through a matplotlib colormap: the
    value v picks entry ⌊v·N⌋ of its N-entry table (v = 1: the last), as the colormap does;
    NaN is black."""
    lut = _colormap_lut(cmap)
    n = len(lut)
    v = np.asarray(values01, dtype=np.float64)
    bad = ~np.isfinite(v)
    xa = np.clip(np.where(bad, 0.0, v) * n, 0, n - 1).astype(np.intp)
    rgb = lut[xa]
    if bad.any():
        rgb[bad] = 0
    return rgb


def _y_up(rgb: np.ndarray, y_m: Optional[np.ndarray]) -> np.ndarray:
    """Flip rows so the picture's top row is the largest y (unless y_m already decreases)."""
    if y_m is not None and len(y_m) > 1 and y_m[-1] < y_m[0]:
        return rgb
    return rgb[::-1]


def _segments_of(overlay) -> np.ndarray:
    """(N, 2, 2) segments of an overlay: a Scene (hidden geometry + relay wall), a SegmentSoup,
    or an array of segments."""
    if hasattr(overlay, "objects") and hasattr(overlay, "wall"):
        from ..scene.geometry import flatten_scene

        soup = flatten_scene(overlay)
        segs = [np.stack([soup.p0, soup.p1], axis=1)] if len(soup) else []
        if overlay.wall is not None:
            segs.append(np.array([[overlay.wall.p0, overlay.wall.p1]], dtype=np.float64))
        return np.concatenate(segs) if segs else np.zeros((0, 2, 2))
    if hasattr(overlay, "p0") and hasattr(overlay, "p1"):
        return np.stack([np.asarray(overlay.p0), np.asarray(overlay.p1)], axis=1)
    arr = np.asarray(overlay, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[1:] != (2, 2):
        raise ImageFileError(f"overlay: expected a Scene, a SegmentSoup or an (N, 2, 2) array of "
                             f"segments, got shape {arr.shape}")
    return arr


def draw_segments(rgb: np.ndarray, segments: np.ndarray, x_m: np.ndarray, y_m: np.ndarray,
                  color=(0, 255, 255)) -> np.ndarray:
    """Rasterise segments (metres) into an RGB image whose row i is y_m[i] (before the y-up flip).
    Points outside the picture are skipped. Returns a new array."""
    out = rgb.copy()
    ny, nx = out.shape[:2]
    dx = (x_m[-1] - x_m[0]) / (nx - 1) if nx > 1 else 1.0
    dy = (y_m[-1] - y_m[0]) / (ny - 1) if ny > 1 else 1.0
    seg = np.asarray(segments, dtype=np.float64).reshape(-1, 2, 2)
    if len(seg) == 0:
        return out
    a, b = seg[:, 0], seg[:, 1]
    # n points per segment, at t = i / (n − 1) (np.linspace's values), all segments at once
    # (one NumPy pass instead of one per segment: the Bunny's 780 took 60 ms)
    n = np.ceil(2 * np.maximum(np.abs(b[:, 0] - a[:, 0]) / abs(dx),
                               np.abs(b[:, 1] - a[:, 1]) / abs(dy))).astype(np.int64) + 2
    which = np.repeat(np.arange(len(seg)), n)
    i = np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)
    t = i * np.repeat(1.0 / (n - 1), n)
    t[np.cumsum(n) - 1] = 1.0
    a, b = a[which], b[which]
    px = np.rint((a[:, 0] + t * (b[:, 0] - a[:, 0]) - x_m[0]) / dx).astype(np.int64)
    py = np.rint((a[:, 1] + t * (b[:, 1] - a[:, 1]) - y_m[0]) / dy).astype(np.int64)
    ok = (px >= 0) & (px < nx) & (py >= 0) & (py < ny)
    out[py[ok], px[ok]] = color
    return out


def render_rgb(image: Any, *, tone: str = "linear", cmap: str = "hot",
               vmax: Optional[float] = None, log_decades: float = 3.0, normalize: str = "auto",
               overlay=None, overlay_color=(0, 255, 255)) -> np.ndarray:
    """The (ny, nx, 3) uint8 picture that :func:`save_image` writes to PNG (y up)."""
    d = as_image_data(image)
    rgb = colorize(tone_map(d.image, tone, vmax=vmax, log_decades=log_decades,
                            normalize=normalize), cmap)
    if overlay is not None:
        if d.x_m is None or d.y_m is None:
            raise ImageFileError("overlay: needs an image with coordinates (x_m, y_m); a plain "
                                 "array has none")
        rgb = draw_segments(rgb, _segments_of(overlay), d.x_m, d.y_m, overlay_color)
    return _y_up(rgb, d.y_m)


def png_bytes(rgb: np.ndarray) -> bytes:
    """An 8-bit RGB PNG of ``rgb`` (uint8, shape (height, width, 3)), encoded with NumPy and
    zlib: every row with the *Sub* filter (each byte minus the byte 3 to its left), zlib level
    6, one IDAT chunk. (PIL's import alone took ~47 ms of a fresh ``refnlos run``; PIL still
    reads images, :func:`load_image`.)"""
    import struct
    import zlib

    rgb = np.ascontiguousarray(rgb, np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"png_bytes: rgb must have shape (height, width, 3), got {rgb.shape}")
    h, w, _ = rgb.shape
    raw = rgb.reshape(h, 3 * w)
    rows = np.empty((h, 3 * w + 1), np.uint8)
    rows[:, 0] = 1                                    # filter type 1: Sub
    rows[:, 1:4] = raw[:, :3]
    np.subtract(raw[:, 3:], raw[:, :-3], out=rows[:, 4:])   # modulo 256

    def chunk(tag: bytes, payload: bytes) -> bytes:
        return (struct.pack(">I", len(payload)) + tag + payload
                + struct.pack(">I", zlib.crc32(tag + payload) & 0xFFFFFFFF))

    return (b"\x89PNG\r\n\x1a\n"
            + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(rows.tobytes(), 6)) + chunk(b"IEND", b""))


def _write_png(path: PathLike, rgb: np.ndarray) -> None:
    data = png_bytes(rgb)
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


# --------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------


def save_image(path: PathLike, recon_or_array: Any, *, tone: str = "linear", cmap: str = "hot",
               overlay=None, vmax: Optional[float] = None, log_decades: float = 3.0,
               normalize: str = "auto", overlay_color=(0, 255, 255)) -> None:
    """Write a reconstruction (or a 2-D array) to ``path``; the extension picks the format.

    Parameters
    ----------
    path : ``.npy`` (the image array), ``.npz`` / ``.h5`` (image, phase, x_m, y_m, camera,
        filter, params; lossless) or ``.png`` (display picture, y up).
    recon_or_array : a Reconstruction-like object (``image`` attribute, see module doc) or a
        (ny, nx) array.
    tone : PNG only: ``linear``, ``sqrt`` or ``log`` (top ``log_decades`` decades).
    cmap : PNG only: matplotlib colormap name (default ``hot``, as Flatland).
    overlay : PNG only: a Scene (hidden geometry and relay wall), a SegmentSoup or an (N, 2, 2)
        array of segments (metres) drawn in ``overlay_color``; needs x_m / y_m.
    vmax : PNG only: value mapped to the top of the colormap (default: the image maximum).
    normalize : PNG only: ``auto`` / ``max`` / ``minmax``, see :func:`tone_map`.

    The write is atomic (``path + ".tmp"``, then rename).
    """
    ext = _ext(path, IMAGE_EXTENSIONS, "save_image")
    if ext == ".png":
        rgb = render_rgb(recon_or_array, tone=tone, cmap=cmap, vmax=vmax,
                         log_decades=log_decades, normalize=normalize, overlay=overlay,
                         overlay_color=overlay_color)
        _write_png(path, rgb)
        return
    if overlay is not None:
        raise ImageFileError(f"save_image: overlay is for .png pictures, not {ext} data files")
    d = as_image_data(recon_or_array)
    if ext == ".npy":
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                np.save(f, d.image, allow_pickle=False)
    elif ext == ".npz":
        arrays = {"image": d.image}
        for name in ("phase", "x_m", "y_m"):
            if getattr(d, name) is not None:
                arrays[name] = getattr(d, name)
        arrays["camera"] = np.array(d.camera or "")
        arrays["filter"] = np.array(d.filter or "")
        arrays["params"] = np.array(_meta.dumps(d.params))
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                # stored, not deflated: float32 image values barely compress (fig6's 910 × 512
                # image: 3.50 of 3.74 MB) and deflating took 0.19 s of a 2.7 s `refnlos run`
                np.savez(f, **arrays)
    else:  # .h5 / .hdf5
        import h5py

        with atomic_path(path) as tmp:
            with h5py.File(tmp, "w") as f:
                f.create_dataset("image", data=d.image)
                for name in ("phase", "x_m", "y_m"):
                    if getattr(d, name) is not None:
                        f.create_dataset(name, data=getattr(d, name))
                f.attrs["camera"] = d.camera or ""
                f.attrs["filter"] = d.filter or ""
                f.attrs["params"] = _meta.dumps(d.params)
                f.attrs["content"] = "refnlos reconstruction"


def save_phase_png(path: PathLike, recon_or_phase: Any, *, cmap: str = "twilight",
                   modulate: bool = False) -> None:
    """Write the phase (radians) of a reconstruction as a PNG with a cyclic colormap.

    Phase in [−π, π] maps to [0, 1] of ``cmap`` (default ``twilight``, cyclic, so −π and π have
    the same colour). ``modulate=True`` scales the brightness by the normalised magnitude
    (``recon.image / max``), hiding the phase of empty voxels. y up, as :func:`save_image`.
    """
    _ext(path, (".png",), "save_phase_png")
    if isinstance(recon_or_phase, np.ndarray):
        phase, mag, y_m = np.asarray(recon_or_phase, dtype=np.float64), None, None
        _check_2d(phase, "phase")
    else:
        d = as_image_data(recon_or_phase, "recon")
        if d.phase is None:
            raise ImageFileError("save_phase_png: this reconstruction has no phase (phase is "
                                 "None; only the phasor filter gives one)")
        phase, mag, y_m = np.asarray(d.phase, dtype=np.float64), d.image, d.y_m
    v = np.mod(np.where(np.isfinite(phase), phase, 0.0) + np.pi, 2 * np.pi) / (2 * np.pi)
    rgb = colorize(v, cmap)
    if modulate:
        if mag is None:
            raise ImageFileError("save_phase_png: modulate=True needs a reconstruction (with an "
                                 "image), not a bare phase array")
        w = tone_map(mag, "linear", normalize="max")
        rgb = np.rint(rgb * w[..., None]).astype(np.uint8)
    _write_png(path, _y_up(rgb, y_m))


def load_image(path: PathLike) -> ImageData:
    """Read an image written by :func:`save_image` (``.npy``, ``.npz``, ``.h5``).

    Raises :class:`ImageFileError` naming the file and the problem (PNG is a display format and
    is not read back: load the ``.npz`` / ``.h5``).
    """
    ext = _ext(path, (".npy", ".npz", ".h5", ".hdf5"), "load_image")
    p = Path(path)
    if not p.is_file():
        raise ImageFileError(f"{p}: no such file")
    try:
        if ext == ".npy":
            img = np.load(p, allow_pickle=False)
            _check_2d(img, f"{p}: image")
            return ImageData(image=img)
        if ext == ".npz":
            with np.load(p, allow_pickle=False) as z:
                if "image" not in z.files:
                    raise ImageFileError(f"{p}: no 'image' array (has {', '.join(z.files)})")
                get = lambda k: z[k] if k in z.files else None  # noqa: E731
                d = ImageData(image=z["image"], phase=get("phase"), x_m=get("x_m"),
                              y_m=get("y_m"),
                              camera=str(z["camera"]) if "camera" in z.files else None,
                              filter=str(z["filter"]) if "filter" in z.files else None,
                              params=_meta.loads(str(z["params"])) if "params" in z.files
                              else {})
        else:
            import h5py

            with h5py.File(p, "r") as f:
                if "image" not in f:
                    hint = " (it looks like a capture: use refnlos.io.hdf5.read_capture)" \
                        if "H" in f else ""
                    raise ImageFileError(f"{p}: no 'image' dataset{hint}")
                get = lambda k: f[k][()] if k in f else None  # noqa: E731
                attr = lambda k: (f.attrs[k].decode() if isinstance(f.attrs[k], bytes)  # noqa
                                  else str(f.attrs[k])) if k in f.attrs else None
                d = ImageData(image=f["image"][()], phase=get("phase"), x_m=get("x_m"),
                              y_m=get("y_m"), camera=attr("camera"), filter=attr("filter"),
                              params=_meta.loads(attr("params")) if attr("params") else {})
    except ImageFileError:
        raise
    except (OSError, ValueError, KeyError, EOFError) as e:
        raise ImageFileError(f"{p}: cannot be read as a {ext} image ({e})") from None
    d.camera = d.camera or None
    d.filter = d.filter or None
    _check_2d(np.asarray(d.image), f"{p}: image")
    return d


# --------------------------------------------------------------------------------------------
# video
# --------------------------------------------------------------------------------------------


def _frames_of(frames: Any) -> tuple:
    """(list of (ny, nx) arrays, y_m or None) from an array (n, ny, nx), a sequence of
    arrays / reconstructions, or an object with ``frames`` (or a 3-D ``image``)."""
    y_m = getattr(frames, "y_m", None)
    if not isinstance(frames, (np.ndarray, list, tuple)):
        if hasattr(frames, "frames"):
            frames = frames.frames
        elif hasattr(frames, "image") and np.ndim(frames.image) == 3:
            frames = frames.image
        else:
            raise ImageFileError(f"save_video: frames: expected an (n, ny, nx) array, a list of "
                                 f"images, or an object with 'frames'; got {type(frames).__name__}")
    if isinstance(frames, np.ndarray):
        if frames.ndim != 3:
            raise ImageFileError(f"save_video: frames: expected shape (n, ny, nx), got "
                                 f"{frames.shape}")
        out = [frames[i] for i in range(len(frames))]
    else:
        out = []
        for i, fr in enumerate(frames):
            d = as_image_data(fr, f"frames[{i}]")
            out.append(d.image)
            y_m = d.y_m if y_m is None else y_m
    if not out:
        raise ImageFileError("save_video: frames: no frames")
    shape = np.shape(out[0])
    for i, fr in enumerate(out):
        _check_2d(np.asarray(fr), f"frames[{i}]")
        if np.shape(fr) != shape:
            raise ImageFileError(f"save_video: frames[{i}] has shape {np.shape(fr)}, frame 0 has "
                                 f"{shape}")
    return out, (None if y_m is None else np.asarray(y_m).reshape(-1))


def save_video(path: PathLike, frames: Any, *, fps: float = 10.0, tone: str = "linear",
               cmap: str = "hot", scale: str = "global", log_decades: float = 3.0,
               loop: int = 0) -> None:
    """Write frames as an animated ``.gif`` (Pillow) or ``.mp4`` (needs ``imageio-ffmpeg``).

    Parameters
    ----------
    frames : (n, ny, nx) array, a sequence of 2-D arrays / reconstructions, or an object with a
        ``frames`` attribute (e.g. a time-gated fluence result).
    fps : frames per second (> 0).
    scale : ``global`` (one maximum over all frames: brightness comparable in time) or
        ``per_frame``.
    tone, cmap, log_decades : as :func:`save_image`.
    loop : GIF loop count (0: forever).
    """
    ext = _ext(path, VIDEO_EXTENSIONS, "save_video")
    if not (fps > 0):
        raise ImageFileError(f"save_video: fps={fps!r} must be positive")
    if scale not in ("global", "per_frame"):
        raise ImageFileError(f"save_video: scale={scale!r} must be 'global' or "
                             "'per_frame'")
    if ext == ".mp4":
        try:
            import imageio.v2 as iio  # noqa: F401
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise ImageFileError("save_video: writing .mp4 needs the imageio-ffmpeg package "
                                 "(pip install imageio imageio-ffmpeg); write a .gif instead") \
                from None
    imgs, y_m = _frames_of(frames)
    vmax = None
    if scale == "global":
        fin = [np.asarray(f, dtype=np.float64) for f in imgs]
        vals = [np.max(f[np.isfinite(f)]) for f in fin if np.isfinite(f).any()]
        vmax = float(max(vals)) if vals else 0.0
    rgbs = [_y_up(colorize(tone_map(f, tone, vmax=vmax, log_decades=log_decades), cmap), y_m)
            for f in imgs]
    if ext == ".gif":
        from PIL import Image

        pics = [Image.fromarray(np.ascontiguousarray(r), mode="RGB") for r in rgbs]
        buf = _io.BytesIO()
        pics[0].save(buf, format="GIF", save_all=True, append_images=pics[1:],
                     duration=max(1, int(round(1000.0 / fps))), loop=int(loop))
        with atomic_path(path) as tmp:
            with open(tmp, "wb") as f:
                f.write(buf.getvalue())
    else:
        import imageio.v2 as iio

        with atomic_path(path) as tmp:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                w = iio.get_writer(os.fspath(tmp), format="FFMPEG", fps=float(fps),
                                   macro_block_size=1)
                try:
                    for r in rgbs:
                        w.append_data(r)
                finally:
                    w.close()


__all__ = ["save_image", "save_phase_png", "load_image", "save_video", "ImageData",
           "ImageFileError", "tone_map", "colorize", "render_rgb", "as_image_data",
           "draw_segments"]
