"""Draw a flatland scene: hidden geometry (coloured by material), relay wall, SPADs, devices,
the laser ray, the absorbing scene bounds and free emitters.

Headless (Agg ``Figure`` objects, no pyplot); see :mod:`refnlos.plot._figure`.
"""
from __future__ import annotations

import functools
import hashlib
import math
import os
from typing import Optional, Union

import numpy as np

from ..scene.model import (AreaEmitter, BeamEmitter, ConeEmitter, LaserEmitter, PointEmitter,
                           Scene, material_kind)
from ..materials import registry as _materials
from ._figure import new_axes, save_figure

PathLike = Union[str, os.PathLike]

class _MaterialColours(dict):
    """Colour of each material kind (the same in every refnlos figure): the registered material
    types' ``colour`` (:mod:`refnlos.materials`), read live."""

    def _table(self):
        return {t.name: t.colour for t in _materials.types()}

    def get(self, key, default=None):
        return self._table().get(key, default)

    def __getitem__(self, key):
        return self._table()[key]

    def __iter__(self):
        return iter(self._table())

    def __len__(self):
        return len(self._table())

    def __contains__(self, key):
        return key in self._table()

    def items(self):
        return self._table().items()

    def keys(self):
        return self._table().keys()

    def values(self):
        return self._table().values()


MATERIAL_COLORS = _MaterialColours()
WALL_COLOR = "#8c564b"
LASER_COLOR = "#d62728"
SENSOR_COLOR = "#ff7f0e"
SPAD_COLOR = "#e377c2"
EMITTER_COLOR = "#bcbd22"


def _draw_segments(ax, p0, p1, colors, lw, label=None, zorder=2):
    from matplotlib.collections import LineCollection

    segs = np.stack([np.asarray(p0), np.asarray(p1)], axis=1)
    lc = LineCollection(segs, colors=colors, linewidths=lw, label=label, zorder=zorder,
                        capstyle="round")
    ax.add_collection(lc)
    return lc


def _dir(deg):
    a = math.radians(deg)
    return np.array([math.cos(a), math.sin(a)])


def _draw_emitters(ax, emitters, scale):
    for i, e in enumerate(emitters):
        label = "emitter" if i == 0 else None
        if isinstance(e, AreaEmitter):
            ax.plot([e.p0[0], e.p1[0]], [e.p0[1], e.p1[1]], color=EMITTER_COLOR, lw=4,
                    label=label, zorder=4, solid_capstyle="butt")
            mid = 0.5 * (np.asarray(e.p0) + np.asarray(e.p1))
            t = np.asarray(e.p1, float) - np.asarray(e.p0, float)
            n = np.array([-t[1], t[0]]) / max(np.linalg.norm(t), 1e-300)
            ax.annotate("", xy=mid + 0.6 * scale * n, xytext=mid,
                        arrowprops=dict(arrowstyle="->", color=EMITTER_COLOR), zorder=4)
            continue
        pos = np.asarray(e.position, dtype=float)
        ax.plot(*pos, marker="*", ms=14, color=EMITTER_COLOR, mec="k", mew=0.5, label=label,
                zorder=5, ls="none")
        if isinstance(e, ConeEmitter):
            for s in (-0.5, 0.5):
                d = _dir(e.direction_deg + math.degrees(s * e.spread_rad))
                ax.plot(*np.stack([pos, pos + 2 * scale * d]).T, color=EMITTER_COLOR, lw=1,
                        ls="--", zorder=4)
        elif isinstance(e, (BeamEmitter, LaserEmitter)):
            d = _dir(e.direction_deg)
            ax.annotate("", xy=pos + scale * d, xytext=pos,
                        arrowprops=dict(arrowstyle="->", color=EMITTER_COLOR, lw=1.5), zorder=4)
            if isinstance(e, BeamEmitter):
                n = np.array([-d[1], d[0]]) * 0.5 * e.width_m
                ax.plot(*np.stack([pos - n, pos + n]).T, color=EMITTER_COLOR, lw=3, zorder=4)
        elif not isinstance(e, PointEmitter):  # pragma: no cover - new emitter types
            pass


