"""The NLOS set-up drawn over pictures of H and of reconstructions: the relay wall, the SPAD
points x_s, the laser spot(s) x_l, and the mirror region behind the wall.

A :class:`Setup` is read from a :class:`~refnlos.scene.model.Scene`, from a
:class:`~refnlos.capture.Capture` (the points it was captured with; the wall's ends from a
scene when one is given) or from both (:func:`setup_of`). Drawing is headless (Agg ``Figure``
objects, no pyplot).

The mirror region: a planar relay wall sees both of its sides alike, so backprojection puts a
mirror image of the hidden scene behind the wall (the half-plane on the far side of the wall's
line from its normal). That region holds no reconstruction of anything and is hatched
(:func:`draw_behind_wall`); the Bunny's "brightest voxel" (1.528, 0.049) is there.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence, Tuple

import numpy as np

#: Colours of the set-up drawn over a heat map (chosen to read on "hot" and on the diverging
#: map alike; the scene picture's palette is in refnlos.plot.scene).
WALL_OVERLAY_COLOR = "#00bfff"      # deep sky blue
SPAD_OVERLAY_COLOR = "#39ff14"      # neon green
LASER_OVERLAY_COLOR = "#ff00ff"     # magenta
GEOMETRY_OVERLAY_COLOR = "#00ffff"  # cyan (the true hidden geometry, as the raw PNG's overlay)
BEHIND_WALL_FACE = (0.6, 0.6, 0.6, 0.3)
BEHIND_WALL_HATCH = (0.9, 0.9, 0.9, 0.6)


@dataclass(frozen=True)
class Setup:
    """Where the relay wall, the SPADs and the laser spots are (metres).

    Attributes
    ----------
    wall_p0, wall_p1 : the wall's ends (or the ends of the SPAD span when the wall's ends are
        unknown, ``wall_known=False``).
    normal : unit normal of the wall facing the hidden scene.
    spads : (S, 2) SPAD points x_s.
    laser_spots : (L, 2) laser spots x_l (the SPAD points for a confocal capture).
    mode : ``single``, ``confocal`` or ``exhaustive``.
    wall_known : whether ``wall_p0`` / ``wall_p1`` are the wall's ends.
    H_unit : the unit of the capture's H when it is not refnlos's (``metadata["H_unit"]``, e.g.
        an imported Flatland signal), else None.
    """

    wall_p0: Tuple[float, float]
    wall_p1: Tuple[float, float]
    normal: Tuple[float, float]
    spads: np.ndarray
    laser_spots: np.ndarray
    mode: str = "single"
    wall_known: bool = True
    H_unit: Optional[str] = None


def laser_spot_on_wall(origin, target, p0, p1) -> Optional[np.ndarray]:
    """Where the ray ``origin`` → ``target`` meets the wall line through ``p0``, ``p1`` (the
    laser spot of a single capture), or None when it is parallel or points away."""
    o = np.asarray(origin, float)
    d = np.asarray(target, float) - o
    e = np.asarray(p1, float) - np.asarray(p0, float)
    den = d[0] * e[1] - d[1] * e[0]
    if not np.linalg.norm(d) > 0 or abs(den) < 1e-12:
        return None
    w = np.asarray(p0, float) - o
    t = (w[0] * e[1] - w[1] * e[0]) / den
    return o + t * d if t > 0 else None


def _from_scene(scene) -> Optional[Setup]:
    w = getattr(scene, "wall", None)
    if w is None:
        return None
    spads = np.asarray(scene.spads.positions(), float).reshape(-1, 2)
    mode = scene.capture.mode
    if mode == "single":
        hit = laser_spot_on_wall(scene.laser.origin, scene.laser.target, w.p0, w.p1)
        spots = np.zeros((0, 2)) if hit is None else hit[None, :]
    elif mode == "confocal":
        spots = spads
    else:
        lp = scene.capture.laser_points
        spots = spads if lp is None else np.asarray(lp, float).reshape(-1, 2)
    return Setup(tuple(map(float, w.p0)), tuple(map(float, w.p1)),
                 tuple(map(float, w.normal)), spads, spots, mode, True)


def _from_capture(capture, scene=None) -> Setup:
    spads = np.asarray(capture.spad_points, float).reshape(-1, 2)
    normals = np.asarray(capture.spad_normals, float).reshape(-1, 2)
    n = normals[0] if len(normals) and np.linalg.norm(normals[0]) > 0 else np.array([-1.0, 0])
    n = n / np.linalg.norm(n)
    unit = (capture.metadata or {}).get("H_unit")
    unit = str(unit) if unit else None
    wall = getattr(scene, "wall", None) if scene is not None else None
    if wall is not None:
        return Setup(tuple(map(float, wall.p0)), tuple(map(float, wall.p1)),
                     tuple(map(float, wall.normal)), spads,
                     np.asarray(capture.laser_points, float).reshape(-1, 2), capture.mode, True,
                     unit)
    # the wall's ends are unknown: the span of the SPADs along the wall's tangent
    t = np.array([n[1], -n[0]])   # p0 -> p1 with the normal on its left
    u = (spads - spads[0]) @ t
    lo, hi = float(u.min()), float(u.max())
    half = 0.5 * (hi - lo) / max(len(spads) - 1, 1) if len(spads) > 1 else 0.0
    p0 = spads[0] + (lo - half) * t
    p1 = spads[0] + (hi + half) * t
    return Setup(tuple(map(float, p0)), tuple(map(float, p1)), tuple(map(float, n)), spads,
                 np.asarray(capture.laser_points, float).reshape(-1, 2), capture.mode, False,
                 unit)


def setup_of(obj=None, scene=None) -> Optional[Setup]:
    """The :class:`Setup` of a Scene, a Capture (with ``scene`` for the wall's ends) or a
    Setup; None for None or a scene without a relay wall."""
    if obj is None:
        obj, scene = scene, None
    if obj is None or isinstance(obj, Setup):
        return obj
    if hasattr(obj, "spad_points") and hasattr(obj, "H"):
        return _from_capture(obj, scene)
    return _from_scene(obj)


def behind_wall_polygon(setup: Setup, extent: Sequence[float]) -> np.ndarray:
    """(K, 2) polygon: the rectangle ``extent`` = (x0, x1, y0, y1) clipped to the half-plane
    behind the wall's line, {x : (x − wall_p0) · normal < 0}. Empty (0, 2) when none of the
    rectangle is behind the wall."""
    x0, x1, y0, y1 = (float(v) for v in extent)
    x0, x1 = min(x0, x1), max(x0, x1)
    y0, y1 = min(y0, y1), max(y0, y1)
    rect = [(x0, y0), (x1, y0), (x1, y1), (x0, y1)]
    p = np.asarray(setup.wall_p0, float)
    n = np.asarray(setup.normal, float)

    def side(q):
        return float((np.asarray(q) - p) @ n)

    out = []
    for i in range(4):
        a, b = rect[i], rect[(i + 1) % 4]
        sa, sb = side(a), side(b)
        if sa < 0:
            out.append(a)
        if (sa < 0) != (sb < 0) and sa != sb:
            t = sa / (sa - sb)
            out.append((a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])))
    return np.asarray(out, float).reshape(-1, 2)


def draw_behind_wall(ax, setup: Setup, extent, *, label: str = "behind the relay wall "
                     "(mirror image)", zorder: float = 2.5):
    """Hatch the part of ``extent`` behind the wall (:func:`behind_wall_polygon`); returns the
    patch or None."""
    from matplotlib.patches import Polygon

    poly = behind_wall_polygon(setup, extent)
    if len(poly) < 3:
        return None
    patch = Polygon(poly, closed=True, facecolor=BEHIND_WALL_FACE, edgecolor=BEHIND_WALL_HATCH,
                    linewidth=0.0, hatch="///", zorder=zorder, label=label)
    ax.add_patch(patch)
    return patch


def draw_setup(ax, setup: Setup, *, spad_size: float = 2.5, zorder: float = 4.0) -> dict:
    """Draw the wall (a line), the SPADs (dots) and the laser spot(s) (stars) of ``setup``
    into ``ax`` in data coordinates; returns the artists by name."""
    arts = {}
    wall_label = "relay wall" if setup.wall_known else "relay wall (SPAD span)"
    (arts["wall"],) = ax.plot([setup.wall_p0[0], setup.wall_p1[0]],
                              [setup.wall_p0[1], setup.wall_p1[1]], color=WALL_OVERLAY_COLOR,
                              lw=2.0, solid_capstyle="butt", zorder=zorder, label=wall_label)
    if len(setup.spads):
        (arts["spads"],) = ax.plot(setup.spads[:, 0], setup.spads[:, 1], ls="none", marker="o",
                                   ms=spad_size, mew=0.0, color=SPAD_OVERLAY_COLOR,
                                   zorder=zorder + 0.1, label=f"{len(setup.spads)} SPADs")
    spots = np.asarray(setup.laser_spots, float).reshape(-1, 2)
    if len(spots) and setup.mode != "confocal":
        label = "laser spot" if len(spots) == 1 else f"{len(spots)} laser spots"
        (arts["laser"],) = ax.plot(spots[:, 0], spots[:, 1], ls="none", marker="*", ms=9,
                                   mew=0.5, mec="k", color=LASER_OVERLAY_COLOR,
                                   zorder=zorder + 0.2, label=label)
    elif setup.mode == "confocal" and len(spots):
        # the laser scans the SPAD points: mark the scan's ends
        ends = spots[[0, -1]] if len(spots) > 1 else spots
        (arts["laser"],) = ax.plot(ends[:, 0], ends[:, 1], ls="none", marker="*", ms=9,
                                   mew=0.5, mec="k", color=LASER_OVERLAY_COLOR,
                                   zorder=zorder + 0.2, label="laser spots = SPADs (confocal)")
    return arts


def hidden_segments(scene) -> np.ndarray:
    """(N, 2, 2) segments of a scene's hidden geometry (no relay wall)."""
    from ..scene.geometry import flatten_scene

    soup = flatten_scene(scene)
    if not len(soup):
        return np.zeros((0, 2, 2))
    return np.stack([np.asarray(soup.p0, float), np.asarray(soup.p1, float)], axis=1)


def draw_geometry(ax, scene, *, zorder: float = 3.5):
    """The true hidden geometry of ``scene`` as thin cyan lines (a LineCollection)."""
    from matplotlib.collections import LineCollection

    segs = hidden_segments(scene) if hasattr(scene, "objects") else \
        np.asarray(scene, float).reshape(-1, 2, 2)
    lc = LineCollection(segs, colors=GEOMETRY_OVERLAY_COLOR, linewidths=0.9, zorder=zorder,
                        label="true geometry")
    ax.add_collection(lc)
    return lc


__all__ = ["Setup", "setup_of", "draw_setup", "draw_behind_wall", "behind_wall_polygon",
           "draw_geometry", "hidden_segments", "laser_spot_on_wall", "WALL_OVERLAY_COLOR",
           "SPAD_OVERLAY_COLOR", "LASER_OVERLAY_COLOR", "GEOMETRY_OVERLAY_COLOR"]