def plot_scene(scene: Scene, ax=None, *, show_spads: bool = True, show_devices: bool = True,
               show_bounds: bool = True, legend: bool = True):
    """Draw ``scene`` into ``ax`` (a new headless figure when None) and return the axes.

    Parameters
    ----------
    scene : a :class:`~refnlos.scene.model.Scene`.
    ax : matplotlib axes to draw into, or None.
    show_spads : draw the SPAD points x_s on the relay wall.
    show_devices : draw the laser device x0 with its ray to the laser spot, and the sensor x_s0.
    show_bounds : draw the absorbing scene box (dashed).
    legend : add a legend of the material kinds and devices present.
    """
    from ..scene.geometry import flatten_scene

    fig, ax = new_axes(ax, figsize=(8.2, 4.2))
    b = scene.bounds
    cx, cy = b.center
    hx, hy = b.half_size
    scale = 0.08 * max(hx, hy)

    soup = flatten_scene(scene)
    if len(soup):
        kinds = [material_kind(m) for m in soup.materials]
        seg_kind = np.array(kinds, dtype=object)[soup.material_index]
        for kind in dict.fromkeys(kinds):
            sel = seg_kind == kind
            _draw_segments(ax, soup.p0[sel], soup.p1[sel], MATERIAL_COLORS.get(kind, "k"), 1.6,
                           label=kind.replace("_", " "))
    if scene.wall is not None:
        w = scene.wall
        ax.plot([w.p0[0], w.p1[0]], [w.p0[1], w.p1[1]], color=WALL_COLOR, lw=4, zorder=3,
                solid_capstyle="butt",
                label=f"relay wall ({material_kind(w.material).replace('_', ' ')})")
        if show_spads:
            pts = np.asarray(scene.spads.positions(), dtype=float).reshape(-1, 2)
            if len(pts):
                off = 0.012 * max(hx, hy) * np.asarray(w.normal)
                ax.plot(pts[:, 0] + off[0], pts[:, 1] + off[1], ls="none", marker="o",
                        ms=2.0, color=SPAD_COLOR, zorder=4, label=f"{len(pts)} SPADs")
        if show_devices:
            lo, lt = np.asarray(scene.laser.origin, float), np.asarray(scene.laser.target, float)
            so = np.asarray(scene.sensor.origin, float)
            mode = scene.capture.mode
            if mode == "single":
                ax.plot(*np.stack([lo, lt]).T, color=LASER_COLOR, lw=1.2, zorder=4,
                        label="laser ray")
            else:  # the laser scans the SPAD points (confocal) or the laser spots (exhaustive)
                pts = scene.capture.laser_points or scene.spads.positions()
                pts = np.asarray(pts, dtype=float).reshape(-1, 2)
                for k, p in enumerate(pts[[0, -1]] if len(pts) > 1 else pts):
                    ax.plot(*np.stack([lo, p]).T, color=LASER_COLOR, lw=0.8, ls="--",
                            zorder=4, label=f"laser scan ({mode})" if k == 0 else None)
            ax.plot(*so, marker="s", ms=9, color=SENSOR_COLOR, mec="k", mew=0.5, ls="none",
                    zorder=6, label="sensor device")
            ax.plot(*lo, marker="^", ms=6, color=LASER_COLOR, mec="k", mew=0.5, ls="none",
                    zorder=7, label="laser device")
    _draw_emitters(ax, scene.emitters, scale)
    if show_bounds:
        from matplotlib.patches import Rectangle

        ax.add_patch(Rectangle((cx - hx, cy - hy), 2 * hx, 2 * hy, fill=False, ls="--", lw=0.8,
                               ec="0.6", zorder=1, label="scene bounds"))
    m = 0.04 * max(hx, hy)
    ax.set_xlim(cx - hx - m, cx + hx + m)
    ax.set_ylim(cy - hy - m, cy + hy + m)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(scene.name)
    if legend:
        ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=7, frameon=False)
    return ax


def save_scene_png(scene: Scene, path: PathLike, *, dpi: int = 150, cache: bool = False,
                   **kwargs) -> None:
    """Draw ``scene`` (keyword arguments as :func:`plot_scene`) and save it atomically to
    ``path`` (``.png``, or ``.pdf`` / ``.svg``).

    ``cache``: also keep the PNG in the on-disk set-up cache (:mod:`refnlos.runtime.disk_cache`),
    where :func:`cached_scene_png` finds it for the same scene and settings."""
    fig, ax = new_axes(None, figsize=(8.2, 4.2))
    plot_scene(scene, ax, **kwargs)
    save_figure(fig, path, dpi=dpi)
    if cache and str(path).lower().endswith(".png"):
        from ..runtime import disk_cache

        key = _picture_key(scene, dpi, kwargs)
        if key is not None:
            with open(path, "rb") as f:
                disk_cache.store("scene-png", key, dict(png=np.frombuffer(f.read(), np.uint8)))


def cached_scene_png(scene: Scene, path: PathLike, *, dpi: int = 150, **kwargs) -> bool:
    """Write ``path`` from the set-up cache if :func:`save_scene_png` with ``cache=True`` drew
    this scene with these settings before (same scene, drawing code and matplotlib version);
    returns whether it did. A fresh ``refnlos run`` of a scene drawn before then skips
    matplotlib (~1 s of CPU beside the render on 2 cores)."""
    from ..runtime import disk_cache
    from ..io._atomic import atomic_path

    key = _picture_key(scene, dpi, kwargs)
    z = disk_cache.load("scene-png", key) if key is not None else None
    if z is None or z["png"].dtype != np.uint8 or z["png"].ndim != 1 or \
            bytes(z["png"][:8]) != b"\x89PNG\r\n\x1a\n":
        return False
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(z["png"].tobytes())
    return True


#: The package folders whose code the scene picture depends on.
_PICTURE_SOURCES = ("plot", "scene", "materials")


@functools.lru_cache(maxsize=1)
def _picture_code() -> str:
    from ..runtime.disk_cache import source_fingerprint

    return source_fingerprint(_PICTURE_SOURCES)


def _picture_key(scene: Scene, dpi, kwargs) -> Optional[str]:
    """Key of a scene picture: the scene (its full repr), the settings, the drawing code and
    matplotlib's version (:func:`refnlos.runtime.disk_cache.package_stamp`); None without
    matplotlib (no caching)."""
    from ..runtime.disk_cache import package_stamp

    mpl = package_stamp("matplotlib")
    if mpl is None:
        return None
    h = hashlib.sha1()
    for part in (repr(scene), repr(dpi), repr(sorted(kwargs.items())), mpl, _picture_code()):
        h.update(part.encode())
        h.update(b"|")
    return h.hexdigest()


__all__ = ["plot_scene", "save_scene_png", "cached_scene_png", "MATERIAL_COLORS"]
